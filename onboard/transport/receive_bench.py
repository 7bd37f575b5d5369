"""Benchmark of one vehicle's receive path on a recorded flight, in process, without a network.

``swarm-bench receive RUN/traffic.mcap [--vehicle I] [--repeat K] [--json FILE]`` feeds the
samples vehicle ``I`` subscribed to during the recorded flight, in their recorded order, through
a :class:`~onboard.transport.bus.SwarmBus` built as the vehicle builds it (the recording's
scenario and swarm key, the link filter of its radio, no telemetry subscription). Only the
dispatch of each inbound sample to the bus's callbacks is timed: key parse, decode,
authentication, replay guard, link filter, radio model and storage. The vehicle's own messages
are published through the same bus, untimed, as the vehicle published them (they move its link
filter's own position and, in lockstep, its simulated time).

The flight is fed ``repeat`` times, each through a new bus; the table gives the fastest pass
(the least disturbed by other work on the machine) and the median of the passes. What the
numbers leave out: Zenoh's own threads (receiving and framing), the hand-over of each sample to a
Python thread and its wake-up, and the lock contention with the control loop of a live process.
Fed one after another, the messages find the dispatch's code and data in the caches; in a live
vehicle most arrive alone, after the control thread's work, and cost four to five times as
much: ``--evict-mb 32`` reads through 32 MB before each message (untimed) to measure that case.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import zenoh

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError, DecodeError, SwarmError
from onboard.recording import (
    SOURCE_LIVELINESS,
    RecordedSample,
    read_recording,
    read_recording_info,
    recording_key,
)
from onboard.scenario import Scenario
from onboard.transport.base import Closer, DataCallback, LivelinessCallback, Subscription, Token
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter

log = logging.getLogger(__name__)


class _CaptureTransport:
    """A Transport that keeps the subscriptions a bus declares, for the bench to call; what the
    bus publishes goes nowhere (a vehicle does not hear itself)."""

    def __init__(self) -> None:
        self.data: list[tuple[zenoh.KeyExpr, DataCallback]] = []
        self.alive: list[tuple[zenoh.KeyExpr, LivelinessCallback]] = []
        self.published = 0

    def publish(self, key: str, payload: bytes) -> None:
        self.published += 1

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        self.data.append((zenoh.KeyExpr(key_expr), callback))
        return Closer(lambda: None)

    def declare_liveliness(self, key: str) -> Token:
        return Closer(lambda: None)

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        self.alive.append((zenoh.KeyExpr(key_expr), callback))
        return Closer(lambda: None)

    def close(self) -> None:
        self.data.clear()
        self.alive.clear()


@dataclass(frozen=True)
class _Item:
    """One recorded sample, sorted for the bench: inbound data (its callbacks), own message
    (decoded, to publish), or a liveliness change."""

    key: str
    payload: bytes
    kind: str
    own: object | None = None  # the vehicle's own decoded message
    alive: bool | None = None  # a liveliness sample


@dataclass
class ReceiveResult:
    vehicle: int
    swarm_id: str
    updates: int  # control updates of the vehicle in the recording
    messages: int  # inbound samples fed per pass
    passes_s: list[float] = field(default_factory=list)  # timed dispatch per pass [s]
    by_kind: dict[str, dict[str, float]] = field(default_factory=dict)  # of the fastest pass
    counters: dict[str, object] = field(default_factory=dict)  # the bus's, fastest pass

    @property
    def best_us(self) -> float:
        return min(self.passes_s) / self.messages * 1e6

    @property
    def median_us(self) -> float:
        return statistics.median(self.passes_s) / self.messages * 1e6

    def record(self) -> dict[str, object]:
        per_update = self.messages / self.updates if self.updates else None
        return {
            "vehicle": self.vehicle, "swarm_id": self.swarm_id, "updates": self.updates,
            "messages": self.messages, "messages_per_update": per_update,
            "passes": len(self.passes_s), "best_us_per_message": self.best_us,
            "median_us_per_message": self.median_us,
            "best_ms_per_update": (min(self.passes_s) / self.updates * 1e3
                                   if self.updates else None),
            "by_kind": self.by_kind, "counters": self.counters,
        }


def _items(samples: Sequence[RecordedSample], swarm_id: str, me: int,
           exprs: Sequence[zenoh.KeyExpr], key: SwarmKey | None) -> list[_Item]:
    items = []
    for s in samples:
        if s.source == SOURCE_LIVELINESS:
            if s.alive is not None:
                items.append(_Item(s.key, b"", "alive", alive=s.alive))
            continue
        try:
            parsed = wire.parse_key(s.key)
        except DecodeError:
            continue  # not of the wire contract (a decoded mirror, another tool's)
        if parsed.swarm_id != swarm_id:
            continue
        if parsed.kind != wire.KIND_ASSIGN and parsed.agent_id == me:
            try:
                msg = wire.decode(s.payload, key=key).msg
            except DecodeError:
                continue
            items.append(_Item(s.key, s.payload, parsed.kind, own=msg))
            continue
        ke = zenoh.KeyExpr(s.key)
        if any(e.intersects(ke) for e in exprs):
            items.append(_Item(s.key, s.payload, parsed.kind))
    return items


class _Evictor:
    """Reads through a buffer of ``mb`` megabytes, untimed, before each inbound message, so that
    the dispatch finds its code and data out of the caches, as in a live vehicle, where most
    messages arrive alone, after the control thread's work (docs/scale.md). 0: nothing."""

    def __init__(self, mb: float) -> None:
        if not (math.isfinite(mb) and 0.0 <= mb <= 1024.0):
            raise ConfigError(f"--evict-mb {mb!r}: expected megabytes in [0, 1024]")
        self._buf = np.ones(int(mb * (1 << 20)) // 8) if mb > 0 else None

    def __call__(self) -> None:
        if self._buf is not None:
            float(self._buf.sum())


def _one_pass(scenario: Scenario, me: int, key: SwarmKey | None, items: Sequence[_Item],
              *, lockstep: bool, evict: _Evictor | None = None
              ) -> tuple[float, dict[str, list[float]], dict[str, object]]:
    transport = _CaptureTransport()
    link = LinkFilter(me, scenario.radio, seed=scenario.sim.seed, lockstep=lockstep,
                      iterations=scenario.planner.admm_iterations) if scenario.radio.emulate else None
    bus = SwarmBus(transport, scenario.swarm_id, me, key=key, link=link,
                   subscribe_telemetry=False, seq_start=0)
    bus.start()
    routes: dict[str, list[DataCallback]] = {}
    total = 0.0
    by_kind: dict[str, list[float]] = {}
    clock = time.perf_counter
    for it in items:
        if it.alive is not None:
            ke = zenoh.KeyExpr(it.key)
            for expr, cb in transport.alive:
                if expr.intersects(ke):
                    cb(it.key, it.alive)
            continue
        if it.own is not None:
            bus.publish(it.own)
            continue
        cbs = routes.get(it.key)
        if cbs is None:
            ke = zenoh.KeyExpr(it.key)
            cbs = routes[it.key] = [cb for expr, cb in transport.data if expr.intersects(ke)]
        if evict is not None:
            evict()
        t0 = clock()
        for cb in cbs:
            cb(it.key, it.payload)
        dt = clock() - t0
        total += dt
        by_kind.setdefault(it.kind, []).append(dt)
    counters = bus.counters
    bus.close()
    return total, by_kind, counters


def bench_receive(samples: Sequence[RecordedSample], scenario: Scenario, me: int, *,
                  key: SwarmKey | None, repeat: int = 5, lockstep: bool = True,
                  evict_mb: float = 0.0,
                  progress: Callable[[int, int], None] | None = None) -> ReceiveResult:
    """Time vehicle ``me``'s receive path on ``samples`` (a recording, in log-time order);
    with ``evict_mb`` the caches are flushed by reading that many megabytes before each
    inbound message (untimed)."""
    if repeat < 1:
        raise ConfigError(f"--repeat {repeat}: expected at least 1")
    evict = _Evictor(evict_mb)
    probe = _CaptureTransport()
    SwarmBus(probe, scenario.swarm_id, me, key=key, subscribe_telemetry=False).start()
    exprs = [e for e, _ in probe.data]
    items = _items(samples, scenario.swarm_id, me, exprs, key)
    inbound = sum(1 for it in items if it.own is None and it.alive is None)
    if inbound == 0:
        raise ConfigError(f"the recording holds no message to vehicle {me} of swarm "
                          f"{scenario.swarm_id!r}")
    updates = sum(1 for it in items if isinstance(it.own, wire.Telemetry))  # one an update
    result = ReceiveResult(vehicle=me, swarm_id=scenario.swarm_id, updates=updates,
                           messages=inbound)
    best = None
    for k in range(repeat):
        total, by_kind, counters = _one_pass(scenario, me, key, items, lockstep=lockstep,
                                             evict=evict)
        result.passes_s.append(total)
        if best is None or total < best:
            best = total
            result.counters = counters
            result.by_kind = {
                kind: {"messages": len(ts), "mean_us": sum(ts) / len(ts) * 1e6,
                       "median_us": statistics.median(ts) * 1e6}
                for kind, ts in sorted(by_kind.items())}
        if progress is not None:
            progress(k + 1, repeat)
    return result


def render(r: ReceiveResult) -> str:
    lines = [f"receive path of vehicle {r.vehicle} (swarm {r.swarm_id!r}): {r.messages} inbound "
             f"messages, {r.updates} control updates, {len(r.passes_s)} passes",
             f"  per message: {r.best_us:.1f} us fastest pass, {r.median_us:.1f} us median pass"]
    if r.updates:
        lines.append(f"  per control update: {r.messages / r.updates:.1f} messages, "
                     f"{min(r.passes_s) / r.updates * 1e3:.2f} ms (fastest pass)")
    lines.append(f"  {'kind':12s} {'messages':>9s} {'mean us':>9s} {'median us':>10s}")
    for kind, s in r.by_kind.items():
        lines.append(f"  {kind:12s} {s['messages']:9d} {s['mean_us']:9.1f} {s['median_us']:10.1f}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-bench receive", description=__doc__.split("\n\n")[0])
    p.add_argument("recording", help="a run's traffic.mcap (with its ADMM channels)")
    p.add_argument("--vehicle", type=int, default=0, help="whose receive path (default 0)")
    p.add_argument("--repeat", type=int, default=5, help="passes over the flight (default 5)")
    p.add_argument("--key", default=None,
                   help="swarm key file (default: swarm.key beside the recording, if any)")
    p.add_argument("--real-time", action="store_true",
                   help="the flight was not in lockstep (radio delays in wall time)")
    p.add_argument("--evict-mb", type=float, default=0.0, metavar="MB",
                   help="read through MB megabytes before each inbound message (untimed), so "
                        "that each dispatch starts with cold caches as in a live vehicle "
                        "(32: about this machine's L3; default 0, one message after another)")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        info = read_recording_info(args.recording)
        if info is None or info.scenario is None:
            raise ConfigError(f"{args.recording}: the recording does not name its scenario")
        scenario = info.scenario
        if not 0 <= args.vehicle < scenario.vehicles.count:
            raise ConfigError(f"--vehicle {args.vehicle}: expected 0..{scenario.vehicles.count - 1}")
        key = recording_key(args.recording, args.key)
        samples = list(read_recording(args.recording))
        result = bench_receive(
            samples, scenario, args.vehicle, key=key, repeat=args.repeat,
            lockstep=not args.real_time, evict_mb=args.evict_mb,
            progress=lambda k, n: log.info("pass %d of %d done", k, n))
    except (SwarmError, ValueError) as e:
        sys.stderr.write(f"swarm-bench receive: {e}\n")
        return 2
    sys.stdout.write(render(result) + "\n")
    record = result.record()
    sys.stdout.write(json.dumps(record) + "\n")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(record, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
