"""Prediction backends: qp against ipopt in a closed loop, avoidance, failure handling."""

import dataclasses
import math

import numpy as np
import pytest

from onboard.planner import geometry
from onboard.planner.admm import AdmmAgent
from onboard.planner.prediction import IpoptPredictor, PredictionProblem, QpLayouts, QpPredictor
from onboard.planner.types import SolveStatus
from onboard.scenario import PlannerConfig, VehiclesConfig
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

OBSTACLES = (
    Obstacle(0, [7.0, 0.3], [2.0, 2.0]),
    Obstacle(1, [14.0, -1.8], [3.0, 1.2], rotation_rad=0.4),
    Obstacle(2, [11.0, 4.0], [1.0, 1.0], velocity_mps=[0.0, -0.6]),
)


def _agent(backend="qp", **planner_kw):
    cfg = dataclasses.replace(PlannerConfig(), escape_tilt_deg=0.0, hyperplane_updates=2,
                              **planner_kw)
    return AdmmAgent(0, cfg, VehiclesConfig(), backend=backend)


def _clearance(plan, t0, ts):
    worst = math.inf
    for k in range(1, plan.shape[0]):
        for ob in OBSTACLES:
            worst = min(worst, float(geometry.distance_to_rect(ob, t0 + k * ts, plan[k:k + 1])[0]))
    return worst


def test_qp_and_ipopt_agree_in_a_closed_loop():
    agent = _agent()
    ip = IpoptPredictor(horizon=agent.N, ts_s=agent.ts, max_speed_mps=agent.veh.max_speed_mps,
                        max_accel_mps2=agent.veh.max_accel_mps2, eta=agent.cfg.eta,
                        slack_weight=agent.cfg.slack_weight,
                        obstacle_slack_weight=agent.cfg.obstacle_slack_weight,
                        obstacle_slots=agent.predictor.O,
                        separation_slots=agent.predictor.S)
    agent.set_goal([22.0, 0.5])
    pos, vel = np.array([0.0, 0.8]), np.zeros(2)
    rel, n = [], 0
    need = agent.obstacle_clearance_m
    for k in range(70):
        t = k * agent.ts
        agent.begin_step(k, t, pos, vel, OBSTACLES, {})
        prob = agent._problem()
        r_ip = ip.solve(prob, agent.x.copy(), agent._warm_u.copy())
        agent.predict()
        agent.coordinate()
        r_qp = agent.plan
        assert r_qp.ok and r_ip.ok and not r_qp.fallback
        if r_qp.slack_max < 1e-6 and r_ip.slack_max < 1e-6:
            n += 1
            # relative difference; costs below 1 (the plan tracks its reference almost
            # exactly) are compared absolutely, a relative figure of ~0 / ~0 means nothing
            rel.append((r_qp.cost - r_ip.cost) / max(abs(r_ip.cost), 1.0))
            assert _clearance(r_qp.positions_m, t, agent.ts) >= need - 1e-6
            assert _clearance(r_ip.positions_m, t, agent.ts) >= need - 1e-5
        pos, vel = r_qp.positions_m[1], r_qp.velocities_mps[1]
    rel = np.array(rel)
    assert n >= 60
    assert np.mean(np.abs(rel) <= 0.01) >= 0.95, np.sort(rel)[-5:]
    assert np.linalg.norm(pos - [22.0, 0.5]) < 6.0  # it made progress past the obstacles


def test_solver_failure_never_raises_nor_returns_nan():
    agent = _agent()
    agent.set_goal([10.0, 0.0])
    agent.begin_step(0, 0.0, [0.0, 0.0], [1.0, 0.0], OBSTACLES, {})
    agent.predict()
    agent.coordinate()
    good = agent.plan

    def boom(*a, **k):
        raise RuntimeError("solver crashed")

    agent.predictor.solve = boom
    agent.begin_step(1, agent.ts, good.positions_m[1], good.velocities_mps[1], OBSTACLES, {})
    msg = agent.predict()
    plan = agent.plan
    assert plan.status == SolveStatus.ERROR and plan.fallback and not plan.ok
    assert np.all(np.isfinite(msg.positions_m))
    np.testing.assert_allclose(plan.positions_m[:-1], good.positions_m[1:], atol=1e-9)
    # no previous plan at all: brake and hold
    fresh = _agent()
    fresh.predictor.solve = boom
    fresh.begin_step(0, 0.0, [0.0, 0.0], [2.0, 0.0], OBSTACLES, {})
    fresh.predict()
    hold = fresh.plan
    assert hold.fallback and np.all(np.isfinite(hold.positions_m))
    assert np.linalg.norm(hold.velocities_mps[-1]) < 1e-9


