"""Rectangles of the world on numpy arrays [m; local NED x north, y east].

The one home of the obstacle geometry: the planner (hyperplanes, obstacle selection, the
reference), the class keys, the link emulation's line of sight, the referee and the ground
station's allocator all call these functions.

An obstacle is a rotated rectangle (:class:`onboard.world.Obstacle`); a moving one is taken at
its predicted centre (constant velocity). Functions of one obstacle take it and a time ``t_s``;
:class:`RectArrays` holds many rectangles as arrays for the vectorised forms. Points are
(P, 2) arrays.

Frames. With (c, s) the cosine and sine of a rectangle's rotation, an offset d from its centre
has the local coordinates (c dx + s dy, -s dx + c dy) (:func:`to_local`) and a local vector
goes back as (c x - s y, s x + c y) (:func:`to_world`). Every form here, scalar or
vectorised, computes with these two in this order of operations, so the forms agree to the
bit where their formulas are the same (missions fly bit-identically whichever form a caller
uses).

Separating hyperplanes follow one convention: ``normal`` (unit, 2) points from the vehicle
towards the obstacle, the whole rectangle satisfies ``normal . x >= offset`` and the vehicle
of radius r is clear of it when ``normal . p <= offset - r``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from onboard.world import Obstacle

# ---------------------------------------------------------------- frames


def to_local(offset_m, cos_r, sin_r) -> tuple[np.ndarray, np.ndarray]:
    """Local (x, y) of offsets (..., 2) [m] from a rectangle's centre; ``cos_r``, ``sin_r`` of
    its rotation broadcast against ``offset_m[..., 0]`` (one rectangle, or one per row)."""
    dx, dy = offset_m[..., 0], offset_m[..., 1]
    return cos_r * dx + sin_r * dy, -sin_r * dx + cos_r * dy


def to_world(x, y, cos_r, sin_r) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of a vector given in a rectangle's frame (the inverse of :func:`to_local`)."""
    return cos_r * x - sin_r * y, sin_r * x + cos_r * y


def frame(obstacle: Obstacle, t_s) -> tuple[np.ndarray, float, float, np.ndarray]:
    """(centre, cos and sin of the rotation, half size (2,) [m]) of the obstacle at ``t_s``.

    ``t_s`` is a time (centre (2,)) or one time per point (K,) (centres (K, 2)).
    """
    rot = obstacle.rotation_rad
    return _centre(obstacle, t_s), math.cos(rot), math.sin(rot), 0.5 * obstacle.size_m


def center_over(obstacle: Obstacle, times_s) -> np.ndarray:
    """Centres (K, 2) [m] of the obstacle at the times (K,)."""
    times = np.asarray(times_s, dtype=float).reshape(-1)
    return obstacle.center_m[None, :] + obstacle.velocity_mps[None, :] * (
        times[:, None] - obstacle.t_ref_s)


def corners_over(obstacle: Obstacle, times_s) -> np.ndarray:
    """Corners (K, 4, 2) [m] of the obstacle at the times (K,), in the order of
    :meth:`Obstacle.corners_at` (the rectangle moves without turning)."""
    base = obstacle.corners_at(obstacle.t_ref_s) - obstacle.center_m  # (4, 2)
    return center_over(obstacle, times_s)[:, None, :] + base[None]


def _centre(obstacle: Obstacle, t_s) -> np.ndarray:
    if np.ndim(t_s) == 0:
        return obstacle.center_at(t_s)
    return center_over(obstacle, t_s)


def _points(points_m) -> np.ndarray:
    return np.asarray(points_m, dtype=float).reshape(-1, 2)


def _local_points(obstacle: Obstacle, t_s, points_m):
    """(x, y, centre, cos, sin, half) of points (P, 2) in the obstacle's frame at ``t_s``."""
    centre, c, s, half = frame(obstacle, t_s)
    x, y = to_local(_points(points_m) - centre, c, s)
    return x, y, centre, c, s, half


# ---------------------------------------------------------------- boxes in their own frame


def box_distance(x, y, half_x, half_y, *, signed: bool = True) -> np.ndarray:
    """Distance [m] from local points (x, y) to the filled box |x| <= half_x, |y| <= half_y
    (broadcasting): signed (< 0 inside: minus the depth) or not (0 inside)."""
    qx = np.abs(x) - half_x
    qy = np.abs(y) - half_y
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    if not signed:
        return outside
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return outside + inside


