"""In-process synchronous run of M vehicles (no network), for tests and benchmarks.

Every control period of ``planner.ts_s`` the harness runs one control update of each of M
:class:`onboard.core.AgentCore` (the decisions of the onboard processes, phase by phase, in
lockstep: every core's prediction, then every core's coordination, ...), in one process and in
a fixed order, so runs are deterministic. Around the cores it stands in for the rest of the
system:

1. the radio: i hears j iff they are within ``radio.range_m`` and the segment between them
   crosses no radio-blocking obstacle (when ``radio.emulate``; otherwise everyone hears
   everyone). Every message a phase sends reaches the cores that hear its sender and expect it;
2. the world: the scenario's obstacles, as one world message; every process is alive;
3. the ground station: when the cores' group views agree on a new partition, a simple
   allocation (:meth:`Harness._allocate`: a circular sub-formation per group, laterally offset
   at the goal, slots matched by minimum total distance; the full formation at the goal once
   merged), handed to the cores as assignments at their next update;
4. the vehicles: every vehicle flies the first input of its plan exactly (the double
   integrator).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
from scipy.optimize import linear_sum_assignment

from onboard import wire
from onboard.agent import timed_ms
from onboard.core import AgentCore, UpdateTimings
from onboard.planner import geometry
from onboard.planner.admm import AdmmAgent
from onboard.planner.dynamics import step as dyn_step
from onboard.planner.grouping import change_kind
from onboard.scenario import Scenario, circle_offsets

log = logging.getLogger(__name__)

_M = TypeVar("_M")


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
    """M vehicles of a scenario flown in-process, each decided by its own :class:`AgentCore`.

    ``iterations`` replaces ``planner.admm_iterations``; ``link_filter`` the scenario's
    ``radio.emulate``; ``regroup=False`` keeps the destinations after a split or merge.
    """

    def __init__(self, scenario: Scenario, *, backend: str | None = None,
                 iterations: int | None = None, link_filter: bool | None = None,
                 regroup: bool = True, key_blocking_only: bool = True) -> None:
        if iterations is not None:
            planner = dataclasses.replace(scenario.planner, admm_iterations=int(iterations))
            scenario = dataclasses.replace(scenario, planner=planner)
        self.sc = scenario
        self.cfg = scenario.planner
        self.M = scenario.vehicles.count
        self.link_filter = scenario.radio.emulate if link_filter is None else bool(link_filter)
        self.regroup = regroup
        self.obstacles = scenario.obstacles_at_start()
        self.world = wire.WorldMsg(sender=wire.SIM_ID, t_s=0.0,
                                   bottom_left_m=np.array(scenario.world.bottom_left, dtype=float),
                                   top_right_m=np.array(scenario.world.top_right, dtype=float),
                                   obstacles=self.obstacles)
        self.goal_center = np.asarray(scenario.goal.center, dtype=float)
        self.cores = [
            AgentCore(i, scenario, key_blocking_only=key_blocking_only,
                      planner=AdmmAgent(i, self.cfg, scenario.vehicles, backend=backend))
            for i in range(self.M)
        ]
        self.pos = scenario.start_positions().copy()
        self.vel = np.zeros((self.M, 2))
        self.dest = scenario.goal_positions().copy()
        self.groups: tuple[tuple[int, ...], ...] = (tuple(range(self.M)),)
        self.assignments: dict[int, wire.Assignment] = {}  # the newest one of each vehicle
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

    def _assign(self, groups: tuple[tuple[int, ...], ...], t_s: float) -> None:
        """The allocation's destinations (``self.dest``) as one assignment per vehicle."""
        for g in groups:
            centre = self.dest[list(g)].mean(axis=0)
            for i in g:
                self.assignments[i] = wire.Assignment(
                    sender=wire.GROUND_ID, t_s=t_s, receiver=i, epoch=self.epoch,
                    group_id=min(g), members=tuple(g), destination_m=self.dest[i].copy(),
                    group_center_m=centre,
                    offsets_m={j: self.dest[i] - self.dest[j] for j in g if j != i})

    # ------------------------------------------------------------ one control update of all

    def _update(self, k: int, t_s: float, heard: Mapping[int, set[int]]
                ) -> tuple[list[wire.Telemetry], list[UpdateTimings], int]:
        """Every core's control update at step ``k``, phase by phase, the radio in between;
        each core's telemetry and wall times (every phase of it in ``total_ms``), and the
        number of ADMM iterations."""
        cores, n = self.cores, self.M
        tm = [UpdateTimings() for _ in cores]
        states, _ = _each(tm, [c.begin_update for c in cores], [k] * n, [t_s] * n,
                          list(self.pos.copy()), list(self.vel.copy()),
                          [self.assignments.get(i) for i in range(n)])
        sent = dict(enumerate(states))
        _each(tm, [c.states_arrived for c in cores],
              [_radio(heard[i], sent, heard[i]) for i in range(n)], [range(n)] * n,
              [self.world] * n)
        iterations = cores[0].iterations
        for _ in range(iterations):
            xs, took = _each(tm, [c.predict for c in cores])
            for t, ms in zip(tm, took, strict=True):
                t.prediction_ms += ms
            sent = {j: out.messages[0] for j, out in enumerate(xs)}
            duals, took = _each(tm, [c.x_arrived for c in cores],
                                [_radio(heard[i], sent, xs[i].expect) for i in range(n)])
            for t, ms in zip(tm, took, strict=True):
                t.coordination_ms += ms
            # (none at the last iteration with planner.duals_in_state: they go with the states)
            sent = {j: out.messages[0] for j, out in enumerate(duals) if out.messages}
            _each(tm, [c.duals_arrived for c in cores],
                  [_radio(heard[i], sent, duals[i].expect) for i in range(n)])
        _, took = _each(tm, [c.classify for c in cores])  # the reports go with the next states
        for t, ms in zip(tm, took, strict=True):
            t.hsignature_ms += ms
        return [c.finish(tm[i], {}) for i, c in enumerate(cores)], tm, iterations

    # ------------------------------------------------------------ the loop

    def run(self, max_steps: int = 600, *, stop_on_arrival: bool = True) -> HarnessResult:
        ts = self.cfg.ts_s
        traj = [self.pos.copy()]
        vels = [self.vel.copy()]
        inputs = []
        res = HarnessResult(scenario=self.sc.name, steps=0, arrived=False, t_s=0.0,
                            positions_m=np.zeros((0,)), velocities_mps=np.zeros((0,)),
                            inputs_mps2=np.zeros((0,)), min_vehicle_distance_m=float("inf"),
                            min_obstacle_clearance_m=float("inf"), fitness_deg_total=0.0)
        for k in range(max_steps):
            t = k * ts
            telemetry, tm, iterations = self._update(k, t, self.heard(t))
            if k > 0:
                res.update_ms.extend(x.total_ms for x in tm)
                res.prediction_ms.extend(x.prediction_ms / iterations for x in tm)
                res.coordination_ms.extend(x.coordination_ms / iterations for x in tm)
            self._regroup(k, t, res)
            res.groups_per_step.append(self.groups)
            # metrics of this update
            res.fitness_deg_total += sum(m.fitness_deg for m in telemetry)
            res.residuals.append((float(np.mean([m.primal_residual for m in telemetry])),
                                  float(np.mean([m.dual_residual for m in telemetry]))))
            plans = [c.plan for c in self.cores if c.plan is not None]
            res.fallbacks += sum(int(p.fallback) for p in plans)
            res.max_slack_m = max([res.max_slack_m, *(p.slack_max for p in plans)])
            # fly
            u = np.array([p.inputs_mps2[0] for p in plans])
            self._referee(t, u, res)
            self.pos, self.vel = dyn_step(self.pos, self.vel, u, ts_s=ts)
            traj.append(self.pos.copy())
            vels.append(self.vel.copy())
            inputs.append(u)
            res.steps = k + 1
            res.t_s = (k + 1) * ts
            if self._arrived():
                res.arrived = True
                if stop_on_arrival:
                    break
        res.positions_m = np.array(traj)
        res.velocities_mps = np.array(vels)
        res.inputs_mps2 = np.array(inputs)
        return res

    def _regroup(self, k: int, t_s: float, res: HarnessResult) -> None:
        """A partition the group views agree on that differs from the current one: an event,
        and (with ``regroup``) a new allocation, assigned to the vehicles."""
        groups = self._consistent_groups()
        if groups is None or groups == self.groups:
            return
        kind = change_kind(self.groups, groups)
        res.events.append(GroupEvent(k, t_s, kind, groups))
        log.info("step %d t=%.1f s: %s into %s", k, t_s, kind, groups)
        self.groups = groups
        if self.regroup:
            self._allocate(groups)
            self._assign(groups, t_s)

    def _referee(self, t_s: float, u: np.ndarray, res: HarnessResult) -> None:
        """Separations and clearances of the motion under inputs ``u``, at quarter steps."""
        ts = self.cfg.ts_s
        for sub in range(1, 5):
            tau = ts * sub / 4.0
            p_sub = self.pos + tau * self.vel + 0.5 * tau * tau * u
            res.min_vehicle_distance_m = min(res.min_vehicle_distance_m, _min_pair(p_sub))
            for ob in self.obstacles:
                d = float(np.min(geometry.distance_to_rect(ob, t_s + tau, p_sub)))
                res.min_obstacle_clearance_m = min(res.min_obstacle_clearance_m, d)

    def _arrived(self) -> bool:
        """One group, every vehicle within tolerance of its destination and slow."""
        near = np.linalg.norm(self.pos - self.dest, axis=1) < self.sc.goal.arrival_tolerance_m
        slow = np.linalg.norm(self.vel, axis=1) < self.sc.goal.arrival_speed_mps
        return len(self.groups) == 1 and bool(np.all(near) and np.all(slow))

    def _consistent_groups(self) -> tuple[tuple[int, ...], ...] | None:
        """The partition the cores' group views agree on, or None while they disagree."""
        views = [c.group_members for c in self.cores]
        for v in views:
            for j in v:
                if views[j] != v:
                    return None
        return tuple(sorted(set(views)))


def _each(tm: list[UpdateTimings], calls: Sequence[Callable[..., _M]],
          *per_call: Sequence[object]) -> tuple[list[_M], list[float]]:
    """``calls[i](*(a[i] for a in per_call))`` for every core i, timed; the results and the
    wall time of each [ms] (also added to ``tm[i].total_ms``)."""
    out, took = [], []
    for i, call in enumerate(calls):
        res, ms = timed_ms(call, *(a[i] for a in per_call))
        tm[i].total_ms += ms
        out.append(res)
        took.append(ms)
    return out, took


def _radio(heard: set[int], sent: Mapping[int, _M], expect: Iterable[int]) -> dict[int, _M]:
    """What a receiver that hears ``heard`` gets of the messages ``sent`` (sender -> message)
    by the senders it ``expect``s."""
    return {j: sent[j] for j in sorted(expect) if j in heard and j in sent}


def _min_pair(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
