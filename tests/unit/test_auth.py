"""Authentication: key loading, replay guard, and forged/tampered/replayed messages refused."""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest

from groundstation import cli as gs_cli
from onboard import auth, wire
from onboard import cli as onboard_cli
from onboard.auth import ReplayGuard, SwarmKey
from onboard.errors import ConfigError, DecodeError
from onboard.recording import ReplayTransport
from onboard.transport.bus import SwarmBus

pytestmark = pytest.mark.unit

SECRET = b"0123456789abcdef0123456789abcdef"
KEY = SwarmKey(SECRET, origin="test")
OTHER = SwarmKey(b"another-key-of-sufficient-length", origin="other")


def state(sender: int = 1, step: int = 0, x: float = 0.0) -> wire.AgentState:
    return wire.AgentState(sender, 0.1 * step, np.array([x, 0.0]), np.zeros(2), "flying", step=step)


# ---------------------------------------------------------------- keys


def test_key_from_file_hex_text_and_raw(tmp_path) -> None:
    hex_file = tmp_path / "k.hex"
    hex_file.write_text(SECRET.hex() + "\n")
    assert SwarmKey.from_file(hex_file).secret == SECRET
    text_file = tmp_path / "k.txt"
    text_file.write_text("  correct horse battery staple  \n")
    assert SwarmKey.from_file(text_file).secret == b"correct horse battery staple"
    raw_file = tmp_path / "k.bin"
    raw_file.write_bytes(bytes(range(200, 232)))
    assert SwarmKey.from_file(raw_file).secret == bytes(range(200, 232))


def test_key_errors_name_the_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"missing\.key"):
        SwarmKey.from_file(tmp_path / "missing.key")
    short = tmp_path / "short.key"
    short.write_text("abc")
    with pytest.raises(ConfigError, match=r"short\.key.*at least 16"):
        SwarmKey.from_file(short)
    empty = tmp_path / "empty.key"
    empty.write_text("   \n")
    with pytest.raises(ConfigError, match="empty"):
        SwarmKey.from_file(empty)


def test_key_from_env_and_load_fallback(monkeypatch, tmp_path, caplog) -> None:
    monkeypatch.setenv("SWARM_KEY", SECRET.hex())
    assert SwarmKey.load(None).secret == SECRET
    f = tmp_path / "k"
    f.write_text("a-file-key-that-is-long-enough")
    assert SwarmKey.load(f).secret == b"a-file-key-that-is-long-enough"  # file wins over env
    monkeypatch.delenv("SWARM_KEY")
    with caplog.at_level(logging.WARNING, logger="onboard.auth"):
        assert SwarmKey.load(None) is None
        assert SwarmKey.load(None, warn_if_missing=False) is None
    warnings = [r for r in caplog.records if "unauthenticated" in r.getMessage()]
    assert len(warnings) == 1  # the process's own load says so; a quiet look-up does not


def test_a_publisher_refuses_to_run_without_a_key_unless_insecure(monkeypatch, tmp_path,
                                                                  caplog) -> None:
    monkeypatch.delenv("SWARM_KEY", raising=False)
    with pytest.raises(ConfigError, match=r"--key FILE.*\$SWARM_KEY.*--insecure"):
        SwarmKey.load_for_publisher(None)
    with caplog.at_level(logging.WARNING, logger="onboard.auth"):
        assert SwarmKey.load_for_publisher(None, insecure=True) is None
    assert "unauthenticated" in caplog.text
    f = auth.write_key_file(tmp_path / "swarm.key")
    assert SwarmKey.load_for_publisher(f).secret == SwarmKey.from_file(f).secret
    assert SwarmKey.load_for_publisher(f, insecure=True) is not None  # a key is still used
    monkeypatch.setenv("SWARM_KEY", SECRET.hex())
    assert SwarmKey.load_for_publisher(None).secret == SECRET


@pytest.mark.parametrize("argv", [["onboard", "--id", "0", "--scenario", "empty"],
                                  ["gs", "run", "--scenario", "empty"]], ids=["onboard", "gs run"])
