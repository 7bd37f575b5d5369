"""Class keys (winding numbers) and the scalar H-signature."""

import numpy as np
import pytest

from onboard.planner.hsignature import (
    ClassRelation,
    ObstacleCache,
    agent_class_key,
    class_key,
    h_scalar,
    h_scalar_quadrature,
    key_difference,
    key_obstacles,
    plan_class_key,
    swept_angles,
)
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

TOWER = Obstacle(0, [14.0, 0.0], [3.0, 3.0], blocks_radio=True)


def _arc(a, b, bulge, n):
    s = np.linspace(0.0, 1.0, n)[:, None]
    base = a + s * (b - a)
    d = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-d[1], d[0]])
    return base + bulge * np.sin(np.pi * s) * normal


def test_same_class_for_different_shapes_and_densities():
    a, b = np.array([0.0, 0.0]), np.array([28.0, 0.0])
    above = [_arc(a, b, 4.0, 5), _arc(a, b, 7.0, 300), _arc(a, b, 3.0, 40) + np.c_[
        np.zeros(40), 0.8 * np.sin(np.linspace(0, 20, 40)) ** 2]]
    below = [_arc(a, b, -4.0, 7), _arc(a, b, -9.0, 123)]
    keys_above = {class_key(p, [TOWER]) for p in above}
    keys_below = {class_key(p, [TOWER]) for p in below}
    assert len(keys_above) == 1 and len(keys_below) == 1
    assert keys_above != keys_below
    ka, kb = keys_above.pop(), keys_below.pop()
    assert abs(dict(ka).get(0, 0) - dict(kb).get(0, 0)) == 1


def test_swept_angles_of_a_loop_are_two_pi():
    t = np.linspace(0, 2 * np.pi, 50)
    loop = np.c_[14 + 3 * np.cos(t), 3 * np.sin(t)]
    th = swept_angles(loop, [[14.0, 0.0], [30.0, 0.0]])
    np.testing.assert_allclose(th, [2 * np.pi, 0.0], atol=1e-12)


def _serpentine(rows, cols, detour=None):
    """A path between all rows of a grid of obstacles (centres (2i, 2r)); optionally going
    round obstacle (i, r) on its other side."""
    pts = [np.array([-1.0, 1.0])]
    for r in range(rows - 1):
        y = 2.0 * r + 1.0
        xs = (-1.0, 2.0 * cols - 1.0) if r % 2 == 0 else (2.0 * cols - 1.0, -1.0)
        if detour is not None and detour[1] == r:
            xl = 2.0 * detour[0]
            order = [xl - 1.0, xl + 1.0] if r % 2 == 0 else [xl + 1.0, xl - 1.0]
            pts += [np.array([order[0], y]), np.array([order[0], y - 2.0]),
                    np.array([order[1], y - 2.0]), np.array([order[1], y])]
        pts.append(np.array([xs[1], y]))
        pts.append(np.array([xs[1], y + 2.0]) if r < rows - 2 else np.array([xs[1], y]))
    return np.array(pts)


def test_separates_paths_around_any_single_one_of_1000_obstacles():
    rows, cols = 25, 40
    obstacles = [Obstacle(r * cols + i, [2.0 * i, 2.0 * r], [0.4, 0.4])
                 for r in range(rows) for i in range(cols)]
    assert len(obstacles) == 1000
    base = _serpentine(rows, cols)
    k0 = class_key(base, obstacles)
    rng = np.random.default_rng(7)
    picks = [(0, 0), (cols - 1, 0), (0, rows - 2), (cols - 1, rows - 2)]
    picks += [(int(i), int(r)) for i, r in zip(rng.integers(0, cols, 200),
                                                rng.integers(0, rows - 1, 200), strict=True)]
    for i, r in picks:
        k1 = class_key(_serpentine(rows, cols, detour=(i, r)), obstacles)
        diff = key_difference(k1, k0)
        assert set(diff) == {r * cols + i}, (i, r, diff)
        assert abs(diff[r * cols + i]) == 1


def test_class_key_with_xi_points_and_ids():
    path = _arc(np.array([0.0, 0.0]), np.array([10.0, 0.0]), 3.0, 30)
    xi = np.array([[5.0, 1.0], [5.0, 5.0], [5.0, -2.0]])
    key = class_key(path, xi, ids=[10, 20, 30])
    assert dict(key).keys() == {10}


def test_tower_key_robust_to_small_reference_differences():
    """A tower on the straight line: tiny changes of the reference points never flip a key."""
    rng = np.random.default_rng(1)
    goal = np.array([30.0, 0.0])
    lanes = {+1: 2.2, -1: -2.2}
    for side, y in lanes.items():
        keys = set()
        for _ in range(200):
            start = np.array([2.0, 0.0]) + rng.normal(scale=0.05, size=2)
            plan = np.c_[np.linspace(8, 20, 21), np.full(21, y)] + rng.normal(scale=0.02,
                                                                                size=(21, 2))
            keys.add(plan_class_key(start, plan, goal, [TOWER]))
        assert len(keys) == 1, (side, keys)


