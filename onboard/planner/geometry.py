"""Rectangles of the world on numpy arrays [m; local NED x north, y east].

Every function takes an :class:`onboard.world.Obstacle` and a time ``t_s`` (moving obstacles
are evaluated at their predicted centre, constant velocity). Points are (P, 2) arrays.

Separating hyperplanes follow one convention: ``normal`` (unit, 2) points from the vehicle
towards the obstacle, the whole rectangle satisfies ``normal . x >= offset`` and the vehicle
of radius r is clear of it when ``normal . p <= offset - r``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from onboard.world import Obstacle


def _frame(obstacle: Obstacle, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre (2,), rotation R (2, 2) local->world, half size (2,))."""
    c, s = np.cos(obstacle.rotation_rad), np.sin(obstacle.rotation_rad)
    rot = np.array([[c, -s], [s, c]])
    return obstacle.center_at(t_s), rot, 0.5 * obstacle.size_m


def _to_local(points_m, centre, rot) -> np.ndarray:
    return (np.asarray(points_m, dtype=float).reshape(-1, 2) - centre) @ rot


def closest_point_on_rect(obstacle: Obstacle, t_s: float, points_m) -> np.ndarray:
    """Closest point of the (filled) rectangle to each point (P, 2); a point inside is its own."""
    centre, rot, half = _frame(obstacle, t_s)
    local = _to_local(points_m, centre, rot)
    return np.clip(local, -half, half) @ rot.T + centre


def point_in_rect(obstacle: Obstacle, t_s: float, points_m) -> np.ndarray:
    """(P,) bool: the point is inside or on the boundary of the rectangle."""
    centre, rot, half = _frame(obstacle, t_s)
    local = _to_local(points_m, centre, rot)
    return np.all(np.abs(local) <= half, axis=1)


def distance_to_rect(obstacle: Obstacle, t_s: float, points_m) -> np.ndarray:
    """(P,) signed distance [m] from each point to the rectangle's boundary (< 0 inside)."""
    centre, rot, half = _frame(obstacle, t_s)
    local = np.abs(_to_local(points_m, centre, rot)) - half
    outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
    inside = np.minimum(np.max(local, axis=1), 0.0)
    return outside + inside


