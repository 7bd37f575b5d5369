"""Rectangles of the world on numpy arrays [m; local NED x north, y east].

Every function takes an :class:`onboard.world.Obstacle` and a time ``t_s`` (moving obstacles
are evaluated at their predicted centre, constant velocity). Points are (P, 2) arrays.

Separating hyperplanes follow one convention: ``normal`` (unit, 2) points from the vehicle
towards the obstacle, the whole rectangle satisfies ``normal . x >= offset`` and the vehicle
of radius r is clear of it when ``normal . p <= offset - r``.
"""

from __future__ import annotations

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


def _planes_local(local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hyperplanes in the rectangle's frame for local points (K, 2): normal (K, 2), contact q."""
    clipped = np.clip(local, -half, half)
    diff = clipped - local
    dist = np.linalg.norm(diff, axis=1)
    outside = dist > 1e-12
    normal = np.zeros_like(local)
    normal[outside] = diff[outside] / dist[outside, None]
    q = clipped.copy()
    # inside (or on the boundary): the face it is least deep behind
    ins = ~outside
    if np.any(ins):
        depth = half - np.abs(local[ins])  # (Ki, 2)
        axis = np.argmin(depth, axis=1)
        sgn = np.where(local[ins, axis] >= 0.0, 1.0, -1.0)
        n_in = np.zeros((int(ins.sum()), 2))
        n_in[np.arange(n_in.shape[0]), axis] = -sgn  # from the vehicle into the obstacle
        q_in = local[ins].copy()
        q_in[np.arange(n_in.shape[0]), axis] = sgn * half[axis]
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
    times = np.asarray(times_s, dtype=float).reshape(-1)
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    c, s = np.cos(obstacle.rotation_rad), np.sin(obstacle.rotation_rad)
    rot = np.array([[c, -s], [s, c]])
    half = 0.5 * obstacle.size_m
    centres = obstacle.center_m[None, :] + obstacle.velocity_mps[None, :] * (
        times[:, None] - obstacle.t_ref_s
    )
    local = (pts - centres) @ rot
    normal, q = _planes_local(local, half)
    if heading is not None and tilt_rad > 0.0:
        hl = np.asarray(heading, dtype=float).reshape(-1, 2) @ rot
        hn = np.linalg.norm(hl, axis=1)
        hl = hl / np.maximum(hn, 1e-12)[:, None]
        on_face = (np.abs(normal[:, 0]) == 1.0) | (np.abs(normal[:, 1]) == 1.0)
        head_on = on_face & (hn > 1e-9) & (np.einsum("ki,ki->k", hl, normal) > 0.5)
        if np.any(head_on):
            idx = np.nonzero(head_on)[0]
            n0 = normal[idx]
            tang = np.column_stack([-n0[:, 1], n0[:, 0]])  # along the face
            along_axis = np.where(np.abs(n0[:, 0]) == 1.0, 1, 0)
            h_t = half[along_axis]
            s_t = np.einsum("ki,ki->k", q[idx], tang)  # contact coordinate along the face
            left = np.column_stack([-hl[idx, 1], hl[idx, 0]])
            side = np.where(np.einsum("ki,ki->k", tang, left) >= 0.0, 1.0, -1.0)
            side = np.where(np.abs(s_t) > tie_band * h_t, np.sign(s_t), side)
            esc = side[:, None] * tang  # direction of escape along the face
            face_pt = n0 * np.einsum("ki,ki->k", q[idx], n0)[:, None]
            pivot = face_pt + esc * h_t[:, None]
            new_n = np.cos(tilt_rad) * n0 - np.sin(tilt_rad) * esc
            normal[idx] = new_n
            q[idx] = pivot
    offsets = np.einsum("ki,ki->k", normal, q) + np.einsum("ki,ki->k", normal @ rot.T, centres)
    return normal @ rot.T, offsets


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