def test_slack_keeps_an_infeasible_start_solvable():
    agent = _agent()
    agent.set_goal([10.0, 0.0])
    # starting inside the clearance band of obstacle 0, heading into it
    agent.begin_step(0, 0.0, [5.8, 0.3], [2.0, 0.0], OBSTACLES, {})
    agent.predict()
    plan = agent.plan
    assert plan.ok and plan.slack_max > 0.0
    assert np.all(np.isfinite(plan.positions_m))


def test_predictors_own_their_layouts_or_share_one():
    cfg = dataclasses.replace(PlannerConfig(), escape_tilt_deg=0.0)
    own_a = AdmmAgent(0, cfg, VehiclesConfig())
    own_b = AdmmAgent(1, cfg, VehiclesConfig())
    assert own_a.predictor.layouts is not own_b.predictor.layouts
    shared = QpLayouts()
    a = AdmmAgent(0, cfg, VehiclesConfig(), qp_layouts=shared)
    b = AdmmAgent(1, cfg, VehiclesConfig(), qp_layouts=shared)
    assert a.predictor.layouts is shared and b.predictor.layouts is shared
    key = dict(N=a.N, ts=a.ts, n_obs=a.predictor.O, n_sep=a.predictor.S,
               amax=a.predictor.amax, vmax=a.predictor.vmax, solver=a.predictor.solver_name)
    assert shared.get(**key) is shared.get(**key)
    # one plan whichever layouts the predictor uses
    plans = []
    for agent in (own_a, a, b):
        agent.set_goal([22.0, 0.5])
        agent.begin_step(0, 0.0, [0.0, 0.8], [0.5, 0.0], OBSTACLES, {})
        plans.append(agent.predict().positions_m)
    np.testing.assert_array_equal(plans[0], plans[1])
    np.testing.assert_array_equal(plans[1], plans[2])


@pytest.mark.parametrize("backend", ["qp", "ipopt"])
def test_separation_rows_give_way_to_an_obstacle(backend):
    """A vehicle squeezed between a wall and another vehicle's plan (the two rows cannot both
    hold) keeps the wall's clearance and relaxes the separation row; with equal weights the
    violation would be shared, and the vehicle would fly into the wall's margin."""
    cfg, veh = PlannerConfig(), VehiclesConfig()
    wall = Obstacle(0, [2.0, 0.0], [1.0, 4.0])  # left face at x = 1.5
    clearance = veh.radius_m + cfg.safety_margin_m
    x_max = 1.5 - clearance  # the wall's row: p_x <= x_max
    x_sep = x_max + 0.25  # the other vehicle's row: p_x >= x_sep, 0.25 m of conflict

    def solve(obstacle_weight):
        cls = QpPredictor if backend == "qp" else IpoptPredictor
        pred = cls(horizon=cfg.horizon, ts_s=cfg.ts_s, max_speed_mps=veh.max_speed_mps,
                   max_accel_mps2=veh.max_accel_mps2, eta=cfg.eta, slack_weight=cfg.slack_weight,
                   obstacle_slack_weight=obstacle_weight, obstacle_slots=1, separation_slots=1)
        N = pred.N
        p0 = np.array([x_max, 0.0])
        W = np.ones(N)
        normals = np.zeros((1, N, 2))
        normals[0, :, 0] = 1.0
        prob = PredictionProblem(
            p0=p0, v0=np.zeros(2), W=W, m=W[:, None] * p0[None, :], const=0.0, t0_s=0.0,
            obstacles=(wall,), clearance_m=clearance, sep_normals=normals,
            sep_rhs=np.full((1, N), x_sep), sep_active=np.array([True]),
            destination_m=np.array([x_max, 10.0]))
        res = pred.solve(prob, np.tile(p0, (N + 1, 1)))
        assert res.ok, res.status
        return float(np.max(res.positions_m[1:, 0]))

    stiff = solve(cfg.obstacle_slack_weight)
    # with costs w (s^2 + s), a conflict of c metres goes wholly into the separation row while
    # w_obstacle > w_separation (2 c + 1): ten times covers conflicts of up to 4.5 m
    assert cfg.obstacle_slack_weight >= 10.0 * cfg.slack_weight
    assert stiff <= x_max + 0.005  # the wall's clearance holds (within 5 mm)
    shared = solve(cfg.slack_weight)
    assert shared > x_max + 0.1  # the same weights split the conflict: into the wall's margin



