"""A peer process for the Zenoh integration tests (run as a script, not collected by pytest).

Modes:
- ``admm``: join the mesh, pass a two-phase start barrier, run ``--steps`` x ``--iterations``
  ADMM exchanges (AdmmX to all, one AdmmDuals with an entry for each neighbour) with its ring
  neighbours, check every received array against the sender's deterministic content (of the
  round it is of: an older one stands in for a missed one), print one JSON summary.
- ``idle``: join, declare liveliness, print ``ready`` and block (to be SIGKILLed).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np

from onboard import wire
from onboard.auth import SwarmKey
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, mesh_endpoints

HORIZON = 20


def plan(i: int, step: int, it: int) -> np.ndarray:
    """Deterministic content of agent i's AdmmX for (step, it)."""
    k = np.arange(HORIZON, dtype=float)
    return np.column_stack([i + 0.1 * step + 0.01 * it + k, -i + 0.5 * k])


def dual(i: int, j: int, step: int, it: int) -> tuple[np.ndarray, np.ndarray]:
    z = plan(i, step, it) - plan(j, step, it)
    return z, 0.5 * z + j


def ring_neighbours(i: int, n: int) -> set[int]:
    if n <= 5:
        return set(range(n)) - {i}
    return {(i + d) % n for d in (-2, -1, 1, 2)}


def barrier(bus: SwarmBus, i: int, peers: set[int], timeout_s: float) -> bool:
    """Phase 0: 'I am up'; phase 1: 'I have heard everyone'. Done when all peers are in phase 1
    (then every peer's subscriptions are known to us, and ours to them)."""
    deadline = time.monotonic() + timeout_s
    phase = 0
    while time.monotonic() < deadline:
        bus.publish(wire.AgentState(i, 0.0, np.zeros(2), np.zeros(2), "init", step=phase))
        _, missed = bus.wait_states(phase, peers, 0.05)
        if not missed and phase == 0:
            phase = 1
        elif not missed and phase == 1:
            bus.publish(wire.AgentState(i, 0.0, np.zeros(2), np.zeros(2), "init", step=1))
            return True
    return False


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["admm", "idle"])
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--base-port", type=int, required=True)
    p.add_argument("--swarm", default="itest")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--timeout", type=float, default=3.0)
    p.add_argument("--key-hex", default="")
    a = p.parse_args(argv)
    listen, connect = mesh_endpoints(a.base_port, a.n, a.id, include_services=False)
    key = SwarmKey(bytes.fromhex(a.key_hex)) if a.key_hex else None
    transport = ZenohTransport.open(listen=listen, connect=connect, lease_ms=1000)
    bus = SwarmBus(transport, a.swarm, a.id, key=key)
    bus.start()
    try:
        if a.mode == "idle":
            print("ready", flush=True)
            threading.Event().wait()
            return 0
        peers = set(range(a.n)) - {a.id}
        t0 = time.monotonic()
        if not barrier(bus, a.id, peers, 30.0):
            print(json.dumps({"id": a.id, "error": "barrier timeout"}), flush=True)
            return 1
        t_ready = time.monotonic() - t0
        nb = ring_neighbours(a.id, a.n)
        missed_x = missed_d = wrong = 0
        round_ms: list[float] = []
        for step in range(a.steps):
            for it in range(a.iterations):
                r0 = time.perf_counter()
                bus.publish(wire.AdmmX(a.id, 0.1 * step, step, it, plan(a.id, step, it)))
                xs, miss = bus.wait_admm_x(step, it, nb, a.timeout)
                missed_x += len(miss)
                wrong += sum(
                    not np.array_equal(m.positions_m, plan(j, m.step, m.iteration))
                    for j, m in xs.items()
                )
                entries = tuple(
                    wire.AdmmDual(a.id, j, 0.1 * step, step, it, *dual(a.id, j, step, it))
                    for j in sorted(nb)
                )
                bus.publish(wire.AdmmDuals(a.id, 0.1 * step, step, it, entries))
                ds, miss = bus.wait_admm_duals(step, it, nb, a.timeout)
                missed_d += len(miss)
                for j, b in ds.items():
                    mine = b.for_receiver(a.id)
                    z, lam = dual(j, a.id, b.step, b.iteration)
                    wrong += mine is None or not (
                        np.array_equal(mine.z_m, z) and np.array_equal(mine.lam, lam)
                    )
                round_ms.append((time.perf_counter() - r0) * 1e3)
        out = {
            "id": a.id,
            "ready_s": t_ready,
            "rounds": len(round_ms),
            "missed_x": missed_x,
            "missed_dual": missed_d,
            "wrong": wrong,
            "round_ms_median": float(np.median(round_ms)),
            "counters": bus.counters_flat(),
        }
        print(json.dumps(out), flush=True)
        # stay until every peer finished, so nobody's last duals go to a closed session
        bus.publish(wire.AgentState(a.id, 0.0, np.zeros(2), np.zeros(2), "arrived", step=2))
        bus.wait_states(2, peers, 10.0)
        return 0
    finally:
        bus.close()
        transport.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
