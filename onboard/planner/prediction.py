"""Prediction (Algorithm 1, step 1): one agent's trajectory optimisation, two backends.

Both backends solve the same problem over the inputs u_0..u_{N-1} and the slacks: s_k per step
for the obstacle rows, and per other vehicle j and step two for its separation row: t_jk for
the clearance and r_jk (at most the row's age margin a_j) for the margin added because j's plan
is old:

    minimise   eta * sum_k (k+1)^2 |u_k|^2                         (the paper's input cost)
             + sum_{k=1..N} ( W_k |p_k|^2 - 2 m_k . p_k + c_k )     (goal and ADMM terms)
             + obstacle_slack_weight * sum_k (s_k^2 + s_k)
             + slack_weight * sum_jk (t_jk^2 + t_jk) + stale_slack_weight * sum_jk (r_jk^2 + r_jk)
    subject to the double integrator from (p0, v0), |a| <= a_max and |v| <= v_max (inscribed
    octagons), obstacle avoidance relaxed by s_k >= 0 and linearised separation from vehicle j
    relaxed by t_jk >= 0 and 0 <= r_jk <= a_j (the obstacle slack far stiffer, see
    ``PlannerConfig.obstacle_slack_weight``; the age margin's cheaper, see
    ``PlannerConfig.stale_slack_weight``).

Each separation row has its own slack. With one slack per step shared by the rows of every
vehicle, relaxing it as far as one neighbour's row needs (a stale neighbour whose clearance is
inflated by the age of its plan) relaxed every other neighbour's row at that step by as much,
for free: a fresh neighbour could then be approached to within the relaxation. And where a
vehicle is squeezed between a neighbour with a fresh plan and one with an old plan, equal
weights split the conflict evenly, into the fresh neighbour's real clearance; the cheaper age
margin is given up first, and all of it, before the fresh row yields anything.

The quadratic (W, m, c) is assembled by the ADMM agent: goal stage cost, terminal cost and the
augmented-Lagrangian terms of z_i and every z_{j->i}. Avoidance differs between backends:

- ``QpPredictor`` (default): for each obstacle and step the separating hyperplane is fixed
  from the linearisation plan (:func:`geometry.hyperplanes`), so the problem is a convex QP on
  a fixed sparsity, solved by CasADi ``conic`` with PIQP (OSQP / proxqp selectable). It may
  re-linearise ``hyperplane_updates`` times.
- ``IpoptPredictor``: the paper's formulation, hyperplane normals and offsets are decision
  variables (|a| <= 1, every corner on the far side, the disc on the near side), IPOPT.

Both are built once (structure fixed, parameters change) and never raise on solver failure.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from onboard.errors import SolverError
from onboard.planner import geometry
from onboard.planner.dynamics import condensed_matrices
from onboard.planner.types import PredictionResult, SolveStatus
from onboard.world import Obstacle

log = logging.getLogger(__name__)

_OCT = np.array([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0],
                 [-math.sqrt(0.5), math.sqrt(0.5)]])
_OCT_SCALE = math.cos(math.pi / 8.0)  # inscribed octagon: speed never exceeds the bound
_INF = float("inf")


@dataclass
class PredictionProblem:
    """Numeric data of one prediction. Arrays: W (N,), m (N, 2), const (float).

    ``sep_normals`` (S, N, 2) and ``sep_rhs`` (S, N) encode n . p_k >= rhs for the other
    vehicles; ``sep_active`` (S,) masks unused slots. ``obstacles`` has at most the
    predictor's number of obstacle slots; ``t0_s`` is the time of row 0; ``clearance_m`` is
    the required obstacle clearance (radius + margin); ``destination_m`` sets the headings of
    the escape tilt. ``sep_margin_m`` (S,) is the part of each separation row's right-hand side
    that is an age margin (``None``: none); it is relaxed by its own, cheaper, slack.
    """

    p0: np.ndarray
    v0: np.ndarray
    W: np.ndarray
    m: np.ndarray
    const: float
    t0_s: float
    obstacles: tuple[Obstacle, ...]
    clearance_m: float
    sep_normals: np.ndarray
    sep_rhs: np.ndarray
    sep_active: np.ndarray
    destination_m: np.ndarray
    sep_margin_m: np.ndarray | None = None

    def margins(self, count: int) -> np.ndarray:
        """The age margins [m] of the first ``count`` separation rows (zeros when unset)."""
        if self.sep_margin_m is None:
            return np.zeros(count)
        return np.maximum(np.asarray(self.sep_margin_m, dtype=float)[:count], 0.0)


class _Base:
    def __init__(self, *, horizon: int, ts_s: float, max_speed_mps: float,
                 max_accel_mps2: float, eta: float, slack_weight: float,
                 obstacle_slots: int, separation_slots: int,
                 escape_tilt_rad: float = 0.0,
                 obstacle_slack_weight: float | None = None,
                 stale_slack_weight: float | None = None) -> None:
        self.N = int(horizon)
        self.ts = float(ts_s)
        self.vmax = float(max_speed_mps)
        self.amax = float(max_accel_mps2)
        self.eta = float(eta)
        self.slack_weight = float(slack_weight)
        self.obstacle_slack_weight = float(slack_weight if obstacle_slack_weight is None
                                           else obstacle_slack_weight)
        self.stale_slack_weight = float(slack_weight if stale_slack_weight is None
                                        else stale_slack_weight)
        self.O = int(obstacle_slots)
        self.S = int(separation_slots)
        self.tilt = float(escape_tilt_rad)
        self.Bp, self.Bv = condensed_matrices(self.N, self.ts)
        self.kts = self.ts * np.arange(1, self.N + 1)
        self.r_in = self.eta * (np.arange(1, self.N + 1) ** 2)  # input weights (N,)
        self.times_rel = self.ts * np.arange(1, self.N + 1)
        # the obstacles of the latest prediction (by identity) and their arrays
        self._rects: tuple[tuple[Obstacle, ...], geometry.RectArrays] | None = None

    # ---- helpers shared by both backends
    def free_response(self, p0: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """Positions (N, 2) at k = 1..N with zero input."""
        return p0[None, :] + self.kts[:, None] * v0[None, :]

    def plan_from_inputs(self, p0, v0, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.empty((self.N + 1, 2))
        vel = np.empty((self.N + 1, 2))
        pos[0], vel[0] = p0, v0
        pos[1:] = self.free_response(p0, v0) + np.column_stack([self.Bp @ u[:, 0], self.Bp @ u[:, 1]])
        vel[1:] = v0[None, :] + np.column_stack([self.Bv @ u[:, 0], self.Bv @ u[:, 1]])
        return pos, vel

    def objective(self, prob: PredictionProblem, u: np.ndarray, s_obs: np.ndarray,
                  s_sep: np.ndarray, s_age: np.ndarray) -> float:
        pos, _ = self.plan_from_inputs(prob.p0, prob.v0, u)
        return self._objective_at(prob, u, pos, s_obs, s_sep, s_age)

    def _objective_at(self, prob: PredictionProblem, u: np.ndarray, pos: np.ndarray,
                      s_obs: np.ndarray, s_sep: np.ndarray, s_age: np.ndarray) -> float:
        """The objective at inputs ``u`` with the obstacle slacks (N,), the separation rows'
        clearance slacks and their age-margin slacks (any shape) [m]."""
        p = pos[1:]
        val = float(np.sum(self.r_in * np.sum(u * u, axis=1)))
        val += float(np.sum(prob.W * np.sum(p * p, axis=1)) - 2.0 * np.sum(prob.m * p))
        val += prob.const
        val += self.obstacle_slack_weight * float(np.sum(s_obs * s_obs + s_obs))
        val += self.slack_weight * float(np.sum(s_sep * s_sep + s_sep))
        val += self.stale_slack_weight * float(np.sum(s_age * s_age + s_age))
        return val

    def hard_violation(self, prob: PredictionProblem, u: np.ndarray, vel: np.ndarray) -> float:
        ah = self.amax * _OCT_SCALE
        vh = self.vmax * _OCT_SCALE
        va = np.max(np.abs(u @ _OCT.T)) - ah
        vv = np.max(np.abs(vel[1:] @ _OCT.T)) - vh
        return float(max(va, vv, 0.0))

    def avoidance_planes(self, prob: PredictionProblem, lin_pos: np.ndarray):
        """Planes (O, N, 2), offsets (O, N) and the active mask (O,) from a plan (N+1, 2)."""
        return self._avoidance_planes(prob, lin_pos)

    def _rects_of(self, obs: tuple[Obstacle, ...]) -> geometry.RectArrays:
        """The arrays of the obstacles ``obs``, kept while the same obstacles come back (a
        world changes far less often than the predictions run)."""
        kept = self._rects
        if kept is None or len(kept[0]) != len(obs) or any(
                a is not b for a, b in zip(kept[0], obs, strict=True)):
            kept = self._rects = (tuple(obs), geometry.RectArrays.of(obs))
        return kept[1]

    def _avoidance_planes(self, prob: PredictionProblem, lin_pos: np.ndarray):
        normals = np.zeros((self.O, self.N, 2))
        offsets = np.zeros((self.O, self.N))
        active = np.zeros(self.O, dtype=bool)
        n, b = self._used_planes(prob, lin_pos)
        normals[: len(n)] = n
        offsets[: len(n)] = b
        active[: len(n)] = True
        return normals, offsets, active

    def _used_planes(self, prob: PredictionProblem, lin_pos: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Planes (n_o, N, 2) and offsets (n_o, N) of the used obstacle slots only (the
        first n_o <= O obstacles of the problem) from a plan (N+1, 2)."""
        obs = prob.obstacles[: self.O]
        if not obs:
            return np.zeros((0, self.N, 2)), np.zeros((0, self.N))
        pts = lin_pos[1:]
        return geometry.hyperplanes_many(obs, prob.t0_s + self.times_rel, pts,
                                         heading=prob.destination_m[None, :] - pts,
                                         tilt_rad=self.tilt, rects=self._rects_of(obs))


