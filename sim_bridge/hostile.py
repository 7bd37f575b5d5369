"""``swarm-bench hostile``: a hostile peer on a swarm's Zenoh mesh, for fault injection.

    swarm-bench hostile --swarm-id S --zenoh-base-port P --agents N [--rate 150] [--duration 40]
                        [--seed K] [--role extra0] [--json FILE]

The peer joins the one-machine mesh of a running swarm as a further tool (role ``extra<k>`` of
:func:`~onboard.transport.zenoh_transport.mesh_endpoints`: loopback endpoints only, no
configuration file), listens to every key of the swarm until it has heard real traffic for a
while, then sends, at ``rate`` messages a second for ``duration`` seconds, a seeded mix of six
classes of hostile payloads on the keys it heard:

- ``random``: random bytes of random length;
- ``bitflip``: a real payload with 1-8 of its bits flipped;
- ``truncated``: a real payload cut short;
- ``oversized``: a real payload padded beyond :data:`onboard.wire.MAX_PAYLOAD_BYTES`;
- ``replay``: a real payload heard at least ``replay_age_s`` earlier, re-sent byte for byte;
- ``forged``: a real message decoded, its body altered (positions moved, arrival claimed,
  obstacles removed, ...) and encoded again under a sequence number a little ahead of the
  sender's newest, so that an open swarm takes it for the next real one. Without the swarm key
  it cannot sign: half the forgeries go unsigned, half carry the tag of the real message they
  were made from (in an open swarm every forgery goes unsigned, with its correct checksum).

It keeps listening while it sends, so that replays and forgeries follow the live traffic. The
number of messages is bounded by ``rate * duration``; the peer stops at the end of the duration
or on :meth:`HostilePeer.stop` (SIGTERM/SIGINT at the command line). The library logs and
returns a frozen :class:`HostileResult`; only the command line prints the counts per class.
Choosing the class of each message and every random byte come from ``seed``; what is copied
depends on the traffic heard.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import msgpack
import numpy as np

from onboard import wire
from onboard.auth import TAG_BYTES
from onboard.errors import ConfigError, DecodeError
from onboard.transport.zenoh_transport import MAX_MESH_AGENTS, ZenohTransport, mesh_endpoints

log = logging.getLogger(__name__)

ATTACK_CLASSES = ("random", "bitflip", "truncated", "oversized", "replay", "forged")
POOL_SIZE = 1024  # real payloads kept to copy from (the newest)
OWN_MEMORY = 8192  # hashes of the peer's own payloads, so that it never copies itself
MAX_RATE_HZ = 2000.0
MAX_DURATION_S = 600.0
MAX_RANDOM_BYTES = 600
SEQ_AHEAD_MAX = 8  # a forgery's seq is 1..SEQ_AHEAD_MAX above the sender's newest heard


# ---------------------------------------------------------------- configuration and result


@dataclass(frozen=True)
class HostileConfig:
    """What the hostile peer does; ConfigError for values out of range."""

    swarm_id: str
    zenoh_base_port: int
    n_agents: int
    rate_hz: float = 150.0
    duration_s: float = 40.0
    seed: int = 0
    role: str = "extra0"  # its place in the port plan
    listen_s: float = 2.0  # listen at least this long after the first real message
    min_samples: int = 20  # ... and until this many real messages were heard
    listen_timeout_s: float = 120.0  # wall seconds to wait for traffic before sending anyway
    replay_age_s: float = 1.0  # a replay re-sends a payload at least this old (if there is one)
    classes: tuple[str, ...] = ATTACK_CLASSES

    def __post_init__(self) -> None:
        try:
            wire.check_swarm_id(self.swarm_id)
        except ValueError as e:
            raise ConfigError(f"hostile --swarm-id: {e}") from e
        checks = (
            (0 < self.rate_hz <= MAX_RATE_HZ, "rate_hz", self.rate_hz, f"in (0, {MAX_RATE_HZ:g}]"),
            (0 < self.duration_s <= MAX_DURATION_S, "duration_s", self.duration_s,
             f"in (0, {MAX_DURATION_S:g}] s"),
            (0 <= self.n_agents <= MAX_MESH_AGENTS, "n_agents", self.n_agents,
             f"in 0..{MAX_MESH_AGENTS}"),
            (self.listen_s >= 0 and math.isfinite(self.listen_s), "listen_s", self.listen_s, ">= 0 s"),
            (self.min_samples >= 0, "min_samples", self.min_samples, ">= 0"),
            (0 < self.listen_timeout_s <= 3600, "listen_timeout_s", self.listen_timeout_s,
             "in (0, 3600] s"),
            (self.replay_age_s >= 0, "replay_age_s", self.replay_age_s, ">= 0 s"),
            (bool(self.classes) and set(self.classes) <= set(ATTACK_CLASSES), "classes",
             self.classes, f"a non-empty subset of {ATTACK_CLASSES}"),
        )
        for ok, name, value, expected in checks:
            if not ok:
                raise ConfigError(f"hostile {name} {value!r}: expected {expected}")

    @property
    def max_messages(self) -> int:
        return math.ceil(self.rate_hz * self.duration_s)


def _frozen_counts(counts: Mapping[str, int]) -> Mapping[str, int]:
    return MappingProxyType({c: int(counts.get(c, 0)) for c in ATTACK_CLASSES})


@dataclass(frozen=True)
class HostileResult:
    """What the peer heard and sent: counts and bytes per class of :data:`ATTACK_CLASSES`."""

    sent: Mapping[str, int]
    bytes_sent: Mapping[str, int]
    heard: int  # real messages heard
    keys_learned: int  # distinct keys they came on
    listen_s: float  # wall seconds spent listening before the first hostile message
    attack_s: float  # wall seconds spent sending
    publish_errors: int = 0

    @property
    def total(self) -> int:
        return sum(self.sent.values())

    def to_dict(self) -> dict:
        return {"sent": dict(self.sent), "bytes_sent": dict(self.bytes_sent), "total": self.total,
                "heard": self.heard, "keys_learned": self.keys_learned,
                "listen_s": round(self.listen_s, 3), "attack_s": round(self.attack_s, 3),
                "publish_errors": self.publish_errors}


# ---------------------------------------------------------------- the payloads (pure)


@dataclass(frozen=True)
class Heard:
    """One real sample: when it was heard [wall s, monotonic], its key and its payload."""

    t_s: float
    key: str
    payload: bytes


def random_payload(rng: np.random.Generator) -> bytes:
    """Random bytes, 1 to MAX_RANDOM_BYTES of them."""
    return rng.bytes(int(rng.integers(1, MAX_RANDOM_BYTES + 1)))


def bit_flipped(payload: bytes, rng: np.random.Generator) -> bytes:
    """``payload`` with 1-8 distinct bits flipped."""
    out = bytearray(payload)
    nbits = 8 * len(out)
    for b in rng.choice(nbits, size=min(nbits, int(rng.integers(1, 9))), replace=False):
        out[int(b) // 8] ^= 1 << (int(b) % 8)
    return bytes(out)


def truncated(payload: bytes, rng: np.random.Generator) -> bytes:
    """A strict prefix of ``payload`` (possibly empty)."""
    return payload[: int(rng.integers(0, max(1, len(payload))))]


def oversized(payload: bytes, rng: np.random.Generator) -> bytes:
    """``payload`` followed by random padding, 1-1024 bytes beyond wire.MAX_PAYLOAD_BYTES."""
    extra = wire.MAX_PAYLOAD_BYTES - len(payload) + int(rng.integers(1, 1025))
    return payload + rng.bytes(max(1, extra))


def altered(msg: object, rng: np.random.Generator) -> object:
    """A plausible but false version of a decoded message (same type, sender and receiver)."""
    shift = rng.uniform(-3.0, 3.0, 2)
    replace = dataclasses.replace
    if isinstance(msg, wire.AgentState):
        return replace(msg, pos_m=msg.pos_m + shift, vel_mps=-msg.vel_mps)
    if isinstance(msg, wire.AdmmX):
        return replace(msg, positions_m=msg.positions_m + shift)
    if isinstance(msg, wire.AdmmDuals):
        return replace(msg, duals=tuple(replace(d, z_m=d.z_m + shift, lam=-d.lam)
                                        for d in msg.duals))
    if isinstance(msg, wire.GroupReport):
        return replace(msg, members=(msg.sender,), group_id=msg.group_id + 1,
                       hclass=tuple((o, -w) for o, w in msg.hclass))
    if isinstance(msg, wire.Telemetry):
        return replace(msg, pos_m=msg.pos_m + shift, arrived=not msg.arrived)
    if isinstance(msg, wire.Assignment):
        return replace(msg, epoch=msg.epoch + 1, destination_m=msg.destination_m + shift,
                       group_center_m=msg.group_center_m + shift)
    if isinstance(msg, wire.WorldMsg):
        return replace(msg, obstacles=())
    raise TypeError(f"not a wire message: {type(msg).__name__}")


def forged(payload: bytes, rng: np.random.Generator, seq: int) -> bytes | None:
    """A forgery made from a real ``payload`` (see the module docstring) with sequence number
    ``seq``, unsigned (with its correct checksum) or with the real payload's HMAC tag copied;
    None if ``payload`` does not decode or the altered message cannot be encoded."""
    try:
        dec = wire.decode(payload)  # without a key: the tag is not checked
        outer = msgpack.unpackb(payload, raw=False)
        fake = wire.encode(altered(dec.msg, rng), seq=seq)
    except (DecodeError, wire.EncodeError, ValueError, TypeError):
        return None
    tag = outer[1] if isinstance(outer, list) and len(outer) == 2 else None
    signed_real = isinstance(tag, bytes) and len(tag) == TAG_BYTES  # a checksum is no secret
    if not signed_real or rng.random() < 0.5:
        return fake  # unsigned
    signed = msgpack.unpackb(fake, raw=False)[0]
    return msgpack.packb([signed, tag], use_bin_type=True)


def make_payload(
    kind: str,
    pool: Sequence[Heard],
    rng: np.random.Generator,
    *,
    now_s: float,
    newest_seq: Mapping[int, int],
    fallback_keys: Sequence[str],
    replay_age_s: float = 1.0,
) -> tuple[str, bytes] | None:
    """One hostile ``(key, payload)`` of class ``kind`` from the real traffic in ``pool``
    (oldest first), or None when the class needs traffic that is not there. ``newest_seq``: the
    newest sequence number heard per sender; ``fallback_keys``: keys for random bytes when
    nothing was heard yet."""
    if kind == "random":
        keys = [h.key for h in pool] or list(fallback_keys)
        if not keys:
            return None
        return keys[int(rng.integers(len(keys)))], random_payload(rng)
    if not pool:
        return None
    if kind == "replay":
        old = [h for h in pool if now_s - h.t_s >= replay_age_s] or [pool[0]]
        h = old[int(rng.integers(len(old)))]
        return h.key, h.payload
    h = pool[int(rng.integers(len(pool)))]
    if kind == "bitflip":
        return h.key, bit_flipped(h.payload, rng)
    if kind == "truncated":
        return h.key, truncated(h.payload, rng)
    if kind == "oversized":
        return h.key, oversized(h.payload, rng)
    if kind == "forged":
        head = wire.peek_header(h.payload)
        if head is None:
            return None
        _code, sender, seq, _t = head
        base = max(seq, newest_seq.get(sender, seq))
        fake = forged(h.payload, rng, min(wire.MAX_SEQ, base + int(rng.integers(1, SEQ_AHEAD_MAX + 1))))
        return None if fake is None else (h.key, fake)
    raise ValueError(f"unknown attack class {kind!r}: expected one of {ATTACK_CLASSES}")


# ---------------------------------------------------------------- the peer


@dataclass
class _Heard:
    """What the listener collected (guarded by ``lock``)."""

    pool: deque = field(default_factory=lambda: deque(maxlen=POOL_SIZE))
    newest_seq: dict[int, int] = field(default_factory=dict)
    keys: set[str] = field(default_factory=set)
    count: int = 0
    first_s: float | None = None
    own: deque = field(default_factory=lambda: deque(maxlen=OWN_MEMORY))
    own_set: set[int] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)


class HostilePeer:
    """The hostile peer (see the module docstring). ``run()`` blocks until done or stopped.

    ``transport`` defaults to a Zenoh session on the port plan (opened and closed by ``run``);
    ``on_send(kind, key, payload)`` is called for every hostile message sent (for tests)."""

    def __init__(
        self,
        config: HostileConfig,
        *,
        transport: ZenohTransport | None = None,
        on_send: Callable[[str, str, bytes], None] | None = None,
    ) -> None:
        self.config = config
        self._transport = transport
        self._on_send = on_send
        self._stop = threading.Event()
        self._heard = _Heard()

    def stop(self) -> None:
        """Ask ``run`` to finish now (thread- and signal-safe)."""
        self._stop.set()

    def run(self) -> HostileResult:
        cfg = self.config
        own_transport = self._transport is None
        if own_transport:
            listen, connect = mesh_endpoints(cfg.zenoh_base_port, cfg.n_agents, cfg.role)
            transport = ZenohTransport.open(listen=listen, connect=connect)
        else:
            transport = self._transport
        sub = transport.subscribe(f"{wire.key_root(cfg.swarm_id)}/**", self._on_sample)
        try:
            t0 = time.monotonic()
            log.info("hostile peer on swarm %r (role %s): listening", cfg.swarm_id, cfg.role)
            self._listen()
            listen_s = time.monotonic() - t0
            with self._heard.lock:
                heard, keys = self._heard.count, len(self._heard.keys)
            log.info("hostile peer: heard %d messages on %d keys in %.1f s; sending %g/s for %g s",
                     heard, keys, listen_s, cfg.rate_hz, cfg.duration_s)
            sent, nbytes, attack_s = self._attack(transport)
        finally:
            sub.close()
            if own_transport:
                transport.close()
        with self._heard.lock:
            heard, keys = self._heard.count, len(self._heard.keys)
        result = HostileResult(_frozen_counts(sent), _frozen_counts(nbytes), heard, keys,
                               listen_s, attack_s, int(transport.publish_errors))
        log.info("hostile peer: sent %d messages in %.1f s: %s", result.total, attack_s,
                 ", ".join(f"{k} {v}" for k, v in result.sent.items()))
        return result

    # ------------------------------------------------------------ listening

    def _on_sample(self, key: str, payload: bytes) -> None:
        h = self._heard
        now = time.monotonic()
        try:
            parsed = wire.parse_key(key)
        except DecodeError:
            parsed = None
        if parsed is not None and parsed.between:  # only the ground tools take those: what
            # it heard between control updates it sends on the vehicles' state key
            key = wire.key_state(parsed.swarm_id, parsed.agent_id)
        with h.lock:
            if hash(payload) in h.own_set:
                return  # its own message, delivered back by the local session
            h.pool.append(Heard(now, key, payload))
            h.keys.add(key)
            h.count += 1
            if h.first_s is None:
                h.first_s = now
        head = wire.peek_header(payload)
        if head is not None:
            sender, seq = head[1], head[2]
            with h.lock:
                if seq > h.newest_seq.get(sender, -1):
                    h.newest_seq[sender] = seq

    def _listen(self) -> None:
        cfg = self.config
        deadline = time.monotonic() + cfg.listen_timeout_s
        while not self._stop.is_set():
            now = time.monotonic()
            with self._heard.lock:
                first, count = self._heard.first_s, self._heard.count
            if first is not None and now - first >= cfg.listen_s and count >= cfg.min_samples:
                return
            if now >= deadline:
                log.warning("hostile peer: heard %d messages in %.0f s; sending anyway", count,
                            cfg.listen_timeout_s)
                return
            self._stop.wait(0.05)

    # ------------------------------------------------------------ sending

    def _remember_own(self, payload: bytes) -> None:
        h = self._heard
        with h.lock:
            if len(h.own) == h.own.maxlen:
                h.own_set.discard(h.own[0])
            k = hash(payload)
            h.own.append(k)
            h.own_set.add(k)

    def _attack(self, transport: ZenohTransport) -> tuple[dict[str, int], dict[str, int], float]:
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        classes = list(cfg.classes)
        fallback = [wire.key_state(cfg.swarm_id, i) for i in range(cfg.n_agents)]
        sent = dict.fromkeys(ATTACK_CLASSES, 0)
        nbytes = dict.fromkeys(ATTACK_CLASSES, 0)
        period = 1.0 / cfg.rate_hz
        t0 = time.monotonic()
        end = t0 + cfg.duration_s
        next_t = t0
        for _ in range(cfg.max_messages):
            if self._stop.is_set() or time.monotonic() >= end:
                break
            kind = classes[int(rng.integers(len(classes)))]
            with self._heard.lock:
                pool = list(self._heard.pool)
                newest = dict(self._heard.newest_seq)
            made = make_payload(kind, pool, rng, now_s=time.monotonic(), newest_seq=newest,
                                fallback_keys=fallback, replay_age_s=cfg.replay_age_s)
            if made is not None:
                key, payload = made
                self._remember_own(payload)
                transport.publish(key, payload)
                sent[kind] += 1
                nbytes[kind] += len(payload)
                if self._on_send is not None:
                    self._on_send(kind, key, payload)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
        return sent, nbytes, time.monotonic() - t0


# ---------------------------------------------------------------- command line


def format_result(result: HostileResult) -> str:
    """The per-class table the command line prints."""
    lines = [f"{'class':10s} {'sent':>7s} {'bytes':>12s}"]
    lines += [f"{k:10s} {result.sent[k]:7d} {result.bytes_sent[k]:12d}" for k in ATTACK_CLASSES]
    lines.append(f"{'total':10s} {result.total:7d} {sum(result.bytes_sent.values()):12d}")
    lines.append(f"heard {result.heard} real messages on {result.keys_learned} keys; listened "
                 f"{result.listen_s:.1f} s, sent for {result.attack_s:.1f} s")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-bench hostile", description=__doc__.split("\n\n")[0])
    p.add_argument("--swarm-id", required=True, help="the swarm's id (its scenario's swarm_id)")
    p.add_argument("--zenoh-base-port", type=int, required=True,
                   help="base port of the swarm's one-machine Zenoh mesh")
    p.add_argument("--agents", type=int, required=True, help="vehicles in the swarm")
    p.add_argument("--rate", type=float, default=150.0, help="hostile messages per second")
    p.add_argument("--duration", type=float, default=40.0, help="seconds of sending")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--role", default="extra0", help="its place in the port plan (extra<k>)")
    p.add_argument("--listen", type=float, default=2.0,
                   help="seconds to listen after the first real message before sending")
    p.add_argument("--listen-timeout", type=float, default=120.0,
                   help="seconds to wait for real traffic before sending anyway")
    p.add_argument("--classes", default=",".join(ATTACK_CLASSES),
                   help="comma-separated classes to send (default all)")
    p.add_argument("--json", default=None, help="also write the result to this file")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the hostile peer; print what it sent per class. Exit 0, or 2 on bad arguments."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = HostileConfig(
            swarm_id=args.swarm_id, zenoh_base_port=args.zenoh_base_port, n_agents=args.agents,
            rate_hz=args.rate, duration_s=args.duration, seed=args.seed, role=args.role,
            listen_s=args.listen, listen_timeout_s=args.listen_timeout,
            classes=tuple(c.strip() for c in args.classes.split(",") if c.strip()))
        peer = HostilePeer(cfg)

        def _on_signal(_signum, _frame) -> None:
            peer.stop()

        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
        result = peer.run()
    except ConfigError as e:
        print(f"swarm-bench hostile: {e}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict(), indent=2))
    print(format_result(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
