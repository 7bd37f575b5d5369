"""The ADMM agent: convergence to the centralised optimum, warm start, neighbour changes."""

import dataclasses

import numpy as np
import pytest

from onboard.planner.admm import AdmmAgent, separation_normals
from onboard.planner.central import formation_violation, joint_cost, solve_central
from onboard.planner.metrics import neighbour_set
from onboard.scenario import load_scenario
from onboard.wire import AdmmDual, AdmmX
from onboard.world import Obstacle

pytestmark = pytest.mark.unit


def _team(n, obstacles, *, rho=20.0, warm_start=True, shift=(8.0, 0.0)):
    sc = load_scenario("empty", count=n)
    cfg = dataclasses.replace(sc.planner, rho=rho, warm_start=warm_start)
    pos = sc.start_positions() + np.asarray(shift)
    dest = sc.goal_positions()
    heard = {i: set(range(n)) - {i} for i in range(n)}
    nb = neighbour_set({i: pos[i] for i in range(n)}, heard, dict.fromkeys(range(n), 0))
    agents = [AdmmAgent(i, cfg, sc.vehicles) for i in range(n)]
    for i, a in enumerate(agents):
        a.freeze_linearisation = True
        a.set_goal(dest[i])
        a.set_neighbours({j: dest[i] - dest[j] for j in nb[i]})
    return agents, pos, obstacles


def _begin(agents, k, t, pos, vel, obstacles):
    for i, a in enumerate(agents):
        a.begin_step(k, t, pos[i], vel[i], obstacles, {})


def _iterate(agents, count, tol=None):
    for it in range(count):
        xs = {a.agent_id: a.predict() for a in agents}
        for a in agents:
            a.receive_x({j: xs[j] for j in a.neighbours})
        duals = {a.agent_id: a.coordinate() for a in agents}
        for a in agents:
            a.receive_dual({j: duals[j][a.agent_id] for j in a.neighbours})
        if tol is not None and max(a.residuals[0] for a in agents) < tol:
            return it + 1
    return count


@pytest.mark.parametrize(("n", "iters"), [(4, 200), (12, 500)])
def test_admm_converges_to_the_centralised_cost(n, iters):
    obstacles = (Obstacle(0, [14.0, 1.0], [2.0, 2.0]),)
    agents, pos, obs = _team(n, obstacles)
    vel = np.tile([1.0, 0.0], (n, 1))
    _begin(agents, 0, 0.0, pos, vel, obs)
    _iterate(agents, iters)
    central = solve_central(agents)
    assert central.success
    plans = {a.agent_id: a.plan.positions_m for a in agents}
    admm_cost = joint_cost(agents, {a.agent_id: a.plan.inputs_mps2 for a in agents})
    gap = abs(admm_cost - central.cost) / central.cost
    assert gap <= 0.02, (admm_cost, central.cost)
    assert max(a.residuals[0] for a in agents) < 5e-3  # primal residual [m] (RMS) to ~0
    assert formation_violation(agents, plans) < 0.05
    assert formation_violation(agents, central.positions_m) < 1e-6


def _iterations_to_optimum(agents, target, limit=400):
    """ADMM iterations until the plans are within 5 cm of the centralised optimum."""
    for it in range(limit):
        _iterate(agents, 1)
        err = max(float(np.max(np.abs(a.plan.positions_m - target[a.agent_id])))
                  for a in agents)
        if err < 0.05:
            return it + 1
    return limit


def test_warm_start_cuts_the_iterations():
    counts = {}
    for warm in (True, False):
        agents, pos, obs = _team(4, (), warm_start=warm)
        vel = np.tile([1.0, 0.0], (4, 1))
        _begin(agents, 0, 0.0, pos, vel, obs)
        _iterate(agents, 300)
        # the next control step, from where the plans say the vehicles are
        pos1 = np.array([a.plan.positions_m[1] for a in agents])
        vel1 = np.array([a.plan.velocities_mps[1] for a in agents])
        _begin(agents, 1, agents[0].ts, pos1, vel1, obs)
        target = solve_central(agents).positions_m
        counts[warm] = _iterations_to_optimum(agents, target)
    assert counts[True] < counts[False], counts


