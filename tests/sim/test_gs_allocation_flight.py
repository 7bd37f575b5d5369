"""Closed-loop flights with the ground station's allocator in the loop (in-process harness, the
real planner): after the split each group flies its own smaller circle, keeping to its side of
the radio-blocking tower; after the merge the full formation is restored at the goal."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.allocator import allocate, point_rect_distance_m
from onboard.planner.harness import Harness
from onboard.scenario import load_scenario

pytestmark = [pytest.mark.sim, pytest.mark.timeout(180)]


class GroundStationHarness(Harness):
    """The harness with :func:`groundstation.allocator.allocate` as its higher-level controller."""

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.allocations: list[dict] = []

    def _allocate(self, groups) -> None:
        self.epoch += 1
        blocking = [o for o in self.obstacles if o.blocks_radio]
        plans = allocate(groups, {i: self.pos[i] for i in range(self.M)}, self.sc,
                         blocking_obstacles=blocking, obstacles=self.obstacles)
        for i, plan in plans.items():
            self.dest[i] = plan.destination_m
        self.allocations.append(plans)


@pytest.mark.parametrize(("name", "max_steps"), [("tower", 300), ("paper", 600)])
def test_split_and_merge_with_the_ground_station_allocator(name: str, max_steps: int) -> None:
    sc = load_scenario(name)
    h = GroundStationHarness(sc)
    res = h.run(max_steps)
    r = sc.vehicles.radius_m
    assert res.fallbacks == 0
    assert res.min_vehicle_distance_m >= 2.0 * r, res.min_vehicle_distance_m
    assert res.min_obstacle_clearance_m >= r, res.min_obstacle_clearance_m
    kinds = [e.kind for e in res.events]
    assert kinds == ["split", "merge"], [(e.step, e.kind, e.groups) for e in res.events]
    split, merge = res.events
    tower = next(o for o in sc.obstacles_at_start() if o.blocks_radio)

    # the split's allocation: one smaller circle per group, clear of each other and of obstacles
    assert len(h.allocations) == 2  # one per group change
    plans = h.allocations[0]
    groups = split.groups
    assert len(groups) == 2
    centres = {}
    for g in groups:
        p0 = plans[g[0]]
        assert p0.radius_m < sc.vehicles.formation.radius_m
        centres[g] = p0.group_center_m
        for i in g:
            for o in sc.obstacles_at_start():
                assert point_rect_distance_m(plans[i].destination_m, o) > r
    a, b = groups
    gap = np.linalg.norm(centres[a] - centres[b]) - plans[a[0]].radius_m - plans[b[0]].radius_m
    assert gap > 2.0 * r

    # between split and merge each group passes the tower on the side its destination is on
    lo_x = tower.center_m[0] - 0.5 * tower.size_m[0]
    hi_x = tower.center_m[0] + 0.5 * tower.size_m[0]
    for k in range(split.step + 1, merge.step + 1):
        p = res.positions_m[k]
        for g in groups:
            side = np.sign(centres[g][1] - tower.center_m[1])
            for i in g:
                if lo_x <= p[i, 0] <= hi_x:
                    assert side * (p[i, 1] - tower.center_m[1]) > 0.5 * tower.size_m[1], (k, i)

    # the merge restores the scenario's full formation at the goal, and the swarm gets there
    assert res.arrived
    dest = h.dest
    slots = sc.goal_positions()
    d = np.linalg.norm(dest[:, None, :] - slots[None, :, :], axis=2)
    assert np.all(d.min(axis=1) < 1e-9) and len({int(j) for j in d.argmin(axis=1)}) == sc.vehicles.count
    err = np.linalg.norm(res.positions_m[-1] - dest, axis=1)
    assert np.all(err <= sc.goal.arrival_tolerance_m)
