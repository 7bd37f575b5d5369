"""Point-mass physics, the position-hold controller, the referee and the autopilot model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.planner import geometry
from onboard.world import Obstacle
from sim_bridge import physics
from sim_bridge.autopilot import (
    ARDUPILOT_VELOCITY_TIMEOUT_S,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_UNSUPPORTED,
    AutopilotModel,
    px4_custom_mode,
    px4_decode_custom_mode,
)
from sim_bridge.referee import Referee

pytestmark = pytest.mark.unit

DT = 0.005


def _run(params, cmd, seconds, n=1, rng=None, active=None):
    pos = np.zeros((n, 2))
    vel = np.zeros((n, 2))
    acc = np.zeros((n, 2))
    trace = []
    for _ in range(round(seconds / DT)):
        noise = physics.disturbance(rng, n, params) if rng is not None else None
        pos, vel, acc = physics.step(pos, vel, cmd, DT, params, active, noise)
        trace.append((pos.copy(), vel.copy(), acc.copy()))
    return pos, vel, acc, trace


def test_step_response_is_first_order_when_unsaturated():
    p = physics.PhysicsParams(velocity_tau_s=0.2, max_accel_mps2=100.0, max_speed_mps=10.0)
    _, _, _, trace = _run(p, np.array([[0.5, 0.0]]), 1.0)
    for t_s in (0.1, 0.2, 0.4, 0.8):
        v = trace[round(t_s / DT) - 1][1][0, 0]
        expected = 0.5 * (1 - math.exp(-t_s / 0.2))
        assert v == pytest.approx(expected, rel=0.02), t_s


def test_acceleration_limit_gives_a_ramp():
    p = physics.PhysicsParams(velocity_tau_s=0.2, max_accel_mps2=2.0, max_speed_mps=10.0)
    _, _, _, trace = _run(p, np.array([[0.0, 3.0]]), 1.0)
    accs = np.array([np.linalg.norm(a[0]) for _, _, a in trace])
    assert np.all(accs <= 2.0 + 1e-12)
    # saturated at first: v = a_max * t while (v_cmd - v)/tau > a_max
    v_at_half = trace[round(0.5 / DT) - 1][1][0, 1]
    assert v_at_half == pytest.approx(1.0, rel=1e-6)
    # the limit is on the norm, not per axis
    _, _, _, trace = _run(p, np.array([[3.0, 3.0]]), 0.2)
    assert np.linalg.norm(trace[0][2][0]) == pytest.approx(2.0)


def test_commanded_speed_is_clipped_and_inactive_vehicles_stay():
    p = physics.PhysicsParams(velocity_tau_s=0.1, max_accel_mps2=50.0, max_speed_mps=2.0)
    _, vel, _, _ = _run(p, np.array([[30.0, 40.0], [30.0, 40.0]]), 2.0, n=2,
                        active=np.array([True, False]))
    assert np.linalg.norm(vel[0]) == pytest.approx(2.0, rel=1e-6)
    assert np.allclose(vel[0] / np.linalg.norm(vel[0]), [0.6, 0.8])
    assert np.all(vel[1] == 0.0)


def test_disturbance_is_seeded_and_deterministic():
    p = physics.PhysicsParams(disturbance_std_mps2=0.5)
    a = _run(p, np.zeros((3, 2)), 1.0, n=3, rng=np.random.default_rng(5))
    b = _run(p, np.zeros((3, 2)), 1.0, n=3, rng=np.random.default_rng(5))
    c = _run(p, np.zeros((3, 2)), 1.0, n=3, rng=np.random.default_rng(6))
    assert np.array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    assert np.max(np.abs(a[0])) > 1e-4
    # without disturbance the generator is still consumed, so streams stay aligned
    p0 = physics.PhysicsParams()
    rng = np.random.default_rng(1)
    assert physics.disturbance(rng, 2, p0) is None
    assert rng.bit_generator.state != np.random.default_rng(1).bit_generator.state


def test_hold_brakes_then_holds_the_stop_point():
    p = physics.PhysicsParams(velocity_tau_s=0.2, max_accel_mps2=2.0, max_speed_mps=3.0)
    pos = np.zeros((1, 2))
    vel = np.array([[1.0, 0.0]])
    hold_pos = np.full((1, 2), np.nan)
    mask = np.array([True])
    t_stop = None
    for k in range(round(3.0 / DT)):
        cmd, hold_pos = physics.hold_command(pos, vel, mask, hold_pos, p)
        pos, vel, _ = physics.step(pos, vel, cmd, DT, p)
        if t_stop is None and not np.isnan(hold_pos[0, 0]):
            t_stop = (k + 1) * DT
    assert t_stop is not None and t_stop < 1.0  # 1 m/s braked at 2 m/s^2 in about 0.5 s
    assert np.linalg.norm(pos - hold_pos) < 0.02
    assert np.linalg.norm(vel) < 0.02
    # leaving hold clears the point
    _, hp = physics.hold_command(pos, vel, np.array([False]), hold_pos, p)
    assert np.isnan(hp[0, 0])


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="velocity_tau_s"):
        physics.PhysicsParams(velocity_tau_s=0.0)
    with pytest.raises(ValueError, match="dt_s"):
        physics.step(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), float("nan"),
                     physics.PhysicsParams())


# ---------------------------------------------------------------- referee


def test_rectangle_distance_with_rotation():
    flat = geometry.RectArrays.of([Obstacle(0, [0.0, 0.0], [2.0, 1.0])])
    pts = np.array([[2.0, 0.0], [0.0, 0.0], [0.0, 1.5], [2.0, 1.5]])
    d = geometry.distance_to_rects(pts, flat, 0.0)[:, 0]
    assert d == pytest.approx([1.0, -0.5, 1.0, math.hypot(1.0, 1.0)])
    # rotated by 90 degrees the long side points along y
    turned = geometry.RectArrays.of([Obstacle(0, [0.0, 0.0], [2.0, 1.0], rotation_rad=math.pi / 2)])
    d = geometry.distance_to_rects(np.array([[0.0, 1.5]]), turned, 0.0)
    assert d[0, 0] == pytest.approx(0.5)


def test_referee_records_contacts_once_with_ids_and_time():
    moving = Obstacle(obstacle_id=3, center_m=[5.0, 0.0], size_m=[1.0, 1.0], velocity_mps=[-1.0, 0.0])
    ref = Referee(3, 0.3, (moving,))
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [10.0, 10.0]])
    acc = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 2.0]])
    for k in range(1, 51):  # 5 s at 0.1 s: the obstacle reaches x = 0 at t = 5
        ref.update(0.1 * k, pos, acc, 0.1)
    rep = ref.report()
    vehicle = [c for c in rep.collisions if c.kind == "vehicle"]
    obstacle = [c for c in rep.collisions if c.kind == "obstacle"]
    assert [(c.ids, c.t_s) for c in vehicle] == [((0, 1), pytest.approx(0.1))]
    assert obstacle and obstacle[0].ids == (1, 3)
    # vehicle 1 at x = 0.5 is touched when the obstacle's near edge 4.5 - t is within 0.3 m
    assert obstacle[0].t_s == pytest.approx(3.7, abs=0.11)
    assert rep.min_separation_m == pytest.approx(0.5)
    assert rep.min_obstacle_clearance_m < 0
    assert rep.control_effort == pytest.approx((5.0, 0.0, 20.0))
    assert rep.to_dict()["collisions"][0]["kind"] == "vehicle"


# ---------------------------------------------------------------- autopilot model


def test_px4_custom_mode_encoding():
    assert px4_custom_mode(6) == 6 << 16
    assert px4_custom_mode(4, 3) == (4 << 16) | (3 << 24)
    assert px4_decode_custom_mode(px4_custom_mode(4, 6)) == (4, 6)


def test_px4_offboard_needs_a_stream_and_falls_back_to_loiter():
    ap = AutopilotModel("px4", offboard_timeout_s=0.5)
    assert ap.mode == "POSCTL" and not ap.armed
    assert ap.set_mode_px4(6, 0, 0.0).result == RESULT_DENIED
    assert ap.arm(True, 0.0).result == RESULT_ACCEPTED
    ap.setpoint((1.0, 0.0), 0.1)
    assert ap.set_mode_px4(6, 0, 0.2).result == RESULT_ACCEPTED
    assert ap.intent(0.3).vel_sp_mps == (1.0, 0.0) and not ap.intent(0.3).hold
    assert ap.update(0.55) == []
    notes = ap.update(0.7)
    assert ap.mode == "AUTO.LOITER" and notes and "Offboard" in notes[0]
    assert ap.intent(0.7).hold and ap.intent(0.7).active
    assert ap.set_mode_px4(9, 9, 1.0).result == RESULT_UNSUPPORTED
    assert ap.set_mode_ardupilot(4, 1.0).result == RESULT_UNSUPPORTED


def test_px4_takeoff_and_land_cycle():
    ap = AutopilotModel("px4")
    assert ap.takeoff(0.0).result == RESULT_DENIED
    ap.arm(True, 0.0)
    assert ap.takeoff(0.0).result == RESULT_ACCEPTED and ap.mode == "AUTO.TAKEOFF"
    ap.update(2.0)
    assert ap.mode == "AUTO.LOITER"
    ap.land(3.0)
    ap.update(6.0)
    assert not ap.armed and ap.landed_state == 1


def test_ardupilot_guided_velocity_lasts_3s():
    ap = AutopilotModel("ardupilot")
    assert ap.mode == "STABILIZE"
    assert not ap.setpoint((1.0, 0.0), 0.0)  # ignored outside GUIDED
    ap.arm(True, 0.0)
    assert ap.set_mode_ardupilot(4, 0.0).result == RESULT_ACCEPTED
    assert ap.external_control and ap.custom_mode == 4
    assert ap.intent(0.5).hold  # in GUIDED without a command: hold
    assert ap.setpoint((1.0, 0.0), 1.0)
    assert ap.intent(1.0 + ARDUPILOT_VELOCITY_TIMEOUT_S - 0.01).vel_sp_mps == (1.0, 0.0)
    assert ap.intent(1.0 + ARDUPILOT_VELOCITY_TIMEOUT_S + 0.01).hold
    assert ap.mode == "GUIDED"
    assert ap.set_mode_ardupilot(99, 5.0).result == RESULT_UNSUPPORTED