def test_publishing_commands_refuse_to_start_without_a_key(monkeypatch, capsys, argv) -> None:
    """Exit code 2 (a configuration error) and a message naming the flags, before any socket
    is opened."""
    monkeypatch.delenv("SWARM_KEY", raising=False)
    main = onboard_cli.main if argv[0] == "onboard" else gs_cli.main
    assert main(argv[1:]) == 2
    err = capsys.readouterr().err
    assert "no swarm key" in err and "--key FILE" in err and "--insecure" in err


def test_write_key_file_is_random_and_owner_only(tmp_path) -> None:
    a = auth.write_key_file(tmp_path / "a.key")
    b = tmp_path / "b.key"
    b.write_text("old")
    b.chmod(0o644)
    auth.write_key_file(b)
    assert a.stat().st_mode & 0o777 == 0o600 and b.stat().st_mode & 0o777 == 0o600
    ka, kb = SwarmKey.from_file(a), SwarmKey.from_file(b)
    assert len(ka.secret) == 32 and ka.secret != kb.secret


def test_sign_verify() -> None:
    tag = KEY.sign(b"hello")
    assert len(tag) == auth.TAG_BYTES
    assert KEY.verify(b"hello", tag)
    assert not KEY.verify(b"hellO", tag)
    assert not OTHER.verify(b"hello", tag)
    assert not KEY.verify(b"hello", tag[:-1])
    assert "0123" not in repr(KEY)  # the secret never shows in logs


# ---------------------------------------------------------------- replay guard


def test_replay_guard_window() -> None:
    g = ReplayGuard(window=8)
    assert g.accept(1, 10)
    assert not g.accept(1, 10)  # repeat
    assert g.accept(1, 12)
    assert g.accept(1, 11)  # late but unseen, inside the window
    assert not g.accept(1, 11)
    assert not g.accept(1, 4)  # older than the window
    assert g.accept(2, 4)  # senders are independent
    assert g.accept(1, 100)
    assert not g.accept(1, 12)
    assert g.newest(1) == 100


def test_a_refusal_of_the_replay_guard_changes_nothing() -> None:
    g = ReplayGuard(window=8)
    assert g.accept(1, 20) and g.accept(1, 18)
    for seq in (20, 18, 3):  # repeats and one older than the window
        assert not g.accept(1, seq)
    assert g.newest(1) == 20
    assert g.accept(1, 19) and g.accept(1, 21)  # the unseen ones are still taken


# ---------------------------------------------------------------- through the bus


def make_bus(key: SwarmKey | None = KEY) -> tuple[ReplayTransport, SwarmBus]:
    t = ReplayTransport(samples=[])
    bus = SwarmBus(t, "s", 0, key=key)
    bus.start()
    return t, bus


def test_forged_tampered_replayed_are_refused_and_counted() -> None:
    t, bus = make_bus()
    k = wire.key_state("s", 1)
    good = wire.encode(state(1, 1, x=1.0), seq=10, key=KEY)
    t.publish(k, good)
    assert bus.latest_states()[1].pos_m[0] == 1.0

    # forged: signed under another key
    t.publish(k, wire.encode(state(1, 2, x=2.0), seq=11, key=OTHER))
    # unsigned
    t.publish(k, wire.encode(state(1, 3, x=3.0), seq=12))
    # tampered: one byte of the signed part changed, the tag kept
    signed, tag = msgpack.unpackb(wire.encode(state(1, 4, x=4.0), seq=13, key=KEY), raw=False)
    bad = bytearray(signed)
    bad[-3] ^= 0x40
    t.publish(k, msgpack.packb([bytes(bad), tag], use_bin_type=True))
    # replayed: the first message again
    t.publish(k, good)
    # valid message of agent 1 republished on agent 2's key
    t.publish(wire.key_state("s", 2), wire.encode(state(1, 5, x=5.0), seq=14, key=KEY))

    assert bus.latest_states()[1].pos_m[0] == 1.0  # nothing after the first was consumed
    assert 2 not in bus.latest_states()
    rej = bus.drops("rejected_auth")
    assert rej == {"bad_tag": 2, "unsigned": 1, "replay": 1, "sender_mismatch": 1}
    assert bus.counters["consumed"] == 1

    # a newer, correctly signed message is still accepted
    t.publish(k, wire.encode(state(1, 6, x=6.0), seq=15, key=KEY))
    assert bus.latest_states()[1].pos_m[0] == 6.0


