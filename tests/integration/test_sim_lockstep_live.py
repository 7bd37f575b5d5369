"""Lockstep waits for a vehicle known to be alive however slow it is (``vehicle_alive``), and
stops waiting once it is no longer known alive. Scripted pymavlink clients stand in for the
vehicles.

Base ports: 17300-17330 (one block of 10 per simulator).
"""

from __future__ import annotations

import pytest

from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator
from tests.integration.simclient import VehicleClient, arm_offboard, drive_lockstep

pytestmark = pytest.mark.integration


def test_live_vehicle_is_waited_for_past_the_timeout_until_it_is_gone():
    sc = load_scenario("empty", count=2, overrides=("sim.lockstep_timeout_s=0.3",))
    alive = [True, True]
    sim = Simulator(sc, lockstep=True, base_port=17300, vehicle_alive=lambda i: alive[i])
    sim.start()
    clients = [VehicleClient(17300 + i, i + 1) for i in range(2)]
    try:
        arm_offboard(clients)
        assert sim.wait_until(lambda: sim.started, 20.0)  # (bounded: seconds on a loaded host)
        drive_lockstep(clients, lambda i, t: (0.5, 0.0), until_ms=1000)
        # vehicle 1 (alive) stops answering: the clock waits for it, far past the 0.3 s timeout
        with pytest.raises(TimeoutError):
            drive_lockstep(clients[:1], lambda i, t: (0.5, 0.0), until_ms=1200, timeout_s=1.5)
        assert sim.time_s <= 1.05 + 1e-9
        assert sim.late_counts == (0, 0)
        assert sim.waited_live_ticks >= 1
        assert [s.mode for s in sim.snapshot()] == ["OFFBOARD", "OFFBOARD"]
        # no longer known alive: counted late at the next timeout, and the clock goes on
        alive[1] = False
        drive_lockstep(clients[:1], lambda i, t: (0.5, 0.0), until_ms=1500, timeout_s=30.0)
        assert sim.late_counts == (0, 1)
    finally:
        for c in clients:
            c.close()
        sim.stop()


def test_start_waits_for_a_live_vehicle_taking_control():
    sc = load_scenario("empty", count=2, overrides=("sim.start_timeout_s=0.3",))
    alive = [True, True]
    sim = Simulator(sc, lockstep=True, base_port=17310, vehicle_alive=lambda i: alive[i])
    sim.start()
    clients = [VehicleClient(17310 + i, i + 1) for i in range(2)]
    try:
        arm_offboard(clients[:1])  # vehicle 1 is alive but has not taken control yet
        assert not sim.wait_until(lambda: sim.started, 1.0)
        # gone (vehicle 0, which streams no setpoints, may have left offboard meanwhile): the
        # start no longer waits for them
        alive[:] = [False, False]
        assert sim.wait_until(lambda: sim.started, 5.0)
    finally:
        for c in clients:
            c.close()
        sim.stop()
