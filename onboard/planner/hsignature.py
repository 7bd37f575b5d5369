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
world box scaled to [-1, 1] with residues in log space (kept per obstacle set by an
:class:`ObstacleCache`). It is for reports and small worlds only: its residues span hundreds
of orders of magnitude for large obstacle counts (30 at 100 obstacles, 267 at 1000, cancelling
to within 1e-5), so in double precision it cannot tell paths apart around most obstacles of a
large world, and it is never used as the key.

Callers that compute keys step after step own an :class:`ObstacleCache` and pass it as
``cache=``; this module keeps no state of its own.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Sequence

import numpy as np

from onboard.planner import geometry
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


class ObstacleCache:
    """What the class keys and the scalar H compute once per obstacle set and then reuse.

    Owned by whoever computes keys step after step (an agent core, a harness), and passed as
    ``cache=`` to :func:`class_key`, :func:`plan_class_key`, :func:`agent_class_key`,
    :class:`ClassRelation` and :func:`h_scalar`; without one they compute everything afresh.

    - :meth:`rects`: the obstacles' arrays (:class:`geometry.RectArrays`), kept for the last
      ``size`` obstacle sets. A set is matched by its obstacles themselves: the cache holds
      them, and an :class:`Obstacle` is immutable, so the same objects in the same order are
      the same rectangles (no ``id()`` that a later object could reuse).
    - :meth:`residues`: the scalar H's residues, keyed by the value of the points and the box.
    """

    def __init__(self, size: int = 8, residue_size: int = 256) -> None:
        self.size = int(size)
        self.residue_size = int(residue_size)
        self._rects: list[tuple[tuple[Obstacle, ...], geometry.RectArrays]] = []
        self._residues: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def rects(self, obstacles: Sequence[Obstacle]) -> geometry.RectArrays:
        for held, arrays in reversed(self._rects):
            if len(held) == len(obstacles) and all(map(operator.is_, held, obstacles)):
                return arrays
        arrays = geometry.RectArrays.of(obstacles)
        self._rects.append((tuple(obstacles), arrays))
        if len(self._rects) > self.size:
            del self._rects[0]
        return arrays

    def residues(self, xi_c: np.ndarray, bl_c: complex, tr_c: complex
                 ) -> tuple[np.ndarray, np.ndarray]:
        key = xi_c.tobytes() + np.array([bl_c, tr_c]).tobytes()
        hit = self._residues.get(key)
        if hit is None:
            if len(self._residues) >= self.residue_size:
                del self._residues[next(iter(self._residues))]
            hit = self._residues[key] = _residues(xi_c, bl_c, tr_c)
        return hit


def _rects(obstacles: Sequence[Obstacle], cache: ObstacleCache | None) -> geometry.RectArrays:
    return geometry.RectArrays.of(obstacles) if cache is None else cache.rects(obstacles)


def class_key(path_m, obstacles: Sequence[Obstacle] | np.ndarray, ids: Sequence[int] | None = None,
              *, virtual: Sequence[int] | None = (), margin_m: float = DEFAULT_MARGIN_M,
              t_s: float | None = None, axis_m=None, cache: ObstacleCache | None = None
              ) -> tuple[tuple[int, int], ...]:
    """Sparse winding numbers ((obstacle_id, winding), ...) of path + closing segment.

    ``obstacles``: Obstacle objects (xi = their centre at ``t_s``, or at their reference time
    if ``t_s`` is None; ids = obstacle_id) or an array of points xi (L, 2) with ``ids``
    (default 0..L-1; the margin test then uses the distance to the point). ``virtual``: indices
    s of the path's segments path[s] -> path[s+1] that are not flown; the closing segment is
    always virtual (``virtual=None`` makes every segment virtual). ``axis_m`` (2,) fixes the
    side virtual segments take round obstacles they pass through (its left); default: from the
    path's start to its end. ``cache`` keeps the obstacles' arrays between calls. See the
    module docstring.
    """
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    if path.shape[0] < 2:
        return ()
    if isinstance(obstacles, np.ndarray) or (len(obstacles) and not isinstance(obstacles[0], Obstacle)):
        xi = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        idarr = np.arange(len(xi)) if ids is None else np.asarray(ids, dtype=int)
        return _winding_key(path, xi, np.zeros(len(xi)), idarr, virtual, margin_m, axis_m)
    if len(obstacles) == 0:
        return ()
    rects = _rects(obstacles, cache)
    idarr = rects.ids if ids is None else np.asarray(ids)
    return _winding_key(path, rects.centers_at(t_s), rects.radius_m, idarr, virtual, margin_m,
                        axis_m)


