"""Rectangle geometry and the separating-hyperplane rule."""

import numpy as np
import pytest

from onboard.planner import geometry as g
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

RECTS = [
    Obstacle(0, [1.0, 2.0], [3.0, 1.0]),
    Obstacle(1, [-2.0, 0.5], [1.0, 2.5], rotation_rad=0.6),
    Obstacle(2, [0.0, 0.0], [2.0, 2.0], velocity_mps=[1.0, -0.5], t_ref_s=1.0),
]


def _inside_by_corners(ob, t, pts):
    c = ob.corners_at(t)
    inside = np.ones(len(pts), dtype=bool)
    for k in range(4):
        e = c[(k + 1) % 4] - c[k]
        rel = pts - c[k]
        inside &= e[0] * rel[:, 1] - e[1] * rel[:, 0] >= -1e-12
    return inside


@pytest.mark.parametrize("ob", RECTS)
def test_inside_distance_and_closest_point(ob):
    rng = np.random.default_rng(ob.obstacle_id)
    t = 2.0
    pts = ob.center_at(t) + rng.uniform(-4, 4, size=(400, 2))
    inside = g.point_in_rect(ob, t, pts)
    np.testing.assert_array_equal(inside, _inside_by_corners(ob, t, pts))
    d = g.distance_to_rect(ob, t, pts)
    assert np.all((d <= 0) == inside)
    q = g.closest_point_on_rect(ob, t, pts)
    outside = ~inside
    np.testing.assert_allclose(np.linalg.norm(q - pts, axis=1)[outside], d[outside], atol=1e-12)
    # the closest point is on the rectangle and no boundary sample is closer
    assert np.all(g.distance_to_rect(ob, t, q) <= 1e-9)
    c = ob.corners_at(t)
    s = np.linspace(0, 1, 200)[:, None]
    boundary = np.vstack([c[k] + s * (c[(k + 1) % 4] - c[k]) for k in range(4)])
    brute = np.min(np.linalg.norm(pts[:, None, :] - boundary[None], axis=2), axis=1)
    assert np.all(np.abs(d) <= brute + 1e-9)


@pytest.mark.parametrize("ob", RECTS)
def test_segment_test_matches_dense_sampling(ob):
    rng = np.random.default_rng(10 + ob.obstacle_id)
    t = 0.5
    a = ob.center_at(t) + rng.uniform(-4, 4, size=(300, 2))
    b = ob.center_at(t) + rng.uniform(-4, 4, size=(300, 2))
    hit = g.segments_intersect_rect(ob, t, a, b)
    s = np.linspace(0, 1, 2001)
    for k in range(300):
        pts = a[k] + s[:, None] * (b[k] - a[k])
        sampled = bool(np.any(g.point_in_rect(ob, t, pts)))
        if sampled:
            assert hit[k]
        if hit[k] and not sampled:  # only a graze thinner than the sampling
            assert float(np.min(g.distance_to_rect(ob, t, pts))) < 5e-3
        assert hit[k] == g.segment_intersects_rect(ob, t, a[k], b[k])
    dist = g.segment_distance_to_rect(ob, t, a, b)
    assert np.all(dist[hit] == 0.0) and np.all(dist[~hit] > 0.0)


@pytest.mark.parametrize("ob", RECTS)
def test_separating_hyperplane_rule(ob):
    rng = np.random.default_rng(20 + ob.obstacle_id)
    t = 1.5
    for p in ob.center_at(t) + rng.uniform(-4, 4, size=(200, 2)):
        n, b = g.separating_hyperplane(ob, t, p)
        assert abs(np.linalg.norm(n) - 1.0) < 1e-12
        corners = ob.corners_at(t)
        assert np.all(corners @ n >= b - 1e-9)  # the whole rectangle on the far side
        q = g.closest_point_on_rect(ob, t, p[None])[0]
        if g.distance_to_rect(ob, t, p[None])[0] > 1e-9:
            assert abs(n @ q - b) < 1e-9  # touches at the closest point
            np.testing.assert_allclose(n, (q - p) / np.linalg.norm(q - p), atol=1e-12)
            assert n @ p < b  # the vehicle on the near side
        else:  # inside: the face it is least deep behind
            assert n @ p >= b - 1e-9
            assert (n @ p - b) <= -float(g.distance_to_rect(ob, t, p[None])[0]) + 1e-9


def test_tilted_planes_still_separate():
    ob = Obstacle(0, [14.0, 0.0], [3.0, 3.0], rotation_rad=0.3)
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(5, 11, 300), rng.uniform(-3, 3, 300)])
    n, b = g.hyperplanes(ob, np.zeros(300), pts, heading=np.tile([1.0, 0.0], (300, 1)),
                         tilt_rad=np.radians(20))
    assert np.all(ob.corners_at(0.0) @ n.T >= b[None, :] - 1e-9)
    # dead ahead of a face: the tilt opens to the left of the heading (+y)
    ob0 = Obstacle(0, [14.0, 0.0], [3.0, 3.0])
    n0, _ = g.hyperplanes(ob0, [0.0], [[10.0, 0.0]], heading=[[1.0, 0.0]], tilt_rad=0.3)
    assert n0[0, 1] < 0.0


def test_predicted_obstacles_and_line_of_sight():
    obs = [Obstacle(0, [0.0, 0.0], [1.0, 1.0], velocity_mps=[0.0, 2.0], t_ref_s=1.0),
           Obstacle(1, [5.0, 0.0], [1.0, 1.0], blocks_radio=True)]
    c = g.predicted_obstacles(obs, 1.0, 0.5, 4)
    assert c.shape == (2, 5, 2)
    np.testing.assert_allclose(c[0, :, 1], [0.0, 1.0, 2.0, 3.0, 4.0])
    assert not g.line_of_sight([3.0, 0.0], [7.0, 0.0], obs, 0.0)
    assert g.line_of_sight([3.0, 2.0], [7.0, 2.0], obs, 0.0)
    assert g.line_of_sight([-3.0, 0.0], [3.0, 0.0], obs, 1.0)  # obstacle 0 does not block radio


@pytest.mark.parametrize("ob", RECTS)
def test_scalar_segment_distance_matches_batched(ob):
    rng = np.random.default_rng(30 + ob.obstacle_id)
    a = ob.center_at(0.7) + rng.uniform(-4, 4, size=(200, 2))
    b = ob.center_at(0.7) + rng.uniform(-4, 4, size=(200, 2))
    batched = g.segment_distance_to_rect(ob, 0.7, a, b)
    scalar = [g.segment_distance_scalar(ob, 0.7, a[k], b[k]) for k in range(200)]
    np.testing.assert_allclose(scalar, batched, atol=1e-12)