def test_neighbour_changes_and_message_handling():
    sc = load_scenario("empty", count=3)
    a = AdmmAgent(0, sc.planner, sc.vehicles)
    a.set_goal([20.0, 0.0])
    plan1 = np.c_[np.linspace(0, 4, a.H), np.full(a.H, 2.0)]
    a.begin_step(0, 0.0, [0.0, 0.0], [0.0, 0.0], (), {1: plan1, 2: np.array([0.0, -2.0])})
    a.set_neighbours({1: np.array([0.0, -2.0])})
    assert a.neighbours == (1,)
    peer = a._peers[1]
    np.testing.assert_allclose(peer.x_j, plan1)  # a new neighbour starts from its latest plan
    assert not np.any(peer.lam_ij) and not np.any(peer.lam_ji)
    x = a.predict()
    assert isinstance(x, AdmmX) and x.positions_m.shape == (a.H, 2) and x.sender == 0
    bad = AdmmX(sender=1, t_s=0.0, step=0, iteration=0, positions_m=np.full((3, 2), np.nan))
    a.receive_x({1: bad})  # malformed: ignored, the last x_j is kept
    np.testing.assert_allclose(a._peers[1].x_j, plan1)
    duals = a.coordinate()
    assert set(duals) == {1} and isinstance(duals[1], AdmmDual) and duals[1].receiver == 1
    a.receive_dual({})  # a neighbour that missed the exchange keeps its last values
    a.set_neighbours({1: np.array([0.0, -2.0]), 2: np.array([0.0, 2.0])})
    assert a.neighbours == (1, 2)
    assert a._peers[1] is peer  # the unchanged neighbour keeps its state
    a.set_neighbours({2: np.array([0.0, 2.0])})
    assert a.neighbours == (2,) and 1 not in a._peers
    # others as an AdmmX of the previous step is time-shifted onto the new step
    prev = AdmmX(sender=1, t_s=0.0, step=0, iteration=1, positions_m=plan1)
    a.begin_step(1, a.ts, x.positions_m[1], [0.0, 0.0], (), {1: prev})
    np.testing.assert_allclose(a._others[1][0], plan1[1])
    p, d = a.residuals
    assert np.isfinite(p) and np.isfinite(d)


def test_an_older_x_or_dual_standing_in_is_time_shifted_onto_the_step():
    """The bus gives a late neighbour's x or duals of an earlier round in place of this one's:
    one step old, it is shifted by one period (x and z extrapolated, lambda held) and the x's
    age is kept for the separation margin; one of this step is taken as it is."""
    sc = load_scenario("empty", count=2)
    a = AdmmAgent(0, sc.planner, sc.vehicles)
    a.set_goal([20.0, 0.0])
    plan = np.c_[np.linspace(0, 4, a.H), np.full(a.H, 2.0)]
    a.begin_step(3, 3 * a.ts, [0.0, 0.0], [0.0, 0.0], (), {1: plan})
    a.set_neighbours({1: np.array([0.0, -2.0])})
    a.predict()

    def shifted(arr: np.ndarray, extrapolate: bool) -> np.ndarray:
        tail = 2 * arr[-1] - arr[-2] if extrapolate else arr[-1]
        return np.vstack([arr[1:], tail])

    a.receive_x({1: AdmmX(1, 2 * a.ts, step=2, iteration=1, positions_m=plan)})
    np.testing.assert_allclose(a._peers[1].x_j, shifted(plan, True))
    assert a._age_s[1] == pytest.approx(a.ts)
    assert a.stale_margin_m(a.ts) > 0.0
    a.receive_x({1: AdmmX(1, 3 * a.ts, step=3, iteration=0, positions_m=plan)})
    np.testing.assert_allclose(a._peers[1].x_j, plan)
    assert a._age_s[1] == pytest.approx(0.0)
    z = np.c_[np.arange(a.H, dtype=float), np.ones(a.H)]
    lam = np.c_[np.ones(a.H), np.arange(a.H, dtype=float)]
    a.receive_dual({1: AdmmDual(1, 0, 2 * a.ts, 2, 1, z_m=z, lam=lam)})
    np.testing.assert_allclose(a._peers[1].z_ji, shifted(z, True))
    want_lam = shifted(lam, False)
    want_lam[0] = 0.0
    np.testing.assert_allclose(a._peers[1].lam_ji, want_lam)
    a.receive_dual({1: AdmmDual(1, 0, 3 * a.ts, 3, 0, z_m=z, lam=lam)})
    np.testing.assert_allclose(a._peers[1].z_ji, z)