class _Layout:
    """The sparse QP of one (obstacle rows, separation rows) count: pattern and solver."""

    def __init__(self, *, N: int, ts: float, n_obs: int, n_sep: int, amax: float, vmax: float,
                 solver: str) -> None:
        # [u_x, u_y, p_x, p_y, s_obstacles, t_(vehicle, step), r_(vehicle, step)]
        self.nv = (5 + 2 * n_sep) * N
        U = lambda k, ax: ax * N + k  # noqa: E731
        P = lambda k, ax: 2 * N + ax * N + k  # noqa: E731
        SL = lambda k: 4 * N + k  # noqa: E731
        SV = lambda j, k: (5 + j) * N + k  # noqa: E731
        SA = lambda j, k: (5 + n_sep + j) * N + k  # noqa: E731
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []

        def put(r: int, c: int, v: float) -> int:
            rows.append(r)
            cols.append(c)
            vals.append(v)
            return len(vals) - 1

        # dynamics without velocity variables (exact ZOH double integrator):
        #   p_1 - ts^2/2 u_0 = p_0 + ts v_0
        #   p_2 - 2 p_1 - ts^2/2 (u_1 + u_0) = -p_0
        #   p_{k+1} - 2 p_k + p_{k-1} - ts^2/2 (u_k + u_{k-1}) = 0
        # and v_k = (p_k - p_{k-1}) / ts + ts/2 u_{k-1} for the speed rows (p_0 given).
        r = 0
        h2 = 0.5 * ts * ts
        for ax in (0, 1):
            for k in range(N):  # row for p_{k+1}
                put(r, P(k, ax), 1.0)
                put(r, U(k, ax), -h2)
                if k >= 1:
                    put(r, P(k - 1, ax), -2.0)
                    put(r, U(k - 1, ax), -h2)
                if k >= 2:
                    put(r, P(k - 2, ax), 1.0)
                r += 1
        self.n_dyn = r
        for d in range(4):  # acceleration octagon
            for k in range(N):
                put(r, U(k, 0), _OCT[d, 0])
                put(r, U(k, 1), _OCT[d, 1])
                r += 1
        for d in range(4):  # speed octagon on v_{k+1} = (p_{k+1} - p_k) / ts + ts/2 u_k
            for k in range(N):
                for ax in (0, 1):
                    cd = _OCT[d, ax]
                    if cd == 0.0:
                        continue
                    put(r, P(k, ax), cd / ts)
                    if k >= 1:
                        put(r, P(k - 1, ax), -cd / ts)
                    put(r, U(k, ax), cd * 0.5 * ts)
                r += 1
        self.obs_row0 = r
        self.obs_idx = np.zeros((n_obs, N, 2), dtype=int)
        for o in range(n_obs):
            for k in range(N):
                self.obs_idx[o, k, 0] = put(r, P(k, 0), 0.0)
                self.obs_idx[o, k, 1] = put(r, P(k, 1), 0.0)
                put(r, SL(k), -1.0)
                r += 1
        self.sep_row0 = r
        self.sep_idx = np.zeros((n_sep, N, 2), dtype=int)
        for j in range(n_sep):
            for k in range(N):
                self.sep_idx[j, k, 0] = put(r, P(k, 0), 0.0)
                self.sep_idx[j, k, 1] = put(r, P(k, 1), 0.0)
                put(r, SV(j, k), 1.0)
                put(r, SA(j, k), 1.0)
                r += 1
        self.nr = r
        rows_a, cols_a = np.array(rows), np.array(cols)
        perm = np.lexsort((rows_a, cols_a))  # CasADi stores nonzeros column by column
        self.a_sp = ca.Sparsity.triplet(self.nr, self.nv, rows_a[perm].tolist(),
                                        cols_a[perm].tolist())
        # every nonzero is kept in CasADi's (column-major) order, so that the vector is the
        # solver's input as it is; the indices of the avoidance rows' entries follow it
        where = np.empty_like(perm)
        where[perm] = np.arange(perm.size)
        self.vals = np.array(vals)[perm]
        self.obs_idx = where[self.obs_idx]
        self.sep_idx = where[self.sep_idx]
        self.h_sp = ca.Sparsity.diag(self.nv)
        self.lba = np.zeros(self.nr)
        self.uba = np.zeros(self.nr)
        ah = amax * _OCT_SCALE
        vh = vmax * _OCT_SCALE
        a0 = self.n_dyn
        self.lba[a0:a0 + 8 * N] = -np.concatenate([np.full(4 * N, ah), np.full(4 * N, vh)])
        self.uba[a0:a0 + 8 * N] = -self.lba[a0:a0 + 8 * N]
        self.lba[self.obs_row0:self.sep_row0] = -_INF
        self.uba[self.sep_row0:] = _INF
        opts: dict = {"error_on_fail": False}
        if solver == "piqp":
            # the slack weights (up to 1e6) scale the cost far beyond the rows: without
            # scaling the cost too, PIQP has called a feasible problem primal infeasible
            opts["piqp"] = {"max_iter": 250, "verbose": False, "preconditioner_scale_cost": True}
        elif solver == "osqp":
            opts["osqp"] = {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7,
                            "max_iter": 20000, "polish": True}
        elif solver == "proxqp":
            opts["proxqp"] = {"eps_abs": 1e-8, "max_iter": 2000}
        try:
            self.solver = ca.conic("prediction_qp", solver, {"h": self.h_sp, "a": self.a_sp},
                                   opts)
        except RuntimeError as e:
            raise SolverError(f"cannot build the QP solver {solver!r}: {e}") from e


