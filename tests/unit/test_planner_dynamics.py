"""Double integrator: numpy step, its CasADi twin, rollout and the condensed maps agree."""

import casadi as ca
import numpy as np
import pytest

from onboard.planner.dynamics import brake_inputs, condensed_matrices, rollout, step, step_casadi

pytestmark = pytest.mark.unit


def test_numpy_and_casadi_steps_agree():
    rng = np.random.default_rng(3)
    p = ca.MX.sym("p", 2)
    v = ca.MX.sym("v", 2)
    a = ca.MX.sym("a", 2)
    f = ca.Function("f", [p, v, a], list(step_casadi(p, v, a, ts_s=0.2)))
    for _ in range(20):
        p0, v0, a0 = rng.normal(size=(3, 2))
        pn, vn = step(p0, v0, a0, ts_s=0.2)
        pc, vc = f(p0, v0, a0)
        np.testing.assert_allclose(np.asarray(pc).ravel(), pn, atol=1e-14)
        np.testing.assert_allclose(np.asarray(vc).ravel(), vn, atol=1e-14)


def test_constant_acceleration_is_exact():
    pos, vel = rollout([1.0, -2.0], [0.5, 0.0], np.tile([0.3, -0.1], (10, 1)), ts_s=0.1)
    t = 1.0
    np.testing.assert_allclose(pos[-1], [1.0 + 0.5 * t + 0.5 * 0.3 * t * t, -2.0 - 0.05 * t * t])
    np.testing.assert_allclose(vel[-1], [0.5 + 0.3 * t, -0.1 * t])


def test_condensed_maps_match_rollout():
    rng = np.random.default_rng(4)
    u = rng.normal(size=(12, 2))
    p0, v0 = np.array([0.3, 0.1]), np.array([-1.0, 2.0])
    pos, vel = rollout(p0, v0, u, ts_s=0.25)
    bp, bv = condensed_matrices(12, 0.25)
    k = 0.25 * np.arange(1, 13)[:, None]
    np.testing.assert_allclose(pos[1:], p0 + k * v0 + np.column_stack([bp @ u[:, 0], bp @ u[:, 1]]))
    np.testing.assert_allclose(vel[1:], v0 + np.column_stack([bv @ u[:, 0], bv @ u[:, 1]]))


def test_brake_inputs_stop_within_bounds():
    u = brake_inputs([3.0, -4.0], 20, ts_s=0.2, max_accel_mps2=2.0)
    _, vel = rollout([0, 0], [3.0, -4.0], u, ts_s=0.2)
    assert np.all(np.linalg.norm(u, axis=1) <= 2.0 + 1e-12)
    assert np.linalg.norm(vel[-1]) < 1e-12