def _clip_constraints(ax, ay, dx, dy, half_x, half_y):
    """Liang-Barsky: the segment a + u d meets the box where p u <= q for these four (p, q)."""
    return ((-dx, half_x + ax), (dx, half_x - ax), (-dy, half_y + ay), (dy, half_y - ay))


def box_meets_segments(ax, ay, dx, dy, half_x, half_y) -> np.ndarray:
    """Bool (broadcast shape): the closed local segment a + u d, u in [0, 1], meets the closed
    box (Liang-Barsky, vectorised; the scalar form is :func:`box_meets_segment`)."""
    shape = np.broadcast(ax, ay, dx, dy, half_x, half_y).shape
    t0 = np.zeros(shape)
    t1 = np.ones(shape)
    ok = np.ones(shape, dtype=bool)
    for p, q in _clip_constraints(ax, ay, dx, dy, half_x, half_y):
        zero = p == 0.0
        ok &= ~(zero & (q < 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
        t0 = np.where(~zero & (p < 0.0), np.maximum(t0, r), t0)
        t1 = np.where(~zero & (p > 0.0), np.minimum(t1, r), t1)
    return ok & (t0 <= t1)


def box_meets_segment(ax: float, ay: float, dx: float, dy: float, half_x: float,
                      half_y: float) -> bool:
    """:func:`box_meets_segments` for one segment in plain floats (stops at the first miss)."""
    t0, t1 = 0.0, 1.0
    for p, q in _clip_constraints(ax, ay, dx, dy, half_x, half_y):
        if p == 0.0:
            if q < 0.0:
                return False
            continue
        r = q / p
        if p < 0.0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            return False
    return True


# ---------------------------------------------------------------- one obstacle, many points


def closest_point_on_rect(obstacle: Obstacle, t_s, points_m) -> np.ndarray:
    """Closest point of the (filled) rectangle to each point (P, 2); a point inside is its own."""
    x, y, centre, c, s, half = _local_points(obstacle, t_s, points_m)
    wx, wy = to_world(np.clip(x, -half[0], half[0]), np.clip(y, -half[1], half[1]), c, s)
    return np.column_stack([wx, wy]) + centre


def point_in_rect(obstacle: Obstacle, t_s, points_m) -> np.ndarray:
    """(P,) bool: the point is inside or on the boundary of the rectangle."""
    x, y, _, _, _, half = _local_points(obstacle, t_s, points_m)
    return (np.abs(x) <= half[0]) & (np.abs(y) <= half[1])


def distance_to_rect(obstacle: Obstacle, t_s, points_m, *, signed: bool = True) -> np.ndarray:
    """(P,) distance [m] from each point to the rectangle: signed (< 0 inside) or not (0 inside).

    ``t_s`` is one time, or one time per point (P,) (a plan's rows against a moving obstacle).
    """
    x, y, _, _, _, half = _local_points(obstacle, t_s, points_m)
    return box_distance(x, y, half[0], half[1], signed=signed)


# ---------------------------------------------------------------- one obstacle, segments


def segments_intersect_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> np.ndarray:
    """(S,) bool: closed segment a[s]-b[s] meets the closed rectangle (Liang-Barsky, batched)."""
    ax, ay, centre, c, s, half = _local_points(obstacle, t_s, a_m)
    bx, by = to_local(_points(b_m) - centre, c, s)
    return box_meets_segments(ax, ay, bx - ax, by - ay, half[0], half[1])


def segment_distance_to_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> np.ndarray:
    """(S,) distance [m] between segments a[s]-b[s] and the filled rectangle (0 if they meet);
    the batched form of :func:`segment_distance_scalar`."""
    ax, ay, centre, c, s, half = _local_points(obstacle, t_s, a_m)
    bx, by = to_local(_points(b_m) - centre, c, s)
    hx, hy = half[0], half[1]
    dx, dy = bx - ax, by - ay
    hit = box_meets_segments(ax, ay, dx, dy, hx, hy)
    best = np.minimum(box_distance(ax, ay, hx, hy, signed=False),
                      box_distance(bx, by, hx, hy, signed=False))
    dd = dx * dx + dy * dy
    dd = np.where(dd > 0.0, dd, 1.0)  # a point segment: u = 0, its own end
    for cx, cy in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)):
        u = np.clip(((cx - ax) * dx + (cy - ay) * dy) / dd, 0.0, 1.0)
        best = np.minimum(best, np.hypot(ax + u * dx - cx, ay + u * dy - cy))
    return np.where(hit, 0.0, best)


