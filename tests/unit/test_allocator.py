"""The ground station's allocator: slot matching, split sub-formations, merge formation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from groundstation.allocator import (
    allocate,
    match_slots,
    min_slot_spacing_m,
    nominal_spacing_m,
    point_rect_distance_m,
    subformation_radius_m,
)
from onboard.scenario import load_scenario, scenario_from_dict
from onboard.world import Obstacle

pytestmark = pytest.mark.unit


def _brute_force(p: np.ndarray, s: np.ndarray, metric: str) -> float:
    best = np.inf
    for perm in itertools.permutations(range(len(p))):
        d = p - s[list(perm)]
        sq = (d**2).sum(axis=1)
        best = min(best, float(sq.sum() if metric == "squared" else np.sqrt(sq).sum()))
    return best


@pytest.mark.parametrize("metric", ["squared", "euclidean"])
def test_slot_matching_is_optimal_against_brute_force(metric: str) -> None:
    rng = np.random.default_rng(1234)
    for trial in range(60):
        n = 2 + trial % 6  # 2..7 vehicles
        p = rng.uniform(-10, 10, size=(n, 2))
        s = rng.uniform(-10, 10, size=(n, 2)) + rng.uniform(-30, 30, size=2)
        a = match_slots(p, s, metric)
        assert sorted(a.tolist()) == list(range(n))  # a permutation
        d = p - s[a]
        sq = (d**2).sum(axis=1)
        cost = float(sq.sum() if metric == "squared" else np.sqrt(sq).sum())
        assert cost == pytest.approx(_brute_force(p, s, metric), rel=1e-12, abs=1e-9)


def test_match_slots_rejects_mismatched_sizes_and_metric() -> None:
    with pytest.raises(ValueError, match="3 positions but 2 slots"):
        match_slots(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="metric"):
        match_slots(np.zeros((2, 2)), np.ones((2, 2)), "manhattan")


def _split_by_side(scenario, positions: dict[int, np.ndarray], obstacle_y: float = 0.0):
    left = [i for i, p in positions.items() if p[1] > obstacle_y]
    right = [i for i, p in positions.items() if p[1] <= obstacle_y]
    return [left, right]


def _check_clear(scenario, plans, margin_m: float) -> None:
    """Sub-formations do not overlap each other or obstacles and stay in the world."""
    obstacles = scenario.obstacles_at_start()
    clearance = scenario.vehicles.radius_m + margin_m
    min_sp = min_slot_spacing_m(scenario, margin_m)
    by_group: dict[int, list] = {}
    for plan in plans.values():
        by_group.setdefault(plan.group_id, []).append(plan)
    bl = np.array(scenario.world.bottom_left)
    tr = np.array(scenario.world.top_right)
    for gid, ps in by_group.items():
        slots = np.array([p.destination_m for p in ps])
        assert np.all(slots >= bl) and np.all(slots <= tr), f"group {gid} outside world"
        for o in obstacles:
            for s in slots:
                assert point_rect_distance_m(s, o) >= clearance - 1e-9, (gid, o.name, s)
        for a, b in itertools.combinations(range(len(slots)), 2):
            assert np.hypot(*(slots[a] - slots[b])) >= min_sp - 1e-9
    groups = list(by_group.values())
    for ga, gb in itertools.combinations(groups, 2):
        ca, ra = ga[0].group_center_m, ga[0].radius_m
        cb, rb = gb[0].group_center_m, gb[0].radius_m
        assert np.hypot(*(ca - cb)) >= ra + rb + min_sp - 1e-9
        for pa in ga:
            for pb in gb:
                assert np.hypot(*(pa.destination_m - pb.destination_m)) >= min_sp - 1e-9


@pytest.mark.parametrize("name", ["tower", "paper"])
def test_split_subformations_are_clear_and_sized_to_their_count(name: str) -> None:
    sc = load_scenario(name)
    tower = next(o for o in sc.obstacles_at_start() if o.blocks_radio)
    # the formation just in front of the tower
    pos = {i: p for i, p in enumerate(sc.start_positions() + tower.center_m - [6.0, 0.0])}
    groups = _split_by_side(sc, pos)
    margin = sc.planner.safety_margin_m + sc.vehicles.radius_m
    plans = allocate(groups, pos, sc, blocking_obstacles=[tower])
    assert sorted(plans) == list(range(sc.vehicles.count))
    _check_clear(sc, plans, margin)
    full_r = sc.vehicles.formation.radius_m
    for g in groups:
        radii = {plans[i].radius_m for i in g}
        assert len(radii) == 1
        r = radii.pop()
        assert 0 < r < full_r  # the smaller circles
        slots = np.array([plans[i].destination_m for i in g])
        c = plans[g[0]].group_center_m
        assert np.allclose(np.hypot(*(slots - c).T), r)
        # spacing of neighbouring slots equals the full formation's (or the safety minimum)
        expect = max(nominal_spacing_m(sc), min_slot_spacing_m(sc, margin))
        dist = [np.hypot(*(slots[a] - slots[b])) for a, b in itertools.combinations(range(len(g)), 2)]
        assert min(dist) == pytest.approx(expect)
        assert plans[g[0]].group_id == min(g)
        assert all(plans[i].members == tuple(sorted(g)) for i in g)


def test_split_groups_keep_the_side_of_the_obstacle_they_pass() -> None:
    sc = load_scenario("tower")
    tower = next(o for o in sc.obstacles_at_start() if o.blocks_radio)
    rng = np.random.default_rng(7)
    for _ in range(10):
        pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([10.0 + rng.uniform(-2, 2), 0.0]))}
        pos = {i: p + rng.normal(0, 0.2, 2) for i, p in pos.items()}
        left, right = _split_by_side(sc, pos)
        plans = allocate([left, right], pos, sc, blocking_obstacles=[tower])
        left_c = plans[left[0]].group_center_m
        right_c = plans[right[0]].group_center_m
        assert left_c[1] > tower.center_m[1] > right_c[1]


def test_offsets_follow_from_slots() -> None:
    sc = load_scenario("tower")
    pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([9.0, 0.0]))}
    plans = allocate(_split_by_side(sc, pos), pos, sc)
    for i, plan in plans.items():
        assert set(plan.offsets_m) == set(plan.members) - {i}
        for j, off in plan.offsets_m.items():
            assert np.allclose(off, plan.destination_m - plans[j].destination_m)


def test_merge_restores_the_full_formation_at_the_goal() -> None:
    sc = load_scenario("paper")
    rng = np.random.default_rng(3)
    # after passing the tower, somewhat scattered
    pos = {i: p + rng.normal(0, 0.5, 2) for i, p in enumerate(sc.start_positions() + np.array([50.0, 0.0]))}
    plans = allocate([list(range(sc.vehicles.count))], pos, sc)
    dest = np.array([plans[i].destination_m for i in range(sc.vehicles.count)])
    goal = sc.goal_positions()
    # the same set of slots as the scenario's full formation ...
    a = match_slots(dest, goal)
    assert np.allclose(dest, goal[a], atol=1e-12)
    # ... matched so that the formation is not rotated or mirrored: the nominal order is optimal
    assert np.array_equal(a, np.arange(sc.vehicles.count))
    assert all(p.group_id == 0 and p.members == tuple(range(12)) for p in plans.values())
    assert all(np.allclose(p.group_center_m, sc.goal.center) for p in plans.values())


def test_destination_is_moved_off_an_obstacle_near_the_goal() -> None:
    sc = scenario_from_dict(
        {
            "name": "blocked_goal",
            "world": {"bottom_left": [-10.0, -20.0], "top_right": [60.0, 20.0]},
            "obstacles": [
                {"name": "tower", "center": [20.0, 0.0], "size": [3.0, 3.0], "blocks_radio": True},
                {"name": "shed", "center": [40.0, 3.0], "size": [2.0, 2.0]},
            ],
            "vehicles": {"count": 6, "formation": {"radius_m": 2.5}},
            "goal": {"center": [40.0, 0.0]},
        }
    )
    tower = sc.obstacles_at_start()[0]
    pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([14.0, 0.0]))}
    margin = sc.planner.safety_margin_m + sc.vehicles.radius_m
    plans = allocate(_split_by_side(sc, pos), pos, sc, blocking_obstacles=[tower])
    _check_clear(sc, plans, margin)


def test_single_vehicle_groups_and_radius_rules() -> None:
    assert subformation_radius_m(1, 2.0, 1.0) == 0.0
    assert subformation_radius_m(2, 2.0, 1.0) == pytest.approx(1.0)
    assert subformation_radius_m(2, 0.2, 1.0) == pytest.approx(0.5)  # never below the minimum
    sc = load_scenario("tower")
    pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([9.0, 0.0]))}
    plans = allocate([[0], [1, 2, 3, 4, 5]], pos, sc)
    assert plans[0].radius_m == 0.0 and plans[0].offsets_m == {}
    assert np.allclose(plans[0].destination_m, plans[0].group_center_m)
    _check_clear(sc, plans, sc.planner.safety_margin_m + sc.vehicles.radius_m)


def test_allocation_is_deterministic() -> None:
    sc = load_scenario("paper")
    pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([40.0, 0.0]))}
    groups = _split_by_side(sc, pos)
    a = allocate(groups, pos, sc, blocking_obstacles=sc.obstacles_at_start()[3:])
    b = allocate(list(reversed(groups)), dict(reversed(list(pos.items()))), sc,
                 blocking_obstacles=sc.obstacles_at_start()[3:])
    for i in a:
        assert np.array_equal(a[i].destination_m, b[i].destination_m)
        assert a[i].members == b[i].members


def test_bad_partitions_are_refused_with_clear_messages() -> None:
    sc = load_scenario("tower")
    pos = {i: p for i, p in enumerate(sc.start_positions())}
    with pytest.raises(ValueError, match="vehicle 1 is in more than one group"):
        allocate([[0, 1], [1, 2]], pos, sc)
    with pytest.raises(ValueError, match="no position for vehicle 9"):
        allocate([[0, 9]], pos, sc)
    with pytest.raises(ValueError, match="empty group"):
        allocate([[0], []], pos, sc)
    bad = dict(pos)
    bad[2] = np.array([np.nan, 0.0])
    with pytest.raises(ValueError, match="position of vehicle 2"):
        allocate([[0, 1, 2]], bad, sc)


def test_point_rect_distance_handles_rotation() -> None:
    o = Obstacle(0, np.array([0.0, 0.0]), np.array([2.0, 2.0]), rotation_rad=np.pi / 4)
    assert point_rect_distance_m(np.array([0.5, 0.0]), o) == 0.0
    assert point_rect_distance_m(np.array([3.0, 0.0]), o) == pytest.approx(3.0 - np.sqrt(2.0))
