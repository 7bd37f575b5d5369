"""Safety that does not wait for messages: the separation margin grows with the age of what a
vehicle knows of another, older plans are time-shifted, and a plan that comes too close to a
lost vehicle's stopping path is not flown (a live vehicle's older plan is left to the rows)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from onboard import wire
from onboard.core import CONFLICT_ROWS, AgentCore, UpdateTimings, coast_then_brake_m
from onboard.planner.admm import AdmmAgent
from onboard.scenario import load_scenario

pytestmark = pytest.mark.unit

SC = load_scenario("empty", count=2)


def _agent() -> AdmmAgent:
    return AdmmAgent(0, SC.planner, SC.vehicles)


def test_the_margin_grows_with_age_at_the_speed_limit_and_is_capped() -> None:
    a = _agent()
    vmax, cap = SC.vehicles.max_speed_mps, SC.planner.stale_margin_max_m
    assert a.stale_margin_m(0.0) == 0.0 and a.stale_margin_m(-1.0) == 0.0
    assert a.stale_margin_m(0.1) == pytest.approx(0.1 * vmax)
    assert a.stale_margin_m(100.0) == cap


def _separation_rhs(ages: dict[int, float] | None) -> np.ndarray:
    a = _agent()
    a.set_goal(np.array([10.0, 0.0]))
    other = np.column_stack([np.linspace(1.0, 3.0, a.H), np.zeros(a.H)])
    a.begin_step(0, 0.0, np.zeros(2), np.zeros(2), (), {1: other}, ages)
    _normals, rhs, active = a._sep
    assert active[0] and not active[1:].any()
    return rhs[0].copy()


def test_an_older_plan_is_kept_further_away() -> None:
    fresh = _separation_rhs(None)
    np.testing.assert_array_equal(fresh, _separation_rhs({1: 0.0}))
    # the row's right-hand side is n . q + clearance: the margin adds to the clearance
    np.testing.assert_allclose(_separation_rhs({1: 0.4}) - fresh, _agent().stale_margin_m(0.4))


def test_an_older_x_is_time_shifted_to_now() -> None:
    a = _agent()
    a.set_goal(np.array([10.0, 0.0]))
    ts = SC.planner.ts_s
    a.begin_step(3, 3 * ts, np.zeros(2), np.zeros(2), (), {})
    a.set_neighbours({1: np.array([0.0, 1.0])})
    plan = np.column_stack([np.arange(a.H, dtype=float), np.ones(a.H)])
    a.receive_x({1: wire.AdmmX(1, 1 * ts, 1, 1, plan)})  # two steps old
    np.testing.assert_array_equal(a._peers[1].x_j[: a.H - 2], plan[2:])
    assert a._age_s[1] == pytest.approx(2 * ts)
    a.receive_x({1: wire.AdmmX(1, 3 * ts, 3, 0, plan)})  # of this step: as it is
    np.testing.assert_array_equal(a._peers[1].x_j, plan)
    assert a._age_s[1] == 0.0


T1 = SC.planner.ts_s  # the update of the tests below is at step 1


def _one_iteration_core() -> tuple[AgentCore, np.ndarray, np.ndarray]:
    """Vehicle 0 of two, one ADMM iteration per update, at its prediction of step 1: the core,
    the start positions and the x it sent."""
    planner = dataclasses.replace(SC.planner, admm_iterations=1, init_iterations=0)
    sc = dataclasses.replace(SC, planner=planner)
    start = sc.start_positions()
    core = AgentCore(0, sc)
    core.begin_update(1, T1, start[0], np.zeros(2), None)
    state1 = wire.AgentState(1, T1, start[1], np.zeros(2), "flying", step=1)
    core.states_arrived({1: state1}, {1}, None)
    return core, start, core.predict().messages[0].positions_m


def test_a_live_vehicles_older_plan_is_left_to_the_separation_rows() -> None:
    core, _, mine = _one_iteration_core()
    # vehicle 1's x of this update is lost; its x of the step before, standing in, holds it
    # where this vehicle plans to be in half a second. Vehicle 1 plans against this vehicle's
    # x: braking here would fly what vehicle 1 does not expect, so the plan is flown.
    theirs = np.repeat(mine[3][None, :], len(mine), axis=0)
    core.x_arrived({1: wire.AdmmX(1, 0.0, 0, 0, theirs, proposed_neighbours=(0,))})
    core.duals_arrived({})
    core.classify()
    assert core.conflict_brakes == 0 and core.plan is not None and not core.plan.fallback


def test_a_plan_into_a_lost_vehicles_stopping_path_is_not_flown() -> None:
    planner = dataclasses.replace(SC.planner, admm_iterations=1, init_iterations=0)
    sc = dataclasses.replace(SC, planner=planner)
    start = sc.start_positions()
    core = AgentCore(0, sc)
    # update 1: vehicle 1, 1.5 m north of vehicle 0, flies south at 2 m/s
    pos1, vel1 = start[0] + np.array([0.0, 1.5]), np.array([0.0, -2.0])
    core.begin_update(1, T1, start[0], np.zeros(2), None)
    core.states_arrived({1: wire.AgentState(1, T1, pos1, vel1, "flying", step=1)}, {1}, None)
    core.predict()
    core.x_arrived({})
    core.duals_arrived({})
    core.classify()
    core.finish(UpdateTimings(), {})
    assert core.conflict_brakes == 0
    # update 2: its process is gone; its autopilot flies it on for lost_vehicle_coast_s
    # across where vehicle 0 is
    t2 = 2 * T1
    core.begin_update(2, t2, start[0], np.zeros(2), None)
    core.states_arrived({}, set(), None)
    assert 1 in core.lost_agents
    mine = core.predict().messages[0].positions_m
    core.x_arrived({})
    core.duals_arrived({})
    core.classify()
    times = t2 - T1 + SC.planner.ts_s * np.arange(1, CONFLICT_ROWS + 1)
    lost = coast_then_brake_m(pos1, vel1, times, coast_s=SC.planner.lost_vehicle_coast_s,
                              decel_mps2=SC.vehicles.max_accel_mps2)
    assert np.min(np.hypot(*(mine[1:CONFLICT_ROWS + 1] - lost).T)) < 2 * SC.vehicles.radius_m
    assert core.conflict_brakes == 1 and core.plan is not None and core.plan.fallback
    assert core.health & wire.HEALTH_SOLVER_FALLBACK
    # the braking plan slows down from where the vehicle is
    np.testing.assert_array_equal(core.plan.positions_m[0], start[0])
    assert np.all(np.isfinite(core.plan.positions_m))


def test_plans_of_this_update_are_left_to_the_separation_rows() -> None:
    core, _, mine = _one_iteration_core()
    theirs = np.repeat(mine[3][None, :], len(mine), axis=0)
    core.x_arrived({1: wire.AdmmX(1, T1, 1, 0, theirs, proposed_neighbours=(0,))})
    core.duals_arrived({})
    core.classify()
    assert core.conflict_brakes == 0


def test_a_plan_clear_of_the_others_is_flown() -> None:
    core, start, _ = _one_iteration_core()
    far = np.repeat((start[1] + np.array([0.0, 5.0]))[None, :], SC.planner.horizon + 1, axis=0)
    core.x_arrived({1: wire.AdmmX(1, 0.0, 0, 0, far, proposed_neighbours=(0,))})  # older
    core.duals_arrived({})
    core.classify()
    assert core.conflict_brakes == 0 and core.plan is not None and not core.plan.fallback


def test_a_vehicle_whose_process_died_is_avoided_along_its_stopping_path() -> None:
    times = np.array([-1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 5.0])
    path = coast_then_brake_m(np.array([1.0, 2.0]), np.array([2.0, 0.0]), times, coast_s=1.0,
                              decel_mps2=2.0)
    # on at 2 m/s for 1 s, then 1 s of braking at 2 m/s^2 (1 m), then held
    np.testing.assert_allclose(path[:, 0], [1.0, 1.0, 2.0, 3.0, 3.75, 4.0, 4.0])
    np.testing.assert_allclose(path[:, 1], 2.0)
    still = coast_then_brake_m(np.zeros(2), np.zeros(2), times, coast_s=1.0, decel_mps2=2.0)
    np.testing.assert_array_equal(still, np.zeros((len(times), 2)))


def test_a_vehicle_near_now_gets_a_separation_row_before_far_future_meetings() -> None:
    """More vehicles nearby than rows: the rows go to the ones close soon, not to plans that
    meet this one's only at the end of the horizon (re-planned by then)."""
    a = _agent()
    a.set_goal(np.array([10.0, 0.0]))
    H, S = a.H, a._sep[2].shape[0]
    t = np.arange(H, dtype=float)
    others: dict[int, np.ndarray] = {}
    for j in range(1, S + 1):  # far now, crossing this vehicle's position at the horizon's end
        y = 6.0 * (1.0 - t / (H - 1)) + 0.1 * j
        others[j] = np.column_stack([np.zeros(H), y])
    near = S + 1  # 0.8 m away now and moving away: closest now, 0.8 m
    others[near] = np.column_stack([np.zeros(H), -0.8 - 0.05 * t])
    a.begin_step(0, 0.0, np.zeros(2), np.zeros(2), (), others)
    dist = np.stack([np.hypot(*(a.x - others[j]).T) for j in sorted(others)])
    assert dist[-1].min() > dist[:-1].min(axis=1).max()  # by closest approach it would rank last
    _normals, rhs, active = a._sep
    assert active.all()
    # the near vehicle's row: n . q + clearance with q its plan (its normal points away from it)
    rows_for_near = [s for s in range(S) if np.allclose(
        rhs[s], (_normals[s] * others[near][1:]).sum(axis=1) + a.vehicle_clearance_m)]
    assert rows_for_near, "the vehicle 0.8 m away got no separation row"
    prio = a.slot_priority_m(dist)
    assert int(np.argmin(prio)) == len(others) - 1