class _Workspace:
    """One predictor's arrays for one layout, bound to a CasADi ``FunctionBuffer`` of its
    solver: the QP's inputs are written into these arrays in place and the solver reads them
    (and writes its solution into ``x``) with no conversion or allocation per call.

    Inputs: ``a`` the constraint matrix's nonzeros (column-major), ``lba``/``uba`` row
    bounds, ``h`` the Hessian's diagonal, ``g`` the linear term, ``lbx``/``ubx`` variable
    bounds; the primal and dual starts are left unbound (zero). The buffer's statistics add
    up over its calls, so a call's own solver time is the difference (:meth:`evaluate`).
    """

    def __init__(self, lay: _Layout, vec: _Vectors) -> None:
        self.layout = lay
        self.a = lay.vals.copy()
        self.lba = lay.lba.copy()
        self.uba = lay.uba.copy()
        self.h = vec.hdiag.copy()
        self.g = vec.g.copy()
        self.lbx = vec.lbx.copy()
        self.ubx = vec.ubx.copy()
        self.age0 = vec.age0
        self.x = np.full(lay.nv, np.nan)  # no solution yet
        self._fb, self._run = lay.solver.buffer()
        names = lay.solver.name_in()
        for name in ("h", "g", "a", "lba", "uba", "lbx", "ubx"):
            self._fb.set_arg(names.index(name), memoryview(getattr(self, name)))
        self._fb.set_res(lay.solver.name_out().index("x"), memoryview(self.x))
        self._wall_s = 0.0
        self._proc_s = 0.0

    def evaluate(self) -> dict:
        """Solve with the inputs as they are now; the solution is in ``x``. Returns the
        solver's statistics of this call: ``success``, ``return_status``, ``iter_count``, and
        ``t_wall_solver``/``t_proc_solver`` [s] of this call alone."""
        self.x[:] = np.nan  # a call that fails before writing leaves no stale solution
        self._run()
        st = self._fb.stats()
        wall = float(st.get("t_wall_solver", 0.0))
        proc = float(st.get("t_proc_solver", 0.0))
        st["t_wall_solver"], self._wall_s = wall - self._wall_s, wall
        st["t_proc_solver"], self._proc_s = proc - self._proc_s, proc
        return st


