"""The mission frame over real MAVLink: the simulator's ``sim.local_frame = "per_vehicle"`` (each
vehicle's LOCAL_POSITION_NED about its own spawn point, as PX4 multi-vehicle SITL) and the
onboard adapter putting positions into the scenario's mission frame; a vehicle that cannot
learn its origin refuses to take control.

Lockstep: simulated time advances only when the adapter answers. MAVLink base ports
15840-15849.
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from onboard.errors import AutopilotError
from onboard.mavlink_adapter import Autopilot, default_url
from onboard.scenario import load_scenario
from sim_bridge.frames import mission_origin
from sim_bridge.mavlink_endpoint import VehicleEndpoint
from sim_bridge.simulator import Simulator

pytestmark = pytest.mark.integration

FLOAT32_M = 1e-5  # LOCAL_POSITION_NED carries float32: ~1e-6 m at 10 m, with margin


def _scenario(port: int, *extra: str):
    return load_scenario("tower", count=2, overrides=(f"sim.base_port={port}",
                                                     "vehicles.start_jitter_m=0.4", *extra))


@pytest.mark.parametrize(("flavour", "port"), [("px4", 15840), ("ardupilot", 15848)])
def test_per_vehicle_positions_come_back_into_the_mission_frame(flavour, port):
    sc = _scenario(port, "sim.local_frame=per_vehicle", f"sim.autopilot={flavour}")
    aps = [Autopilot(default_url(i, port), target_system=i + 1, max_speed_mps=2.0,
                     mission_origin=mission_origin(sc)) for i in range(2)]
    sim = Simulator(sc, lockstep=True, base_port=port)
    try:
        sim.start()
        for ap in aps:
            ap.connect(5.0)
            ap.request_rates(50.0)
        # both at once (the clock starts once both are in control; one waiting for the other
        # without streaming would fall out of offboard)
        errors: list[BaseException] = []

        def take(ap: Autopilot) -> None:
            try:
                ap.start_control(20.0)
            except BaseException as e:  # handed to the test thread
                errors.append(e)

        threads = [threading.Thread(target=take, args=(ap,)) for ap in aps]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        assert not errors, errors
        truth0 = {s.vehicle_id: s.pos_m for s in sim.snapshot()}
        for _ in range(10):  # fly 0.5 s north-east
            for ap in aps:
                pos = ap.next_position(5.0)
                assert pos is not None
                ap.send_velocity((1.0, 0.5), time_boot_ms=pos.time_boot_ms)
        last = {i: ap.last_position for i, ap in enumerate(aps)}
        truth = {s.vehicle_id: s.pos_m for s in sim.snapshot()}
        for i, ap in enumerate(aps):
            frame = ap.frame
            assert frame is not None
            # its origin is its spawn point (to MAVLink's 1e-7 deg), not the mission origin
            assert np.allclose(frame.to_mission_m(np.zeros(2)), truth0[i], atol=0.01)
            assert frame.distance_m() > 2.0
            p = last[i]
            assert p.in_mission_frame
            assert np.allclose(p.local_pos_m, p.pos_m - frame.to_mission_m(np.zeros(2)), atol=1e-12)
            assert np.linalg.norm(p.local_pos_m) < 1.0  # about its own spawn point
        # the positions answered were taken one tick before the snapshot: check against that
        gt = sim.ground_truth()
        for i in range(len(aps)):
            p = last[i]
            k = np.flatnonzero((gt["id"] == i) & np.isclose(gt["t"], p.time_s))
            assert len(k) == 1, (p.time_s, i)
            assert np.hypot(gt["x"][k[0]] - p.pos_m[0], gt["y"][k[0]] - p.pos_m[1]) < FLOAT32_M
        assert all(np.linalg.norm(truth[i] - truth0[i]) > 0.1 for i in truth)
    finally:
        sim.stop()
        for ap in aps:
            ap.close()


def test_shared_frame_needs_no_shift():
    port = 15843
    sc = _scenario(port)
    with Autopilot(default_url(0, port), target_system=1, max_speed_mps=2.0,
                   mission_origin=mission_origin(sc)) as ap:
        sim = Simulator(sc, lockstep=True, base_port=port)
        try:
            sim.start()
            ap.connect(5.0)
            frame = ap.learn_origin(5.0)  # the step start_control begins with
            assert frame is ap.frame
            assert ap.frame.origin_in_mission_m == (0.0, 0.0, 0.0)
        finally:
            sim.stop()


def test_a_vehicle_that_cannot_learn_its_origin_refuses_control():
    port = 15846
    sc = _scenario(port, "sim.local_frame=per_vehicle")
    with Autopilot(default_url(0, port), target_system=1, max_speed_mps=2.0,
                   mission_origin=mission_origin(sc)) as ap:
        sim = Simulator(sc, lockstep=True, base_port=port)
        # vehicle 0 without a position fix: no GPS_GLOBAL_ORIGIN, HOME_POSITION or global position
        old = sim.endpoints[0]
        old.close()
        sim.endpoints[0] = VehicleEndpoint(dataclasses.replace(old.cfg, report_origin=False))
        try:
            sim.start()
            ap.connect(5.0)
            ap.request_rates(50.0)
            with pytest.raises(AutopilotError,
                               match=r"refusing to take control: the vehicle's origin is unknown "
                                     r"\(no GPS_GLOBAL_ORIGIN and no HOME_POSITION"):
                ap.start_control(20.0)
            assert ap.frame is None
            status = ap.status()
            assert not status.armed and not status.in_control
            snap = sim.snapshot()[0]
            assert not snap.armed
            # it asked (MAV_CMD_REQUEST_MESSAGE) and was told the messages are not available
            assert sim.vehicle_counters(0).get("ack_3", 0) >= 2
        finally:
            sim.stop()
