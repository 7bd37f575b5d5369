"""Lockstep simulation driven by scripted pymavlink clients that answer every tick.

Base ports: 15100-15290 (one block of 10 per simulator).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator
from tests.integration.simclient import (
    VehicleClient,
    arm_offboard,
    drive_lockstep,
    keep_alive,
    wait_started,
)

pytestmark = pytest.mark.integration


def _start_lockstep(port: int, count: int, overrides: tuple[str, ...] = (), out_dir=None):
    sc = load_scenario("empty", count=count, overrides=overrides)
    sim = Simulator(sc, lockstep=True, base_port=port, out_dir=out_dir)
    sim.start()
    clients = [VehicleClient(port + i, i + 1) for i in range(count)]
    return sim, clients


def _close(sim, clients) -> None:
    for c in clients:
        c.close()
    sim.stop()


def test_frozen_until_all_in_offboard_then_flies_3m_north(tmp_path):
    sim, clients = _start_lockstep(15100, 2)
    try:
        a, b = clients
        arm_offboard([a])
        # one of two vehicles in offboard (its stream kept alive): time stays frozen at 0,
        # positions are stamped 0
        assert not wait_started(sim, [a], 0.5)
        pos = a.wait_type("LOCAL_POSITION_NED", 1.0, while_waiting=keep_alive([a]))
        assert pos.time_boot_ms == 0 and sim.time_s == 0.0
        arm_offboard([b], keep=[a])
        assert wait_started(sim, clients)
        x0 = [s.pos_m[0] for s in sim.snapshot()]
        drive_lockstep(clients, lambda i, t: (1.0, 0.0) if t < 3000 else (0.0, 0.0), until_ms=3000)
        snap = sim.snapshot()
        moved = [snap[i].pos_m[0] - x0[i] for i in range(2)]
        # 3 s at 1 m/s through a first-order lag (tau 0.2 s) limited to 2 m/s^2
        assert all(2.6 < m < 3.0 for m in moved), moved
        assert sim.late_counts == (0, 0)
        assert sim.time_s == pytest.approx(3.0, abs=0.051)
    finally:
        _close(sim, clients)


def test_stream_stops_brakes_and_holds_within_1s():
    sim, clients = _start_lockstep(15110, 1, ("sim.lockstep_timeout_s=0.5",))
    try:
        (c,) = clients
        arm_offboard(clients)
        assert wait_started(sim, clients)
        drive_lockstep(clients, lambda i, t: (1.0, 0.0), until_ms=2000)
        # no more answers: the tick waits 0.5 s wall, the vehicle is counted late, time moves on
        # in real time and after the 0.5 s offboard timeout the vehicle brakes and holds
        assert sim.wait_until(lambda: sim.snapshot()[0].mode == "AUTO.LOITER", 5.0)
        t_switch = sim.time_s
        assert sim.late_counts[0] >= 1
        stopped = c.wait_type("LOCAL_POSITION_NED", 3.0,
                              lambda m: m.time_boot_ms / 1000 > t_switch and math.hypot(m.vx, m.vy) < 0.05)
        assert stopped is not None and stopped.time_boot_ms / 1000 - t_switch <= 1.0
        later = c.wait_type("LOCAL_POSITION_NED", 3.0, lambda m: m.time_boot_ms > stopped.time_boot_ms + 500)
        assert abs(later.x - stopped.x) < 0.05
    finally:
        _close(sim, clients)


def _script(i: int, t_ms: int) -> tuple[float, float]:
    t = t_ms / 1000.0
    return 1.0 + 0.5 * math.sin(0.9 * t + i), 0.4 * math.cos(1.3 * t - i)


def _chatter(c: VehicleClient, i: int, t_ms: int) -> None:
    """Extra setpoints not stamped with the tick: they must not change what the tick flies."""
    if i == 0:
        c.setpoint(-1.5, 1.5, time_boot_ms=t_ms + 7)


def _deterministic_run(port: int, seed: int, out_dir=None, chatter: bool = False) -> dict[str, np.ndarray]:
    sim, clients = _start_lockstep(
        port, 3, (f"sim.seed={seed}", "sim.disturbance_std_mps2=0.5"), out_dir=out_dir
    )
    try:
        arm_offboard(clients)
        assert wait_started(sim, clients)
        drive_lockstep(clients, _script, until_ms=4000, after=_chatter if chatter else None)
        assert sim.late_counts == (0, 0, 0)
    finally:
        _close(sim, clients)
    gt = sim.ground_truth()
    keep = gt["t"] <= 4.0 + 1e-9
    return {k: v[keep] for k, v in gt.items()}


def test_two_lockstep_runs_give_identical_ground_truth(tmp_path):
    a = _deterministic_run(15120, seed=7, out_dir=tmp_path / "a")
    b = _deterministic_run(15130, seed=7, out_dir=tmp_path / "b", chatter=True)
    assert len(a["t"]) == 3 * 81  # ticks 0, 0.05, ..., 4.0 for three vehicles
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    # the disturbance is on and seeded: another seed flies differently
    c = _deterministic_run(15140, seed=8)
    assert not np.array_equal(a["x"], c["x"])
    assert np.max(np.abs(a["x"] - c["x"])) > 1e-3
    # the written ground truth agrees up to the common prefix
    rows_a = (tmp_path / "a" / "ground_truth.csv").read_text().splitlines()
    rows_b = (tmp_path / "b" / "ground_truth.csv").read_text().splitlines()
    n = 1 + len(a["t"])
    assert rows_a[0] == "t,id,x,y,vx,vy,ax,ay,armed,mode"
    assert rows_a[:n] == rows_b[:n]


def test_late_vehicle_is_counted_and_rejoins():
    sim, clients = _start_lockstep(15150, 2, ("sim.lockstep_timeout_s=1.0",))
    try:
        arm_offboard(clients)
        assert wait_started(sim, clients)
        # vehicle 1 misses the ticks in [1000, 1300) ms, less than the offboard timeout
        drive_lockstep(clients, lambda i, t: (0.5, 0.0), until_ms=2500,
                       skip=lambda i, t: i == 1 and 1000 <= t < 1300)
        assert sim.late_counts == (0, 1)
        snap = sim.snapshot()
        assert [s.mode for s in snap] == ["OFFBOARD", "OFFBOARD"]
        # it gates the clock again: time cannot pass 2.5 s while nobody answers
        assert not sim.wait_until(lambda: sim.time_s > 2.6, 0.2)
    finally:
        _close(sim, clients)


def test_start_timeout_starts_without_the_missing_vehicles():
    sc = load_scenario("empty", count=2, overrides=("sim.start_timeout_s=0.3",))
    sim = Simulator(sc, lockstep=True, base_port=15160)
    sim.start()
    try:
        assert sim.wait_until(lambda: sim.started, 20.0)
        # nobody gates: the clock runs at real-time pace, not as fast as it can
        assert sim.wait_until(lambda: sim.time_s >= 0.5, 3.0)
        assert sim.time_s < 5.0
        assert all(not s.armed for s in sim.snapshot())
    finally:
        sim.stop()
