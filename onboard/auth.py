"""Message authentication: a pre-shared swarm key and a per-sender replay guard.

Every payload can carry an HMAC-SHA256 tag under the swarm key (see :mod:`onboard.wire`). The
key is read from a file (``--key FILE``) or from an environment variable; without one the swarm
runs unauthenticated and :meth:`SwarmKey.load` says so as a warning (a process loads its key
once, at start). A process that publishes to the swarm (a vehicle, the ground-station
controller) loads it with :meth:`SwarmKey.load_for_publisher`, which refuses to go on without a
key unless the operator said ``--insecure``; read-only tools use :meth:`SwarmKey.load`.
:func:`write_key_file` makes a new random key file (``swarm-sim launch`` does, once per run).

A key file holds the secret either as text (hex, or any other text, used as UTF-8 after
stripping surrounding whitespace) or as raw bytes. At least 16 bytes of secret are required.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import threading
from dataclasses import dataclass, field
from pathlib import Path

from onboard.errors import ConfigError

log = logging.getLogger(__name__)

TAG_BYTES = 32  # HMAC-SHA256
MIN_KEY_BYTES = 16
MAX_KEY_FILE_BYTES = 4096


def read_key_file(path: str | os.PathLike[str], what: str) -> bytes:
    """The bytes of a key file (``what``: the kind of key, for the error); ConfigError naming
    the file when it cannot be read or is larger than ``MAX_KEY_FILE_BYTES``."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_KEY_FILE_BYTES:
            raise ConfigError(f"{p}: {what} file has {size} bytes: expected at most "
                              f"{MAX_KEY_FILE_BYTES}")
        return p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read {what} file: {e.strerror or e}") from e
INSECURE_FLAG = "--insecure"  # the flag that lets a publishing process run without a key


def _secret_from_bytes(raw: bytes, origin: str) -> bytes:
    text: str | None
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        text = None
    if text is not None:
        if not text:
            raise ConfigError(
                f"{origin}: swarm key is empty: expected at least {MIN_KEY_BYTES} bytes"
            )
        try:
            secret = bytes.fromhex(text) if len(text) % 2 == 0 else text.encode("utf-8")
        except ValueError:
            secret = text.encode("utf-8")
    else:
        secret = raw
    if len(secret) < MIN_KEY_BYTES:
        raise ConfigError(
            f"{origin}: swarm key has {len(secret)} bytes: expected at least {MIN_KEY_BYTES}"
        )
    return secret


