"""MAVLink 2 message signing of the companion-autopilot link: keys, timestamps, verification.

Pure Python (hashlib, no pymavlink): the two MAVLink adapters (``onboard/mavlink_adapter.py`` on
the vehicle, ``sim_bridge/mavlink_endpoint.py`` in the simulator) install a
:class:`SignatureVerifier` into their pymavlink parser and let pymavlink sign what they send.

How MAVLink 2 signing works (the protocol, and what pymavlink does with it):

- A signed packet has bit 0 of ``incompat_flags`` set and ends with a 13-byte block: the
  sender's link id (1 byte), a timestamp (6 bytes, little endian, in 10 us units since
  2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(secret key + header + payload + CRC +
  link id + timestamp). The secret key is 32 bytes, shared by the two ends.
- A receiver keeps the newest timestamp of every *stream*, (link id, system id, component id):
  a packet whose timestamp is not above its stream's newest is a replay and refused; a stream
  not seen before is accepted only if its timestamp is at most one minute behind the receiver's
  own. A sender's timestamp rises by one for every packet it signs.
- Unsigned (and wrongly signed) packets are refused unless an "accept unsigned" callback takes
  them: PX4 takes RADIO_STATUS, ADSB_VEHICLE and COLLISION unsigned, ArduPilot RADIO_STATUS and
  RADIO (and everything on its USB channel 0).
- pymavlink: ``conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None,
  initial_timestamp=T, link_id=L)`` sets ``mav.signing``; every packet packed afterwards is
  signed with ``mav.signing.timestamp`` (then incremented); a packet refused on reception
  raises MAVError("Invalid signature") inside ``decode``, which a parser with
  ``robust_parsing`` turns into a BAD_DATA message whose ``reason`` says so. Its own check,
  ``MAVLink.check_signature``, records a stream's timestamp *before* it compares the
  signature, so one forged packet with a high timestamp and a copied link id would make the
  genuine sender's packets look like replays until its clock caught up. The C library (what
  PX4 and ArduPilot run) compares the signature first. :class:`SignatureVerifier` does the
  same and is installed in place of pymavlink's check; it also says *why* it refused a packet.

Key files (``--mavlink-key FILE``): 64 hex digits (the 32-byte key, what
:func:`write_signing_key` writes), exactly 32 raw bytes, or any other text of at least 8
characters, taken as a passphrase whose SHA-256 is the key (MAVProxy's ``signing setup``
convention). The two ends must hold the same key; on a real autopilot it is set once with
SETUP_SIGNING (MAVProxy ``signing setup``, or PX4/ArduPilot's own tools) and stored there.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from onboard.auth import read_key_file
from onboard.errors import ConfigError

KEY_BYTES = 32
MIN_PASSPHRASE_CHARS = 8
SIGNATURE_BLOCK_BYTES = 13
SIGNED_FLAG = 0x01  # incompat_flags bit of a signed packet
MAGIC_V2 = 0xFD
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC
TIMESTAMP_UNITS_PER_S = 100_000  # 10 us units
NEW_STREAM_MAX_AGE = 60 * TIMESTAMP_UNITS_PER_S  # a new stream may be this far behind us

# message ids a signing autopilot takes unsigned (PX4 mavlink_sign_control, ArduPilot GCS_Signing)
PX4_UNSIGNED_OK = frozenset({109, 246, 247})  # RADIO_STATUS, ADSB_VEHICLE, COLLISION
ARDUPILOT_UNSIGNED_OK = frozenset({109, 166})  # RADIO_STATUS, RADIO

REFUSED_UNSIGNED = "unsigned"
REFUSED_BAD_SIGNATURE = "bad_signature"
REFUSED_REPLAY = "replayed"
REFUSED_OLD_STREAM = "old_stream"


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink signing timestamp of a Unix time [s]: 10 us units since 2015-01-01 UTC
    (0 for a time before then)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


def is_signed(packet: bytes | bytearray) -> bool:
    """True for a MAVLink 2 packet whose header says it carries a signature block."""
    return len(packet) >= 3 and packet[0] == MAGIC_V2 and bool(packet[2] & SIGNED_FLAG)


def packet_message_id(packet: bytes | bytearray) -> int | None:
    """The message id in a MAVLink 2 packet's header (None for MAVLink 1 or a short packet)."""
    if len(packet) < 10 or packet[0] != MAGIC_V2:
        return None
    return packet[7] | (packet[8] << 8) | (packet[9] << 16)


def signature_of(secret: bytes, signed_part: bytes | bytearray) -> bytes:
    """The 6-byte signature of a packet: SHA-256 of the key and of the packet up to and
    including its link id and timestamp, truncated."""
    return hashlib.sha256(bytes(secret) + bytes(signed_part)).digest()[:6]


# ---------------------------------------------------------------- keys