def _local_segment(obstacle: Obstacle, t_s: float, a_m, b_m):
    """Plain floats (ax, ay, bx, by, half_x, half_y) of one segment in the obstacle's frame."""
    centre = obstacle.center_at(t_s)
    cx, cy = float(centre[0]), float(centre[1])
    c, s = math.cos(obstacle.rotation_rad), math.sin(obstacle.rotation_rad)
    ax, ay = float(a_m[0]) - cx, float(a_m[1]) - cy
    bx, by = float(b_m[0]) - cx, float(b_m[1]) - cy
    ax, ay = c * ax + s * ay, -s * ax + c * ay
    bx, by = c * bx + s * by, -s * bx + c * by
    return ax, ay, bx, by, 0.5 * float(obstacle.size_m[0]), 0.5 * float(obstacle.size_m[1])


def segment_intersects_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> bool:
    """True iff the closed segment a-b [m] meets the closed rectangle at ``t_s`` (plain floats)."""
    ax, ay, bx, by, hx, hy = _local_segment(obstacle, t_s, a_m, b_m)
    return box_meets_segment(ax, ay, bx - ax, by - ay, hx, hy)


def segment_distance_scalar(obstacle: Obstacle, t_s: float, a_m, b_m) -> float:
    """:func:`segment_distance_to_rect` for one segment, in plain floats (fast for one call)."""
    ax, ay, bx, by, hx, hy = _local_segment(obstacle, t_s, a_m, b_m)
    dx, dy = bx - ax, by - ay
    if box_meets_segment(ax, ay, dx, dy, hx, hy):
        return 0.0

    def box(px: float, py: float) -> float:
        ex, ey = max(abs(px) - hx, 0.0), max(abs(py) - hy, 0.0)
        return math.hypot(ex, ey)

    best = min(box(ax, ay), box(bx, by))
    dd = dx * dx + dy * dy
    if dd > 0.0:
        for cx, cy in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)):
            u = min(max(((cx - ax) * dx + (cy - ay) * dy) / dd, 0.0), 1.0)
            best = min(best, math.hypot(ax + u * dx - cx, ay + u * dy - cy))
    return best


def line_of_sight(a_m, b_m, obstacles: Sequence[Obstacle], t_s: float) -> bool:
    """True iff the segment a-b crosses no radio-blocking obstacle at ``t_s``."""
    return not any(
        ob.blocks_radio and segment_intersects_rect(ob, t_s, a_m, b_m) for ob in obstacles
    )


# ---------------------------------------------------------------- many rectangles as arrays


@dataclass(frozen=True, eq=False)
class RectArrays:
    """L rectangles as arrays [m]: the vectorised form of a sequence of obstacles.

    ``centers_m`` (L, 2) at the reference times ``t_ref_s`` (L,), ``velocities_mps`` (L, 2),
    ``cos`` and ``sin`` (L,) of the rotations, ``half_m`` (L, 2) half sizes, ``radius_m`` (L,)
    from the centre to a corner and ``ids`` (L,) the obstacle ids. Build with :meth:`of`.
    """

    centers_m: np.ndarray
    velocities_mps: np.ndarray
    t_ref_s: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    half_m: np.ndarray
    radius_m: np.ndarray
    ids: np.ndarray

    @classmethod
    def of(cls, obstacles: Sequence[Obstacle]) -> RectArrays:
        rot = np.array([ob.rotation_rad for ob in obstacles], dtype=float)
        half = np.array([0.5 * ob.size_m for ob in obstacles]).reshape(-1, 2)
        return cls(centers_m=np.array([ob.center_m for ob in obstacles]).reshape(-1, 2),
                   velocities_mps=np.array([ob.velocity_mps for ob in obstacles]).reshape(-1, 2),
                   t_ref_s=np.array([ob.t_ref_s for ob in obstacles], dtype=float),
                   cos=np.cos(rot), sin=np.sin(rot), half_m=half,
                   radius_m=np.hypot(half[:, 0], half[:, 1]),
                   ids=np.array([ob.obstacle_id for ob in obstacles], dtype=int))

    def __len__(self) -> int:
        return len(self.ids)

    def centers_at(self, t_s: float | None = None) -> np.ndarray:
        """Centres (L, 2) [m] at ``t_s`` (None: at their reference times)."""
        if t_s is None:
            return self.centers_m
        return self.centers_m + self.velocities_mps * (t_s - self.t_ref_s)[:, None]

    def centers_over(self, times_s) -> np.ndarray:
        """Centres (L, K, 2) [m] at the times (K,)."""
        times = np.asarray(times_s, dtype=float).reshape(-1)
        return self.centers_m[:, None, :] + self.velocities_mps[:, None, :] * (
            times[None, :, None] - self.t_ref_s[:, None, None])