def test_unauthenticated_bus_accepts_signed_and_unsigned_but_still_checks_replay() -> None:
    t, bus = make_bus(key=None)
    k = wire.key_state("s", 1)
    p = wire.encode(state(1, 1), seq=5, key=KEY)
    t.publish(k, p)
    t.publish(k, wire.encode(state(1, 2), seq=6))
    t.publish(k, p)
    assert bus.latest_states()[1].step == 2
    assert bus.drops("rejected_auth") == {"replay": 1}


def _with_seq(payload: bytes, seq: int) -> bytes:
    """``payload`` whose seq was changed in transit, its tag kept."""
    signed, tag = msgpack.unpackb(payload, raw=False)
    header = msgpack.unpackb(signed, raw=False)
    header[3] = seq
    return msgpack.packb([msgpack.packb(header, use_bin_type=True), tag], use_bin_type=True)


def test_without_a_key_a_bit_flipped_seq_does_not_lock_out_the_sender() -> None:
    """Without a key a payload carries a checksum: a seq corrupted in transit is dropped as
    malformed before the replay guard, so the sender's later real messages are still taken."""
    t, bus = make_bus(key=None)
    k = wire.key_state("s", 1)
    t.publish(k, wire.encode(state(1, 1, x=1.0), seq=10))
    t.publish(k, _with_seq(wire.encode(state(1, 2, x=2.0), seq=11), 11 ^ (1 << 62)))
    assert bus.drops("malformed") == {"checksum": 1}
    assert bus.latest_states()[1].pos_m[0] == 1.0
    for seq, step in ((11, 2), (12, 3)):
        t.publish(k, wire.encode(state(1, step, x=float(step)), seq=seq))
    assert bus.latest_states()[1].step == 3
    assert bus.drops("rejected_auth") == {}
    assert bus.counters["consumed"] == 3


@pytest.mark.parametrize("key", [KEY, None], ids=["key", "no key"])
def test_a_message_refused_for_any_reason_never_moves_the_replay_window(key) -> None:
    """A huge seq on a message refused by the integrity check, the tag, the key check or the
    body's validation: none reaches the replay guard, the sender's next real message is taken."""
    t, bus = make_bus(key=key)
    k = wire.key_state("s", 1)
    huge = wire.MAX_SEQ
    t.publish(k, wire.encode(state(1, 1), seq=10, key=key))
    refused = [
        (k, _with_seq(wire.encode(state(1, 2), seq=11, key=key), huge)),  # corrupted in transit
        (wire.key_state("s", 2), wire.encode(state(1, 2), seq=huge, key=key)),  # another's key
        (k, wire.seal(msgpack.packb([wire.SCHEMA_VERSION, wire.TYPE_CODES[wire.AgentState], 1,
                                     huge, 0.2, [[[2], b"short"]]], use_bin_type=True), key)),
    ]
    if key is not None:  # without the key an HMAC tag cannot be checked
        refused.append((k, wire.encode(state(1, 2), seq=huge, key=OTHER)))
    for key_expr, payload in refused:
        t.publish(key_expr, payload)
    assert bus.counters["consumed"] == 1
    t.publish(k, wire.encode(state(1, 3, x=3.0), seq=11, key=key))
    assert bus.latest_states()[1].step == 3, bus.counters
    assert bus.drops("rejected_auth").get("replay", 0) == 0


def test_decode_auth_reasons() -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(wire.encode(state(), seq=1), key=KEY)
    assert e.value.reason == "unsigned"
    with pytest.raises(DecodeError) as e:
        wire.decode(wire.encode(state(), seq=1, key=OTHER), key=KEY)
    assert e.value.reason == "bad_tag"
    assert wire.decode(wire.encode(state(), seq=1, key=KEY), key=KEY).authenticated


def test_malformed_is_counted_not_raised() -> None:
    t, bus = make_bus()
    t.publish(wire.key_state("s", 1), b"\xff\x00garbage")
    t.publish("swarm/s/agent/x/state", wire.encode(state(), seq=1, key=KEY))
    t.publish(wire.key_state("t", 1), wire.encode(state(), seq=2, key=KEY))  # not subscribed
    assert bus.counters["received"] == 2
    assert bus.drops("malformed") == {"msgpack": 1, "key": 1}
    assert bus.latest_states() == {}
