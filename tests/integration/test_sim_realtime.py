"""The simulator in real time against a plain pymavlink client on loopback UDP.

Base ports: 15000-15090 (one block of 10 per test).
"""

from __future__ import annotations

import math

import pytest

from onboard.scenario import load_scenario
from sim_bridge.autopilot import px4_custom_mode
from sim_bridge.simulator import Simulator
from tests.integration.simclient import MASK_VELOCITY_YAW, VehicleClient

pytestmark = pytest.mark.integration

PX4_OFFBOARD = px4_custom_mode(6)
PX4_LOITER = px4_custom_mode(4, 3)
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = 0, 2, 3


@pytest.fixture
def rig(request):
    port = request.param if hasattr(request, "param") else 15000
    sc = load_scenario("empty", count=1)
    sim = Simulator(sc, lockstep=False, base_port=port)
    sim.start()
    client = VehicleClient(port, 1)
    yield sim, client
    client.close()
    sim.stop()


@pytest.mark.parametrize("rig", [15000], indirect=True)
def test_arm_offboard_fly_north_then_brake_and_hold(rig):
    sim, c = rig
    hb = c.wait_type("HEARTBEAT", 3.0)
    assert hb is not None and hb.get_srcSystem() == 1
    assert hb.type == 2 and hb.autopilot == 12  # quadrotor, PX4
    assert hb.base_mode & 1 and not hb.base_mode & 128  # custom mode flag, not armed

    assert c.arm() == MAV_RESULT_ACCEPTED
    assert c.wait_type("HEARTBEAT", 3.0, lambda m: m.base_mode & 128) is not None
    c.setpoint(0.0, 0.0)
    assert c.command(176, 1, 6, 0) == MAV_RESULT_ACCEPTED
    assert c.wait_type("HEARTBEAT", 3.0, lambda m: m.custom_mode == PX4_OFFBOARD) is not None

    start = c.wait_type("LOCAL_POSITION_NED", 2.0)
    x0 = start.x
    c.stream_for(1.0, 0.0, 3.0, rate_hz=20.0)
    pos = c.wait_type("LOCAL_POSITION_NED", 1.0)
    moved = pos.x - x0
    # first-order tracking (tau 0.2 s) lags about 0.2 m behind 3 m of commanded travel
    assert 2.5 < moved < 3.3, moved
    assert abs(pos.y) < 0.05
    assert 0.9 < pos.vx < 1.1

    # setpoints stop: after the 0.5 s offboard timeout it brakes and holds, reporting LOITER
    hb = c.wait_type("HEARTBEAT", 2.0, lambda m: m.custom_mode == PX4_LOITER)
    assert hb is not None and hb.base_mode & 128
    t_switch_ms = c.latest("LOCAL_POSITION_NED").time_boot_ms

    def offboard_lost_text() -> bool:
        return any(m.get_type() == "STATUSTEXT" and "Offboard" in m.text for m in c.received)

    if not offboard_lost_text():
        c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "Offboard" in m.text, 1.0)
    assert offboard_lost_text()
    stopped = c.wait_type("LOCAL_POSITION_NED", 1.5, lambda m: math.hypot(m.vx, m.vy) < 0.05)
    assert stopped is not None and stopped.time_boot_ms - t_switch_ms <= 1000
    held = c.wait_type("LOCAL_POSITION_NED", 2.0, lambda m: m.time_boot_ms > stopped.time_boot_ms + 1000)
    assert abs(held.x - stopped.x) < 0.05 and math.hypot(held.vx, held.vy) < 0.05
    snap = sim.snapshot()[0]
    assert snap.armed and snap.mode == "AUTO.LOITER"
    assert sim.referee.control_effort[0] > 0


