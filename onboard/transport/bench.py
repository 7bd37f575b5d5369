"""Benchmark of the wire contract and the Zenoh transport on this machine.

``python -m onboard.transport.bench [--json FILE] [--base-port P] [--count N]`` measures

- encode + decode time of one ADMM message (AdmmX, and AdmmDuals for 4 neighbours; horizon 20), unsigned and
  HMAC-signed, and the payload size;
- one-way latency between two SwarmBus instances on separate Zenoh sessions over loopback TCP,
  in one process (the same clock at both ends): publish -> subscriber callback, paced so that
  it measures latency and not queueing;
- the round trip to a SwarmBus in another process (echo), halved.

It prints a table and the same numbers as JSON (to FILE with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from onboard import wire
from onboard.auth import SwarmKey
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, endpoint

log = logging.getLogger(__name__)

HORIZON = 20
BENCH_KEY = SwarmKey(b"benchmark-only-key-0123456789abcdef", origin="bench")


def _stats_us(samples_s: Sequence[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {
        "median_us": float(np.median(a)),
        "p95_us": float(np.percentile(a, 95)),
        "mean_us": float(a.mean()),
        "n": len(a),
    }


def bench_codec(count: int) -> dict[str, dict[str, float]]:
    """Encode+decode time per message, per message type and signing."""
    rng = np.random.default_rng(0)
    x = wire.AdmmX(1, 0.0, 10, 1, rng.normal(size=(HORIZON, 2)))
    # the duals of one vehicle for its four neighbours (the default planner.max_neighbours)
    d = wire.AdmmDuals(1, 0.0, 10, 1, tuple(
        wire.AdmmDual(1, j, 0.0, 10, 1, rng.normal(size=(HORIZON, 2)),
                      rng.normal(size=(HORIZON, 2))) for j in (2, 3, 4, 5)))
    out: dict[str, dict[str, float]] = {}
    for name, msg in (("AdmmX", x), ("AdmmDuals", d)):
        for key in (None, BENCH_KEY):
            label = f"{name} {'signed' if key else 'unsigned'}"
            enc, dec, both = [], [], []
            for seq in range(count):
                t0 = time.perf_counter()
                p = wire.encode(msg, seq=seq, key=key)
                t1 = time.perf_counter()
                wire.decode(p, key=key)
                t2 = time.perf_counter()
                enc.append(t1 - t0)
                dec.append(t2 - t1)
                both.append(t2 - t0)
            out[label] = {
                **_stats_us(both),
                "encode_median_us": float(np.median(enc) * 1e6),
                "decode_median_us": float(np.median(dec) * 1e6),
                "bytes": len(p),
            }
    return out


def _pair(base_port: int, key: SwarmKey | None) -> tuple[list[ZenohTransport], SwarmBus, SwarmBus]:
    ta = ZenohTransport.open(listen=[endpoint(base_port)], connect=[endpoint(base_port + 1)])
    tb = ZenohTransport.open(listen=[endpoint(base_port + 1)], connect=[endpoint(base_port)])
    a, b = SwarmBus(ta, "bench", 0, key=key), SwarmBus(tb, "bench", 1, key=key)
    a.start()
    b.start()
    if not (a.wait_alive({0, 1}, 10.0) and b.wait_alive({0, 1}, 10.0)):
        raise RuntimeError("benchmark peers did not see each other within 10 s")
    return [ta, tb], a, b


def bench_one_way(base_port: int, count: int, key: SwarmKey | None) -> dict[str, float]:
    """publish on A -> callback on B, both in this process (same clock)."""
    transports, a, b = _pair(base_port, key)
    arrived: dict[int, float] = {}
    done = threading.Condition()

    def on_x(msg: object) -> None:
        with done:
            arrived[msg.step] = time.perf_counter()  # type: ignore[attr-defined]
            done.notify_all()

    b.on(wire.AdmmX, on_x)
    try:
        plan = np.zeros((HORIZON, 2))
        # warm up: publisher declaration and first-contact costs are not latency
        for k in range(50):
            a.publish(wire.AdmmX(0, 0.0, k, 0, plan))
        b.wait_admm_x(49, 0, {0}, 5.0)
        sent: dict[int, float] = {}
        lat = []
        for k in range(100, 100 + count):
            sent[k] = time.perf_counter()
            a.publish(wire.AdmmX(0, 0.0, k, 0, plan))
            with done:
                done.wait_for(lambda k=k: k in arrived, 1.0)
            if k in arrived:
                lat.append(arrived[k] - sent[k])
        stats = _stats_us(lat)
        stats["lost"] = count - len(lat)
        return stats
    finally:
        for bus in (a, b):
            bus.close()
        for t in transports:
            t.close()


def _echo_main(base_port: int, signed: bool) -> int:
    """Child process: echo every AdmmX of agent 0 back as agent 1's AdmmX of the same step."""
    t = ZenohTransport.open(listen=[endpoint(base_port + 1)], connect=[endpoint(base_port)])
    bus = SwarmBus(t, "bench", 1, key=BENCH_KEY if signed else None)

    def echo(m: object) -> None:
        if isinstance(m, wire.AdmmX) and m.sender == 0:
            bus.publish(wire.AdmmX(1, 0.0, m.step, 0, m.positions_m))

    bus.on(wire.AdmmX, echo)
    bus.start()
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    sys.stdin.read()  # until the parent closes our stdin
    bus.close()
    t.close()
    return 0


