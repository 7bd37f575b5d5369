"""One agent's state machine of the modified ADMM (Algorithm 1 of the paper).

The agent owns x_i (its plan), z_i, lambda_i and, per neighbour j, the received plan x_j, its
own proposal z_{i->j} with multiplier lambda_{i->j}, and j's proposal for it z_{j->i} with
lambda_{j->i}. It consumes and produces the message objects of :mod:`onboard.wire` and never
touches a network or a clock. One control step is::

    agent.begin_step(step, t_s, pos, vel, obstacles, others)   # time-shift warm start
    for it in range(m):
        x_msg = agent.predict()                 # step 1 (send x_msg to the neighbours: step 2)
        agent.receive_x({j: AdmmX, ...})        # step 2, missing neighbours keep their last x_j
        duals = agent.coordinate()              # steps 3 and 4; send duals[j] to j (step 5)
        agent.receive_dual({j: AdmmDual, ...})  # step 5
    agent.plan                                  # the plan to fly

Every (H, 2) array has H = N + 1 rows, row k at time t_s + k * ts_s; row 0 is the measured
position. Row 0 carries no multiplier (lambda(0) = 0): x_i(0) is not a decision variable, and
the coordination rows at k = 0 therefore never feed back into the prediction.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from onboard.planner import geometry
from onboard.planner.coordination import Coordinator
from onboard.planner.dynamics import brake_inputs
from onboard.planner.prediction import IpoptPredictor, PredictionProblem, QpLayouts, QpPredictor
from onboard.planner.types import PredictionResult, SolveStatus
from onboard.scenario import PlannerConfig, VehiclesConfig
from onboard.wire import AdmmDual, AdmmX
from onboard.world import Obstacle

log = logging.getLogger(__name__)

#: obstacle and separation row slots of the prediction problem (nearest ones are used)
DEFAULT_OBSTACLE_SLOTS = 3
DEFAULT_SEPARATION_SLOTS = 4


# where two plans are nearer than the clearance, a normal that turns by less than this from the
# step before (45 degrees) is still taken from the plans: the other is passed by, not through
_NEAR_TURN_COS = math.sqrt(0.5)


def separation_normals(diff_m: np.ndarray, dist_m: np.ndarray, clearance_m: float,
                       fallback: np.ndarray) -> np.ndarray:
    """Unit normals (N, 2) of the separation rows from another vehicle at steps 1..N.

    ``diff_m`` (H, 2) is my linearisation plan minus the other's plan [m] at steps 0..N (step 0:
    my measured position), ``dist_m`` (H,) its length. Each row keeps me on my side of the
    plane through the other's plan point with this normal, ``clearance_m`` out. The normal is
    the direction from the other's plan point to mine, but it must not flip across the other:
    two plans that pass through each other (a crossing bought with slack in an earlier
    iteration) would give the later steps normals pointing the other way, and the rows would
    then pull each vehicle on through the other instead of back. So it is followed from step 0
    (the sides as they are now), step by step: a step's own direction is taken when the plans
    are at least the clearance apart and it turns by less than 90 degrees from the step before,
    or when they are nearer and it turns by less than 45 degrees; otherwise the normal of the
    step before is kept. (``fallback``: the normal where two points coincide at step 0.)
    """
    safe = np.maximum(dist_m, 1e-6)[:, None]
    unit = diff_m / safe
    own = unit[1:]
    prev = unit[:-1]
    # the common case: no step turns by 45 degrees or more from the step before
    if dist_m[0] > 1e-6 and np.all(np.sum(own * prev, axis=1) >= _NEAR_TURN_COS) and np.all(
            dist_m[1:] > 1e-6):
        return own.copy()
    out = np.empty_like(own)
    n_prev = unit[0] if dist_m[0] > 1e-6 else np.asarray(fallback, dtype=float)
    for k in range(own.shape[0]):
        d = float(dist_m[k + 1])
        turn = float(own[k] @ n_prev)
        if d > 1e-6 and (turn >= _NEAR_TURN_COS or (d >= clearance_m and turn > 0.0)):
            n_prev = own[k]
        out[k] = n_prev
    return out


def _shift_rows(arr: np.ndarray, s: int, *, extrapolate: bool) -> np.ndarray:
    """Drop the first ``s`` rows and fill the tail linearly (or by repeating the last row)."""
    H = arr.shape[0]
    if s <= 0:
        return arr.copy()
    s = min(s, H - 1)
    out = np.empty_like(arr)
    out[: H - s] = arr[s:]
    if extrapolate and H >= 2:
        step = arr[-1] - arr[-2]
        out[H - s:] = arr[-1] + np.arange(1, s + 1)[:, None] * step
    else:
        out[H - s:] = arr[-1]
    return out


class _Peer:
    """What agent i keeps about neighbour j."""

    __slots__ = ("lam_ij", "lam_ji", "x_j", "z_ij", "z_ji")

    def __init__(self, x_j: np.ndarray, x_i: np.ndarray) -> None:
        self.x_j = x_j.copy()
        self.z_ij = x_j.copy()
        self.lam_ij = np.zeros_like(x_j)
        self.z_ji = x_i.copy()
        self.lam_ji = np.zeros_like(x_i)


class AdmmAgent:
    """Agent ``agent_id``'s ADMM state machine; builds its prediction problem once.

    ``qp_layouts`` lets agents of one process share the QP backend's solver layouts.
    """

    def __init__(self, agent_id: int, planner: PlannerConfig, vehicles: VehiclesConfig,
                 *, backend: str | None = None,
                 obstacle_slots: int = DEFAULT_OBSTACLE_SLOTS,
                 separation_slots: int = DEFAULT_SEPARATION_SLOTS,
                 qp_layouts: QpLayouts | None = None) -> None:
        self.agent_id = int(agent_id)
        self.cfg = planner
        self.veh = vehicles
        self.N = int(planner.horizon)
        self.H = self.N + 1
        self.ts = float(planner.ts_s)
        # the lead of each horizon row in the separation slots' ranking (slot_priority_m) [m]
        self._slot_lead_m = vehicles.max_speed_mps * self.ts * np.arange(self.H)
        self.rho = float(planner.rho)
        self.backend = backend or planner.backend
        common = dict(horizon=self.N, ts_s=self.ts, max_speed_mps=vehicles.max_speed_mps,
                      max_accel_mps2=vehicles.max_accel_mps2, eta=planner.eta,
                      slack_weight=planner.slack_weight,
                      obstacle_slack_weight=planner.obstacle_slack_weight,
                      stale_slack_weight=planner.stale_slack_weight,
                      obstacle_slots=obstacle_slots,
                      separation_slots=separation_slots,
                      escape_tilt_rad=math.radians(planner.escape_tilt_deg))
        if self.backend == "qp":
            self.predictor: QpPredictor | IpoptPredictor = QpPredictor(
                solver=planner.qp_solver, hyperplane_updates=planner.hyperplane_updates,
                layouts=qp_layouts, **common)
        elif self.backend == "ipopt":
            self.predictor = IpoptPredictor(**common)
        else:
            raise ValueError(f"backend {self.backend!r}: expected 'qp' or 'ipopt'")
        self.obstacle_clearance_m = vehicles.radius_m + planner.safety_margin_m
        self.vehicle_clearance_m = 2.0 * vehicles.radius_m + planner.safety_margin_m
        self.cruise_mps = vehicles.max_speed_mps * planner.cruise_fraction
        self.guidance_margin_m = planner.guidance_margin_m
        self.goal_m: np.ndarray | None = None
        self._offsets: dict[int, np.ndarray] = {}
        self._coord = Coordinator({}, self.rho, planner.gamma_z)
        self._peers: dict[int, _Peer] = {}
        self._known: dict[int, np.ndarray] = {}  # latest plan (H, 2) heard from each agent
        self.step = -1
        self.t_s = float("nan")
        self.iteration = 0
        self.pos = np.zeros(2)
        self.vel = np.zeros(2)
        self.x = np.zeros((self.H, 2))
        self.z = np.zeros((self.H, 2))
        self.lam = np.zeros((self.H, 2))
        self._plan: PredictionResult | None = None
        self._shifted: PredictionResult | None = None
        self._residuals = (float("nan"), float("nan"))
        self._obstacles: tuple[Obstacle, ...] = ()
        self._others: dict[int, np.ndarray] = {}
        self._age_s: dict[int, float] = {}  # age of each of _others' plans at t_s [s]
        # separation rows: normals (S, N, 2), right-hand sides (S, N) [m], active (S,) and the
        # age margin [m] included in each row's right-hand side (S,)
        self._sep = (np.zeros((separation_slots, self.N, 2)), np.zeros((separation_slots, self.N)),
                     np.zeros(separation_slots, dtype=bool))
        self._sep_margin = np.zeros(separation_slots)
        self._goal_W = np.zeros(self.N)
        self._goal_m = np.zeros((self.N, 2))
        self._goal_c = 0.0
        self.reference_m = np.zeros((self.N, 2))
        self.last_prediction: PredictionResult | None = None
        self._sep_stale = False
        #: keep the hyperplanes and separation rows of begin_step for all iterations of a step
        #: (a static problem: what the convergence tests and the central comparison use)
        self.freeze_linearisation = False
        self._lin0 = self.x.copy()

    # ------------------------------------------------------------ configuration

    @property
    def neighbours(self) -> tuple[int, ...]:
        return self._coord.neighbours

    def set_goal(self, destination_m) -> None:
        """This agent's own slot at the destination [m]."""
        g = np.asarray(destination_m, dtype=float).reshape(2)
        if not np.all(np.isfinite(g)):
            raise ValueError(f"destination_m must be finite, got {g.tolist()}")
        self.goal_m = g

    def set_neighbours(self, offsets_m: Mapping[int, np.ndarray]) -> None:
        """Neighbours and desired offsets dx_ij = p_i - p_j [m].

        New neighbours start from their latest known plan with zero multipliers; removed
        ones are dropped. The coordination is re-factorised only when something changed.
        """
        new = {int(j): np.asarray(d, dtype=float).reshape(2) for j, d in offsets_m.items()
               if int(j) != self.agent_id}
        same = set(new) == set(self._offsets) and all(
            np.array_equal(new[j], self._offsets[j]) for j in new)
        if same:
            return
        self._offsets = new
        self._coord = Coordinator(new, self.rho, self.cfg.gamma_z)
        for j in list(self._peers):
            if j not in new:
                del self._peers[j]
        for j in new:
            if j not in self._peers:
                xj = self._known.get(j)
                if xj is None:
                    xj = self.x - new[j][None, :]  # no plan heard yet: where it should be
                self._peers[j] = _Peer(xj, self.x)

    # ------------------------------------------------------------ one control step

    def _aligned(self, value: object, t_s: float) -> np.ndarray | None:
        """An (H, 2) plan aligned to t_s from a position, a plan or an AdmmX."""
        if isinstance(value, AdmmX):
            arr = np.asarray(value.positions_m, dtype=float)
            s = round((t_s - value.t_s) / self.ts)
        else:
            arr = np.asarray(value, dtype=float)
            s = 0
        if arr.shape == (2,):
            arr = np.repeat(arr[None, :], self.H, axis=0)
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2 or not np.all(np.isfinite(arr)):
            return None
        if arr.shape[0] != self.H:
            arr = np.vstack([arr[: self.H], np.repeat(arr[-1:], max(0, self.H - arr.shape[0]), 0)])
        return _shift_rows(arr, s, extrapolate=True) if s > 0 else arr

    def begin_step(self, step: int, t_s: float, pos_m, vel_mps, obstacles: Sequence[Obstacle],
                   others: Mapping[int, object], ages_s: Mapping[int, float] | None = None) -> None:
        """Start control step ``step`` at time ``t_s`` from the measured state.

        ``others``: every audible vehicle (any group) -> its latest plan (H, 2) aligned to
        t_s, its position (2,), or its latest :class:`AdmmX` (time-shifted here by its t_s).
        Used for the linearised separation rows and to initialise new neighbours. ``ages_s``:
        how old each one's information is [s] (missing: 0); the separation from a vehicle
        known from information of age a keeps ``stale_margin(a)`` more clearance.
        """
        pos = np.asarray(pos_m, dtype=float).reshape(2)
        vel = np.asarray(vel_mps, dtype=float).reshape(2)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise ValueError("begin_step: pos_m and vel_mps must be finite")
        if self.goal_m is None:
            self.goal_m = pos.copy()
        shift = None
        if self._plan is not None and math.isfinite(self.t_s):
            shift = round((t_s - self.t_s) / self.ts)
        self.step, self.t_s, self.iteration = int(step), float(t_s), 0
        self.pos, self.vel = pos, vel
        self._others = {}
        self._age_s = {int(j): max(0.0, float(a)) for j, a in (ages_s or {}).items()}
        for j, val in others.items():
            if int(j) == self.agent_id:
                continue
            arr = self._aligned(val, t_s)
            if arr is not None:
                self._others[int(j)] = arr
                self._known[int(j)] = arr
        can_shift = shift is not None and 0 <= shift < self.N
        self._shifted = None
        if can_shift:  # the time-shifted previous plan: warm start and failure fallback
            prev = self._plan
            u = np.zeros((self.N, 2))
            u[: self.N - shift] = prev.inputs_mps2[shift:]
            ppos, pvel = self.predictor.plan_from_inputs(prev.positions_m[shift],
                                                         prev.velocities_mps[shift], u)
            self._shifted = PredictionResult(
                status=prev.status, cost=prev.cost, iterations=0, solve_time_s=0.0,
                positions_m=ppos, velocities_mps=pvel, inputs_mps2=u, slack_max=prev.slack_max,
                violation=prev.violation, fallback=True)
        if self.cfg.warm_start and can_shift:
            s = shift
            self.x = _shift_rows(self.x, s, extrapolate=True)
            self.z = _shift_rows(self.z, s, extrapolate=True)
            self.lam = _shift_rows(self.lam, s, extrapolate=False)
            for j, p in self._peers.items():
                if j not in self._others:  # (an audible neighbour's plan replaces it below)
                    p.x_j = _shift_rows(p.x_j, s, extrapolate=True)
                p.z_ij = _shift_rows(p.z_ij, s, extrapolate=True)
                p.z_ji = _shift_rows(p.z_ji, s, extrapolate=True)
                p.lam_ij = _shift_rows(p.lam_ij, s, extrapolate=False)
                p.lam_ji = _shift_rows(p.lam_ji, s, extrapolate=False)
            self._warm_u = self._shifted.inputs_mps2.copy()
        else:  # cold start: brake-and-hold plan, copies from the latest plans, zero multipliers
            hold = self.hold_plan()
            self.x = hold.positions_m.copy()
            self.z = self.x.copy()
            self.lam = np.zeros_like(self.x)
            self._warm_u = hold.inputs_mps2.copy()
            for j in list(self._peers):
                xj = self._others.get(j, self._known.get(j))
                self._peers[j] = _Peer(xj if xj is not None else self.x - self._offsets[j], self.x)
        self.x[0] = pos
        self.lam[0] = 0.0
        for j, p in self._peers.items():
            if j in self._others:
                p.x_j = self._others[j].copy()
            p.lam_ij[0] = 0.0
            p.lam_ji[0] = 0.0
        self._lin0 = self.x.copy()
        self._select_obstacles(obstacles)
        self._build_separation()
        self._build_goal_terms()

    def _select_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        slots = self.predictor.O
        reach = self.veh.max_speed_mps * self.N * self.ts + 2.0 + self.obstacle_clearance_m
        ks = np.arange(0, self.H, 4)
        times = self.t_s + ks * self.ts
        pts = self.x[ks]
        scored = []
        for ob in obstacles:
            # distance from a few plan samples to the obstacle at the matching times
            dist = float(np.min(geometry.distance_to_rect(ob, times, pts, signed=False)))
            if dist < reach:
                scored.append((dist, ob.obstacle_id, ob))
        scored.sort(key=lambda e: (e[0], e[1]))
        self._obstacles = tuple(e[2] for e in scored[:slots])

    def _build_separation(self) -> None:
        self._sep_stale = False
        normals, rhs, active = self._sep
        active[:] = False
        self._sep_margin[:] = 0.0
        if not self._others:
            return
        reach = 2.0 * self.veh.max_speed_mps * self.N * self.ts + self.vehicle_clearance_m
        ids = list(self._others)
        plans = np.stack([self._others[j] for j in ids])  # (M, H, 2)
        diff = self.x[None, :, :] - plans
        dist = np.hypot(diff[..., 0], diff[..., 1])  # (M, H)
        dmin = dist.min(axis=1)
        order = [k for k in np.lexsort((np.array(ids), self.slot_priority_m(dist)))
                 if dmin[k] < reach]
        for slot, k in enumerate(order[: normals.shape[0]]):
            j = ids[k]
            q = plans[k, 1:]
            fallback = np.array([1.0, 0.0]) if self.agent_id < j else np.array([-1.0, 0.0])
            n = separation_normals(diff[k], dist[k], self.vehicle_clearance_m, fallback)
            normals[slot] = n
            rhs[slot] = n[:, 0] * q[:, 0] + n[:, 1] * q[:, 1] + self.vehicle_clearance_m
            age = self._age_s.get(j, 0.0)
            if age > 0.0:
                self._sep_margin[slot] = self.stale_margin_m(age)
                rhs[slot] += self._sep_margin[slot]
            active[slot] = True

    def slot_priority_m(self, dist_m: np.ndarray) -> np.ndarray:
        """Rank [m] of each other vehicle for the separation rows (smallest first), from the
        distances ``dist_m`` (M, H) between this vehicle's plan and each other's over the
        horizon: the closest approach, each step ``t`` counted ``t * ts * max_speed`` further
        (how far the other vehicle alone can close the gap before it, at the speed limit).

        There are fewer rows than vehicles nearby in a tight formation. Ranked by the closest
        approach alone, vehicles whose plans met this one's only near the end of the horizon,
        which later updates re-plan anyway, took every row in the `paper` mission's gap
        while a vehicle 0.77 m away now had none, and the two touched 0.2 s later. Twice this
        lead flew the fault campaign's cells alike, but the in-process `paper` flight of
        ``tests/sim/test_harness_flight.py`` then regrouped once between its split and merge."""
        return (dist_m + self._slot_lead_m[None, : dist_m.shape[1]]).min(axis=1)

    def stale_margin_m(self, age_s: float) -> float:
        """Extra clearance [m] from a vehicle whose plan is ``age_s`` old: how far it may have
        strayed from it at the speed limit meanwhile, capped (``stale_margin_max_m``)."""
        return min(max(0.0, age_s) * self.veh.max_speed_mps, self.cfg.stale_margin_max_m)

    def _reference(self) -> np.ndarray:
        """Goal reference r_k (N, 2): towards the destination at cruise speed, bent round the
        first obstacle that blocks the straight line (the shorter way round; for an obstacle
        dead ahead, even agent ids go left and odd ones right, so a formation meeting a tower
        on its axis divides evenly instead of dragging every vehicle to one side)."""
        start, goal = self.pos, self.goal_m
        pts = [start]
        blocking = []
        margin = self.obstacle_clearance_m + self.guidance_margin_m
        seg = goal - start
        seg_len2 = max(float(seg @ seg), 1e-12)
        for ob in self._obstacles:
            c0 = ob.center_at(self.t_s)
            u = min(max(float((c0 - start) @ seg) / seg_len2, 0.0), 1.0)
            if float(np.hypot(*(start + u * seg - c0))) > 0.5 * float(np.hypot(*ob.size_m)) + margin:
                continue  # clearly away from the straight line
            if geometry.segment_distance_scalar(ob, self.t_s, start, goal) < margin \
                    and geometry.segment_distance_scalar(ob, self.t_s, start, start) > 0.0 \
                    and geometry.segment_distance_scalar(ob, self.t_s, goal, goal) > margin:
                c = ob.center_at(self.t_s)
                blocking.append((float(np.dot(c - start, goal - start)), ob))
        if blocking:
            blocking.sort(key=lambda e: e[0])
            ob = blocking[0][1]
            c = ob.center_at(self.t_s)
            axis = goal - start
            axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
            left = np.array([-axis[1], axis[0]])
            corners = ob.corners_at(self.t_s)
            along = (corners - start) @ axis
            ahead = along > 1e-3
            lat = (corners - start) @ left
            lat_c = float((c - start) @ left)
            half_extent = 0.5 * float(lat.max() - lat.min())
            if abs(lat_c) <= 0.1 * half_extent:  # dead ahead: even ids left, odd ids right
                side = 1.0 if self.agent_id % 2 == 0 else -1.0
            else:  # the shorter way round
                side = -1.0 if lat_c > 0.0 else 1.0
            if np.any(ahead):
                score = np.where(ahead, side * lat, -np.inf)
                best = np.flatnonzero(score >= score.max() - 1e-6)
                corner = corners[best[int(np.argmin(along[best]))]]
            else:
                corner = None
            if corner is not None:
                out = corner - c
                pts.append(corner + out / max(float(np.linalg.norm(out)), 1e-9) * margin)
        pts.append(goal)
        pts = np.array(pts)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(cum[-1])
        s = np.minimum(self.cruise_mps * self.ts * np.arange(1, self.N + 1), total)
        if total < 1e-9:
            return np.repeat(goal[None, :], self.N, axis=0)
        rx = np.interp(s, cum, pts[:, 0])
        ry = np.interp(s, cum, pts[:, 1])
        return np.column_stack([rx, ry])

    def _build_goal_terms(self) -> None:
        ref = self._reference()
        self.reference_m = ref
        W = np.full(self.N, float(self.cfg.goal_weight))
        W[-1] += float(self.cfg.terminal_weight)
        self._goal_W = W
        self._goal_m = W[:, None] * ref
        self._goal_c = float(np.sum(W * np.sum(ref * ref, axis=1)))

    def _problem(self) -> PredictionProblem:
        rho = self.rho
        n = len(self._peers)
        W = self._goal_W + 0.5 * rho * (1 + n)
        zsum = self.z[1:].copy()
        lsum = self.lam[1:].copy()
        const = self._goal_c + float(np.sum(0.5 * rho * self.z[1:] ** 2 - self.lam[1:] * self.z[1:]))
        for p in self._peers.values():
            zsum += p.z_ji[1:]
            lsum += p.lam_ji[1:]
            const += float(np.sum(0.5 * rho * p.z_ji[1:] ** 2 - p.lam_ji[1:] * p.z_ji[1:]))
        m = self._goal_m + 0.5 * (rho * zsum - lsum)
        normals, rhs, active = self._sep
        return PredictionProblem(p0=self.pos, v0=self.vel, W=W, m=m, const=const, t0_s=self.t_s,
                                 obstacles=self._obstacles,
                                 clearance_m=self.obstacle_clearance_m, sep_normals=normals,
                                 sep_rhs=rhs, sep_active=active, destination_m=self.goal_m,
                                 sep_margin_m=self._sep_margin)

    def predict(self) -> AdmmX:
        """Step 1: the prediction; returns the AdmmX to send to every neighbour (step 2)."""
        if self._sep_stale and not self.freeze_linearisation:
            self._build_separation()
        prob = self._problem()
        lin = self._lin0 if self.freeze_linearisation else self.x
        try:
            res = self.predictor.solve(prob, lin, self._warm_u,
                                       updates=1 if self.freeze_linearisation else None)
        except Exception as e:
            log.warning("agent %d: prediction raised %s", self.agent_id, e)
            res = None
        self.last_prediction = res
        if res is not None and res.ok:
            plan = res
        else:
            status = res.status if res is not None else SolveStatus.ERROR
            if status not in (SolveStatus.ERROR, SolveStatus.INFEASIBLE):
                status = SolveStatus.ERROR
            base = self._shifted if self._shifted is not None else self.hold_plan()
            plan = replace(base, status=status, fallback=True,
                           solve_time_s=res.solve_time_s if res is not None else 0.0)
            log.debug("agent %d step %d: prediction %s, flying the fallback plan",
                      self.agent_id, self.step, status.value)
        self._plan = plan
        self._warm_u = plan.inputs_mps2.copy()
        self.x = plan.positions_m.copy()
        msg = AdmmX(sender=self.agent_id, t_s=self.t_s, step=self.step,
                    iteration=self.iteration, positions_m=self.x.copy())
        return msg

    def receive_x(self, msgs: Mapping[int, AdmmX]) -> None:
        """Step 2: neighbours' plans x_j. Missing or malformed ones keep their last x_j; an
        older x (of an earlier step, standing in for a late one) is time-shifted to t_s and
        its age kept for the separation margin."""
        for j, msg in msgs.items():
            arr = np.asarray(msg.positions_m, dtype=float)
            if arr.shape != (self.H, 2) or not np.all(np.isfinite(arr)):
                log.debug("agent %d: ignoring x from %d with shape %s", self.agent_id, j, arr.shape)
                continue
            age_s = self.t_s - float(msg.t_s)
            if age_s > 0.5 * self.ts:
                arr = _shift_rows(arr, round(age_s / self.ts), extrapolate=True)
            self._age_s[int(j)] = max(0.0, age_s)
            self._known[int(j)] = arr
            peer = self._peers.get(int(j))
            if peer is not None:
                peer.x_j = arr.copy()
                self._others[int(j)] = peer.x_j  # separation re-linearised on the newest plan
                self._sep_stale = True

    def coordinate(self) -> dict[int, AdmmDual]:
        """Steps 3 and 4: z_i, z_{i->j} in closed form, then the dual update."""
        rho = self.rho
        a_js = {j: p.x_j + p.lam_ij / rho for j, p in self._peers.items()}
        z_old = self.z
        z_new, z_ij = self._coord.solve(self.x + self.lam / rho, a_js)
        self.z = z_new
        self.lam = self.lam + rho * (self.x - z_new)
        self.lam[0] = 0.0
        sq_p = float(np.sum((self.x[1:] - z_new[1:]) ** 2))
        sq_d = float(np.sum((z_new[1:] - z_old[1:]) ** 2))
        cnt = self.N
        out: dict[int, AdmmDual] = {}
        for j, p in self._peers.items():
            zn = z_ij[j]
            sq_d += float(np.sum((zn[1:] - p.z_ij[1:]) ** 2))
            p.z_ij = zn
            p.lam_ij = p.lam_ij + rho * (p.x_j - zn)
            p.lam_ij[0] = 0.0
            sq_p += float(np.sum((p.x_j[1:] - zn[1:]) ** 2))
            sq_p += float(np.sum((self.x[1:] - p.z_ji[1:]) ** 2))
            cnt += 2 * self.N
            out[j] = AdmmDual(sender=self.agent_id, receiver=j, t_s=self.t_s, step=self.step,
                              iteration=self.iteration, z_m=zn.copy(), lam=p.lam_ij.copy())
        self._residuals = (math.sqrt(sq_p / cnt), rho * math.sqrt(sq_d / max(cnt, 1)))
        self.iteration += 1
        return out

    def receive_dual(self, msgs: Mapping[int, AdmmDual]) -> None:
        """Step 5: z_{j->i} and lambda_{j->i}; missing or malformed ones keep their last value,
        older ones (of an earlier step) are time-shifted to t_s."""
        for j, msg in msgs.items():
            peer = self._peers.get(int(j))
            if peer is None:
                continue
            z = np.asarray(msg.z_m, dtype=float)
            lam = np.asarray(msg.lam, dtype=float)
            if z.shape != (self.H, 2) or lam.shape != (self.H, 2) or not (
                    np.all(np.isfinite(z)) and np.all(np.isfinite(lam))):
                continue
            shift = round((self.t_s - float(msg.t_s)) / self.ts)
            if shift > 0:  # of an earlier step (standing in for a late one): time-shifted
                z = _shift_rows(z, shift, extrapolate=True)
                lam = _shift_rows(lam, shift, extrapolate=False)
            peer.z_ji = z.copy()
            peer.lam_ji = lam.copy()
            peer.lam_ji[0] = 0.0

    # ------------------------------------------------------------ views

    @property
    def plan(self) -> PredictionResult:
        """The latest prediction (the plan to fly); a hold plan before the first one."""
        return self._plan if self._plan is not None else self.hold_plan()

    @property
    def residuals(self) -> tuple[float, float]:
        """(primal [m], dual [rho * m]) RMS residuals of the last coordination."""
        return self._residuals

    @property
    def obstacles_in_use(self) -> tuple[Obstacle, ...]:
        return self._obstacles

    def hold_plan(self) -> PredictionResult:
        """Safe fallback: brake at the acceleration limit along the velocity, then hold."""
        u = brake_inputs(self.vel, self.N, ts_s=self.ts, max_accel_mps2=self.veh.max_accel_mps2)
        pos, vel = self.predictor.plan_from_inputs(self.pos, self.vel, u)
        return PredictionResult(status=SolveStatus.CONVERGED, cost=float("nan"), iterations=0,
                                solve_time_s=0.0, positions_m=pos, velocities_mps=vel,
                                inputs_mps2=u, slack_max=0.0, violation=0.0, fallback=True)