@dataclass(frozen=True)
class _Vectors:
    """Per-layout vectors of the QP: variable bounds, Hessian diagonal, linear term."""

    lbx: np.ndarray
    ubx: np.ndarray  # the age-margin slacks' bounds [m] change with each problem
    hdiag: np.ndarray
    g: np.ndarray
    age0: int  # index of the first age-margin slack


class QpLayouts:
    """The QP layouts (sparsity pattern and CasADi solver) built so far, by shape and count of
    used slots. Each :class:`QpPredictor` owns one; predictors in one process (the agents of
    a harness) may share one, as a CasADi Function holds no state between calls."""

    def __init__(self) -> None:
        self._layouts: dict[tuple, _Layout] = {}

    def get(self, *, N: int, ts: float, n_obs: int, n_sep: int, amax: float, vmax: float,
            solver: str) -> _Layout:
        key = (N, ts, n_obs, n_sep, amax, vmax, solver)
        lay = self._layouts.get(key)
        if lay is None:
            lay = self._layouts[key] = _Layout(N=N, ts=ts, n_obs=n_obs, n_sep=n_sep, amax=amax,
                                               vmax=vmax, solver=solver)
        return lay


class QpPredictor(_Base):
    """Convexified prediction: fixed hyperplanes, one QP per linearisation (CasADi conic).

    Sparse formulation (measured faster than the condensed one with PIQP): the decision
    vector is [u_x, u_y, p_x, p_y, s_obs, s_veh] over k (p at k = 1..N), the dynamics are
    second-order equality rows in p and u (velocities eliminated), the Hessian is diagonal. Only the avoidance rows'
    coefficients and the bounds change between solves. One fixed sparsity (and solver) is
    built per count of used obstacle and separation slots, lazily, so unused slots cost
    nothing; they are kept in ``layouts`` (its own unless one to share is given).
    """

    def __init__(self, *, solver: str = "piqp", hyperplane_updates: int = 1,
                 layouts: QpLayouts | None = None, **kw) -> None:
        super().__init__(**kw)
        self.layouts = QpLayouts() if layouts is None else layouts
        self.updates = int(hyperplane_updates)
        self.solver_name = solver
        self._spaces: dict[tuple[int, int], _Workspace] = {}
        self._get(self.O, self.S)  # build the full layout now: fail early on a bad solver

    def _get(self, n_obs: int, n_sep: int) -> _Workspace:
        ws = self._spaces.get((n_obs, n_sep))
        if ws is None:
            lay = self.layouts.get(N=self.N, ts=self.ts, n_obs=n_obs, n_sep=n_sep,
                                   amax=self.amax, vmax=self.vmax, solver=self.solver_name)
            ws = self._spaces[(n_obs, n_sep)] = _Workspace(lay, self._vectors(n_sep))
        return ws

    def _evaluate(self, ws: _Workspace) -> dict:
        """One solver call on ``ws`` (the seam where ``swarm-bench planner`` times it)."""
        return ws.evaluate()

    def _vectors(self, n_sep: int) -> _Vectors:
        """Bounds, Hessian diagonal and linear term of a layout with ``n_sep`` separation
        rows (per step)."""
        N = self.N
        nv = (5 + 2 * n_sep) * N
        a0 = (5 + n_sep) * N  # first age-margin slack
        lbx = np.full(nv, -_INF)
        lbx[4 * N:] = 0.0  # every slack is non-negative
        hdiag = np.zeros(nv)
        hdiag[0:2 * N] = np.tile(2.0 * self.r_in, 2)
        hdiag[4 * N:5 * N] = 2.0 * self.obstacle_slack_weight
        hdiag[5 * N:a0] = 2.0 * self.slack_weight
        hdiag[a0:] = 2.0 * self.stale_slack_weight
        g = np.zeros(nv)
        g[4 * N:5 * N] = self.obstacle_slack_weight
        g[5 * N:a0] = self.slack_weight
        g[a0:] = self.stale_slack_weight
        return _Vectors(lbx=lbx, ubx=np.full(nv, _INF), hdiag=hdiag, g=g, age0=a0)

    def solve(self, prob: PredictionProblem, lin_pos: np.ndarray,
              warm_u: np.ndarray | None = None, *, updates: int | None = None
              ) -> PredictionResult:
        """Solve from the linearisation plan ``lin_pos`` (N+1, 2) (the previous plan),
        re-linearising ``updates`` (default ``hyperplane_updates``) times."""
        t_start = time.perf_counter()
        result: PredictionResult | None = None
        iters = 0
        lin = lin_pos
        count = self.updates if updates is None else max(1, int(updates))
        for n in range(count):
            try:
                result, it = self._solve_once(prob, lin, warm_u)
            except RuntimeError as e:  # CasADi call failures surface as RuntimeError
                log.warning("QP solver raised: %s", e)
                result, it = None, 0
            iters += it
            if n == count - 1 or result is None or not result.ok:
                break
            lin = result.positions_m
            warm_u = result.inputs_mps2
        elapsed = time.perf_counter() - t_start
        if result is None:
            return _failed(self.N, elapsed)
        return _with(result, iterations=iters, solve_time_s=elapsed)

    def _solve_once(self, prob: PredictionProblem, lin_pos: np.ndarray,
                    warm_u: np.ndarray | None) -> tuple[PredictionResult, int]:
        N = self.N
        ts = self.ts
        p0, v0 = prob.p0, prob.v0
        normals, offsets = self._used_planes(prob, lin_pos)
        n_o = len(normals)  # the used slots come first
        n_s = int(np.count_nonzero(prob.sep_active[: self.S]))
        ws = self._get(n_o, n_s)
        lay, lba, uba = ws.layout, ws.lba, ws.uba
        # dynamics right-hand sides (rows of p_1 and p_2 only) and the speed rows of v_1
        for ax in (0, 1):
            r0 = ax * N
            lba[r0] = uba[r0] = p0[ax] + ts * v0[ax]
            lba[r0 + 1] = uba[r0 + 1] = -p0[ax]
        vh = self.vmax * _OCT_SCALE
        rv = lay.n_dyn + 4 * N
        for d in range(4):  # v_1 = (p_1 - p_0) / ts + ts/2 u_0: move the p_0 term to the bound
            shift = (_OCT[d, 0] * p0[0] + _OCT[d, 1] * p0[1]) / ts
            lba[rv + d * N] = -vh + shift
            uba[rv + d * N] = vh + shift
        r0, r1 = lay.obs_row0, lay.sep_row0
        if n_o:
            ws.a[lay.obs_idx] = normals
            uba[r0:r1] = (offsets - prob.clearance_m).reshape(-1)
        margins = prob.margins(n_s)  # the separation rows' age margins [m]
        if n_s:
            ws.a[lay.sep_idx] = prob.sep_normals[:n_s]
            lba[r1:] = prob.sep_rhs[:n_s].reshape(-1)
            ws.ubx[ws.age0:] = np.repeat(margins, N)
        hd, g = ws.h, ws.g
        hd[2 * N:3 * N] = hd[3 * N:4 * N] = 2.0 * prob.W
        g[2 * N:3 * N] = -2.0 * prob.m[:, 0]
        g[3 * N:4 * N] = -2.0 * prob.m[:, 1]
        # (an interior-point solver starts from its own point: no primal warm start passed)
        stats = self._evaluate(ws)
        w = ws.x
        iters = int(stats.get("iter_count", 0) or 0)
        status_text = str(stats.get("return_status", ""))
        if not np.isfinite(w).all():
            return _failed(N, 0.0, SolveStatus.ERROR), iters
        u = np.column_stack([w[0:N], w[N:2 * N]])
        s_all = np.maximum(w[4 * N:], 0.0)  # obstacle (N), clearance and age (n_s, N) each
        s = s_all[:N]
        sv = s_all[N:(1 + n_s) * N].reshape(n_s, N)
        sa = s_all[(1 + n_s) * N:].reshape(n_s, N)
        pos, vel = self.plan_from_inputs(p0, v0, u)
        # our own residual check (the status alone is not trusted): rows evaluated on the
        # rollout of u, with the solver's slacks
        viol = self.hard_violation(prob, u, vel)
        p = pos[1:]
        px, py = p[:, 0], p[:, 1]
        if n_o:
            ex = (normals[..., 0] * px + normals[..., 1] * py - s
                  - (offsets - prob.clearance_m))
            viol = max(viol, float(ex.max()))
        if n_s:
            sn = prob.sep_normals[:n_s]
            ex = prob.sep_rhs[:n_s] - (sn[..., 0] * px + sn[..., 1] * py) - sv - sa
            viol = max(viol, float((sa - margins[:, None]).max()), float(ex.max()))
        if stats.get("success", False):
            status = SolveStatus.CONVERGED
        elif "infeas" in status_text.lower():
            status = SolveStatus.INFEASIBLE
        elif "iter" in status_text.lower():
            status = SolveStatus.MAX_ITERATIONS
        else:
            status = SolveStatus.ERROR if viol > 1e-3 else SolveStatus.MAX_ITERATIONS
        cost = self._objective_at(prob, u, pos, s, sv, sa)
        res = PredictionResult(status=status, cost=cost, iterations=iters, solve_time_s=0.0,
                               positions_m=pos, velocities_mps=vel, inputs_mps2=u,
                               slack_max=float(s_all.max()), violation=viol)
        return res, iters


