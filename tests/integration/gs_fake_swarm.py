"""Test helpers for the ground-station tests: a fake swarm on Zenoh and a bounded wait.

The fake swarm is one Zenoh session that declares the vehicles' liveliness tokens and publishes
their real AgentState / GroupReport / Telemetry messages step by step, as the onboard loop does,
and records the assignments it receives.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import numpy as np

from groundstation.controller import Controller
from onboard import wire
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, endpoint


def wait_until(pred, timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class FakeSwarm:
    """Publishes vehicles' messages of a step; records the assignments it receives."""

    def __init__(self, scenario, port: int, connect: tuple[int, ...] = (), key=None) -> None:
        self.sc = scenario
        self.t = ZenohTransport.open(listen=[endpoint(port)], connect=[endpoint(p) for p in connect])
        self.bus = SwarmBus(self.t, scenario.swarm_id, wire.SIM_ID, subscribe_admm=False, key=key)
        self.bus.start()
        self.tokens = [self.t.declare_liveliness(wire.key_alive(scenario.swarm_id, i))
                       for i in range(scenario.vehicles.count)]
        self.got: dict[int, list[wire.Assignment]] = defaultdict(list)
        self._lock = threading.Lock()
        self.bus.on(wire.Assignment, self._on_assign)

    def _on_assign(self, a: wire.Assignment) -> None:
        with self._lock:
            self.got[a.receiver].append(a)

    def count(self, i: int, epoch: int) -> int:
        with self._lock:
            return sum(1 for a in self.got[i] if a.epoch == epoch)

    def latest(self, i: int) -> wire.Assignment | None:
        with self._lock:
            return self.got[i][-1] if self.got[i] else None

    def wait_ground(self, *, alive: bool = True, timeout_s: float = 10.0) -> None:
        """Until this session sees the ground station's liveliness token (``alive=False``: its
        end). A SwarmBus declares its subscriptions before its token, and Zenoh delivers one
        session's declarations in order, so once the token is seen a step published here is
        delivered to the ground station: on a loaded machine its subscriptions can otherwise
        still be on the way when the vehicles of a peer it already sees publish."""
        if alive:
            ok = self.bus.wait_alive({wire.GROUND_ID}, timeout_s)
        else:
            ok = self.bus.wait_gone({wire.GROUND_ID}, timeout_s)
        assert ok, f"the fake swarm did not see the ground station {'come' if alive else 'go'}"

    def step(self, k: int, partition, positions, epochs) -> None:
        group_of = {i: tuple(sorted(g)) for g in partition for i in g}
        t_s = k * self.sc.planner.ts_s
        for i in sorted(group_of):
            p = np.asarray(positions[i], float)
            m = group_of[i]
            e = epochs[i] if isinstance(epochs, dict) else epochs
            self.bus.publish(wire.AgentState(sender=i, t_s=t_s, pos_m=p, vel_mps=np.zeros(2),
                                             mode="flying", step=k))
            self.bus.publish(wire.GroupReport(sender=i, t_s=t_s, step=k, hclass=(), visible=m,
                                              members=m, group_id=min(m), epoch=e))
            self.bus.publish(wire.Telemetry(
                sender=i, t_s=t_s, step=k, mode="flying", pos_m=p, vel_mps=np.zeros(2),
                plan_m=np.tile(p, (3, 1)), neighbours=tuple(j for j in m if j != i),
                group_id=min(m), epoch=e, prediction_ms=1.0, coordination_ms=0.1,
                waiting_ms=0.5, update_ms=2.0, primal_residual=0.0, dual_residual=0.0,
                fitness_deg=0.0, solver_status="ok", slack=0.0, arrived=False, members=m))

    def close(self) -> None:
        for tok in self.tokens:
            tok.close()
        self.bus.close()
        self.t.close()


class GroundStation:
    def __init__(self, scenario, port: int, swarm_port: int, resend_s: float) -> None:
        self.t = ZenohTransport.open(listen=[endpoint(port)], connect=[endpoint(swarm_port)])
        self.bus = SwarmBus(self.t, scenario.swarm_id, wire.GROUND_ID, subscribe_admm=False)
        self.ctl = Controller(scenario, self.bus, resend_s=resend_s)
        self.ctl.start()
        self.bus.start()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.ctl.run, args=(self.stop, 0.05), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.bus.close()
        self.t.close()


class SteppingSwarm:
    """Runs ``FakeSwarm.step`` every ``period_s`` on a thread: ``plan(k) -> (partition,
    positions, epochs)`` says what step k looks like."""

    def __init__(self, swarm: FakeSwarm, plan, period_s: float = 0.1) -> None:
        self.swarm = swarm
        self.plan = plan
        self.period_s = period_s
        self.k = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            partition, positions, epochs = self.plan(self.k)
            self.swarm.step(self.k, partition, positions, epochs)
            self.k += 1
            self._stop.wait(self.period_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