def test_relation_tower_left_right_before_and_after():
    goal = np.array([30.0, 0.0])
    axis = goal - np.array([0.0, 0.0])
    rel = ClassRelation(goal, [TOWER], axis_m=axis)

    def key(p0, y):
        plan = np.c_[np.linspace(p0[0], p0[0] + 7.0, 21), np.linspace(p0[1], y, 21)]
        return agent_class_key(plan, goal, [TOWER], axis_m=axis), plan[0]

    # in front of the tower, plans passing left and right: different classes
    kl, pl = key(np.array([10.0, 2.5]), 2.4)
    kr, pr = key(np.array([10.0, -2.5]), -2.4)
    kl2, pl2 = key(np.array([9.0, 2.0]), 2.4)
    assert not rel.same(kl, pl, kr, pr) and not rel.same(kr, pr, kl, pl)
    assert rel.same(kl, pl, kl2, pl2)
    # past it: one class again
    ka, pa = key(np.array([17.0, 2.5]), 1.5)
    kb, pb = key(np.array([17.0, -2.5]), -1.5)
    assert rel.same(ka, pa, kb, pb)
    # far before it, plans that have not reached it yet: no decision, one class
    kf1, pf1 = key(np.array([0.0, 2.5]), 2.5)
    kf2, pf2 = key(np.array([0.0, -2.5]), -2.5)
    assert kf1 == () and kf2 == ()
    assert rel.same(kf1, pf1, kf2, pf2)


def test_key_obstacles_prefers_radio_blocking():
    walls = [Obstacle(1, [5, 5], [1, 1]), Obstacle(2, [5, -5], [1, 1])]
    assert key_obstacles([*walls, TOWER]) == (TOWER,)
    assert key_obstacles(walls) == tuple(walls)
    assert key_obstacles([*walls, TOWER], blocking_only=False) == (*walls, TOWER)


@pytest.mark.parametrize("n_obs", [1, 3, 4, 5, 8])
def test_scalar_h_matches_quadrature(n_obs):
    rng = np.random.default_rng(n_obs)
    bl, tr = np.array([-10.0, -20.0]), np.array([70.0, 20.0])
    xi = np.c_[rng.uniform(5, 55, n_obs), rng.uniform(-10, 10, n_obs)]
    path = np.c_[np.linspace(-5, 65, 40), 14.0 * np.sin(np.linspace(0, 3, 40))]
    dist = np.min(np.linalg.norm(path[:, None] - xi[None], axis=2))
    assert dist > 0.5
    h = h_scalar(path, xi, bl, tr)
    q = h_scalar_quadrature(path, xi, bl, tr, points_per_segment=400)
    assert abs(h - q) <= 1e-7 * max(1.0, abs(q))


def test_class_key_independent_of_obstacle_order():
    rng = np.random.default_rng(0)
    obstacles = [Obstacle(i, rng.uniform([-30, -10], [30, 10]), [0.5, 0.5]) for i in range(300)]
    plan = np.c_[np.linspace(-20, 20, 50), 5 * np.sin(np.linspace(0, 4, 50))]
    key = class_key(plan, obstacles)
    assert key  # this plan winds round some of them
    order = rng.permutation(len(obstacles))
    assert class_key(plan, [obstacles[k] for k in order]) == key


def test_obstacle_cache_gives_the_same_keys_and_holds_sets_by_their_obstacles():
    rng = np.random.default_rng(4)
    obstacles = [Obstacle(i, rng.uniform([-30, -10], [30, 10]), [1.0, 0.7], blocks_radio=True,
                          velocity_mps=[0.2 * (i % 2), 0.0]) for i in range(40)]
    plan = np.c_[np.linspace(-20, 20, 30), 5 * np.sin(np.linspace(0, 4, 30))]
    goal, axis = np.array([25.0, 0.0]), np.array([1.0, 0.0])
    cache = ObstacleCache(size=2)
    for t in (None, 3.0):
        assert (plan_class_key([-22.0, 0.0], plan, goal, obstacles, t_s=t, cache=cache)
                == plan_class_key([-22.0, 0.0], plan, goal, obstacles, t_s=t))
        assert (agent_class_key(plan, goal, obstacles, axis_m=axis, t_s=t, cache=cache)
                == agent_class_key(plan, goal, obstacles, axis_m=axis, t_s=t))
        with_cache = ClassRelation(goal, obstacles, axis_m=axis, t_s=t, cache=cache)
        without = ClassRelation(goal, obstacles, axis_m=axis, t_s=t)
        for pi, pj in rng.uniform([-20, -8], [20, 8], (10, 2, 2)):
            assert with_cache.triangle(pi, pj) == without.triangle(pi, pj)
    arrays = cache.rects(obstacles)
    assert cache.rects(list(obstacles)) is arrays  # the same obstacles: the same arrays
    # equal ids but a moved obstacle: a different set, computed afresh
    moved = [*obstacles[:-1], Obstacle(39, obstacles[-1].center_m + 1.0, [1.0, 0.7])]
    assert cache.rects(moved) is not arrays
    np.testing.assert_array_equal(cache.rects(moved).centers_m[-1], obstacles[-1].center_m + 1.0)
    cache.rects(obstacles[:5])
    assert cache.rects(obstacles) is not arrays  # only the last two sets are kept


def test_scalar_h_with_a_cache_is_the_same():
    rng = np.random.default_rng(1)
    bl, tr = np.array([-10.0, -20.0]), np.array([70.0, 20.0])
    xi = np.c_[rng.uniform(5, 55, 6), rng.uniform(-10, 10, 6)]
    path = np.c_[np.linspace(-5, 65, 40), 14.0 * np.sin(np.linspace(0, 3, 40))]
    cache = ObstacleCache(residue_size=1)
    h = h_scalar(path, xi, bl, tr)
    assert h_scalar(path, xi, bl, tr, cache=cache) == h
    assert h_scalar(path, xi, bl, tr, cache=cache) == h  # from the cache
    assert h_scalar(path, xi[:3], bl, tr, cache=cache) == h_scalar(path, xi[:3], bl, tr)
