"""In-process synchronous run of M agents (no network), for tests and benchmarks.

Every control period of ``planner.ts_s`` the harness does what the onboard loops and the ground
station do together, in one process and in a fixed order, so runs are deterministic:

1. links: i hears j iff they are within ``radio.range_m`` and the segment between them crosses
   no radio-blocking obstacle (when ``radio.emulate``; otherwise everyone hears everyone);
2. symmetric neighbour sets (up to ``planner.max_neighbours`` nearest of the same group);
3. every agent's ADMM step (``init_iterations`` at the first step, then ``admm_iterations``),
   exchanging AdmmX and AdmmDual objects directly;
4. class keys (reference start = centre of the agents it hears and itself, reference end = the
   mission goal centre), group reports and group trackers;
5. when the groups change: a simple allocation (what the ground station does): a circular
   sub-formation per group, laterally offset at the goal, slots matched by minimum total
   distance; the full formation at the goal once merged;
6. every vehicle flies the first input of its plan exactly (the double integrator).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from onboard.planner import geometry
from onboard.planner.admm import AdmmAgent
from onboard.planner.dynamics import step as dyn_step
from onboard.planner.grouping import GroupTracker
from onboard.planner.hsignature import ClassRelation, agent_class_key, key_obstacles
from onboard.planner.metrics import fitness_deg, neighbour_set
from onboard.scenario import Scenario, circle_offsets

log = logging.getLogger(__name__)


@dataclass
class GroupEvent:
    step: int
    t_s: float
    kind: str  # "split" | "merge" | "regroup"
    groups: tuple[tuple[int, ...], ...]


@dataclass
class HarnessResult:
    scenario: str
    steps: int
    arrived: bool
    t_s: float
    positions_m: np.ndarray  # (T+1, M, 2)
    velocities_mps: np.ndarray  # (T+1, M, 2)
    inputs_mps2: np.ndarray  # (T, M, 2)
    min_vehicle_distance_m: float
    min_obstacle_clearance_m: float  # distance from a vehicle centre to an obstacle boundary
    fitness_deg_total: float
    events: list[GroupEvent] = field(default_factory=list)
    groups_per_step: list[tuple[tuple[int, ...], ...]] = field(default_factory=list)
    prediction_ms: list[float] = field(default_factory=list)
    coordination_ms: list[float] = field(default_factory=list)
    update_ms: list[float] = field(default_factory=list)  # per agent per control update
    fallbacks: int = 0
    max_slack_m: float = 0.0
    residuals: list[tuple[float, float]] = field(default_factory=list)

    @property
    def splits(self) -> int:
        return sum(1 for e in self.events if e.kind == "split")

    @property
    def merges(self) -> int:
        return sum(1 for e in self.events if e.kind == "merge")


class Harness:
    """M agents of a scenario flown in-process."""

    def __init__(self, scenario: Scenario, *, backend: str | None = None,
                 iterations: int | None = None, link_filter: bool | None = None,
                 regroup: bool = True, key_blocking_only: bool = True) -> None:
        self.sc = scenario
        self.cfg = scenario.planner
        self.M = scenario.vehicles.count
        self.m = int(iterations or self.cfg.admm_iterations)
        self.link_filter = scenario.radio.emulate if link_filter is None else bool(link_filter)
        self.regroup = regroup
        self.obstacles = scenario.obstacles_at_start()
        # the class key counts the obstacles that break radio links (see key_obstacles())
        self.key_obstacles = key_obstacles(self.obstacles, blocking_only=key_blocking_only)
        self.goal_center = np.asarray(scenario.goal.center, dtype=float)
        self.axis = self.goal_center - np.asarray(scenario.vehicles.formation.center, dtype=float)
        self.agents = [AdmmAgent(i, self.cfg, scenario.vehicles, backend=backend)
                       for i in range(self.M)]
        self.pos = scenario.start_positions().copy()
        self.vel = np.zeros((self.M, 2))
        self.dest = scenario.goal_positions().copy()
        self.trackers = [GroupTracker(i, self.cfg.split_hysteresis, self.cfg.merge_hysteresis,
                                      initial_members=range(self.M)) for i in range(self.M)]
        self.groups: tuple[tuple[int, ...], ...] = (tuple(range(self.M)),)
        self.views: list[tuple[int, ...]] = [tuple(range(self.M))] * self.M
        self.keys: list[tuple] = [()] * self.M
        self.last_x: dict[int, object] = {}
        self.step_index = 0
        self.epoch = 0

    # ------------------------------------------------------------ pieces

    def heard(self, t_s: float) -> dict[int, set[int]]:
        out = {i: set() for i in range(self.M)}
        rng = self.sc.radio.range_m
        for i in range(self.M):
            for j in range(i + 1, self.M):
                if self.link_filter:
                    if np.linalg.norm(self.pos[i] - self.pos[j]) > rng:
                        continue
                    if not geometry.line_of_sight(self.pos[i], self.pos[j], self.obstacles, t_s):
                        continue
                out[i].add(j)
                out[j].add(i)
        return out

    def _allocate(self, groups: tuple[tuple[int, ...], ...]) -> None:
        """Destinations and formations per group (the ground station's job, simplified)."""
        self.epoch += 1
        full = self.sc.formation_offsets(self.M)
        if len(groups) == 1:
            slots = self.goal_center + full
            self._match(groups[0], slots)
            return
        axis = self.goal_center - self.pos.mean(axis=0)
        axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
        left = np.array([-axis[1], axis[0]])
        radius = self.sc.vehicles.formation.radius_m
        lat = sorted(((float((self.pos[list(g)].mean(axis=0) - self.goal_center) @ left), g)
                      for g in groups), key=lambda e: e[0])
        spread = 2.0 * radius
        offs = (np.arange(len(groups)) - 0.5 * (len(groups) - 1)) * spread
        for (_, g), off in zip(lat, offs, strict=True):
            r_g = max(radius * math.sqrt(len(g) / self.M), 0.8)
            slots = self.goal_center + off * left + circle_offsets(len(g), r_g)
            self._match(g, slots)

    def _match(self, members: tuple[int, ...], slots: np.ndarray) -> None:
        idx = list(members)
        cost = np.linalg.norm(self.pos[idx][:, None, :] - slots[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols, strict=True):
            self.dest[idx[r]] = slots[c]

    # ------------------------------------------------------------ the loop

    def run(self, max_steps: int = 600, *, stop_on_arrival: bool = True) -> HarnessResult:
        ts = self.cfg.ts_s
        tol = self.sc.goal.arrival_tolerance_m
        traj = [self.pos.copy()]
        vels = [self.vel.copy()]
        inputs = []
        res = HarnessResult(scenario=self.sc.name, steps=0, arrived=False, t_s=0.0,
                            positions_m=np.zeros((0,)), velocities_mps=np.zeros((0,)),
                            inputs_mps2=np.zeros((0,)), min_vehicle_distance_m=float("inf"),
                            min_obstacle_clearance_m=float("inf"), fitness_deg_total=0.0)
        for k in range(max_steps):
            t = k * ts
            heard = self.heard(t)
            group_of = {i: self.views[i][0] for i in range(self.M)}
            for i in range(self.M):  # only mutual members count as the same group
                if any(i not in self.views[j] for j in self.views[i]):
                    group_of[i] = -1 - i
            nbrs = neighbour_set({i: self.pos[i] for i in range(self.M)}, heard, group_of,
                                 k=self.cfg.max_neighbours)
            obstacles_now = self.obstacles
            t_upd = np.zeros(self.M)
            t_pred = np.zeros(self.M)
            t_coord = np.zeros(self.M)
            for i, ag in enumerate(self.agents):
                t0 = time.perf_counter()
                ag.set_goal(self.dest[i])
                ag.set_neighbours({j: self.dest[i] - self.dest[j] for j in nbrs[i]})
                others = {j: self.last_x.get(j, self.pos[j]) for j in heard[i]}
                ag.begin_step(k, t, self.pos[i], self.vel[i], obstacles_now, others)
                t_upd[i] += time.perf_counter() - t0
            iters = self.cfg.init_iterations if k == 0 and self.cfg.init_iterations > 0 else self.m
            for _ in range(iters):
                xs = {}
                for i, ag in enumerate(self.agents):
                    t0 = time.perf_counter()
                    xs[i] = ag.predict()
                    dt = time.perf_counter() - t0
                    t_pred[i] += dt
                    t_upd[i] += dt
                duals = {}
                for i, ag in enumerate(self.agents):
                    t0 = time.perf_counter()
                    ag.receive_x({j: xs[j] for j in ag.neighbours})
                    duals[i] = ag.coordinate()
                    dt = time.perf_counter() - t0
                    t_coord[i] += dt
                    t_upd[i] += dt
                for i, ag in enumerate(self.agents):
                    t0 = time.perf_counter()
                    ag.receive_dual({j: duals[j][i] for j in ag.neighbours if i in duals[j]})
                    t_upd[i] += time.perf_counter() - t0
                self.last_x = dict(xs)
            if k > 0:
                res.update_ms.extend((t_upd * 1e3).tolist())
                res.prediction_ms.extend((t_pred * 1e3 / iters).tolist())
                res.coordination_ms.extend((t_coord * 1e3 / iters).tolist())
            # class keys and group views
            for i, ag in enumerate(self.agents):
                self.keys[i] = agent_class_key(ag.plan.positions_m, self.goal_center,
                                               self.key_obstacles, axis_m=self.axis, t_s=t)
            reports = {i: (self.keys[i], heard[i]) for i in range(self.M)}
            relation = ClassRelation(self.goal_center, self.key_obstacles, axis_m=self.axis,
                                     t_s=t)
            where = {i: self.pos[i] for i in range(self.M)}
            for i, tr in enumerate(self.trackers):
                view = tr.update(self.keys[i], {j: reports[j] for j in heard[i]}, heard[i],
                                 positions=where, same=relation.same)
                self.views[i] = view.members
            groups = self._consistent_groups()
            if groups is not None and groups != self.groups:
                kind = "split" if len(groups) > len(self.groups) else (
                    "merge" if len(groups) < len(self.groups) else "regroup")
                res.events.append(GroupEvent(k, t, kind, groups))
                log.info("step %d t=%.1f s: %s into %s", k, t, kind, groups)
                self.groups = groups
                if self.regroup:
                    self._allocate(groups)
            res.groups_per_step.append(self.groups)
            # metrics of this update
            offs = {(i, j): self.dest[i] - self.dest[j] for i in range(self.M) for j in nbrs[i]}
            res.fitness_deg_total += fitness_deg({i: self.pos[i] for i in range(self.M)}, nbrs, offs)
            res.residuals.append(tuple(float(np.mean([a.residuals[q] for a in self.agents]))
                                       for q in (0, 1)))
            # fly
            u = np.array([ag.plan.inputs_mps2[0] for ag in self.agents])
            for ag in self.agents:
                res.fallbacks += int(ag.plan.fallback)
                res.max_slack_m = max(res.max_slack_m, ag.plan.slack_max)
            for sub in range(1, 5):  # continuous-motion referee at quarter steps
                tau = ts * sub / 4.0
                p_sub = self.pos + tau * self.vel + 0.5 * tau * tau * u
                res.min_vehicle_distance_m = min(res.min_vehicle_distance_m,
                                                 _min_pair(p_sub))
                for ob in self.obstacles:
                    d = float(np.min(geometry.distance_to_rect(ob, t + tau, p_sub)))
                    res.min_obstacle_clearance_m = min(res.min_obstacle_clearance_m, d)
            self.pos, self.vel = dyn_step(self.pos, self.vel, u, ts_s=ts)
            traj.append(self.pos.copy())
            vels.append(self.vel.copy())
            inputs.append(u)
            res.steps = k + 1
            res.t_s = (k + 1) * ts
            if len(self.groups) == 1 and np.all(np.linalg.norm(self.pos - self.dest, axis=1) < tol) \
                    and np.all(np.linalg.norm(self.vel, axis=1) < self.sc.goal.arrival_speed_mps):
                res.arrived = True
                if stop_on_arrival:
                    break
        res.positions_m = np.array(traj)
        res.velocities_mps = np.array(vels)
        res.inputs_mps2 = np.array(inputs)
        return res

    def _consistent_groups(self) -> tuple[tuple[int, ...], ...] | None:
        """The partition the views agree on, or None while they disagree."""
        seen: dict[int, tuple[int, ...]] = {}
        for i, v in enumerate(self.views):
            for j in v:
                if self.views[j] != v:
                    return None
            seen[i] = v
        return tuple(sorted(set(seen.values())))


def _min_pair(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