def _winding_key(path: np.ndarray, xi: np.ndarray, reach: np.ndarray, idarr: np.ndarray,
                 virtual: Sequence[int] | None, margin_m: float, axis_m
                 ) -> tuple[tuple[int, int], ...]:
    """:func:`class_key` of a path (P >= 2, 2) round points xi (L, 2) of obstacles reaching
    ``reach`` (L,) [m] from them, with ids ``idarr`` (L,)."""
    # prune obstacles outside the loop's bounding box (+ margin): their winding is zero
    lo = path.min(axis=0) - margin_m
    hi = path.max(axis=0) + margin_m
    keep = np.all((xi + reach[:, None] >= lo) & (xi - reach[:, None] <= hi), axis=1)
    if not np.any(keep):
        return ()
    xi = xi[keep]
    idarr = idarr[keep]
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
    """The closed-up path (reference start) -> plan -> (reference end), (P, 2)."""
    return np.vstack([np.reshape(formation_center_m, (1, 2)),
                      np.asarray(plan_positions_m, dtype=float).reshape(-1, 2),
                      np.reshape(goal_center_m, (1, 2))])


def plan_class_key(ref_start_m, plan_positions_m, ref_end_m, obstacles: Sequence[Obstacle], *,
                   t_s: float | None = None, margin_m: float = DEFAULT_MARGIN_M, axis_m=None,
                   cache: ObstacleCache | None = None) -> tuple[tuple[int, int], ...]:
    """Class key of a plan closed up by :func:`plan_path`; the two connections are virtual."""
    path = plan_path(ref_start_m, plan_positions_m, ref_end_m)
    n = path.shape[0]
    return class_key(path, obstacles, virtual=(0, n - 2), margin_m=margin_m, t_s=t_s,
                     axis_m=axis_m, cache=cache)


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
                    decide_m: float = DEFAULT_DECIDE_M, cache: ObstacleCache | None = None
                    ) -> tuple[tuple[int, int], ...]:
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

    Two agents' keys are compared with :class:`ClassRelation`; ``cache`` keeps the obstacles'
    arrays between calls.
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
    nz = dict(class_key(path, obs, virtual=(n - 2,), margin_m=margin_m, t_s=t_s, axis_m=axis_m,
                        cache=cache))
    return tuple(sorted((ob.obstacle_id, nz.get(ob.obstacle_id, 0)) for ob in obs))


def key_difference(a: Sequence[tuple[int, int]], b: Sequence[tuple[int, int]]) -> dict[int, int]:
    """Sparse a - b of two keys (non-zero entries only)."""
    out: dict[int, int] = {}
    for oid, w in a:
        out[int(oid)] = out.get(int(oid), 0) + int(w)
    for oid, w in b:
        out[int(oid)] = out.get(int(oid), 0) - int(w)
    return {k: v for k, v in out.items() if v != 0}


#: up to this many obstacles a triangle's winding is computed on Python floats (a loop of three
#: segments round one or two towers costs tens of numpy calls on arrays of a few numbers)
SCALAR_MAX = 8


_ScalarRects = tuple[tuple[float, float, float, int], ...]  # (x_m, y_m, reach_m, id) each


def _scalar_rects(xi: np.ndarray, reach: np.ndarray, ids: np.ndarray) -> _ScalarRects:
    """A :class:`ClassRelation`'s obstacle points, reaches and ids as Python numbers."""
    return tuple((float(x), float(y), float(r), int(k))
                 for (x, y), r, k in zip(xi, reach, ids, strict=True))


