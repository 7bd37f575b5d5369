"""The pairwise class test's triangle on Python floats gives the keys of the general numpy rule
(:func:`onboard.planner.hsignature._winding_key` with every segment virtual): on random loops
round a few towers, on loops whose segments pass within the margin of a tower on either side,
and on degenerate loops (two corners in one place)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.planner import hsignature as hs
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

TOWERS = (
    Obstacle(3, [10.0, -1.5], [2.0, 2.0], blocks_radio=True),
    Obstacle(7, [10.0, 1.5], [2.0, 2.0], blocks_radio=True),
    Obstacle(9, [16.0, 0.0], [1.0, 3.0], rotation_rad=0.3, velocity_mps=[0.0, 0.4]),
)


def _general(rel: hs.ClassRelation, pos_i, pos_j) -> dict[int, int]:
    rects = hs._rects(rel.obstacles, None)
    path = np.vstack([np.reshape(pos_j, (1, 2)), rel.goal[None, :], np.reshape(pos_i, (1, 2))])
    return dict(hs._winding_key(path, rects.centers_at(rel.t_s), rects.radius_m, rects.ids,
                                None, rel.margin, rel.axis))


@pytest.mark.parametrize("t_s", [None, 2.5])
def test_the_float_triangle_gives_the_numpy_keys_on_random_loops(t_s):
    rng = np.random.default_rng(11)
    rel = hs.ClassRelation([24.0, 0.0], TOWERS, axis_m=[1.0, 0.1], t_s=t_s)
    nonzero = 0
    for _ in range(3000):
        pos_i = rng.uniform([-2.0, -8.0], [22.0, 8.0])
        pos_j = rng.uniform([-2.0, -8.0], [22.0, 8.0])
        want = _general(rel, pos_i, pos_j)
        assert rel.triangle(pos_i, pos_j) == want, (pos_i, pos_j)
        nonzero += bool(want)
    assert nonzero > 300  # the cases do wind round the towers


def test_segments_grazing_a_tower_take_the_same_side_as_the_numpy_rule():
    rng = np.random.default_rng(5)
    rel = hs.ClassRelation([24.0, 0.0], TOWERS[:2], axis_m=[1.0, 0.0])
    centres = hs._rects(rel.obstacles, None).centers_at(None)
    for _ in range(2000):
        c = centres[rng.integers(len(centres))]
        # p_i -> p_j passes within the margin of a tower's point, on either side of it
        off = rng.uniform(-0.6, 0.6)
        pos_i = c + np.array([-rng.uniform(1.0, 6.0), off])
        pos_j = c + np.array([rng.uniform(1.0, 6.0), off + rng.uniform(-0.2, 0.2)])
        if rng.random() < 0.5:
            pos_i, pos_j = pos_j, pos_i
        assert rel.triangle(pos_i, pos_j) == _general(rel, pos_i, pos_j), (pos_i, pos_j)


def test_a_loop_with_two_corners_in_one_place_gives_the_numpy_keys():
    rel = hs.ClassRelation([24.0, 0.0], TOWERS, axis_m=[1.0, 0.0])
    for p in ([10.0, 0.0], [5.0, -1.5], [24.0, 0.0], [9.8, 1.2]):
        pos = np.array(p)
        assert rel.triangle(pos, pos) == _general(rel, pos, pos)
        assert rel.triangle(pos, np.array([0.0, 0.0])) == _general(rel, pos, np.array([0.0, 0.0]))


def test_many_obstacles_use_the_numpy_rule():
    many = tuple(Obstacle(k, [2.0 * k, 0.0], [0.5, 0.5]) for k in range(hs.SCALAR_MAX + 1))
    rel = hs.ClassRelation([30.0, 0.0], many, axis_m=[1.0, 0.0])
    pos_i, pos_j = np.array([0.0, -2.0]), np.array([0.0, 2.0])
    assert rel.triangle(pos_i, pos_j) == _general(rel, pos_i, pos_j)
    assert rel._scalar is None