def test_rejects_non_finite_state():
    sc = load_scenario("empty", count=2)
    a = AdmmAgent(0, sc.planner, sc.vehicles)
    with pytest.raises(ValueError, match="finite"):
        a.begin_step(0, 0.0, [np.nan, 0.0], [0.0, 0.0], (), {})
    with pytest.raises(ValueError, match="backend"):
        AdmmAgent(0, sc.planner, sc.vehicles, backend="nope")


def _normals_of(mine, other, clearance=0.75):
    diff = np.asarray(mine, dtype=float) - np.asarray(other, dtype=float)
    return separation_normals(diff, np.hypot(diff[:, 0], diff[:, 1]), clearance,
                              np.array([1.0, 0.0]))


def test_separation_normals_do_not_flip_where_the_plans_pass_through_each_other():
    """Two plans that cross (head on, 1 m/step closing, through each other at step 2) keep the
    sides of step 0 at every step: the rows push each vehicle back, not on through the other."""
    k = np.arange(6)[:, None]
    mine = np.hstack([0.5 * k, 0.1 * k])  # east, drifting north
    other = np.hstack([2.0 - 0.5 * k, np.zeros_like(k, dtype=float)])  # west
    n = _normals_of(mine, other)
    assert n.shape == (5, 2)
    assert np.all(n[:, 0] < -0.9), n  # I stay west of the other throughout
    # the naive normals (the direction between the plan points) flip from step 3 on
    diff = mine - other
    naive = diff[1:] / np.hypot(diff[1:, 0], diff[1:, 1])[:, None]
    assert np.all(naive[2:, 0] > 0.0)


def test_separation_normals_follow_a_plan_that_goes_round_the_other():
    """Passing by at the clearance or more, the normal turns with the plans (20 degrees a step)."""
    ang = np.radians(20.0) * np.arange(8)
    mine = np.column_stack([np.cos(ang), np.sin(ang)])
    other = np.zeros((8, 2))
    n = _normals_of(mine, other)
    np.testing.assert_allclose(n, mine[1:], atol=1e-12)


def test_separation_normals_pick_up_the_plans_again_after_a_close_pass_on_the_same_side():
    """Nearer than the clearance but turning gently, the plans' own directions are kept; a step
    where the points coincide keeps the step before's normal instead of a fixed fallback."""
    mine = np.array([[0.0, 1.0], [0.0, 0.6], [0.1, 0.5], [0.0, 0.0], [0.0, 0.9]])
    other = np.zeros((5, 2))
    n = _normals_of(mine, other)
    np.testing.assert_allclose(n[0], [0.0, 1.0])
    np.testing.assert_allclose(n[1], np.array([0.1, 0.5]) / np.hypot(0.1, 0.5))
    np.testing.assert_allclose(n[2], n[1])  # coincident points: held
    np.testing.assert_allclose(n[3], [0.0, 1.0])


def test_an_agent_plans_back_to_its_side_of_a_plan_that_crossed_it():
    """A neighbour's plan that runs through this vehicle's own warm plan: the separation rows
    keep the vehicle on the side where it is now at every step (cold start, hold plan)."""
    sc = load_scenario("empty", count=2)
    agent = AdmmAgent(0, sc.planner, sc.vehicles)
    agent.set_goal([10.0, 0.0])
    H = agent.N + 1
    t = np.arange(H)[:, None] * agent.ts
    other = np.hstack([3.0 - 1.5 * t, np.zeros_like(t)])  # straight through where I hover
    agent.begin_step(0, 0.0, [0.0, 0.0], [0.0, 0.0], (), {1: other})
    plan = agent.predict()
    pos = np.asarray(plan.positions_m)
    # the other comes from the east: at every step I am west of it, or have stepped aside
    gap = np.hypot(*(pos - other).T)
    assert np.all(gap[1:] >= agent.vehicle_clearance_m - 0.2), gap