@dataclass(frozen=True)
class SigningKey:
    """A 32-byte MAVLink signing key; ``origin`` says where it came from (never the secret)."""

    secret: bytes = field(repr=False)
    origin: str = "<memory>"

    def __post_init__(self) -> None:
        if not isinstance(self.secret, (bytes, bytearray)) or len(self.secret) != KEY_BYTES:
            raise ConfigError(f"{self.origin}: MAVLink signing key must be exactly {KEY_BYTES} bytes")
        object.__setattr__(self, "secret", bytes(self.secret))

    @classmethod
    def from_bytes(cls, raw: bytes, origin: str = "<memory>") -> SigningKey:
        """A key from a key file's content (64 hex digits, 32 raw bytes or a passphrase)."""
        if len(raw) == KEY_BYTES and not _is_text(raw):
            return cls(raw, origin)
        try:
            text = raw.decode("utf-8").strip()
        except UnicodeDecodeError as e:
            raise ConfigError(f"{origin}: MAVLink signing key: expected 64 hex digits, {KEY_BYTES} raw "
                              f"bytes or a passphrase of at least {MIN_PASSPHRASE_CHARS} characters") from e
        if len(text) == 2 * KEY_BYTES:
            try:
                return cls(bytes.fromhex(text), origin)
            except ValueError:
                pass
        if len(text) < MIN_PASSPHRASE_CHARS:
            raise ConfigError(f"{origin}: MAVLink signing key has {len(text)} characters: expected 64 hex "
                              f"digits or a passphrase of at least {MIN_PASSPHRASE_CHARS} characters")
        return cls(hashlib.sha256(text.encode("utf-8")).digest(), origin)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> SigningKey:
        """Read a key file; ConfigError naming the file when it is missing or unusable."""
        return cls.from_bytes(read_key_file(path, "MAVLink signing key"), str(path))

    def fingerprint(self) -> str:
        """Eight hex digits that tell keys apart in logs without revealing them."""
        return hashlib.sha256(b"mavlink-key-id" + self.secret).hexdigest()[:8]


def _is_text(raw: bytes) -> bool:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return False
    return text.isprintable()


def write_signing_key(path: str | os.PathLike[str]) -> Path:
    """Write a new random signing key (32 bytes as 64 hex digits) to ``path``, readable by its
    owner only (mode 0600, also when the file existed); returns the path. OSError if it cannot."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), 0o600)
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    return p


# ---------------------------------------------------------------- verification


class SignatureVerifier:
    """Checks the signature block of received packets like the MAVLink C library.

    :meth:`check` has the signature of pymavlink's ``MAVLink.check_signature(msgbuf, srcSystem,
    srcComponent)`` and is installed in its place (``mav.check_signature = verifier.check``).
    Order: the signature first (a wrong one changes no state), then the stream's timestamp. A
    refusal is counted in ``refused`` by reason and remembered as ``last_reason``;
    ``newest_timestamp`` is the newest timestamp accepted, which a sender should not sign below.
    ``now_timestamp`` gives the receiver's own signing time (the wall clock by default).
    """

    def __init__(self, key: SigningKey,
                 now_timestamp: Callable[[], int] = lambda: signing_timestamp(time.time())) -> None:
        self._secret = key.secret
        self._now = now_timestamp
        self.streams: dict[tuple[int, int, int], int] = {}
        self.newest_timestamp = 0
        self.accepted = 0
        self.refused: Counter[str] = Counter()
        self.last_reason = ""

    def check(self, msgbuf: bytes | bytearray, src_system: int, src_component: int) -> bool:
        if len(msgbuf) < SIGNATURE_BLOCK_BYTES + 12:
            return self._refuse(REFUSED_BAD_SIGNATURE)
        block = msgbuf[-SIGNATURE_BLOCK_BYTES:]
        if not hmac.compare_digest(signature_of(self._secret, msgbuf[:-6]), bytes(block[7:])):
            return self._refuse(REFUSED_BAD_SIGNATURE)
        link_id = block[0]
        stamp = int.from_bytes(block[1:7], "little")
        stream = (int(link_id), int(src_system), int(src_component))
        last = self.streams.get(stream)
        if last is not None:
            if stamp <= last:
                return self._refuse(REFUSED_REPLAY)
        elif stamp + NEW_STREAM_MAX_AGE < max(self._now(), self.newest_timestamp):
            return self._refuse(REFUSED_OLD_STREAM)
        self.streams[stream] = stamp
        self.newest_timestamp = max(self.newest_timestamp, stamp)
        self.accepted += 1
        self.last_reason = ""
        return True

    def _refuse(self, reason: str) -> bool:
        self.refused[reason] += 1
        self.last_reason = reason
        return False

    def reason_for(self, packet: bytes | bytearray) -> str:
        """Why a packet that pymavlink refused as "Invalid signature" was refused: unsigned, or
        the reason :meth:`check` gave for it (call right after the parse that refused it)."""
        if not is_signed(packet):
            return REFUSED_UNSIGNED
        return self.last_reason or REFUSED_BAD_SIGNATURE


def keys_by_vehicle(specs: list[str] | tuple[str, ...], count: int) -> dict[int, SigningKey]:
    """Parse ``--mavlink-key`` values of ``swarm-sim run``: ``FILE`` (every vehicle) or
    ``I=FILE`` (vehicle I; later ones win). ConfigError naming a bad value or file."""
    out: dict[int, SigningKey] = {}
    for spec in specs:
        head, sep, tail = spec.partition("=")
        if sep and head.strip().isdigit():
            i = int(head)
            if not 0 <= i < count:
                raise ConfigError(f"--mavlink-key {spec!r}: no vehicle {i} (expected an id in [0, {count - 1}])")
            out[i] = SigningKey.from_file(tail)
        else:
            key = SigningKey.from_file(spec)
            out.update(dict.fromkeys(range(count), key))
    return out
