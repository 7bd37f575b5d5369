"""The onboard driver before the mission starts, against the real simulator over MAVLink (UDP on
loopback): in lockstep the simulator stays frozen at t = 0 until every vehicle is armed in
offboard, and a vehicle that has taken control may wait there for a long time while the others
start. Its setpoints keep the autopilot's offboard watchdog fed; should they stall (a process
starved of CPU on a loaded machine), the driver takes control again.
"""

from __future__ import annotations

import threading
import time

import pytest

from onboard.agent import OnboardAgent
from onboard.mavlink_adapter import Autopilot, default_url
from onboard.recording import ReplayTransport
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus
from sim_bridge.simulator import Simulator

pytestmark = pytest.mark.integration

PORT = 16900  # a block of the adapter tests' range (16000-16990) that they do not use


def _until(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def test_a_vehicle_that_left_offboard_while_the_clock_was_frozen_takes_control_again():
    # two vehicles, of which only vehicle 0 has a companion: the simulator stays frozen
    sc = load_scenario("empty", count=2, overrides=(f"sim.base_port={PORT}",))
    sim = Simulator(sc, lockstep=True, base_port=PORT)
    sim.start()
    transport = ReplayTransport(samples=[])
    bus = SwarmBus(transport, sc.swarm_id, 0)
    ap = Autopilot(default_url(0, PORT), target_system=1, max_speed_mps=sc.vehicles.max_speed_mps)
    stop = threading.Event()
    agent = OnboardAgent(0, sc, autopilot=ap, bus=bus, lockstep=True, stop_event=stop)
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(agent.run(connect_timeout_s=5.0)))
    model = sim.endpoints[0].autopilot
    try:
        runner.start()
        # the driver has taken control and waits in its loop for the clock to run
        _until(lambda: agent.core.mode == "flying", 30.0, "vehicle 0 in control")
        assert model.armed and model.mode == "OFFBOARD"
        # what the watchdog does when the setpoints stall: the vehicle holds in AUTO.LOITER
        model._set_mode("AUTO.LOITER", 0.0)
        _until(lambda: agent.control_retakes >= 1, 10.0, "the driver noticed")
        _until(lambda: model.mode == "OFFBOARD" and model.armed, 15.0, "control taken again")
        assert agent.control_retakes == 1
        assert ap.counters["control_retries"] == 0  # the first take of control went smoothly
        assert sim.snapshot()[0].vel_mps.tolist() == [0.0, 0.0]  # the clock never ran
    finally:
        stop.set()
        runner.join(timeout=20.0)
        sim.stop()
        ap.close()
        bus.close()
    assert not runner.is_alive() and result == [0]