def _triangle_key(rects: _ScalarRects, p0, p1, p2, margin_m: float, axis_m) -> dict[int, int]:
    """:func:`_winding_key` of the closed loop p0 -> p1 -> p2 -> p0 with every segment virtual,
    on Python floats: the same rules (bounding-box pruning, the margin's side rule for a
    segment passing within ``margin_m`` of a point, rounding of the swept angle), the same
    keys (``tests/unit/test_hsignature_fast.py`` compares them on random loops)."""
    xs = (float(p0[0]), float(p1[0]), float(p2[0]))
    ys = (float(p0[1]), float(p1[1]), float(p2[1]))
    lo_x, hi_x = min(xs) - margin_m, max(xs) + margin_m
    lo_y, hi_y = min(ys) - margin_m, max(ys) + margin_m
    ax0, ax1 = float(axis_m[0]), float(axis_m[1])
    left0, left1 = -ax1, ax0
    segs = []
    for s in range(3):
        a0, a1, b0, b1 = xs[s], ys[s], xs[(s + 1) % 3], ys[(s + 1) % 3]
        d0, d1 = b0 - a0, b1 - a1
        segs.append((a0, a1, b0, b1, d0, d1, d0 * d0 + d1 * d1, (d0 * left1 - d1 * left0) >= 0.0))
    out: dict[int, int] = {}
    for x, y, r, oid in rects:
        if not (x + r >= lo_x and y + r >= lo_y and x - r <= hi_x and y - r <= hi_y):
            continue
        total = 0.0
        for a0, a1, b0, b1, d0, d1, dd, xi_right in segs:
            ra0, ra1 = a0 - x, a1 - y
            rb0, rb1 = b0 - x, b1 - y
            phi = math.atan2(ra0 * rb1 - ra1 * rb0, ra0 * rb0 + ra1 * rb1)
            if dd >= 1e-24:
                u = min(max(((x - a0) * d0 + (y - a1) * d1) / dd, 0.0), 1.0)
                e0, e1 = a0 + u * d0 - x, a1 + u * d1 - y
                if math.sqrt(e0 * e0 + e1 * e1) <= margin_m:
                    if xi_right and phi > 0.0:
                        phi -= TWO_PI
                    elif not xi_right and phi < 0.0:
                        phi += TWO_PI
            total += phi
        w = round(total / TWO_PI)
        if w:
            out[oid] = int(w)
    return out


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

    The relation computes the obstacles' arrays once, on its first triangle (from ``cache``
    when given).
    """

    def __init__(self, goal_center_m, obstacles: Sequence[Obstacle], *, axis_m,
                 t_s: float | None = None, margin_m: float = DEFAULT_MARGIN_M,
                 cache: ObstacleCache | None = None) -> None:
        self.goal = np.asarray(goal_center_m, dtype=float).reshape(2)
        self.obstacles = tuple(obstacles)
        self.axis = np.asarray(axis_m, dtype=float).reshape(2)
        self.t_s = t_s
        self.margin = float(margin_m)
        self._cache = cache
        self._rects: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # xi, reach, ids
        self._scalar: _ScalarRects | None = None

    def triangle(self, pos_i, pos_j) -> dict[int, int]:
        """Winding numbers {obstacle_id: w} (non-zero only) of p_j -> goal -> p_i -> p_j."""
        if not self.obstacles:
            return {}
        if self._rects is None:
            rects = _rects(self.obstacles, self._cache)
            self._rects = (rects.centers_at(self.t_s), rects.radius_m, rects.ids)
            self._scalar = _scalar_rects(*self._rects) if len(rects) <= SCALAR_MAX else None
        if self._scalar is not None:
            return _triangle_key(self._scalar, pos_j, self.goal, pos_i, self.margin, self.axis)
        path = np.vstack([np.reshape(pos_j, (1, 2)), self.goal[None, :], np.reshape(pos_i, (1, 2))])
        return dict(_winding_key(path, *self._rects, None, self.margin, self.axis))

    def same(self, key_i, pos_i, key_j, pos_j) -> bool:
        ki, kj = dict(key_i), dict(key_j)
        common = set(ki) & set(kj)
        if not common:
            return True
        tri = self.triangle(pos_i, pos_j)
        return all(ki[k] - kj[k] == tri.get(k, 0) for k in common)


# ---------------------------------------------------------------- the scalar H-signature

def _scaled(z: np.ndarray, centre: complex, scale: float) -> np.ndarray:
    return (z - centre) / scale


def _scaled_inputs(path_m, xi_m, bottom_left, top_right):
    """(path (P,), points xi (L,), BL, TR) as complex numbers scaled by :func:`world_scaling`."""
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    xi = np.asarray(xi_m, dtype=float).reshape(-1, 2)
    centre, scale = world_scaling(bottom_left, top_right)
    zc = _scaled(path[:, 0] + 1j * path[:, 1], centre, scale)
    xc = _scaled(xi[:, 0] + 1j * xi[:, 1], centre, scale)
    bl = _scaled(complex(*np.asarray(bottom_left, dtype=float)), centre, scale)
    tr = _scaled(complex(*np.asarray(top_right, dtype=float)), centre, scale)
    return zc, xc, bl, tr


def _residues(xi_c: np.ndarray, bl_c: complex, tr_c: complex) -> tuple[np.ndarray, np.ndarray]:
    """Log-residues of F(z) = f0(z) / prod (z - xi) and its polynomial part (scaled coords)."""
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
    return log_a, quot_int


def world_scaling(bottom_left, top_right) -> tuple[complex, float]:
    """(centre, scale) mapping the world box to [-1, 1] along its longer side."""
    bl = np.asarray(bottom_left, dtype=float)
    tr = np.asarray(top_right, dtype=float)
    c = 0.5 * (bl + tr)
    return complex(c[0], c[1]), 0.5 * float(np.max(tr - bl))


def h_scalar(path_m, xi_m, bottom_left, top_right, *, cache: ObstacleCache | None = None
             ) -> complex:
    """The paper's H-signature of an open path, in world-box-scaled coordinates.

    H = integral over the path of F(z) dz, F(z) = f0(z) / prod_l (z - xi_l) and
    f0 = (z - BL)^2 (z - TR)^2, with z scaled by :func:`world_scaling`. By partial fractions
    H = sum_l A_l (ln|z_e - xi_l| - ln|z_s - xi_l| + i theta_l) (+ the integral of the
    polynomial part when there are at most four obstacles), theta_l the angle the path sweeps
    around xi_l. May overflow to inf/nan for very many obstacles; report only. ``cache`` keeps
    the residues per obstacle set.
    """
    zc, xc, bl, tr = _scaled_inputs(path_m, xi_m, bottom_left, top_right)
    log_a, quot_int = _residues(xc, bl, tr) if cache is None else cache.residues(xc, bl, tr)
    theta = swept_angles(np.column_stack([zc.real, zc.imag]), np.column_stack([xc.real, xc.imag]))
    lnr = np.log(np.abs(zc[-1] - xc)) - np.log(np.abs(zc[0] - xc))
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.sum(np.exp(log_a) * (lnr + 1j * theta))
    total += np.polyval(quot_int, zc[-1]) - np.polyval(quot_int, zc[0])
    return complex(total)


def h_scalar_quadrature(path_m, xi_m, bottom_left, top_right, points_per_segment: int = 64
                        ) -> complex:
    """Numeric Gauss-Legendre quadrature of the same integral (for tests on small worlds)."""
    zc, xc, bl, tr = _scaled_inputs(path_m, xi_m, bottom_left, top_right)
    nodes, weights = np.polynomial.legendre.leggauss(points_per_segment)
    total = 0.0 + 0.0j
    for za, zb in itertools.pairwise(zc):
        z = 0.5 * (za + zb) + 0.5 * (zb - za) * nodes
        f = (z - bl) ** 2 * (z - tr) ** 2 / np.prod(z[:, None] - xc[None, :], axis=1)
        total += np.sum(weights * f) * 0.5 * (zb - za)
    return complex(total)
