"""Authentication: key loading, replay guard, and forged/tampered/replayed messages refused."""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest

from onboard import auth, wire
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
