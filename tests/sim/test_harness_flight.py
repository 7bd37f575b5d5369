"""Closed-loop flights of the planner core in-process (no network): scenarios reach their
goals in formation, without collisions; the tower splits and merges without flapping."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from onboard.planner.harness import Harness
from onboard.scenario import load_scenario

pytestmark = pytest.mark.sim


def _check_safe(sc, res):
    r = sc.vehicles.radius_m
    assert res.min_vehicle_distance_m >= 2.0 * r, res.min_vehicle_distance_m
    assert res.min_obstacle_clearance_m >= r, res.min_obstacle_clearance_m
    assert res.fallbacks == 0
    assert np.all(np.isfinite(res.positions_m))
    # the flown inputs and velocities respect the vehicle's bounds
    assert np.max(np.linalg.norm(res.inputs_mps2, axis=2)) <= sc.vehicles.max_accel_mps2 + 1e-6
    assert np.max(np.linalg.norm(res.velocities_mps, axis=2)) <= sc.vehicles.max_speed_mps + 1e-6


def _arrived_in_formation(sc, h, res):
    assert res.arrived, (res.steps, np.linalg.norm(h.pos - h.dest, axis=1).max())
    err = np.linalg.norm(res.positions_m[-1] - h.dest, axis=1)
    assert np.all(err <= sc.goal.arrival_tolerance_m), err
    # the assigned slots are the mission's formation at the goal (matched by distance, so
    # possibly permuted after a split and merge)
    slots = sc.goal_positions()
    cost = np.linalg.norm(h.dest[:, None, :] - slots[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    assert np.max(cost[rows, cols]) < 1e-9


@pytest.mark.parametrize("count", [None, 4])
def test_corridor_squeezes_through_the_gap(count):
    sc = load_scenario("corridor", count=count)
    h = Harness(sc)
    res = h.run(250)
    _check_safe(sc, res)
    _arrived_in_formation(sc, h, res)
    assert res.splits == 0 and res.merges == 0
    # inside the walls (x in [10.5, 13.5]) every vehicle is in the 3 m gap: the formation shrank
    P = res.positions_m.reshape(-1, 2)
    inside = (P[:, 0] > 10.5) & (P[:, 0] < 13.5)
    assert inside.any()
    assert np.all(np.abs(P[inside, 1]) <= 1.5 - sc.vehicles.radius_m)


def test_tower_splits_in_two_and_merges_once_past():
    sc = load_scenario("tower")
    h = Harness(sc)
    res = h.run(300)
    _check_safe(sc, res)
    _arrived_in_formation(sc, h, res)
    kinds = [e.kind for e in res.events]
    assert kinds == ["split", "merge"], [(e.step, e.kind, e.groups) for e in res.events]
    split, merge = res.events
    assert len(split.groups) == 2 and min(len(g) for g in split.groups) >= 2
    tower = sc.obstacles_at_start()[0]
    x_split = res.positions_m[split.step + 1][:, 0].max()
    assert x_split < tower.center_m[0] - 0.5 * tower.size_m[0]  # decided before the tower
    x_merge = res.positions_m[merge.step + 1][:, 0].max()
    assert x_merge > tower.center_m[0] + 0.5 * tower.size_m[0]  # merged once past it


def test_paper_twelve_vehicles():
    sc = load_scenario("paper")
    h = Harness(sc)
    res = h.run(400)
    _check_safe(sc, res)
    _arrived_in_formation(sc, h, res)
    kinds = [e.kind for e in res.events]
    assert kinds == ["split", "merge"], [(e.step, e.kind, e.groups) for e in res.events]
    # the formation shrinks through the 4 m corridor gap (walls at x in [14, 18])
    P = res.positions_m.reshape(-1, 2)
    inside = (P[:, 0] > 14.0) & (P[:, 0] < 18.0)
    assert inside.any()
    assert np.all(np.abs(P[inside, 1]) <= 2.0 - sc.vehicles.radius_m)