def _separation_problem(pred, *, normals, rhs, margins, p0, v0=(0.0, 0.0), goal=None):
    """A problem with only separation rows n_j . p_k >= rhs_j (the same for every step k)."""
    N = pred.N
    n = np.repeat(np.asarray(normals, dtype=float)[:, None, :], N, axis=1)  # (S, N, 2)
    p0 = np.asarray(p0, dtype=float)
    goal = p0 if goal is None else np.asarray(goal, dtype=float)
    W = np.ones(N)
    return PredictionProblem(
        p0=p0, v0=np.asarray(v0, dtype=float), W=W, m=W[:, None] * goal[None, :], const=0.0,
        t0_s=0.0, obstacles=(), clearance_m=0.0, sep_normals=n,
        sep_rhs=np.repeat(np.asarray(rhs, dtype=float)[:, None], N, axis=1),
        sep_active=np.ones(len(rhs), dtype=bool), destination_m=goal + np.array([0.0, 10.0]),
        sep_margin_m=None if margins is None else np.asarray(margins, dtype=float))


def _predictor(backend, cfg, veh):
    cls = QpPredictor if backend == "qp" else IpoptPredictor
    return cls(horizon=cfg.horizon, ts_s=cfg.ts_s, max_speed_mps=veh.max_speed_mps,
               max_accel_mps2=veh.max_accel_mps2, eta=cfg.eta, slack_weight=cfg.slack_weight,
               obstacle_slack_weight=cfg.obstacle_slack_weight,
               stale_slack_weight=cfg.stale_slack_weight, obstacle_slots=1, separation_slots=2)


@pytest.mark.parametrize("backend", ["qp", "ipopt"])
def test_a_stale_neighbours_margin_gives_way_before_a_fresh_neighbours_clearance(backend):
    """Squeezed between a neighbour known from a fresh plan (on the left) and one known from an
    old plan (on the right, the age margin on top of the clearance), the full clearances cannot
    both hold. The stale row's age margin is given up first, so the fresh neighbour keeps its
    full clearance; with one weight for the whole row the conflict is split evenly, into the
    fresh neighbour's safety margin and below contact."""
    cfg, veh = PlannerConfig(), VehiclesConfig()
    full = 2.0 * veh.radius_m + cfg.safety_margin_m
    contact = 2.0 * veh.radius_m
    margin = cfg.stale_margin_max_m
    left_m, right_m = -0.65, 0.9  # 1.55 m apart: 0.45 m short of 2 full + margin
    assert 0.0 < 2.0 * full + margin - (right_m - left_m) <= margin
    pred = _predictor(backend, cfg, veh)
    # rows: p_x >= left + full (fresh), -p_x >= -(right - full - margin) (stale)
    prob = _separation_problem(pred, normals=[[1.0, 0.0], [-1.0, 0.0]],
                               rhs=[left_m + full, -(right_m - full - margin)],
                               margins=[0.0, margin], p0=[left_m + full, 0.0])
    res = pred.solve(prob, np.tile(prob.p0, (pred.N + 1, 1)))
    assert res.ok, res.status
    x = res.positions_m[1:, 0]
    assert np.all(x - left_m >= full - 0.01)  # the fresh neighbour's full clearance holds
    assert np.all(right_m - x >= contact)  # and the stale one is not touched either
    # the same rows without the age margin known as such: the conflict splits evenly
    flat = pred.solve(dataclasses.replace(prob, sep_margin_m=None),
                      np.tile(prob.p0, (pred.N + 1, 1)))
    assert flat.ok, flat.status
    assert float(np.min(flat.positions_m[1:, 0] - left_m)) < contact - 0.05


@pytest.mark.parametrize("backend", ["qp", "ipopt"])
def test_one_neighbours_relaxation_is_not_another_ones(backend):
    """Each separation row has its own slack. A vehicle flying at speed towards a neighbour
    ahead cannot stop in time, so that row must be relaxed for a few steps; the row of a
    neighbour to the side, towards which the goal pulls, must not be relaxed with it (with one
    slack per step shared by the rows it would be, for free)."""
    cfg, veh = PlannerConfig(), VehiclesConfig()
    pred = _predictor(backend, cfg, veh)
    # ahead: p_x <= 0.2 (the vehicle at x = 0 at 90 % of the speed limit); side: p_y >= 0
    prob = _separation_problem(pred, normals=[[-1.0, 0.0], [0.0, 1.0]], rhs=[-0.2, 0.0],
                               margins=None, p0=[0.0, 0.0], v0=(0.9 * veh.max_speed_mps, 0.0),
                               goal=[0.0, -3.0])
    res = pred.solve(prob, np.tile(prob.p0, (pred.N + 1, 1)))
    assert res.ok, res.status
    p = res.positions_m[1:]
    assert float(np.max(p[:, 0])) > 0.2 + 0.05  # the row ahead had to give way
    assert float(np.min(p[:, 1])) >= -0.005  # the side row did not