@pytest.mark.parametrize("rig", [15010], indirect=True)
def test_command_acks_are_truthful(rig):
    sim, c = rig
    assert c.wait_type("HEARTBEAT", 3.0) is not None
    # offboard without a setpoint stream is denied, with a reason
    assert c.command(176, 1, 6, 0) == MAV_RESULT_DENIED
    assert c.wait_type("STATUSTEXT", 1.0) is not None
    assert c.command(31000) == MAV_RESULT_UNSUPPORTED  # a command the sim does not know
    assert c.command(176, 1, 9, 9) == MAV_RESULT_UNSUPPORTED  # no such PX4 mode
    assert c.command(22) == MAV_RESULT_DENIED  # takeoff while disarmed
    assert c.arm() == MAV_RESULT_ACCEPTED
    assert c.command(22) == MAV_RESULT_ACCEPTED
    takeoff = px4_custom_mode(4, 2)
    assert c.wait_type("HEARTBEAT", 2.0, lambda m: m.custom_mode == takeoff) is not None
    assert c.wait_type("HEARTBEAT", 4.0, lambda m: m.custom_mode == PX4_LOITER) is not None
    # the velocity+yaw mask MAVSDK sends is accepted; offboard entry then succeeds
    c.setpoint(0.0, 0.0, mask=MASK_VELOCITY_YAW)
    assert c.command(176, 1, 6, 0) == MAV_RESULT_ACCEPTED
    # REQUEST_MESSAGE: AUTOPILOT_VERSION and HOME_POSITION; an unknown id is unsupported
    assert c.command(512, 148) == MAV_RESULT_ACCEPTED
    ver = c.wait_type("AUTOPILOT_VERSION", 2.0)
    assert ver is not None and ver.capabilities & 0x2000  # MAVLink 2
    assert c.command(512, 242) == MAV_RESULT_ACCEPTED
    home = c.wait_type("HOME_POSITION", 2.0)
    assert home is not None and abs(home.latitude - round(47.397742e7)) <= 1
    assert c.command(512, 9999) == MAV_RESULT_UNSUPPORTED
    # SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at 5 Hz, then back to the default
    assert c.command(511, 32, 200000) == MAV_RESULT_ACCEPTED
    c.poll()
    first = c.wait_type("LOCAL_POSITION_NED", 1.0)
    nxt = c.wait_type("LOCAL_POSITION_NED", 1.0)
    assert 150 <= nxt.time_boot_ms - first.time_boot_ms <= 260
    assert c.command(511, 32, 0) == MAV_RESULT_ACCEPTED
    assert c.command(511, 12345, 1000) == MAV_RESULT_UNSUPPORTED
    # land: mode AUTO.LAND, then on the ground and disarmed
    assert c.command(21) == MAV_RESULT_ACCEPTED
    landed = c.wait_type("HEARTBEAT", 5.0, lambda m: not m.base_mode & 128)
    assert landed is not None
    # a command for another system gets no answer and is counted
    assert c.command(400, 1, target_system=7, timeout_s=0.5) is None
    assert sim.counters.get("wrong_target", 0) >= 1
    for name in ("SYS_STATUS", "EXTENDED_SYS_STATE", "GPS_RAW_INT", "GLOBAL_POSITION_INT",
                 "ATTITUDE", "SYSTEM_TIME"):
        assert c.latest(name) is not None or c.wait_type(name, 2.0) is not None, name


@pytest.mark.parametrize("rig", [15020], indirect=True)
def test_set_mode_message_and_disarm(rig):
    sim, c = rig
    assert c.wait_type("HEARTBEAT", 3.0) is not None
    assert c.arm() == MAV_RESULT_ACCEPTED
    c.setpoint(0.5, 0.0)
    c.conn.mav.set_mode_send(1, 1, PX4_OFFBOARD)
    ack = c.wait_type("COMMAND_ACK", 2.0, lambda m: m.command == 176)
    assert ack is not None and ack.result == MAV_RESULT_ACCEPTED
    assert sim.wait_until(lambda: sim.snapshot()[0].mode == "OFFBOARD", 2.0)
    assert c.command(400, 0) == MAV_RESULT_ACCEPTED
    assert c.wait_type("HEARTBEAT", 2.0, lambda m: not m.base_mode & 128) is not None
    assert not sim.snapshot()[0].armed


def test_optional_ground_control_stream_carries_every_vehicle():
    gcs = VehicleClient(15590, 1)  # listens where a ground-control station would
    sc = load_scenario("empty", count=2, overrides=("sim.gcs_port=15590",))
    sim = Simulator(sc, lockstep=False, base_port=15030)
    sim.start()
    try:
        seen: set[int] = set()
        assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT"
                            and (seen.add(m.get_srcSystem()) or seen >= {1, 2}), 5.0) is not None
    finally:
        gcs.close()
        sim.stop()