def distance_to_rects(points_m, rects: RectArrays, t_s: float | None = None, *,
                      signed: bool = True) -> np.ndarray:
    """(P, L) distance [m] from P points to L rectangles at ``t_s`` (None: at their reference
    times): signed (< 0 inside) or not (0 inside). :func:`distance_to_rect` for many."""
    d = _points(points_m)[:, None, :] - rects.centers_at(t_s)[None, :, :]
    x, y = to_local(d, rects.cos, rects.sin)
    return box_distance(x, y, rects.half_m[:, 0], rects.half_m[:, 1], signed=signed)


def predicted_obstacles(
    obstacles: Sequence[Obstacle], t0_s: float, ts_s: float, horizon: int
) -> np.ndarray:
    """Centres (n_obstacles, horizon + 1, 2) [m] at t0 + k ts, k = 0..horizon."""
    return RectArrays.of(obstacles).centers_over(t0_s + ts_s * np.arange(horizon + 1))


# ---------------------------------------------------------------- separating hyperplanes


def _planes_local(local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hyperplanes in the rectangle's frame for local points (K, 2): normal (K, 2), contact q.

    ``half`` is (2,) or one half size per point (K, 2).
    """
    half = np.broadcast_to(half, local.shape)
    clipped = np.minimum(np.maximum(local, -half), half)  # the closest point of the rectangle
    diff = clipped - local
    dist = np.hypot(diff[:, 0], diff[:, 1])
    outside = dist > 1e-12
    if outside.all():  # the usual case: no point inside, no masks needed
        return diff / dist[:, None], clipped
    normal = np.zeros_like(local)
    normal[outside] = diff[outside] / dist[outside, None]
    q = clipped.copy()
    # inside (or on the boundary): the face it is least deep behind
    ins = ~outside
    li = local[ins]
    hi = half[ins]
    depth = hi - np.abs(li)
    axis = np.argmin(depth, axis=1)
    rows = np.arange(li.shape[0])
    sgn = np.where(li[rows, axis] >= 0.0, 1.0, -1.0)
    n_in = np.zeros_like(li)
    n_in[rows, axis] = -sgn  # from the vehicle into the obstacle
    q_in = li.copy()
    q_in[rows, axis] = sgn * hi[rows, axis]
    normal[ins] = n_in
    q[ins] = q_in
    return normal, q


def separating_hyperplane(obstacle: Obstacle, t_s: float, p_m) -> tuple[np.ndarray, float]:
    """The hyperplane rule of the QP backend for one point p [m].

    q = the rectangle's point closest to p, normal = (q - p) / |q - p|, offset = normal . q:
    the line touches the rectangle at q. If p is inside (or on the boundary), the face it is
    least deep behind is used. Returns (normal (2,), offset [m]).
    """
    normals, offsets = hyperplanes(obstacle, np.array([t_s]), np.reshape(p_m, (1, 2)))
    return normals[0], float(offsets[0])


def hyperplanes(
    obstacle: Obstacle,
    times_s: np.ndarray,
    points_m: np.ndarray,
    *,
    heading: np.ndarray | None = None,
    tilt_rad: float = 0.0,
    tie_band: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Separating hyperplanes for K points (K, 2) against the obstacle at times (K,).

    Without ``heading`` this is :func:`separating_hyperplane` for every point. With
    ``heading`` (K, 2) and ``tilt_rad`` > 0, a point whose contact lies on a face it is heading
    into (heading . normal > 0.5) gets the face's plane rotated by ``tilt_rad`` about the face's
    end nearer to the contact (the shorter way round; within ``tie_band`` of the face's middle,
    the end to the left of the heading). The rotated plane still has the whole rectangle on
    its far side, and it lets a plan that meets an obstacle head-on slide round it instead of
    stopping in front of it (the symmetric deadlock of a vehicle exactly behind a tower).
    """
    normals, offsets = hyperplanes_many([obstacle], np.asarray(times_s, dtype=float).reshape(-1),
                                        np.asarray(points_m, dtype=float).reshape(-1, 2),
                                        heading=heading, tilt_rad=tilt_rad, tie_band=tie_band)
    return normals[0], offsets[0]


def _planes_outside(lx: np.ndarray, ly: np.ndarray, half_m: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_planes_local` for local points (O, K) as x and y arrays when every point is
    outside its rectangle (None otherwise): normals and contacts (nx, ny, qx, qy), the same
    arithmetic without the masks and copies of the general case."""
    hx, hy = half_m[:, 0:1], half_m[:, 1:2]
    qx = np.minimum(np.maximum(lx, -hx), hx)
    qy = np.minimum(np.maximum(ly, -hy), hy)
    dx, dy = qx - lx, qy - ly
    dist = np.hypot(dx, dy)
    if not (dist > 1e-12).all():
        return None
    return dx / dist, dy / dist, qx, qy


def _tilt_head_on(nx: np.ndarray, ny: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                  half_m: np.ndarray, heading: np.ndarray, cs: np.ndarray, sn: np.ndarray,
                  tilt_rad: float, tie_band: float) -> None:
    """The escape tilt of :func:`hyperplanes`, in place on the local normals (nx, ny) and
    contacts (qx, qy) (O, K) of the points on a face that head into it."""
    o, k = np.nonzero((np.abs(nx) == 1.0) | (np.abs(ny) == 1.0))  # on a face
    if o.size == 0:
        return
    h = heading.reshape(-1, 2)
    c, s = cs[o, 0], sn[o, 0]
    hx, hy = to_local(h[k], c, s)
    hn = np.hypot(hx, hy)
    scale = np.maximum(hn, 1e-12)
    hx, hy = hx / scale, hy / scale
    n0x, n0y = nx[o, k], ny[o, k]
    head_on = (hn > 1e-9) & (hx * n0x + hy * n0y > 0.5)
    if not head_on.any():
        return
    o, k, hx, hy = o[head_on], k[head_on], hx[head_on], hy[head_on]
    n0x, n0y = n0x[head_on], n0y[head_on]
    tx, ty = -n0y, n0x  # along the face
    h_t = half_m[o, np.where(np.abs(n0x) == 1.0, 1, 0)]
    qix, qiy = qx[o, k], qy[o, k]
    s_t = qix * tx + qiy * ty  # contact along the face
    side = np.where(tx * -hy + ty * hx >= 0.0, 1.0, -1.0)  # the face's way to the heading's left
    side = np.where(np.abs(s_t) > tie_band * h_t, np.sign(s_t), side)
    ex, ey = side * tx, side * ty  # direction of escape along the face
    d = qix * n0x + qiy * n0y
    cos_t, sin_t = np.cos(tilt_rad), np.sin(tilt_rad)
    nx[o, k] = cos_t * n0x - sin_t * ex
    ny[o, k] = cos_t * n0y - sin_t * ey
    qx[o, k] = n0x * d + ex * h_t
    qy[o, k] = n0y * d + ey * h_t


def hyperplanes_many(
    obstacles: Sequence[Obstacle],
    times_s: np.ndarray,
    points_m: np.ndarray,
    *,
    heading: np.ndarray | None = None,
    tilt_rad: float = 0.0,
    tie_band: float = 0.1,
    rects: RectArrays | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hyperplanes` for several obstacles at once: normals (O, K, 2), offsets (O, K).
    ``rects``: ``RectArrays.of(obstacles)`` if the caller keeps it (it is built otherwise)."""
    n_o = len(obstacles)
    times = np.asarray(times_s, dtype=float).reshape(-1)
    pts = _points(points_m)
    K = pts.shape[0]
    if n_o == 0:
        return np.zeros((0, K, 2)), np.zeros((0, K))
    if rects is None:
        rects = RectArrays.of(obstacles)
    cs, sn = rects.cos[:, None], rects.sin[:, None]
    centres = rects.centers_over(times)  # (O, K, 2)
    lx, ly = to_local(pts[None, :, :] - centres, cs, sn)
    planes = _planes_outside(lx, ly, rects.half_m)
    if planes is None:  # some point inside: the general rule
        half_rows = np.repeat(rects.half_m, K, axis=0)
        normal, q = _planes_local(np.stack([lx, ly], axis=-1).reshape(-1, 2), half_rows)
        nx, ny = normal[:, 0].reshape(n_o, K), normal[:, 1].reshape(n_o, K)
        qx, qy = q[:, 0].reshape(n_o, K), q[:, 1].reshape(n_o, K)
    else:
        nx, ny, qx, qy = planes
    if heading is not None and tilt_rad > 0.0:
        _tilt_head_on(nx, ny, qx, qy, rects.half_m, np.asarray(heading, dtype=float), cs, sn,
                      tilt_rad, tie_band)
    # back to the world frame: n_w = R n, offset = n_l . q_l + n_w . centre
    nwx, nwy = to_world(nx, ny, cs, sn)
    offsets = nx * qx + ny * qy + nwx * centres[..., 0] + nwy * centres[..., 1]
    return np.stack([nwx, nwy], axis=-1), offsets
