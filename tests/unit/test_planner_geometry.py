"""Rectangle geometry and the separating-hyperplane rule."""

import math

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


# ---------------------------------------------------------------- one formula, every form


def _random_rects(rng, n):
    return [Obstacle(i, rng.uniform(-5, 5, 2), rng.uniform(0.2, 4, 2),
                     rotation_rad=float(rng.choice([0.0, np.pi / 2, rng.uniform(-4, 4)])),
                     velocity_mps=rng.uniform(-1, 1, 2) * rng.integers(0, 2),
                     t_ref_s=float(rng.uniform(0, 3)), blocks_radio=True) for i in range(n)]


def _previous_point_distance(p, ob, t):
    """The allocator's and the obstacle selection's former formula (unsigned)."""
    c, s = math.cos(ob.rotation_rad), math.sin(ob.rotation_rad)
    rel = np.asarray(p, dtype=float) - ob.center_at(t)
    local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    excess = np.maximum(np.abs(local) - 0.5 * ob.size_m, 0.0)
    return float(np.hypot(excess[0], excess[1]))


def _previous_signed_distances(points, obstacles, t):
    """The referee's former formula: (P, L) signed distances."""
    centres = np.array([ob.center_at(t) for ob in obstacles])
    half = 0.5 * np.array([ob.size_m for ob in obstacles])
    rot = np.array([ob.rotation_rad for ob in obstacles])
    d = points[:, None, :] - centres[None, :, :]
    lx = d[..., 0] * np.cos(rot) + d[..., 1] * np.sin(rot)
    ly = -d[..., 0] * np.sin(rot) + d[..., 1] * np.cos(rot)
    qx, qy = np.abs(lx) - half[:, 0], np.abs(ly) - half[:, 1]
    return (np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            + np.minimum(np.maximum(qx, qy), 0.0))


def _previous_segment_hits(p0, p1, ob, t):
    """The link filter's former line-of-sight test of one obstacle."""
    c, s = np.cos(ob.rotation_rad), np.sin(ob.rotation_rad)
    centre, half = ob.center_at(t), 0.5 * ob.size_m

    def local(p):
        d = np.asarray(p, dtype=float) - centre
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    a, b = local(p0), local(p1)
    d = b - a
    t0, t1 = 0.0, 1.0
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            p, q = sign * d[axis], half[axis] - sign * a[axis]
            if p == 0.0:
                if q < 0.0:
                    return False
                continue
            if p < 0.0:
                t0 = max(t0, q / p)
            else:
                t1 = min(t1, q / p)
            if t0 > t1:
                return False
    return True


def test_shared_forms_agree_bit_for_bit_with_the_previous_formulas():
    rng = np.random.default_rng(2024)
    for _ in range(60):
        obs = _random_rects(rng, int(rng.integers(1, 6)))
        t = float(rng.uniform(0, 4))
        pts = rng.uniform(-8, 8, (40, 2))
        # grazing cases: corners, points on the edges, degenerate segments
        for ob in obs:
            corners = ob.corners_at(t)
            pts = np.vstack([pts, corners, 0.5 * (corners + np.roll(corners, 1, axis=0))])
        rects = g.RectArrays.of(obs)
        many = g.distance_to_rects(pts, rects, t)
        np.testing.assert_array_equal(many, _previous_signed_distances(pts, obs, t))
        np.testing.assert_array_equal(g.distance_to_rects(pts, rects, t, signed=False),
                                      np.maximum(many, 0.0))
        times = t + 0.25 * np.arange(len(pts))
        for k, ob in enumerate(obs):
            np.testing.assert_array_equal(g.distance_to_rect(ob, t, pts), many[:, k])
            unsigned = g.distance_to_rect(ob, t, pts, signed=False)
            assert unsigned.tolist() == [_previous_point_distance(p, ob, t) for p in pts]
            per_row = g.distance_to_rect(ob, times, pts, signed=False)  # one time per point
            assert per_row.tolist() == [_previous_point_distance(p, ob, tk)
                                        for p, tk in zip(pts, times, strict=True)]
            a, b = pts[rng.permutation(len(pts))], pts[rng.permutation(len(pts))]
            b[:3] = a[:3]  # point segments
            batched = g.segments_intersect_rect(ob, t, a, b)
            for s in range(len(a)):
                scalar = g.segment_intersects_rect(ob, t, a[s], b[s])
                assert scalar == batched[s] == _previous_segment_hits(a[s], b[s], ob, t)
            np.testing.assert_allclose(
                g.segment_distance_to_rect(ob, t, a, b),
                [g.segment_distance_scalar(ob, t, a[s], b[s]) for s in range(len(a))],
                rtol=0.0, atol=1e-12)


def test_centres_and_hyperplanes_of_many_rectangles_match_one_by_one():
    rng = np.random.default_rng(7)
    obs = _random_rects(rng, 4)
    rects = g.RectArrays.of(obs)
    times = 1.0 + 0.2 * np.arange(21)
    over = rects.centers_over(times)
    for k, ob in enumerate(obs):
        np.testing.assert_array_equal(over[k], g.center_over(ob, times))
        np.testing.assert_array_equal(rects.centers_at(1.4)[k], ob.center_at(1.4))
        np.testing.assert_array_equal(g.corners_over(ob, times)[3], ob.corners_at(times[3]))
    np.testing.assert_array_equal(rects.centers_at(None), np.array([ob.center_m for ob in obs]))
    pts = rng.uniform(-6, 6, (21, 2))
    heading = rng.uniform(-1, 1, (21, 2))
    normals, offsets = g.hyperplanes_many(obs, times, pts, heading=heading, tilt_rad=0.3)
    for k, ob in enumerate(obs):
        n1, b1 = g.hyperplanes(ob, times, pts, heading=heading, tilt_rad=0.3)
        np.testing.assert_array_equal(normals[k], n1)
        np.testing.assert_array_equal(offsets[k], b1)
    empty = g.RectArrays.of([])
    assert len(empty) == 0 and g.distance_to_rects(pts, empty, 0.0).shape == (21, 0)


def test_frames_round_trip():
    rng = np.random.default_rng(11)
    for ob in _random_rects(rng, 5):
        centre, c, s, half = g.frame(ob, 2.0)
        np.testing.assert_array_equal(half, 0.5 * ob.size_m)
        corners_local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
        wx, wy = g.to_world(corners_local[:, 0], corners_local[:, 1], c, s)
        np.testing.assert_allclose(np.column_stack([wx, wy]) + centre, ob.corners_at(2.0),
                                   atol=1e-12)
        lx, ly = g.to_local(ob.corners_at(2.0) - centre, c, s)
        np.testing.assert_allclose(np.column_stack([lx, ly]), corners_local, atol=1e-12)
