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


def _fly_safely(name: str, max_steps: int, count: int | None = None):
    """The scenario flown by the harness: safe, and arrived in formation."""
    sc = load_scenario(name, count=count)
    h = Harness(sc)
    res = h.run(max_steps)
    _check_safe(sc, res)
    _arrived_in_formation(sc, h, res)
    return sc, res


def _squeezed(sc, res, x_m: tuple[float, float], half_gap_m: float) -> None:
    """Inside the walls (x in ``x_m``) every vehicle is in the gap: the formation shrank."""
    P = res.positions_m.reshape(-1, 2)
    inside = (P[:, 0] > x_m[0]) & (P[:, 0] < x_m[1])
    assert inside.any()
    assert np.all(np.abs(P[inside, 1]) <= half_gap_m - sc.vehicles.radius_m)


@pytest.mark.parametrize("count", [None, 4])
def test_corridor_squeezes_through_the_gap(count):
    sc, res = _fly_safely("corridor", 250, count)
    assert res.splits == 0 and res.merges == 0
    _squeezed(sc, res, (10.5, 13.5), 1.5)  # the 3 m gap


def test_tower_splits_in_two_and_merges_once_past():
    sc, res = _fly_safely("tower", 300)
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
    sc, res = _fly_safely("paper", 400)
    kinds = [e.kind for e in res.events]
    assert kinds == ["split", "merge"], [(e.step, e.kind, e.groups) for e in res.events]
    _squeezed(sc, res, (14.0, 18.0), 2.0)  # the 4 m corridor gap
