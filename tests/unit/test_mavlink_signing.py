"""MAVLink 2 signing, pure: key files, timestamps, and the verifier against pymavlink's signer."""

from __future__ import annotations

import hashlib
import os
import stat
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.errors import ConfigError
from onboard.mavlink_signing import (
    REFUSED_BAD_SIGNATURE,
    REFUSED_OLD_STREAM,
    REFUSED_REPLAY,
    REFUSED_UNSIGNED,
    SignatureVerifier,
    SigningKey,
    is_signed,
    keys_by_vehicle,
    packet_message_id,
    signing_timestamp,
    write_signing_key,
)

pytestmark = pytest.mark.unit

KEY = SigningKey(bytes(range(32)))
NOW = signing_timestamp(time.time())


def _signer(key: SigningKey | None, timestamp: int = NOW, link_id: int = 1,
            src: tuple[int, int] = (1, 191)) -> mavlink.MAVLink:
    os.environ["MAVLINK20"] = "1"
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key = key.secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
    return mav


def _heartbeat(mav: mavlink.MAVLink) -> bytes:
    return mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)


def _receiver(key: SigningKey) -> tuple[mavlink.MAVLink, SignatureVerifier]:
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = key.secret
    verifier = SignatureVerifier(key, now_timestamp=lambda: NOW)
    rx.check_signature = verifier.check
    return rx, verifier


def _parse(rx: mavlink.MAVLink, packet: bytes):
    msgs = rx.parse_buffer(packet) or []
    assert len(msgs) == 1
    return msgs[0]


def test_timestamps_count_10_us_since_2015():
    assert signing_timestamp(1_420_070_400.0) == 0
    assert signing_timestamp(1_420_070_401.0) == 100_000
    assert signing_timestamp(0.0) == 0


def test_key_files_hex_raw_and_passphrase(tmp_path):
    p = write_signing_key(tmp_path / "k")
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    text = p.read_text().strip()
    assert len(text) == 64
    assert SigningKey.from_file(p).secret == bytes.fromhex(text)
    raw = tmp_path / "raw"
    raw.write_bytes(bytes([0, 255] * 16))
    assert SigningKey.from_file(raw).secret == bytes([0, 255] * 16)
    phrase = tmp_path / "phrase"
    phrase.write_text("correct horse battery\n")
    assert SigningKey.from_file(phrase).secret == hashlib.sha256(b"correct horse battery").digest()
    short = tmp_path / "short"
    short.write_text("abc")
    with pytest.raises(ConfigError, match=r"short: MAVLink signing key has 3 characters"):
        SigningKey.from_file(short)
    with pytest.raises(ConfigError, match="cannot read MAVLink signing key file"):
        SigningKey.from_file(tmp_path / "missing")
    assert text not in repr(SigningKey.from_file(p))  # logs never show the secret
    assert SigningKey.from_file(p).fingerprint() != KEY.fingerprint()


def test_keys_by_vehicle(tmp_path):
    a = write_signing_key(tmp_path / "a")
    b = write_signing_key(tmp_path / "b")
    keys = keys_by_vehicle([str(a), f"2={b}"], 3)
    assert keys[0] == keys[1] == SigningKey.from_file(a)
    assert keys[2] == SigningKey.from_file(b)
    with pytest.raises(ConfigError, match="no vehicle 5"):
        keys_by_vehicle([f"5={a}"], 3)


def test_a_packet_signed_by_pymavlink_is_accepted_once():
    rx, v = _receiver(KEY)
    tx = _signer(KEY)
    pkt = _heartbeat(tx)
    assert is_signed(pkt) and packet_message_id(pkt) == 0
    msg = _parse(rx, pkt)
    assert msg.get_type() == "HEARTBEAT" and msg.get_signed() and msg.get_link_id() == 1
    assert v.accepted == 1 and v.newest_timestamp == NOW
    again = _parse(rx, pkt)  # the very same bytes: a replay
    assert again.get_type() == "BAD_DATA" and "signature" in again.reason
    assert v.reason_for(pkt) == REFUSED_REPLAY


@pytest.mark.parametrize(("make", "reason"), [
    (lambda: _signer(None), REFUSED_UNSIGNED),
    (lambda: _signer(SigningKey(bytes(32))), REFUSED_BAD_SIGNATURE),
    (lambda: _signer(KEY, timestamp=NOW - 61 * 100_000), REFUSED_OLD_STREAM),
])
def test_unsigned_wrong_and_stale_packets_are_refused_with_their_reason(make, reason):
    rx, v = _receiver(KEY)
    pkt = _heartbeat(make())
    msg = _parse(rx, pkt)
    assert msg.get_type() == "BAD_DATA"
    assert msg.reason == "Invalid signature"
    assert v.reason_for(pkt) == reason
    assert v.accepted == 0


def test_a_forgery_cannot_block_the_genuine_stream():
    """A packet with the genuine sender's ids and a far-future timestamp but a wrong signature
    changes nothing: the genuine sender's next packet is still taken. (pymavlink's own check
    records the forged timestamp before it compares the signature, and refuses the genuine one.)"""
    rx, v = _receiver(KEY)
    forged = _heartbeat(_signer(SigningKey(bytes(32)), timestamp=NOW + 10**9))
    genuine = _heartbeat(_signer(KEY, timestamp=NOW + 5))
    assert _parse(rx, forged).get_type() == "BAD_DATA"
    assert _parse(rx, genuine).get_type() == "HEARTBEAT"
    assert v.refused[REFUSED_BAD_SIGNATURE] == 1 and v.accepted == 1

    stock = mavlink.MAVLink(None)  # the same two packets through pymavlink's check
    stock.robust_parsing = True
    stock.signing.secret_key = KEY.secret
    stock.signing.timestamp = NOW
    assert _parse(stock, forged).get_type() == "BAD_DATA"
    assert _parse(stock, genuine).get_type() == "BAD_DATA"  # blocked: why it is replaced


def test_streams_are_per_link_system_and_component():
    rx, v = _receiver(KEY)
    assert _parse(rx, _heartbeat(_signer(KEY, timestamp=NOW + 10, link_id=1))).get_type() == "HEARTBEAT"
    # an older timestamp on another link of the same sender is a stream of its own
    assert _parse(rx, _heartbeat(_signer(KEY, timestamp=NOW + 5, link_id=2))).get_type() == "HEARTBEAT"
    assert _parse(rx, _heartbeat(_signer(KEY, timestamp=NOW + 5, src=(2, 1)))).get_type() == "HEARTBEAT"
    assert _parse(rx, _heartbeat(_signer(KEY, timestamp=NOW + 9, link_id=1))).get_type() == "BAD_DATA"
    assert v.accepted == 3 and v.refused[REFUSED_REPLAY] == 1
