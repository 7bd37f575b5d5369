"""Homology classes of plans: the swept-angle class key and the paper's scalar H-signature.

The key (what agents compare and put on the wire) is the vector of integer winding numbers of
a closed loop around one point xi_l inside each obstacle, kept sparse:
``((obstacle_id, winding), ...)`` for the non-zero ones, sorted by id. The loop is the path
followed by the straight segment from its end back to its start.

Virtual segments. Some segments of the loop are not flown: the connection from the reference
start to the plan, from the plan to the reference end, and the closing segment. Where such a
segment passes within ``margin_m`` of an obstacle's point xi (through its middle, typically
when a tower sits on the straight line to the goal), we take it to pass that obstacle on one
fixed side, the left of the loop's axis (start -> end), whatever the exact crossing point.
Elsewhere it passes xi on the side it actually does, which for a straight segment through an
obstacle is the shorter way round (e.g. through the gap of a corridor). This makes the key
independent of small differences between agents' reference points: flown plans passing left
and right of a tower get different keys, every agent on one side gets the same key, and the
only boundary left is a virtual segment passing at exactly ``margin_m`` to the right of xi.

For grouping, each agent reports :func:`agent_class_key` (the loop from its own position,
listing only the obstacles its plan has reached) and pairs are compared with
:class:`ClassRelation`, which corrects for the agents' different start points exactly; only
radio-blocking obstacles count (:func:`key_obstacles`). No formation centre is needed, so the
relation does not change when an agent hears a different set of vehicles.

The scalar H (the paper's (11)-(12)) is computed in closed form by partial fractions, in the
world box scaled to [-1, 1] with residues in log space, cached per obstacle set. It is for
reports and small worlds only: its residues span hundreds of orders of magnitude for large
obstacle counts (see DESIGN.md), so it is never used as the key.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from onboard.world import Obstacle

TWO_PI = 2.0 * math.pi
DEFAULT_MARGIN_M = 0.5


def swept_angles(path_m, xi_m) -> np.ndarray:
    """Total signed angle [rad] (L,) the polyline (P, 2) sweeps around each point xi (L, 2)."""
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    xi = np.asarray(xi_m, dtype=float).reshape(-1, 2)
    return _segment_angles(path[:-1], path[1:], xi).sum(axis=1)


def _segment_angles(a: np.ndarray, b: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """(L, S) signed angle of each segment a[s]-b[s] seen from each xi, in (-pi, pi]."""
    ra = a[None, :, :] - xi[:, None, :]
    rb = b[None, :, :] - xi[:, None, :]
    cross = ra[..., 0] * rb[..., 1] - ra[..., 1] * rb[..., 0]
    dot = ra[..., 0] * rb[..., 0] + ra[..., 1] * rb[..., 1]
    return np.arctan2(cross, dot)


_ARRAY_CACHE: dict[tuple, tuple] = {}


def _rect_arrays(obstacles: Sequence[Obstacle], t_s: float | None):
    """(centres (L, 2) at t_s, rotations (L,), half sizes (L, 2), ids (L,)), cached per
    obstacle set (the cache holds the obstacles, so their ids stay unique)."""
    key = tuple(map(id, obstacles))
    hit = _ARRAY_CACHE.get(key)
    if hit is None:
        c0 = np.array([ob.center_m for ob in obstacles]).reshape(-1, 2)
        vel = np.array([ob.velocity_mps for ob in obstacles]).reshape(-1, 2)
        tref = np.array([ob.t_ref_s for ob in obstacles])
        rot = np.array([ob.rotation_rad for ob in obstacles])
        half = np.array([0.5 * ob.size_m for ob in obstacles]).reshape(-1, 2)
        ids = np.array([ob.obstacle_id for ob in obstacles], dtype=int)
        if len(_ARRAY_CACHE) > 64:
            _ARRAY_CACHE.clear()
        hit = _ARRAY_CACHE[key] = (tuple(obstacles), c0, vel, tref, rot, half, ids)
    _, c0, vel, tref, rot, half, ids = hit
    centres = c0 if t_s is None else c0 + vel * (t_s - tref)[:, None]
    return centres, rot, half, ids


def _segment_rect_distance(a: np.ndarray, b: np.ndarray, centres: np.ndarray, rot: np.ndarray,
                           half: np.ndarray) -> np.ndarray:
    """(L,) distance between one segment a-b and each of L rectangles (0 if they meet)."""
    c, s = np.cos(rot), np.sin(rot)

    def local(p):
        d = p[None, :] - centres
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    la, lb = local(a), local(b)
    d = lb - la
    t0 = np.zeros(len(centres))
    t1 = np.ones(len(centres))
    ok = np.ones(len(centres), dtype=bool)
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            p = sign * d[:, axis]
            q = half[:, axis] - sign * la[:, axis]
            zero = p == 0.0
            ok &= ~(zero & (q < 0.0))
            r = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
            t0 = np.where(~zero & (p < 0.0), np.maximum(t0, r), t0)
            t1 = np.where(~zero & (p > 0.0), np.minimum(t1, r), t1)
    hit = ok & (t0 <= t1)

    def box_dist(p):
        return np.linalg.norm(np.maximum(np.abs(p) - half, 0.0), axis=1)

    best = np.minimum(box_dist(la), box_dist(lb))
    dd = max(float(d[0] @ d[0]), 1e-300)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            corner = np.column_stack([sx * half[:, 0], sy * half[:, 1]])
            u = np.clip(np.einsum("li,li->l", corner - la, d) / dd, 0.0, 1.0)
            foot = la + u[:, None] * d
            best = np.minimum(best, np.linalg.norm(foot - corner, axis=1))
    return np.where(hit, 0.0, best)


def class_key(path_m, obstacles: Sequence[Obstacle] | np.ndarray, ids: Sequence[int] | None = None,
              *, virtual: Sequence[int] | None = (), margin_m: float = DEFAULT_MARGIN_M,
              t_s: float | None = None, axis_m=None) -> tuple[tuple[int, int], ...]:
    """Sparse winding numbers ((obstacle_id, winding), ...) of path + closing segment.

    ``obstacles``: Obstacle objects (xi = their centre at ``t_s``, or at their reference time
    if ``t_s`` is None; ids = obstacle_id) or an array of points xi (L, 2) with ``ids``
    (default 0..L-1; the margin test then uses the distance to the point). ``virtual``: indices
    s of the path's segments path[s] -> path[s+1] that are not flown; the closing segment is
    always virtual (``virtual=None`` makes every segment virtual). ``axis_m`` (2,) fixes the
    side virtual segments take round obstacles they pass through (its left); default: from the
    path's start to its end. See the module docstring.
    """
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    if path.shape[0] < 2:
        return ()
    if isinstance(obstacles, np.ndarray) or (len(obstacles) and not isinstance(obstacles[0], Obstacle)):
        xi = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        idarr = np.arange(len(xi)) if ids is None else np.asarray(ids, dtype=int)
        rects = None
    else:
        if len(obstacles) == 0:
            return ()
        xi, rot, half, own_ids = _rect_arrays(obstacles, t_s)
        idarr = own_ids if ids is None else np.asarray(ids)
        rects = (rot, half)
    # prune obstacles outside the loop's bounding box (+ margin): their winding is zero
    lo = path.min(axis=0) - margin_m
    hi = path.max(axis=0) + margin_m
    reach = np.zeros(len(xi)) if rects is None else np.hypot(rects[1][:, 0], rects[1][:, 1])
    keep = np.all((xi + reach[:, None] >= lo) & (xi - reach[:, None] <= hi), axis=1)
    if not np.any(keep):
        return ()
    xi = xi[keep]
    idarr = idarr[keep]
    if rects is not None:
        rects = (rects[0][keep], rects[1][keep])
    a = np.vstack([path[:-1], path[-1:]])
    b = np.vstack([path[1:], path[:1]])
    phi = _segment_angles(a, b, xi)  # (L, S)
    n_seg = a.shape[0]
    axis = path[-1] - path[0] if axis_m is None else np.asarray(axis_m, dtype=float).reshape(2)
    left = np.array([-axis[1], axis[0]])
    if virtual is None:
        vset = list(range(n_seg))
    else:
        vset = sorted({int(v) % n_seg for v in virtual} | {n_seg - 1})
    for s in vset:
        d = b[s] - a[s]
        if float(d @ d) < 1e-24:
            continue
        dd = float(d @ d)
        u = np.clip(((xi - a[s]) @ d) / dd, 0.0, 1.0)
        dist = np.linalg.norm(a[s] + u[:, None] * d - xi, axis=1)
        near = dist <= margin_m
        if not np.any(near):
            continue
        xi_right = (d[0] * left[1] - d[1] * left[0]) >= 0.0  # left of axis is left of d
        col = phi[near, s]
        if xi_right:
            col = np.where(col <= 0.0, col, col - TWO_PI)
        else:
            col = np.where(col >= 0.0, col, col + TWO_PI)
        phi[near, s] = col
    wind = np.rint(phi.sum(axis=1) / TWO_PI).astype(int)
    nz = np.nonzero(wind)[0]
    return tuple(sorted((int(idarr[k]), int(wind[k])) for k in nz))


def plan_path(formation_center_m, plan_positions_m, goal_center_m) -> np.ndarray:
    """The closed-up path of DESIGN.md: (reference start) -> plan -> (reference end), (P, 2)."""
    return np.vstack([np.reshape(formation_center_m, (1, 2)),
                      np.asarray(plan_positions_m, dtype=float).reshape(-1, 2),
                      np.reshape(goal_center_m, (1, 2))])


def plan_class_key(ref_start_m, plan_positions_m, ref_end_m, obstacles: Sequence[Obstacle], *,
                   t_s: float | None = None, margin_m: float = DEFAULT_MARGIN_M, axis_m=None
                   ) -> tuple[tuple[int, int], ...]:
    """Class key of a plan closed up by :func:`plan_path`; the two connections are virtual."""
    path = plan_path(ref_start_m, plan_positions_m, ref_end_m)
    n = path.shape[0]
    return class_key(path, obstacles, virtual=(0, n - 2), margin_m=margin_m, t_s=t_s,
                     axis_m=axis_m)


DEFAULT_DECIDE_M = 3.0


def key_obstacles(obstacles: Sequence[Obstacle], *, blocking_only: bool = True
                  ) -> tuple[Obstacle, ...]:
    """Obstacles the grouping's class key is computed over.

    Radio-blocking ones only by default: a formation must split when its plans pass on both
    sides of an obstacle that will cut its links (the paper's tower), while it may pass a
    wall or a crossing obstacle on either side without splitting, as the agents keep hearing
    each other round it. With no radio-blocking obstacle at all, every obstacle counts.
    """
    blocking = tuple(ob for ob in obstacles if ob.blocks_radio)
    if blocking_only and blocking:
        return blocking
    return tuple(obstacles)


def agent_class_key(plan_positions_m, goal_center_m, obstacles: Sequence[Obstacle], *,
                    axis_m, t_s: float | None = None, margin_m: float = DEFAULT_MARGIN_M,
                    decide_m: float = DEFAULT_DECIDE_M) -> tuple[tuple[int, int], ...]:
    """The key an agent reports for its plan (rows from its own position at k = 0).

    The loop is (its position) -> plan -> mission goal centre -> straight back to its position;
    plan rows are flown, the other two segments are virtual; ``axis_m`` is the mission axis
    (goal centre - start centre), the same for all agents.

    Only obstacles the plan has *decided* about appear in the key: those whose front (along
    the mission axis) the flown plan reaches to within ``decide_m``, and every obstacle
    behind that. Their winding is listed even when it is zero, so the key is
    ((obstacle_id, winding), ...) for the obstacles the plan is passing, sorted by id; an
    obstacle absent from the key is still ahead of the plan's reach, and a plan cannot be in a
    different class from another one because of it. This keeps a formation from splitting
    because of where the straight tails to the goal happen to cross an obstacle tens of metres
    ahead, and makes all agents of one side decide before the group splits.

    Two agents' keys are compared with :class:`ClassRelation`.
    """
    plan = np.asarray(plan_positions_m, dtype=float).reshape(-1, 2)
    ax = np.asarray(axis_m, dtype=float).reshape(2)
    ax = ax / max(float(np.hypot(ax[0], ax[1])), 1e-12)
    reach = float(np.max(plan @ ax))
    obs = [ob for ob in obstacles
           if float(np.min(ob.corners_at(ob.t_ref_s if t_s is None else t_s) @ ax)) - decide_m
           <= reach]
    if not obs:
        return ()
    path = np.vstack([plan, np.reshape(goal_center_m, (1, 2))])
    n = path.shape[0]
    nz = dict(class_key(path, obs, virtual=(n - 2,), margin_m=margin_m, t_s=t_s, axis_m=axis_m))
    return tuple(sorted((ob.obstacle_id, nz.get(ob.obstacle_id, 0)) for ob in obs))


def key_difference(a: Sequence[tuple[int, int]], b: Sequence[tuple[int, int]]) -> dict[int, int]:
    """Sparse a - b of two keys (non-zero entries only)."""
    out: dict[int, int] = {}
    for oid, w in a:
        out[int(oid)] = out.get(int(oid), 0) + int(w)
    for oid, w in b:
        out[int(oid)] = out.get(int(oid), 0) - int(w)
    return {k: v for k, v in out.items() if v != 0}


class ClassRelation:
    """Whether two agents' plans are in one homology class, from their keys and positions.

    With K_i the key of agent i's loop (:func:`agent_class_key`) and T the triangle
    p_j -> goal -> p_i -> p_j (all virtual), the loop p_i -> plan_i -> goal -> plan_j reversed
    -> p_j -> p_i winds round obstacle l  K_i(l) - K_j(l) - W_T(l) times; the plans are in one
    class iff that is zero for every obstacle both keys list (both plans have decided about
    it). Using each agent's own position (not a formation centre that differs between agents)
    keeps the relation exact and stable while a group passes an obstacle; the joining segment
    p_j -> p_i is a clear line of sight whenever the two hear each other, so it never passes
    through a radio-blocking tower.
    """

    def __init__(self, goal_center_m, obstacles: Sequence[Obstacle], *, axis_m,
                 t_s: float | None = None, margin_m: float = DEFAULT_MARGIN_M) -> None:
        self.goal = np.asarray(goal_center_m, dtype=float).reshape(2)
        self.obstacles = tuple(obstacles)
        self.axis = np.asarray(axis_m, dtype=float).reshape(2)
        self.t_s = t_s
        self.margin = float(margin_m)

    def triangle(self, pos_i, pos_j) -> dict[int, int]:
        path = np.vstack([np.reshape(pos_j, (1, 2)), self.goal[None, :], np.reshape(pos_i, (1, 2))])
        return dict(class_key(path, self.obstacles, virtual=None, margin_m=self.margin,
                              t_s=self.t_s, axis_m=self.axis))

    def same(self, key_i, pos_i, key_j, pos_j) -> bool:
        ki, kj = dict(key_i), dict(key_j)
        common = set(ki) & set(kj)
        if not common:
            return True
        tri = self.triangle(pos_i, pos_j)
        return all(ki[k] - kj[k] == tri.get(k, 0) for k in common)


# ---------------------------------------------------------------- the scalar H-signature

_RESIDUE_CACHE: dict[bytes, tuple] = {}


def _scaled(z: np.ndarray, centre: complex, scale: float) -> np.ndarray:
    return (z - centre) / scale


def _residues(xi_c: np.ndarray, bl_c: complex, tr_c: complex):
    """Log-residues of F(z) = f0(z) / prod (z - xi) and its polynomial part (scaled coords)."""
    key = xi_c.tobytes() + np.array([bl_c, tr_c]).tobytes()
    hit = _RESIDUE_CACHE.get(key)
    if hit is not None:
        return hit
    L = len(xi_c)
    diff = xi_c[:, None] - xi_c[None, :]
    np.fill_diagonal(diff, 1.0)
    f0 = (xi_c - bl_c) ** 2 * (xi_c - tr_c) ** 2
    with np.errstate(divide="ignore"):
        log_a = np.log(f0.astype(complex)) - np.sum(np.log(diff.astype(complex)), axis=1)
    # polynomial part of f0 / prod(z - xi) when deg f0 = 4 >= L
    f0_poly = np.polymul(np.polymul([1.0, -bl_c], [1.0, -bl_c]),
                         np.polymul([1.0, -tr_c], [1.0, -tr_c]))
    den = np.poly(xi_c) if L else np.array([1.0 + 0j])
    quot, _ = np.polydiv(f0_poly, den)
    quot_int = np.polyint(quot) if L <= 4 else np.array([0.0 + 0j])
    out = (log_a, quot_int)
    if len(_RESIDUE_CACHE) > 256:
        _RESIDUE_CACHE.clear()
    _RESIDUE_CACHE[key] = out
    return out


def world_scaling(bottom_left, top_right) -> tuple[complex, float]:
    """(centre, scale) mapping the world box to [-1, 1] along its longer side."""
    bl = np.asarray(bottom_left, dtype=float)
    tr = np.asarray(top_right, dtype=float)
    c = 0.5 * (bl + tr)
    return complex(c[0], c[1]), 0.5 * float(np.max(tr - bl))


def h_scalar(path_m, xi_m, bottom_left, top_right) -> complex:
    """The paper's H-signature of an open path, in world-box-scaled coordinates.

    H = integral over the path of F(z) dz, F(z) = f0(z) / prod_l (z - xi_l) and
    f0 = (z - BL)^2 (z - TR)^2, with z scaled by :func:`world_scaling`. By partial fractions
    H = sum_l A_l (ln|z_e - xi_l| - ln|z_s - xi_l| + i theta_l) (+ the integral of the
    polynomial part when there are at most four obstacles), theta_l the angle the path sweeps
    around xi_l. May overflow to inf/nan for very many obstacles; report only.
    """
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    xi = np.asarray(xi_m, dtype=float).reshape(-1, 2)
    centre, scale = world_scaling(bottom_left, top_right)
    zc = _scaled(path[:, 0] + 1j * path[:, 1], centre, scale)
    xc = _scaled(xi[:, 0] + 1j * xi[:, 1], centre, scale)
    bl = _scaled(complex(*np.asarray(bottom_left, dtype=float)), centre, scale)
    tr = _scaled(complex(*np.asarray(top_right, dtype=float)), centre, scale)
    log_a, quot_int = _residues(xc, bl, tr)
    theta = swept_angles(np.column_stack([zc.real, zc.imag]), np.column_stack([xc.real, xc.imag]))
    lnr = np.log(np.abs(zc[-1] - xc)) - np.log(np.abs(zc[0] - xc))
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.sum(np.exp(log_a) * (lnr + 1j * theta))
    total += np.polyval(quot_int, zc[-1]) - np.polyval(quot_int, zc[0])
    return complex(total)


def h_scalar_quadrature(path_m, xi_m, bottom_left, top_right, points_per_segment: int = 64
                        ) -> complex:
    """Numeric Gauss-Legendre quadrature of the same integral (for tests on small worlds)."""
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    xi = np.asarray(xi_m, dtype=float).reshape(-1, 2)
    centre, scale = world_scaling(bottom_left, top_right)
    zc = _scaled(path[:, 0] + 1j * path[:, 1], centre, scale)
    xc = _scaled(xi[:, 0] + 1j * xi[:, 1], centre, scale)
    bl = _scaled(complex(*np.asarray(bottom_left, dtype=float)), centre, scale)
    tr = _scaled(complex(*np.asarray(top_right, dtype=float)), centre, scale)
    nodes, weights = np.polynomial.legendre.leggauss(points_per_segment)
    total = 0.0 + 0.0j
    for za, zb in itertools.pairwise(zc):
        z = 0.5 * (za + zb) + 0.5 * (zb - za) * nodes
        f = (z - bl) ** 2 * (z - tr) ** 2 / np.prod(z[:, None] - xc[None, :], axis=1)
        total += np.sum(weights * f) * 0.5 * (zb - za)
    return complex(total)