@dataclass(frozen=True)
class SwarmKey:
    """The pre-shared HMAC-SHA256 key of one swarm. ``origin`` says where it came from."""

    secret: bytes = field(repr=False)
    origin: str = "<memory>"
    # the HMAC keyed with ``secret`` and fed nothing, copied per message (the key schedule is
    # done once): a quarter of the cost of hmac.new per message on the development machine
    _keyed: hmac.HMAC = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, (bytes, bytearray)) or len(self.secret) < MIN_KEY_BYTES:
            raise ConfigError(f"{self.origin}: swarm key must be at least {MIN_KEY_BYTES} bytes")
        object.__setattr__(self, "secret", bytes(self.secret))
        object.__setattr__(self, "_keyed", hmac.new(self.secret, digestmod=hashlib.sha256))

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> SwarmKey:
        """Read a key file; raise ConfigError naming the file when it is missing or too short."""
        raw = read_key_file(path, "swarm key")
        return cls(_secret_from_bytes(raw, str(path)), origin=str(path))

    @classmethod
    def from_env(cls, var: str = "SWARM_KEY") -> SwarmKey | None:
        """The key in environment variable ``var`` (hex or text), or None when unset/empty."""
        value = os.environ.get(var)
        if value is None or not value.strip():
            return None
        return cls(_secret_from_bytes(value.encode("utf-8"), f"${var}"), origin=f"${var}")

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        var: str = "SWARM_KEY",
        *,
        warn_if_missing: bool = True,
    ) -> SwarmKey | None:
        """The key from ``path`` if given, else from ``$var``; None if neither, with a warning
        unless ``warn_if_missing`` is false (a process loads its key once, at start)."""
        if path is not None and str(path) != "":
            return cls.from_file(path)
        key = cls.from_env(var)
        if key is None and warn_if_missing:
            log.warning("no swarm key configured: messages are sent and accepted unauthenticated")
        return key

    @classmethod
    def load_for_publisher(
        cls,
        path: str | os.PathLike[str] | None = None,
        var: str = "SWARM_KEY",
        *,
        insecure: bool = False,
    ) -> SwarmKey | None:
        """The key of a process that publishes to the swarm, as :meth:`load` finds it.

        Without one it raises ConfigError naming ``--key``, ``$var`` and :data:`INSECURE_FLAG`,
        unless ``insecure`` is true: then it returns None with the warning of :meth:`load`."""
        key = cls.load(path, var, warn_if_missing=insecure)
        if key is None and not insecure:
            raise ConfigError(
                f"no swarm key: give --key FILE (or set ${var}), or {INSECURE_FLAG} to send and "
                "accept messages unauthenticated"
            )
        return key

    def sign(self, data: bytes) -> bytes:
        """HMAC-SHA256 tag (32 bytes) of ``data``."""
        h = self._keyed.copy()  # never updated itself: copies are independent, thread-safe
        h.update(data)
        return h.digest()

    def verify(self, data: bytes, tag: bytes) -> bool:
        """True iff ``tag`` is the tag of ``data`` (constant-time comparison)."""
        if not isinstance(tag, (bytes, bytearray)) or len(tag) != TAG_BYTES:
            return False
        return hmac.compare_digest(self.sign(data), bytes(tag))


def write_key_file(path: str | os.PathLike[str]) -> Path:
    """Write a new random swarm key (32 bytes, as hex text) to ``path``, readable by its owner
    only (mode 0600, also when the file existed); returns the path. OSError if it cannot."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), 0o600)
        fh.write(secrets.token_hex(32) + "\n")
    return p


class ReplayGuard:
    """Refuses a sequence number already seen, or too old, from the same sender.

    ``accept(sender, seq)`` is True for a seq newer than the newest seen from that sender, and
    for a not yet seen seq at most ``window`` below it (messages on different keys may be
    reordered in transit, as in the anti-replay window of IPsec). A repeated seq, or one older
    than the window, is refused. Thread-safe.

    An accepted seq moves the window for good, so the guard must be asked last, once a message
    has passed every other check (integrity, authentication, sender): a message refused for any
    other reason must never reach it, or a corrupted or forged huge seq would make every later
    genuine message of that sender look like a replay. A refusal by the guard itself changes
    nothing.
    """

    def __init__(self, window: int = 1024) -> None:
        if window < 1:
            raise ValueError(f"ReplayGuard window must be >= 1, got {window}")
        self.window = int(window)
        self._lock = threading.Lock()
        self._newest: dict[int, int] = {}
        self._seen: dict[int, int] = {}  # bit b set: newest - b was seen

    def accept(self, sender: int, seq: int) -> bool:
        with self._lock:
            newest = self._newest.get(sender)
            if newest is None:
                self._newest[sender] = seq
                self._seen[sender] = 1
                return True
            if seq > newest:
                shift = seq - newest
                bits = (self._seen[sender] << shift) if shift < self.window else 0
                self._newest[sender] = seq
                self._seen[sender] = (bits | 1) & ((1 << self.window) - 1)
                return True
            back = newest - seq
            if back >= self.window:
                return False
            mask = 1 << back
            if self._seen[sender] & mask:
                return False
            self._seen[sender] |= mask
            return True

    def newest(self, sender: int) -> int | None:
        with self._lock:
            return self._newest.get(sender)

    def forget(self, sender: int) -> None:
        with self._lock:
            self._newest.pop(sender, None)
            self._seen.pop(sender, None)
