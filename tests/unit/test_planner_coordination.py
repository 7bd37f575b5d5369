"""Closed-form coordination equals a general solver's answer and meets the constraint exactly."""

import casadi as ca
import numpy as np
import pytest

from onboard.planner.coordination import Coordinator, coordinate

pytestmark = pytest.mark.unit


def _reference(a_i, a_js, offsets, rho, gamma):
    """Solve the per-k QP with IPOPT at tight tolerance (a general NLP/QP solver)."""
    ids = sorted(offsets)
    H = a_i.shape[0]
    out_i = np.zeros((H, 2))
    out_j = {j: np.zeros((H, 2)) for j in ids}
    for k in range(H):
        w = ca.SX.sym("w", 2 * (len(ids) + 1))
        f = rho / 2 * ca.sumsqr(w[0:2] - a_i[k])
        g = []
        for b, j in enumerate(ids, start=1):
            zij = w[2 * b:2 * b + 2]
            d = offsets[j]
            f += gamma * ca.sumsqr(w[0:2] - zij - d) + rho / 2 * ca.sumsqr(zij - a_js[j][k])
            v = w[0:2] - zij
            g.append(v[0] * d[1] - v[1] * d[0])
        solver = ca.nlpsol("s", "ipopt", {"x": w, "f": f, "g": ca.vertcat(*g)},
                           {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                            "ipopt.tol": 1e-14})
        sol = np.asarray(solver(lbg=0, ubg=0)["x"]).ravel()
        out_i[k] = sol[0:2]
        for b, j in enumerate(ids, start=1):
            out_j[j][k] = sol[2 * b:2 * b + 2]
    return out_i, out_j


@pytest.mark.parametrize("seed", range(6))
def test_closed_form_matches_general_solver(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 6))
    H = 6
    rho, gamma = float(rng.uniform(0.3, 5)), float(rng.uniform(0.1, 3))
    offsets = {int(j): rng.normal(size=2) * 2 for j in rng.choice(50, size=n, replace=False)}
    a_i = rng.normal(size=(H, 2)) * 3
    a_js = {j: rng.normal(size=(H, 2)) * 3 for j in offsets}
    z_i, z_j = Coordinator(offsets, rho, gamma).solve(a_i, a_js)
    r_i, r_j = _reference(a_i, a_js, offsets, rho, gamma)
    np.testing.assert_allclose(z_i, r_i, atol=1e-8)
    for j, d in offsets.items():
        np.testing.assert_allclose(z_j[j], r_j[j], atol=1e-8)
        v = z_i - z_j[j]
        assert np.max(np.abs(v[:, 0] * d[1] - v[:, 1] * d[0])) < 1e-12 * (1 + np.abs(v).max())


def test_function_form_and_no_neighbours():
    rng = np.random.default_rng(9)
    x = rng.normal(size=(5, 2))
    lam = rng.normal(size=(5, 2))
    z, zj = coordinate(x, lam, {}, {}, {}, rho=2.0, gamma_z=1.0)
    np.testing.assert_allclose(z, x + lam / 2.0)  # nothing to coordinate with: z = x + lam/rho
    assert zj == {}