class IpoptPredictor(_Base):
    """The paper's formulation: hyperplanes (a, b) per obstacle and step are decision variables."""

    def __init__(self, *, max_iter: int = 200, tol: float = 1e-8, **kw) -> None:
        super().__init__(**kw)
        N, O, S = self.N, self.O, self.S  # noqa: E741
        u = ca.SX.sym("u", N, 2)
        s = ca.SX.sym("s", N)
        sv = ca.SX.sym("sv", S * N)  # one slack per separation row (vehicle j, step k)
        sa = ca.SX.sym("sa", S * N)  # and its age-margin slack, bounded by the margin
        a = ca.SX.sym("a", O * N, 2)
        b = ca.SX.sym("b", O * N)
        p0 = ca.SX.sym("p0", 2)
        v0 = ca.SX.sym("v0", 2)
        W = ca.SX.sym("W", N)
        m = ca.SX.sym("m", N, 2)
        corners = ca.SX.sym("corners", O * N, 8)  # 4 corners (x, y) per obstacle and step
        omask = ca.SX.sym("omask", O)
        clear = ca.SX.sym("clear")
        sepn = ca.SX.sym("sepn", S * N, 2)
        seprhs = ca.SX.sym("seprhs", S * N)
        smask = ca.SX.sym("smask", S)
        Bp = ca.DM(self.Bp)
        Bv = ca.DM(self.Bv)
        kts = ca.DM(self.kts)
        px = p0[0] + kts * v0[0] + ca.mtimes(Bp, u[:, 0])
        py = p0[1] + kts * v0[1] + ca.mtimes(Bp, u[:, 1])
        vx = v0[0] + ca.mtimes(Bv, u[:, 0])
        vy = v0[1] + ca.mtimes(Bv, u[:, 1])
        f = ca.sum1(ca.DM(self.r_in) * (u[:, 0] ** 2 + u[:, 1] ** 2))
        f += ca.sum1(W * (px ** 2 + py ** 2)) - 2.0 * ca.sum1(m[:, 0] * px + m[:, 1] * py)
        f += self.obstacle_slack_weight * ca.sum1(s ** 2 + s)
        f += self.slack_weight * ca.sum1(sv ** 2 + sv)
        f += self.stale_slack_weight * ca.sum1(sa ** 2 + sa)
        g, lbg, ubg = [], [], []
        ah, vh = self.amax * _OCT_SCALE, self.vmax * _OCT_SCALE
        for d in range(4):
            g.append(_OCT[d, 0] * u[:, 0] + _OCT[d, 1] * u[:, 1])
            lbg += [-ah] * N
            ubg += [ah] * N
            g.append(_OCT[d, 0] * vx + _OCT[d, 1] * vy)
            lbg += [-vh] * N
            ubg += [vh] * N
        for o in range(O):
            for k in range(N):
                row = o * N + k
                ao = a[row, :]
                for c in range(4):
                    g.append(omask[o] * (ao[0] * corners[row, 2 * c] + ao[1] * corners[row, 2 * c + 1]
                                         - b[row]))
                    lbg.append(0.0)
                    ubg.append(_INF)
                g.append(omask[o] * (ao[0] * px[k] + ao[1] * py[k] - b[row] + clear - s[k]))
                lbg.append(-_INF)
                ubg.append(0.0)
                g.append(ao[0] ** 2 + ao[1] ** 2)
                lbg.append(-_INF)
                ubg.append(1.0)
        for j in range(S):
            for k in range(N):
                row = j * N + k
                g.append(smask[j] * (sepn[row, 0] * px[k] + sepn[row, 1] * py[k] + sv[row]
                                     + sa[row] - seprhs[row]))
                lbg.append(0.0)
                ubg.append(_INF)
        x = ca.vertcat(ca.vec(u), s, sv, sa, ca.vec(a), b)
        par = ca.vertcat(p0, v0, W, ca.vec(m), ca.vec(corners), omask, clear, ca.vec(sepn),
                         seprhs, smask)
        self.nx = int(x.shape[0])
        self._lbg = np.array(lbg)
        self._ubg = np.array(ubg)
        self._lbx = np.full(self.nx, -_INF)
        self._lbx[2 * N:(3 + 2 * S) * N] = 0.0
        self._ubx = np.full(self.nx, _INF)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": int(max_iter), "ipopt.tol": float(tol),
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-3,
                "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                "error_on_fail": False}
        try:
            self._solver = ca.nlpsol("prediction_nlp", "ipopt",
                                     {"x": x, "p": par, "f": f, "g": ca.vertcat(*g)}, opts)
        except RuntimeError as e:
            raise SolverError(f"cannot build the IPOPT prediction: {e}") from e
        self._lam_g: np.ndarray | None = None

    def solve(self, prob: PredictionProblem, lin_pos: np.ndarray,
              warm_u: np.ndarray | None = None, *, updates: int | None = None
              ) -> PredictionResult:
        del updates  # the hyperplanes are decision variables here
        t_start = time.perf_counter()
        N, O, S = self.N, self.O, self.S  # noqa: E741
        try:
            normals, offsets, active = self.avoidance_planes(prob, lin_pos)
            corners = np.zeros((O * N, 8))
            times = prob.t0_s + self.times_rel
            for o, ob in enumerate(prob.obstacles[:O]):
                corners[o * N:(o + 1) * N] = geometry.corners_over(ob, times).reshape(N, 8)
            par = np.concatenate([
                prob.p0, prob.v0, prob.W, prob.m.reshape(-1, order="F"),
                corners.reshape(-1, order="F"), active.astype(float), [prob.clearance_m],
                prob.sep_normals.reshape(S * N, 2).reshape(-1, order="F"),
                prob.sep_rhs.reshape(-1), prob.sep_active.astype(float)])
            x0 = np.zeros(self.nx)
            if warm_u is not None:
                x0[0:2 * N] = warm_u.reshape(-1, order="F")
            a0 = (3 + 2 * S) * N  # after u (2N), s (N) and the row slacks (2 S N)
            x0[a0:a0 + 2 * O * N] = normals.reshape(O * N, 2).reshape(-1, order="F")
            x0[a0 + 2 * O * N:] = offsets.reshape(-1) - 1e-3
            ubx = self._ubx.copy()
            ubx[(3 + S) * N:(3 + 2 * S) * N] = np.repeat(prob.margins(S), N)
            out = self._solver(x0=x0, p=par, lbx=self._lbx, ubx=ubx, lbg=self._lbg,
                               ubg=self._ubg)
            stats = self._solver.stats()
        except RuntimeError as e:
            log.warning("IPOPT raised: %s", e)
            return _failed(N, time.perf_counter() - t_start)
        w = np.asarray(out["x"]).reshape(-1)
        elapsed = time.perf_counter() - t_start
        if not np.all(np.isfinite(w)):
            return _failed(N, elapsed)
        u = w[0:2 * N].reshape(N, 2, order="F")
        s_all = np.maximum(w[2 * N:(3 + 2 * S) * N], 0.0)
        s_obs, s_sep, s_age = s_all[:N], s_all[N:(1 + S) * N], s_all[(1 + S) * N:]
        pos, vel = self.plan_from_inputs(prob.p0, prob.v0, u)
        gval = np.asarray(out["g"]).reshape(-1)
        viol = float(max(np.max(self._lbg - gval), np.max(gval - self._ubg), 0.0))
        text = str(stats.get("return_status", ""))
        if stats.get("success", False):
            status = SolveStatus.CONVERGED
        elif "Infeasible" in text:
            status = SolveStatus.INFEASIBLE
        elif "Maximum" in text:
            status = SolveStatus.MAX_ITERATIONS
        else:
            status = SolveStatus.ERROR if viol > 1e-3 else SolveStatus.MAX_ITERATIONS
        return PredictionResult(status=status, cost=self.objective(prob, u, s_obs, s_sep, s_age),
                                iterations=int(stats.get("iter_count", 0)),
                                solve_time_s=elapsed, positions_m=pos, velocities_mps=vel,
                                inputs_mps2=u, slack_max=float(np.max(s_all)), violation=viol)


def _with(res: PredictionResult, **changes) -> PredictionResult:
    return replace(res, **changes)


def _failed(N: int, elapsed: float, status: SolveStatus = SolveStatus.ERROR) -> PredictionResult:
    nan = np.full((N + 1, 2), np.nan)
    return PredictionResult(status=status, cost=float("inf"), iterations=0, solve_time_s=elapsed,
                            positions_m=nan, velocities_mps=nan.copy(),
                            inputs_mps2=np.full((N, 2), np.nan), slack_max=float("inf"),
                            violation=float("inf"))
