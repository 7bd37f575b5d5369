"""The ArduPilot copter flavour: GUIDED entry, a velocity command lasts 3 s.

Base ports: 15300-15390.
"""

from __future__ import annotations

import math

import pytest

from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator
from tests.integration.simclient import VehicleClient, drive_lockstep, wait_started

pytestmark = pytest.mark.integration

GUIDED, LOITER, BRAKE = 4, 5, 17


def test_guided_entry_and_velocity_lasts_3s():
    sc = load_scenario("empty", count=1, overrides=("sim.autopilot=ardupilot",))
    sim = Simulator(sc, lockstep=False, base_port=15300)
    sim.start()
    c = VehicleClient(15300, 1, dialect="ardupilotmega")
    try:
        hb = c.wait_type("HEARTBEAT", 3.0)
        assert hb is not None and hb.autopilot == 3 and hb.type == 2  # ArduPilot, quadrotor
        assert c.arm() == 0
        c.conn.mav.set_mode_send(1, 1, GUIDED)
        ack = c.wait_type("COMMAND_ACK", 2.0, lambda m: m.command == 11)
        assert ack is not None and ack.result == 0
        assert c.wait_type("HEARTBEAT", 2.0, lambda m: m.custom_mode == GUIDED) is not None
        # one velocity command, then silence
        c.setpoint(1.0, 0.0)
        start = c.wait_type("LOCAL_POSITION_NED", 1.0)
        moving = c.wait_type("LOCAL_POSITION_NED", 2.0, lambda m: m.vx > 0.9)
        assert moving is not None
        stopped = c.wait_type("LOCAL_POSITION_NED", 5.0, lambda m: m.vx < 0.02 and m.x > 1.0)
        assert stopped is not None
        dt_s = (stopped.time_boot_ms - start.time_boot_ms) / 1000
        assert 3.0 < dt_s < 4.2, dt_s  # 3 s of command plus braking
        assert 2.3 < stopped.x - start.x < 3.5
        assert sim.snapshot()[0].mode == "GUIDED"  # it stays in GUIDED
        # LOITER and BRAKE are accepted through DO_SET_MODE; unknown modes are unsupported
        assert c.command(176, 1, LOITER) == 0
        assert c.command(176, 1, BRAKE) == 0
        assert c.command(176, 1, 42) == 3
    finally:
        c.close()
        sim.stop()


def test_lockstep_gates_on_guided_vehicles():
    sc = load_scenario("empty", count=2, overrides=("sim.autopilot=ardupilot",))
    sim = Simulator(sc, lockstep=True, base_port=15310)
    sim.start()
    clients = [VehicleClient(15310 + i, i + 1, dialect="ardupilotmega") for i in range(2)]
    try:
        for c in clients:
            assert c.wait_type("HEARTBEAT", 3.0) is not None
            assert c.arm() == 0
            assert c.command(176, 1, GUIDED) == 0
        assert wait_started(sim, clients)
        drive_lockstep(clients, lambda i, t: (0.0, 1.0), until_ms=2000)
        snap = sim.snapshot()
        assert all(1.4 < s.pos_m[1] - sc.start_positions()[s.vehicle_id][1] < 2.0 for s in snap)
        assert sim.late_counts == (0, 0)
        assert all(math.isclose(s.vel_mps[1], 1.0, abs_tol=0.05) for s in snap)
    finally:
        for c in clients:
            c.close()
        sim.stop()