def bench_round_trip(base_port: int, count: int, signed: bool) -> dict[str, float]:
    """Round trip to an echo in another process, halved (one-way estimate across processes)."""
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "onboard.transport.bench",
            "--echo",
            str(base_port),
            *(["--signed"] if signed else []),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    t = ZenohTransport.open(listen=[endpoint(base_port)], connect=[endpoint(base_port + 1)])
    bus = SwarmBus(t, "bench", 0, key=BENCH_KEY if signed else None)
    bus.start()
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready" or not bus.wait_alive({1}, 10.0):
            raise RuntimeError("echo process did not come up")
        plan = np.zeros((HORIZON, 2))
        warm = 0
        while warm < 50:  # until echoes come back reliably
            bus.publish(wire.AdmmX(0, 0.0, warm, 0, plan))
            if not bus.wait_admm_x(warm, 0, {1}, 0.2)[1]:
                warm += 1
        half = []
        for k in range(1000, 1000 + count):
            t0 = time.perf_counter()
            bus.publish(wire.AdmmX(0, 0.0, k, 0, plan))
            _, missed = bus.wait_admm_x(k, 0, {1}, 1.0)
            if not missed:
                half.append((time.perf_counter() - t0) / 2.0)
        stats = _stats_us(half)
        stats["lost"] = count - len(half)
        return stats
    finally:
        bus.close()
        t.close()
        if child.stdin is not None:
            child.stdin.close()
        try:
            child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def run(base_port: int, count: int, codec_count: int, processes: bool) -> dict[str, object]:
    result: dict[str, object] = {
        "codec": bench_codec(codec_count),
        "one_way_in_process": {
            "unsigned": bench_one_way(base_port, count, None),
            "signed": bench_one_way(base_port + 2, count, BENCH_KEY),
        },
    }
    if processes:
        result["one_way_rtt_half_cross_process"] = {
            "unsigned": bench_round_trip(base_port + 4, count, False),
            "signed": bench_round_trip(base_port + 6, count, True),
        }
    result["python"] = sys.version.split()[0]
    return result


def format_table(result: dict[str, object]) -> str:
    lines = [f"{'measurement':<48} {'median':>10} {'p95':>10} {'bytes':>7}"]
    for label, s in result["codec"].items():  # type: ignore[union-attr]
        lines.append(
            f"{'encode+decode ' + label:<48} {s['median_us']:>8.1f}us {s['p95_us']:>8.1f}us {s['bytes']:>7}"
        )
    for group in ("one_way_in_process", "one_way_rtt_half_cross_process"):
        for label, s in result.get(group, {}).items():  # type: ignore[union-attr]
            name = f"{group.replace('_', ' ')} {label}"
            lines.append(f"{name:<48} {s['median_us']:>8.1f}us {s['p95_us']:>8.1f}us {'':>7}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m onboard.transport.bench", description=__doc__.splitlines()[0]
    )
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument(
        "--base-port", type=int, default=17600, help="first of 8 loopback TCP ports used"
    )
    p.add_argument("--count", type=int, default=500, help="messages per latency measurement")
    p.add_argument("--codec-count", type=int, default=5000, help="messages per codec measurement")
    p.add_argument("--no-processes", action="store_true", help="skip the cross-process round trip")
    p.add_argument("--echo", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--signed", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.echo is not None:
        return _echo_main(args.echo, args.signed)
    if args.count < 10 or args.codec_count < 10:
        p.error("--count and --codec-count must be at least 10")
    result = run(args.base_port, args.count, args.codec_count, not args.no_processes)
    print(format_table(result))
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