def segments_intersect_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> np.ndarray:
    """(S,) bool: closed segment a[s]-b[s] meets the closed rectangle (Liang-Barsky, batched)."""
    centre, rot, half = _frame(obstacle, t_s)
    a = _to_local(a_m, centre, rot)
    d = _to_local(b_m, centre, rot) - a
    t0 = np.zeros(a.shape[0])
    t1 = np.ones(a.shape[0])
    ok = np.ones(a.shape[0], dtype=bool)
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            p = sign * d[:, axis]
            q = half[axis] - sign * a[:, axis]
            zero = p == 0.0
            ok &= ~(zero & (q < 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
            t0 = np.where(~zero & (p < 0.0), np.maximum(t0, r), t0)
            t1 = np.where(~zero & (p > 0.0), np.minimum(t1, r), t1)
    return ok & (t0 <= t1)


def segment_intersects_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> bool:
    """True iff the closed segment a-b [m] meets the closed rectangle at ``t_s``."""
    return bool(segments_intersect_rect(obstacle, t_s, np.reshape(a_m, (1, 2)),
                                        np.reshape(b_m, (1, 2)))[0])


def segment_distance_to_rect(obstacle: Obstacle, t_s: float, a_m, b_m) -> np.ndarray:
    """(S,) distance [m] between segments a[s]-b[s] and the filled rectangle (0 if they meet)."""
    a = np.asarray(a_m, dtype=float).reshape(-1, 2)
    b = np.asarray(b_m, dtype=float).reshape(-1, 2)
    hit = segments_intersect_rect(obstacle, t_s, a, b)
    da = np.maximum(distance_to_rect(obstacle, t_s, a), 0.0)
    db = np.maximum(distance_to_rect(obstacle, t_s, b), 0.0)
    corners = obstacle.corners_at(t_s)  # (4, 2)
    d = b - a
    dd = np.maximum(np.einsum("si,si->s", d, d), 1e-300)
    rel = corners[None, :, :] - a[:, None, :]  # (S, 4, 2)
    u = np.clip(np.einsum("sci,si->sc", rel, d) / dd[:, None], 0.0, 1.0)
    foot = a[:, None, :] + u[..., None] * d[:, None, :]
    dc = np.min(np.linalg.norm(foot - corners[None], axis=2), axis=1)
    out = np.minimum(np.minimum(da, db), dc)
    return np.where(hit, 0.0, out)


def segment_distance_scalar(obstacle: Obstacle, t_s: float, a_m, b_m) -> float:
    """:func:`segment_distance_to_rect` for one segment, in plain floats (fast for one call)."""
    c, s = math.cos(obstacle.rotation_rad), math.sin(obstacle.rotation_rad)
    cen = obstacle.center_at(t_s)
    hx, hy = 0.5 * float(obstacle.size_m[0]), 0.5 * float(obstacle.size_m[1])
    ax, ay = float(a_m[0]) - cen[0], float(a_m[1]) - cen[1]
    bx, by = float(b_m[0]) - cen[0], float(b_m[1]) - cen[1]
    ax, ay = c * ax + s * ay, -s * ax + c * ay
    bx, by = c * bx + s * by, -s * bx + c * by
    dx, dy = bx - ax, by - ay
    t0, t1 = 0.0, 1.0
    hit = True
    for p, q in ((-dx, hx + ax), (dx, hx - ax), (-dy, hy + ay), (dy, hy - ay)):
        if p == 0.0:
            if q < 0.0:
                hit = False
                break
            continue
        r = q / p
        if p < 0.0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            hit = False
            break
    if hit:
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


def _planes_local(local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hyperplanes in the rectangle's frame for local points (K, 2): normal (K, 2), contact q.

    ``half`` is (2,) or one half size per point (K, 2).
    """
    half = np.broadcast_to(half, local.shape)
    clipped = np.clip(local, -half, half)
    diff = clipped - local
    dist = np.hypot(diff[:, 0], diff[:, 1])
    outside = dist > 1e-12
    normal = np.zeros_like(local)
    normal[outside] = diff[outside] / dist[outside, None]
    q = clipped.copy()
    # inside (or on the boundary): the face it is least deep behind
    ins = ~outside
    if np.any(ins):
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


def hyperplanes_many(
    obstacles: Sequence[Obstacle],
    times_s: np.ndarray,
    points_m: np.ndarray,
    *,
    heading: np.ndarray | None = None,
    tilt_rad: float = 0.0,
    tie_band: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hyperplanes` for several obstacles at once: normals (O, K, 2), offsets (O, K)."""
    n_o = len(obstacles)
    times = np.asarray(times_s, dtype=float).reshape(-1)
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    K = pts.shape[0]
    if n_o == 0:
        return np.zeros((0, K, 2)), np.zeros((0, K))
    ang = np.array([ob.rotation_rad for ob in obstacles])
    cs, sn = np.cos(ang), np.sin(ang)
    half = np.array([0.5 * ob.size_m for ob in obstacles])  # (O, 2)
    c0 = np.array([ob.center_m for ob in obstacles])
    vel = np.array([ob.velocity_mps for ob in obstacles])
    tref = np.array([ob.t_ref_s for ob in obstacles])
    centres = c0[:, None, :] + vel[:, None, :] * (times[None, :, None] - tref[:, None, None])
    d = pts[None, :, :] - centres  # (O, K, 2)
    # local = R^T d with R = [[c, -s], [s, c]]
    lx = cs[:, None] * d[..., 0] + sn[:, None] * d[..., 1]
    ly = -sn[:, None] * d[..., 0] + cs[:, None] * d[..., 1]
    local = np.stack([lx, ly], axis=-1).reshape(-1, 2)
    half_rows = np.repeat(half, K, axis=0)
    normal, q = _planes_local(local, half_rows)
    if heading is not None and tilt_rad > 0.0:
        hw = np.asarray(heading, dtype=float).reshape(-1, 2)
        hx = cs[:, None] * hw[None, :, 0] + sn[:, None] * hw[None, :, 1]
        hy = -sn[:, None] * hw[None, :, 0] + cs[:, None] * hw[None, :, 1]
        hl = np.stack([hx, hy], axis=-1).reshape(-1, 2)
        hn = np.hypot(hl[:, 0], hl[:, 1])
        hl = hl / np.maximum(hn, 1e-12)[:, None]
        on_face = (np.abs(normal[:, 0]) == 1.0) | (np.abs(normal[:, 1]) == 1.0)
        head_on = on_face & (hn > 1e-9) & (hl[:, 0] * normal[:, 0] + hl[:, 1] * normal[:, 1] > 0.5)
        if np.any(head_on):
            idx = np.nonzero(head_on)[0]
            n0 = normal[idx]
            tang = np.column_stack([-n0[:, 1], n0[:, 0]])  # along the face
            along_axis = np.where(np.abs(n0[:, 0]) == 1.0, 1, 0)
            h_t = half_rows[idx, along_axis]
            qi = q[idx]
            s_t = qi[:, 0] * tang[:, 0] + qi[:, 1] * tang[:, 1]  # contact along the face
            left = np.column_stack([-hl[idx, 1], hl[idx, 0]])
            side = np.where(tang[:, 0] * left[:, 0] + tang[:, 1] * left[:, 1] >= 0.0, 1.0, -1.0)
            side = np.where(np.abs(s_t) > tie_band * h_t, np.sign(s_t), side)
            esc = side[:, None] * tang  # direction of escape along the face
            face_pt = n0 * (qi[:, 0] * n0[:, 0] + qi[:, 1] * n0[:, 1])[:, None]
            normal[idx] = np.cos(tilt_rad) * n0 - np.sin(tilt_rad) * esc
            q[idx] = face_pt + esc * h_t[:, None]
    normal = normal.reshape(n_o, K, 2)
    q = q.reshape(n_o, K, 2)
    # back to the world frame: n_w = R n, offset = n_l . q_l + n_w . centre
    nwx = cs[:, None] * normal[..., 0] - sn[:, None] * normal[..., 1]
    nwy = sn[:, None] * normal[..., 0] + cs[:, None] * normal[..., 1]
    offsets = (normal[..., 0] * q[..., 0] + normal[..., 1] * q[..., 1]
               + nwx * centres[..., 0] + nwy * centres[..., 1])
    return np.stack([nwx, nwy], axis=-1), offsets


def predicted_obstacles(
    obstacles: Sequence[Obstacle], t0_s: float, ts_s: float, horizon: int
) -> np.ndarray:
    """Centres (n_obstacles, horizon + 1, 2) [m] at t0 + k ts, k = 0..horizon."""
    times = t0_s + ts_s * np.arange(horizon + 1)
    out = np.empty((len(obstacles), horizon + 1, 2))
    for i, ob in enumerate(obstacles):
        out[i] = ob.center_m[None, :] + ob.velocity_mps[None, :] * (times[:, None] - ob.t_ref_s)
    return out


def line_of_sight(a_m, b_m, obstacles: Sequence[Obstacle], t_s: float) -> bool:
    """True iff the segment a-b crosses no radio-blocking obstacle at ``t_s``."""
    return not any(
        ob.blocks_radio and segment_intersects_rect(ob, t_s, a_m, b_m) for ob in obstacles
    )
