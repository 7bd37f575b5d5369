"""The prediction's fast paths give what the general code gives: the solver reading its inputs
in place (a CasADi FunctionBuffer) against a plain call of the same Function, and the planes of
points outside every rectangle against the general rule with its masks."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from onboard.planner import geometry
from onboard.planner.admm import AdmmAgent
from onboard.scenario import PlannerConfig, VehiclesConfig
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

OBSTACLES = (
    Obstacle(0, [7.0, 0.3], [2.0, 2.0]),
    Obstacle(1, [14.0, -1.8], [3.0, 1.2], rotation_rad=0.4),
    Obstacle(2, [11.0, 4.0], [1.0, 1.0], velocity_mps=[0.0, -0.6]),
)


def test_the_solver_reads_its_inputs_in_place_as_a_plain_call_would():
    agent = AdmmAgent(0, PlannerConfig(), VehiclesConfig())
    agent.set_goal([22.0, 0.5])
    pos, vel = np.array([0.0, 0.8]), np.zeros(2)
    calls = 0
    for k in range(25):
        agent.begin_step(k, k * agent.ts, pos, vel, OBSTACLES, {})
        agent.predict()
        agent.coordinate()
        plan = agent.plan
        assert plan.ok and not plan.fallback
        for ws in agent.predictor._spaces.values():
            if not np.isfinite(ws.x).all():
                continue  # a layout not used yet
            ref = ws.layout.solver(h=ca.DM(ws.layout.h_sp, ws.h), g=ws.g,
                                   a=ca.DM(ws.layout.a_sp, ws.a), lba=ws.lba, uba=ws.uba,
                                   lbx=ws.lbx, ubx=ws.ubx)
            assert np.array_equal(np.asarray(ref["x"]).reshape(-1), ws.x)
            calls += 1
        pos, vel = plan.positions_m[1], plan.velocities_mps[1]
    assert calls >= 25
    # the buffer's statistics add up over its calls: each call reports its own share
    ws = next(w for w in agent.predictor._spaces.values() if np.isfinite(w.x).all())
    before = float(ws._fb.stats()["t_wall_solver"])
    times = [ws.evaluate()["t_wall_solver"] for _ in range(3)]
    assert all(t > 0.0 for t in times)
    assert sum(times) == pytest.approx(float(ws._fb.stats()["t_wall_solver"]) - before, rel=1e-9)
    assert max(times) < float(ws._fb.stats()["t_wall_solver"]) - before


def test_planes_of_points_outside_match_the_general_rule():
    rng = np.random.default_rng(3)
    rects = geometry.RectArrays.of(OBSTACLES)
    checked = 0
    for _ in range(200):
        K = 20
        pts = rng.uniform(-2.0, 20.0, (K, 2))
        times = rng.uniform(0.0, 4.0, K)
        centres = rects.centers_over(times)
        cs, sn = rects.cos[:, None], rects.sin[:, None]
        lx, ly = geometry.to_local(pts[None, :, :] - centres, cs, sn)
        fast = geometry._planes_outside(lx, ly, rects.half_m)
        local = np.stack([lx, ly], axis=-1).reshape(-1, 2)
        normal, q = geometry._planes_local(local, np.repeat(rects.half_m, K, axis=0))
        if fast is None:  # a point inside a rectangle: only the general rule applies
            inside = geometry.distance_to_rects(pts[:, None, :].reshape(-1, 2), rects, None)
            assert inside.shape[0] == K
            continue
        nx, ny, qx, qy = fast
        assert np.array_equal(nx.reshape(-1), normal[:, 0])
        assert np.array_equal(ny.reshape(-1), normal[:, 1])
        assert np.array_equal(qx.reshape(-1), q[:, 0])
        assert np.array_equal(qy.reshape(-1), q[:, 1])
        checked += 1
    assert checked > 100


def test_the_escape_tilt_keeps_the_rectangle_beyond_the_plane():
    """The tilted planes (fast path) still have every corner of the rectangle on their far
    side, and the tilt happens for points heading into a face."""
    rng = np.random.default_rng(5)
    ob = Obstacle(0, [5.0, 0.0], [2.0, 6.0])
    tilted = 0
    for _ in range(100):
        pts = np.column_stack([rng.uniform(0.0, 3.9, 20), rng.uniform(-2.9, 2.9, 20)])
        head = np.column_stack([np.ones(20), rng.normal(0.0, 0.3, 20)])
        n, b = geometry.hyperplanes_many([ob], np.zeros(20), pts, heading=head, tilt_rad=0.35)
        plain, _ = geometry.hyperplanes_many([ob], np.zeros(20), pts)
        tilted += int(np.count_nonzero(np.abs(n[0] - plain[0]).max(axis=1) > 1e-9))
        c = ob.center_m + 0.5 * ob.size_m * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
        assert (c @ n[0].T >= b[0][None, :] - 1e-9).all()
    assert tilted > 0
