"""The onboard loop's and the launcher's pure pieces: setpoints, metrics, events, arguments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import wire
from onboard.agent import WaitBudget, follow_plan
from onboard.core import initial_mission, mission_from_assignment, shift_plan
from onboard.errors import ConfigError
from onboard.planner.metrics import fitness_term_deg
from onboard.scenario import load_scenario
from sim_bridge.launcher import Observer, formation_scale, parse_kill, partition_events

pytestmark = pytest.mark.unit

TS = 0.2


def _straight_plan(v=(1.0, 0.0), h=21):
    t = np.arange(h)[:, None] * TS
    vel = np.repeat(np.array([v], dtype=float), h, axis=0)
    return t * np.array(v), vel


def test_follow_plan_on_the_plan_gives_the_planned_velocity():
    pos, vel = _straight_plan()
    sp = follow_plan(0.3, 0.0, TS, pos, vel, np.array([0.3, 0.0]), gain=1.0, max_speed_mps=2.0)
    np.testing.assert_allclose(sp, [1.0, 0.0], atol=1e-12)


def test_follow_plan_corrects_position_error_and_leads_velocity():
    pos = np.column_stack([np.arange(21) * 0.1 * np.arange(21) * TS, np.zeros(21)])
    vel = np.column_stack([np.arange(21) * 0.2, np.zeros(21)])  # accelerating plan
    behind = follow_plan(1.0, 0.0, TS, pos, vel, pos[5] - [0.5, 0.0], gain=1.0, max_speed_mps=10)
    on = follow_plan(1.0, 0.0, TS, pos, vel, pos[5], gain=1.0, max_speed_mps=10)
    assert behind[0] == pytest.approx(on[0] + 0.5)
    lead = follow_plan(1.0, 0.0, TS, pos, vel, pos[5], gain=1.0, max_speed_mps=10, lead_s=0.2)
    assert lead[0] == pytest.approx(vel[6, 0])  # the velocity one sample (0.2 s) ahead


def test_follow_plan_is_bounded_and_finite():
    pos, vel = _straight_plan(v=(5.0, 5.0))
    sp = follow_plan(0.0, 0.0, TS, pos, vel, np.array([-50.0, 0.0]), gain=2.0, max_speed_mps=2.0)
    assert np.hypot(*sp) == pytest.approx(2.0)
    bad = pos.copy()
    bad[1] = np.nan
    sp = follow_plan(0.1, 0.0, TS, bad, vel, np.zeros(2), gain=1.0, max_speed_mps=2.0)
    np.testing.assert_array_equal(sp, [0.0, 0.0])


def test_follow_plan_past_the_horizon_holds_the_end():
    pos, vel = _straight_plan()
    sp = follow_plan(100.0, 0.0, TS, pos, vel, pos[-1], gain=1.0, max_speed_mps=2.0)
    np.testing.assert_allclose(sp, [0.0, 0.0], atol=1e-12)


def test_shift_plan_moves_forward_and_repeats_the_end():
    plan = np.arange(10, dtype=float).reshape(5, 2)
    np.testing.assert_array_equal(shift_plan(plan, 2), [[4, 5], [6, 7], [8, 9], [8, 9], [8, 9]])
    assert shift_plan(plan, 0) is plan


def test_fitness_term_is_the_angle_to_the_desired_direction():
    me = np.zeros(2)
    # neighbour j should be 1 m north of me (dx_ij = p_i - p_j = (-1, 0)); it is 1 m east
    deg = fitness_term_deg(me, {1: np.array([0.0, 1.0])}, {1: np.array([-1.0, 0.0])})
    assert deg == pytest.approx(90.0)
    assert fitness_term_deg(me, {1: np.array([2.0, 0.0])}, {1: np.array([-1.0, 0.0])}) == \
        pytest.approx(0.0, abs=1e-9)  # the size may change, the direction not
    assert fitness_term_deg(me, {1: np.array([-1.0, 0.0])}, {1: np.array([-1.0, 0.0])}) == \
        pytest.approx(180.0)


def test_initial_mission_is_the_scenario_formation_at_the_goal():
    s = load_scenario("tower")
    m = initial_mission(s, 2)
    assert m.epoch == 0 and m.members == tuple(range(6))
    np.testing.assert_allclose(m.destination_m, s.goal_positions()[2])
    for j, off in m.offsets_m.items():
        np.testing.assert_allclose(off, s.goal_positions()[2] - s.goal_positions()[j])


def test_mission_from_assignment_keeps_every_field():
    a = wire.Assignment(sender=wire.GROUND_ID, t_s=3.0, receiver=1, epoch=4, group_id=0,
                        members=(2, 0, 1), destination_m=np.array([1.0, 2.0]),
                        group_center_m=np.array([0.0, 2.0]),
                        offsets_m={0: np.array([1.0, 0.0]), 2: np.array([0.0, 1.0])},
                        apply_step=12)
    m = mission_from_assignment(a)
    assert m.epoch == 4 and m.members == (0, 1, 2)
    np.testing.assert_allclose(m.offsets_m[2], [0.0, 1.0])


def test_partition_events_name_splits_and_merges():
    parts = [(0, 0.0, ((0, 1, 2, 3),)), (10, 2.0, ((0, 1), (2, 3))), (20, 4.0, ((0, 1, 2, 3),))]
    ev = partition_events(parts)
    assert [e["kind"] for e in ev] == ["split", "merge"]
    assert ev[0]["t"] == 2.0 and ev[0]["groups"] == [[0, 1], [2, 3]]


def test_observer_records_only_consistent_partitions():
    obs = Observer(4)

    def rep(i, step, members):
        return wire.GroupReport(sender=i, t_s=step * TS, step=step, hclass=(), visible=(),
                                members=members, group_id=min(members), epoch=0)

    for i in range(4):  # step 1: vehicle 3 already thinks it is alone, the others not yet
        obs.on_group(rep(i, 1, (3,) if i == 3 else (0, 1, 2, 3)))
    obs.close_step(1, {0, 1, 2, 3})
    for i in range(4):
        obs.on_group(rep(i, 2, (3,) if i == 3 else (0, 1, 2)))
    obs.close_step(2, {0, 1, 2, 3})
    assert [p[2] for p in obs.partitions] == [((0, 1, 2), (3,))]


def test_arrival_time_is_when_the_last_vehicle_reports_arrival():
    obs = Observer(2)

    def tel(i, t, arrived):
        return wire.Telemetry(sender=i, t_s=t, step=round(t / TS), mode="flying", pos_m=np.zeros(2),
                              vel_mps=np.zeros(2), plan_m=np.zeros((3, 2)), neighbours=(),
                              group_id=0, epoch=0, prediction_ms=0, coordination_ms=0,
                              waiting_ms=0, update_ms=0, primal_residual=0, dual_residual=0,
                              fitness_deg=0, solver_status="converged", slack=0, arrived=arrived)

    for t, a0, a1 in [(0.2, False, False), (0.4, True, False), (0.6, False, True),
                      (0.8, True, True), (1.0, True, True)]:
        obs.on_telemetry(tel(0, t, a0))
        obs.on_telemetry(tel(1, t, a1))
    assert obs.arrival_time({0, 1}) == pytest.approx(0.8)
    assert obs.arrival_time({0}) == pytest.approx(0.4)
    # stopped after the arrival, vehicle 1 reports holding: at the arrival time both arrived
    obs.on_telemetry(tel(1, 1.2, False))
    assert obs.arrived() == {0}
    assert obs.arrived(until_s=0.8) == {0, 1}
    assert obs.arrived(until_s=0.6) == {1}
    assert obs.arrived(until_s=0.1) == set()


def test_formation_scale_of_a_shrunk_circle():
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    circle = np.column_stack([np.cos(ang), np.sin(ang)])
    assert formation_scale(3.0 * circle + 5.0, 3.0) == pytest.approx(1.0)
    assert formation_scale(1.5 * circle, 3.0) == pytest.approx(0.5)


def test_parse_kill():
    k = parse_kill("3@12.5")
    assert (k.agent_id, k.t_s) == (3, 12.5)
    for bad in ("3", "x@1", "3@-1", "3@nan"):
        with pytest.raises(ConfigError, match="--kill"):
            parse_kill(bad)
    assert math.isfinite(parse_kill("0@0").t_s)


class _Clock:
    """A wall clock the test advances by hand [s]."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


@pytest.mark.parametrize("lockstep", [False, True])
def test_update_waits_share_one_budget_in_real_time(lockstep):
    sc = load_scenario("empty", count=2)
    clock = _Clock()
    budget = WaitBudget.for_planner(sc.planner, lockstep=lockstep, clock=clock)
    share = sc.planner.update_budget_fraction * sc.planner.ts_s
    budget.start()
    first = budget.wait_s()
    clock.now_s += 0.5 * share
    half = budget.wait_s()
    clock.now_s += share  # the budget is spent
    spent = budget.wait_s()
    if lockstep:  # simulated time waits for the vehicles: only the timeout against a dead peer
        assert first == half == spent == sc.planner.lockstep_exchange_timeout_s
    else:
        assert first == pytest.approx(min(share, sc.planner.exchange_timeout_s))
        assert half == pytest.approx(min(0.5 * share, sc.planner.exchange_timeout_s))
        assert spent == 0.0
    budget.start()  # the next update starts with the whole budget again
    assert budget.wait_s() == first

