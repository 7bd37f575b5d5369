"""The onboard control loop: the paper's Algorithm 2 over MAVLink and Zenoh.

This is the only place that ties the planner, the transport, the autopilot and time together.
The loop is driven by the autopilot's LOCAL_POSITION_NED stream: every position is answered with
a velocity setpoint stamped with the position's ``time_boot_ms`` (which is what a lockstep
simulator waits for), and at every control period ``planner.ts_s`` a control update runs first:

1. publish the vehicle's state for control step k and wait (bounded) for the states of step k of
   every live vehicle; those that arrive are the vehicles it hears;
2. warm-start the planner by time shift and run m iterations of the modified ADMM with its
   neighbours (prediction, exchange of x, coordination and dual update, exchange of z and lambda);
   the neighbour relation is made symmetric from the neighbours each vehicle proposes in its x;
3. compute the homology class of its plan, publish its group report, wait for the others' reports
   and update its group view (with hysteresis);
4. apply a newer assignment of the ground station (destination, formation, group);
5. publish telemetry.

Between control updates the setpoint follows the plan with position feedback.
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from onboard import wire
from onboard.errors import AutopilotError
from onboard.scenario import Scenario

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- mission state


@dataclass(frozen=True)
class Mission:
    """What the vehicle is asked to do: its group, destination and formation offsets."""

    epoch: int
    group_id: int
    members: tuple[int, ...]
    destination_m: np.ndarray  # (2,) its own slot at the destination
    group_center_m: np.ndarray  # (2,) its group's formation centre at the destination
    offsets_m: Mapping[int, np.ndarray]  # j -> desired (p_i - p_j)


def initial_mission(scenario: Scenario, agent_id: int) -> Mission:
    """Epoch 0: every vehicle in one group, the scenario's formation at the mission goal."""
    slots = scenario.goal_positions()
    n = len(slots)
    return Mission(
        epoch=0,
        group_id=0,
        members=tuple(range(n)),
        destination_m=slots[agent_id].copy(),
        group_center_m=np.asarray(scenario.goal.center, dtype=float),
        offsets_m={j: slots[agent_id] - slots[j] for j in range(n) if j != agent_id},
    )


def mission_from_assignment(a: wire.Assignment) -> Mission:
    return Mission(
        epoch=a.epoch,
        group_id=a.group_id,
        members=tuple(sorted(a.members)),
        destination_m=np.asarray(a.destination_m, dtype=float),
        group_center_m=np.asarray(a.group_center_m, dtype=float),
        offsets_m={int(j): np.asarray(v, dtype=float) for j, v in a.offsets_m.items()},
    )


# ---------------------------------------------------------------- setpoints between updates


def follow_plan(
    t_s: float,
    plan_t0_s: float,
    ts_s: float,
    plan_pos_m: np.ndarray,
    plan_vel_mps: np.ndarray,
    pos_m: np.ndarray,
    *,
    gain: float,
    max_speed_mps: float,
    lead_s: float = 0.0,
) -> np.ndarray:
    """Velocity setpoint [m/s] at ``t_s``: the planned velocity ``lead_s`` ahead (the autopilot's
    velocity loop lags by about its time constant) plus ``gain`` times the position error.

    The plan is sampled at ``plan_t0_s + k * ts_s``; between samples it is interpolated linearly,
    past its end it holds the last position at rest. The result is finite and bounded by
    ``max_speed_mps``.
    """
    s = (t_s - plan_t0_s) / ts_s
    ref_p = _sample(plan_pos_m, s, hold=plan_pos_m[-1])
    ref_v = _sample(plan_vel_mps, s + lead_s / ts_s, hold=np.zeros(2))
    v = ref_v + gain * (ref_p - pos_m)
    if not np.all(np.isfinite(v)):
        return np.zeros(2)
    speed = float(np.hypot(v[0], v[1]))
    if speed > max_speed_mps:
        v = v * (max_speed_mps / speed)
    return v


def _sample(rows: np.ndarray, s: float, *, hold: np.ndarray) -> np.ndarray:
    """Rows interpolated linearly at fractional index ``s``; ``hold`` past the end."""
    if s >= len(rows) - 1:
        return hold
    s = max(s, 0.0)
    k = math.floor(s)
    w = s - k
    return (1.0 - w) * rows[k] + w * rows[k + 1]


def shift_plan(plan_m: np.ndarray, steps: int = 1) -> np.ndarray:
    """The plan moved ``steps`` samples forward in time, its last sample repeated."""
    if steps <= 0 or len(plan_m) == 0:
        return plan_m
    steps = min(steps, len(plan_m) - 1)
    return np.concatenate([plan_m[steps:], np.repeat(plan_m[-1:], steps, axis=0)])


def fitness_term_deg(
    pos_m: np.ndarray, neighbour_pos: Mapping[int, np.ndarray], offsets_m: Mapping[int, np.ndarray]
) -> float:
    """This agent's share of the paper's fitness [deg]: for each neighbour j the angle between
    (p_j - p_i) and the desired direction -(dx_ij)."""
    total = 0.0
    for j, pj in neighbour_pos.items():
        dx = offsets_m.get(j)
        if dx is None:
            continue
        a = pj - pos_m
        b = -dx
        na, nb = float(np.hypot(*a)), float(np.hypot(*b))
        if na < 1e-9 or nb < 1e-9:
            continue
        c = float(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))
        total += math.degrees(math.acos(c))
    return total


# ---------------------------------------------------------------- timings


@dataclass
class UpdateTimings:
    """Wall times of one control update [ms]."""

    prediction_ms: float = 0.0
    coordination_ms: float = 0.0
    waiting_ms: float = 0.0
    hsignature_ms: float = 0.0
    total_ms: float = 0.0


@dataclass
class TimingLog:
    updates: list[UpdateTimings] = field(default_factory=list)

    def add(self, t: UpdateTimings) -> None:
        self.updates.append(t)
        if len(self.updates) > 100_000:
            del self.updates[:50_000]

    def summary(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for name in ("prediction_ms", "coordination_ms", "waiting_ms", "hsignature_ms", "total_ms"):
            vals = sorted(getattr(u, name) for u in self.updates)
            if vals:
                out[name] = {
                    "median": statistics.median(vals),
                    "p95": vals[min(len(vals) - 1, int(0.95 * len(vals)))],
                    "max": vals[-1],
                }
        return out


# ---------------------------------------------------------------- the agent


class OnboardAgent:
    """One vehicle's companion program: planner + transport + autopilot.

    ``autopilot`` is an ``onboard.mavlink_adapter.Autopilot`` (or anything with the same methods),
    ``bus`` an ``onboard.transport.bus.SwarmBus``. ``clock`` selects the time base of control
    steps: ``"autopilot"`` (time_boot_ms; the simulator's simulated time) or ``"system"``
    (the companion computer's wall clock, for real vehicles whose autopilot clocks differ; keep
    the computers' clocks synchronised).
    """

    def __init__(
        self,
        agent_id: int,
        scenario: Scenario,
        autopilot,
        bus,
        *,
        lockstep: bool = False,
        clock: str = "autopilot",
        planner=None,
        stop_event: threading.Event | None = None,
        wall_time: Callable[[], float] = time.monotonic,
        wait_for: tuple[int | str, ...] = (),
    ) -> None:
        from onboard.planner.admm import AdmmAgent
        from onboard.planner.grouping import GroupTracker

        if clock not in ("autopilot", "system"):
            raise ValueError(f"clock must be 'autopilot' or 'system', got {clock!r}")
        self.id = agent_id
        self.scenario = scenario
        self.cfg = scenario.planner
        self.autopilot = autopilot
        self.bus = bus
        self.lockstep = lockstep
        self.clock = clock
        self.stop_event = stop_event or threading.Event()
        self.wait_for = tuple(wait_for)  # liveliness tokens (services) to see before taking off
        self._wall = wall_time
        self.planner = planner or AdmmAgent(agent_id, scenario.planner, scenario.vehicles)
        self.groups = GroupTracker(
            agent_id, scenario.planner.split_hysteresis, scenario.planner.merge_hysteresis,
            initial_members=range(scenario.vehicles.count),
        )
        self.mission = initial_mission(scenario, agent_id)
        self.planner.set_goal(self.mission.destination_m)
        # the mission axis (start centre -> goal centre), the same for every vehicle
        self.axis_m = np.asarray(scenario.goal.center, dtype=float) - np.asarray(
            scenario.vehicles.formation.center, dtype=float)
        self.timeout_s = (
            self.cfg.lockstep_exchange_timeout_s if lockstep else self.cfg.exchange_timeout_s
        )
        self.timings = TimingLog()
        self.step = -1
        self.mode = "init"
        self.health = wire.HEALTH_OK
        self.arrived = False
        self.group_members: tuple[int, ...] = tuple(range(scenario.vehicles.count))
        self.group_id = 0
        self.neighbours: tuple[int, ...] = ()
        self.heard: set[int] = set()
        self.last_plans: dict[int, np.ndarray] = {}
        self.last_positions: dict[int, np.ndarray] = {}
        self.lost_agents: dict[int, np.ndarray] = {}
        self.hclass: tuple[tuple[int, int], ...] = ()
        self.fitness_deg = 0.0
        self.fallbacks = 0
        self._plan_pos = None  # (H, 2)
        self._plan_vel = None
        self._plan_t0 = 0.0
        self._last_state_pub = -1.0
        self._state_period = 1.0 / 10.0

    # ------------------------------------------------------------ time

    def _time_s(self, pos) -> float:
        return pos.time_s if self.clock == "autopilot" else time.time()

    def _step_of(self, t_s: float) -> int:
        return math.floor(t_s / self.cfg.ts_s + 1e-6)

    # ------------------------------------------------------------ main loop

    def run(self, *, connect_timeout_s: float = 30.0) -> int:
        """Connect, take control, fly until stopped. Returns a process exit code."""
        try:
            info = self.autopilot.connect(connect_timeout_s)
            log.info("agent %d: autopilot %s (system %d)", self.id, info.flavour, info.system_id)
            # one setpoint answers each position, so the position rate is the setpoint rate
            self.autopilot.request_rates(position_hz=self.cfg.setpoint_rate_hz)
            self.bus.start()
            self._wait_ready(connect_timeout_s)
            self.autopilot.start_control(connect_timeout_s)
        except AutopilotError as e:
            log.error("agent %d: cannot take control of the autopilot: %s", self.id, e)
            return 3
        self.mode = "flying"
        log.info("agent %d: in control; flying to %s", self.id, np.round(self.mission.destination_m, 2))
        try:
            self._loop()
        finally:
            self._shutdown()
        return 0

    def _wait_ready(self, timeout_s: float) -> None:
        """Before taking control: wait (bounded) to see every vehicle of the scenario alive and the
        world published, so that the first control step already knows its peers. In lockstep this
        makes runs repeatable; in flight it only delays take-off by up to ``timeout_s``."""
        n = self.scenario.vehicles.count
        deadline = self._wall() + timeout_s
        while self._wall() < deadline and not self.stop_event.is_set():
            self.autopilot.send_heartbeat_if_due()
            have_all = len(self.bus.alive() | {self.id}) >= n
            services = set(self.wait_for) <= set(self.bus.alive_all())
            if have_all and services and self.bus.latest_world() is not None:
                return
            self.stop_event.wait(0.05)
        log.warning(
            "agent %d: starting with %d of %d vehicles alive, world %s, missing services %s",
            self.id, len(self.bus.alive() | {self.id}), n,
            "known" if self.bus.latest_world() is not None else "unknown",
            sorted(map(str, set(self.wait_for) - set(self.bus.alive_all()))),
        )

    def _loop(self) -> None:
        started = False
        while not self.stop_event.is_set():
            self.autopilot.send_heartbeat_if_due()
            pos = self.autopilot.next_position(timeout_s=0.5)
            if pos is None:
                if self.autopilot.lost:
                    self._autopilot_lost()
                continue
            if self.health & wire.HEALTH_AUTOPILOT_LOST:
                log.warning("agent %d: autopilot heartbeat back", self.id)
                self.health &= ~wire.HEALTH_AUTOPILOT_LOST
                self.mode = "flying"
            t_s = self._time_s(pos)
            p = np.asarray(pos.pos_m, dtype=float)
            v = np.asarray(pos.vel_mps, dtype=float)
            if not started:
                # control steps start once simulated time has begun to run (lockstep: all armed)
                if pos.time_boot_ms <= 0 and self.clock == "autopilot":
                    self.autopilot.send_velocity(np.zeros(2), time_boot_ms=pos.time_boot_ms)
                    continue
                started = True
                self.step = self._step_of(t_s) - 1
            k = self._step_of(t_s)
            if k > self.step:
                first = self.step < 0 or not self.timings.updates
                self.step = k
                self._control_update(k, t_s, p, v, first=first)
            elif t_s - self._last_state_pub >= self._state_period:
                self._publish_state(k, t_s, p, v)
            sp = self._setpoint(t_s, p)
            self.autopilot.send_velocity(sp, time_boot_ms=pos.time_boot_ms)

    def _setpoint(self, t_s: float, p: np.ndarray) -> np.ndarray:
        if self._plan_pos is None:
            return np.zeros(2)
        return follow_plan(
            t_s,
            self._plan_t0,
            self.cfg.ts_s,
            self._plan_pos,
            self._plan_vel,
            p,
            gain=self.cfg.position_gain,
            max_speed_mps=self.scenario.vehicles.max_speed_mps,
            lead_s=self.cfg.velocity_lead_s,
        )

    def _autopilot_lost(self) -> None:
        if not self.health & wire.HEALTH_AUTOPILOT_LOST:
            log.error("agent %d: autopilot heartbeat lost; planning stopped", self.id)
            self.health |= wire.HEALTH_AUTOPILOT_LOST
            self.mode = "no_autopilot"
        p = self.last_positions.get(self.id, np.zeros(2))
        self._publish_state(self.step, -1.0, p, np.zeros(2))

    def _shutdown(self) -> None:
        log.info("agent %d: stopping: hold", self.id)
        self.mode = "stopping"
        try:
            self.autopilot.hold()
        except Exception as e:  # best effort on the way out
            log.warning("agent %d: hold failed: %s", self.id, e)
        s = self.timings.summary()
        if s:
            log.info(
                "agent %d: %d control updates, total ms median %.2f p95 %.2f",
                self.id,
                len(self.timings.updates),
                s["total_ms"]["median"],
                s["total_ms"]["p95"],
            )

    # ------------------------------------------------------------ messages

    def _publish_state(self, k: int, t_s: float, p: np.ndarray, v: np.ndarray) -> None:
        self._last_state_pub = t_s
        self.bus.publish(
            wire.AgentState(
                sender=self.id,
                t_s=float(t_s),
                pos_m=p,
                vel_mps=v,
                mode=self.mode,
                health=int(self.health),
                step=int(k),
            )
        )

    # ------------------------------------------------------------ one control update

    def _control_update(
        self, k: int, t_s: float, p: np.ndarray, v: np.ndarray, *, first: bool
    ) -> None:
        from onboard.planner import hsignature

        tm = UpdateTimings()
        t_start = time.perf_counter()
        # real time: every wait of this update together stays within a share of the period, so
        # a slow or silent neighbour delays the update by a bounded amount, not per exchange
        self._update_deadline = t_start + self.cfg.update_budget_fraction * self.cfg.ts_s
        self.last_positions[self.id] = p
        link = getattr(self.bus, "link", None)
        if link is not None:
            link.set_own_position(p)

        # a newer assignment of the ground station, from the step it names
        self._apply_assignment(k)

        # 1. states of this step
        self._publish_state(k, t_s, p, v)
        alive = self.bus.alive() - {self.id}
        w0 = time.perf_counter()
        states, _missed = self.bus.wait_states(k, alive, self._wait_s())
        tm.waiting_ms += (time.perf_counter() - w0) * 1e3
        for j, st in states.items():
            self.last_positions[j] = np.asarray(st.pos_m, dtype=float)
        self.heard = set(states)
        # vehicles whose process died: keep clear of where they were last heard (they hold)
        for j in list(self.last_positions):
            if j != self.id and j not in alive:
                self.lost_agents[j] = self.last_positions[j]
        for j in alive:
            self.lost_agents.pop(j, None)

        world = self.bus.latest_world()
        if world is None:
            obstacles = self.scenario.obstacles_at_start()
            self.health |= wire.HEALTH_NO_WORLD
        else:
            obstacles = world.obstacles
            self.health &= ~wire.HEALTH_NO_WORLD

        others: dict[int, np.ndarray] = {}
        for j in self.heard:
            plan = self.last_plans.get(j)
            others[j] = shift_plan(plan) if plan is not None else self.last_positions[j]
        for j, pj in self.lost_agents.items():
            others[j] = pj

        # 2. ADMM
        members = set(self.group_members)
        proposal = self._propose_neighbours(p, members)
        self.planner.begin_step(k, t_s, p, v, obstacles, others)
        iterations = self.cfg.admm_iterations + (self.cfg.init_iterations if first else 0)
        for it in range(iterations):
            t0 = time.perf_counter()
            xmsg = self.planner.predict()
            tm.prediction_ms += (time.perf_counter() - t0) * 1e3
            xmsg = _with_fields(xmsg, proposed_neighbours=proposal, group_id=self.group_id)
            self.bus.publish(xmsg)
            peers = (self.heard if it == 0 else set(self.neighbours)) - {self.id}
            w0 = time.perf_counter()
            xs, _ = self.bus.wait_admm_x(k, it, peers, self._wait_s())
            tm.waiting_ms += (time.perf_counter() - w0) * 1e3
            for j, m in xs.items():
                self.last_plans[j] = np.asarray(m.positions_m, dtype=float)
            if it == 0:
                self._set_neighbours(proposal, xs)
            t0 = time.perf_counter()
            self.planner.receive_x({j: m for j, m in xs.items() if j in self.neighbours})
            duals = self.planner.coordinate()
            tm.coordination_ms += (time.perf_counter() - t0) * 1e3
            for msg in duals.values():
                self.bus.publish(msg)
            w0 = time.perf_counter()
            ds, _ = self.bus.wait_admm_dual(k, it, set(self.neighbours), self._wait_s())
            tm.waiting_ms += (time.perf_counter() - w0) * 1e3
            self.planner.receive_dual(ds)

        result = self.planner.plan
        if not result.ok:
            self.fallbacks += 1
            self.health |= wire.HEALTH_SOLVER_FALLBACK
            log.warning("agent %d step %d: planner status %s; flying fallback", self.id, k,
                        result.status.name)
            result = self._fallback_plan(t_s)
        else:
            self.health &= ~wire.HEALTH_SOLVER_FALLBACK
        self._plan_pos = np.asarray(result.positions_m, dtype=float)
        self._plan_vel = np.asarray(result.velocities_mps, dtype=float)
        self._plan_t0 = t_s
        self.last_plans[self.id] = self._plan_pos

        # 3. homology class and group
        t0 = time.perf_counter()
        goal_c = np.asarray(self.scenario.goal.center, dtype=float)
        key_obs = hsignature.key_obstacles(obstacles)
        self.hclass = hsignature.agent_class_key(self._plan_pos, goal_c, key_obs,
                                                 axis_m=self.axis_m, t_s=t_s)
        relation = hsignature.ClassRelation(goal_c, key_obs, axis_m=self.axis_m, t_s=t_s)
        tm.hsignature_ms = (time.perf_counter() - t0) * 1e3
        self.bus.publish(
            wire.GroupReport(
                sender=self.id,
                t_s=t_s,
                step=k,
                hclass=self.hclass,
                visible=tuple(sorted(self.heard)),
                members=self.group_members,
                group_id=self.group_id,
                epoch=self.mission.epoch,
            )
        )
        w0 = time.perf_counter()
        reports, _ = self.bus.wait_group_reports(k, self.heard, self._wait_s())
        tm.waiting_ms += (time.perf_counter() - w0) * 1e3
        where = {j: self.last_positions[j] for j in self.heard | {self.id}}
        view = self.groups.update(
            self.hclass, {j: (r.hclass, set(r.visible)) for j, r in reports.items()}, self.heard,
            positions=where, same=relation.same,
        )
        if view.changed and tuple(view.members) != self.group_members:
            log.info(
                "agent %d step %d: group %s -> %s", self.id, k, self.group_members, view.members
            )
            self.group_members = tuple(view.members)
            self.group_id = view.group_id

        # arrival
        # at the destination, slow, and flying a formation that holds every live vehicle (a
        # sub-formation of a split has not arrived; a vehicle whose process died is not waited for)
        dist = float(np.hypot(*(p - self.mission.destination_m)))
        speed = float(np.hypot(*v))
        self.arrived = (
            dist <= self.scenario.goal.arrival_tolerance_m
            and speed <= self.scenario.goal.arrival_speed_mps
            and alive | {self.id} <= set(self.mission.members)
        )
        if self.arrived and self.mode == "flying":
            self.mode = "arrived"
        elif not self.arrived and self.mode == "arrived":
            self.mode = "flying"

        # 5. telemetry
        nb_pos = {j: self.last_positions[j] for j in self.neighbours if j in self.last_positions}
        self.fitness_deg = fitness_term_deg(p, nb_pos, self.mission.offsets_m)
        tm.total_ms = (time.perf_counter() - t_start) * 1e3
        self.timings.add(tm)
        primal, dual = self.planner.residuals
        counters = dict(getattr(self.bus, "counters", {}))
        self.bus.publish(
            wire.Telemetry(
                sender=self.id,
                t_s=t_s,
                step=k,
                mode=self.mode,
                pos_m=p,
                vel_mps=v,
                plan_m=self._plan_pos,
                neighbours=self.neighbours,
                group_id=self.group_id,
                epoch=self.mission.epoch,
                prediction_ms=tm.prediction_ms,
                coordination_ms=tm.coordination_ms,
                waiting_ms=tm.waiting_ms,
                update_ms=tm.total_ms,
                primal_residual=float(primal),
                dual_residual=float(dual),
                fitness_deg=self.fitness_deg,
                solver_status=result.status.name.lower(),
                slack=float(result.slack_max),
                arrived=self.arrived,
                counters={str(a): int(b) for a, b in counters.items() if isinstance(b, int)},
                members=tuple(self.group_members),
            )
        )
        log.debug(
            "agent %d step %d: predict %.2f coord %.2f wait %.2f total %.2f ms, nb %s, group %s",
            self.id, k, tm.prediction_ms, tm.coordination_ms, tm.waiting_ms, tm.total_ms,
            self.neighbours, self.group_members,
        )

    # ------------------------------------------------------------ helpers

    _update_deadline: float = math.inf

    def _wait_s(self) -> float:
        """How long the next exchange of this update may wait [s]: the per-exchange timeout, in
        real time also cut to what is left of the update's budget (in lockstep simulated time
        waits for the vehicles, so only the wall-clock timeout against a dead peer applies)."""
        if self.lockstep:
            return self.timeout_s
        return min(self.timeout_s, max(0.0, self._update_deadline - time.perf_counter()))

    def _propose_neighbours(self, p: np.ndarray, members: set[int]) -> tuple[int, ...]:
        cands = [j for j in self.heard if j in members and j in self.last_positions]
        cands.sort(key=lambda j: (float(np.hypot(*(self.last_positions[j] - p))), j))
        return tuple(sorted(cands[: self.cfg.max_neighbours]))

    def _set_neighbours(self, proposal: tuple[int, ...], xs: Mapping[int, wire.AdmmX]) -> None:
        # the pair (i, j) is decided from both proposals alone, so both sides agree even while
        # their group views differ for a period or two (hysteresis)
        mine = set(proposal)
        nbrs = {j for j, m in xs.items() if j in mine or self.id in set(m.proposed_neighbours)}
        new = tuple(sorted(nbrs))
        if new != self.neighbours:
            self.neighbours = new
        offsets = {j: self._offset(j) for j in new}
        self.planner.set_neighbours(offsets)

    def _offset(self, j: int) -> np.ndarray:
        off = self.mission.offsets_m.get(j)
        if off is not None:
            return np.asarray(off, dtype=float)
        # a neighbour outside the current assignment (e.g. just merged): nominal slots
        slots = self.scenario.goal_positions()
        return slots[self.id] - slots[j]

    def _apply_assignment(self, k: int) -> None:
        """Fly the newest assignment once its ``apply_step`` has come. The ground station names
        a step a few periods ahead, so every vehicle of a group switches at the same step; one
        that arrives after its step is flown at once (and said so)."""
        a = self.bus.latest_assignment()
        if a is None or a.epoch <= self.mission.epoch or (0 <= k < a.apply_step):
            return
        if a.apply_step >= 0 and k > a.apply_step:
            log.warning("agent %d step %d: assignment epoch %d arrived late (for step %d)",
                        self.id, k, a.epoch, a.apply_step)
        self.mission = mission_from_assignment(a)
        self.planner.set_goal(self.mission.destination_m)
        # the group view stays the vehicle's own (it may already have moved on); the assignment
        # gives the destination and the formation offsets
        log.info(
            "agent %d: assignment epoch %d: group %d %s, destination %s",
            self.id, a.epoch, a.group_id, self.mission.members,
            np.round(self.mission.destination_m, 2),
        )

    def _fallback_plan(self, t_s: float):
        """The time-shifted previous plan if it is still usable, else brake and hold."""
        if self._plan_pos is not None:
            steps = max(1, round((t_s - self._plan_t0) / self.cfg.ts_s))
            if steps < len(self._plan_pos) - 1:
                return _ShiftedPlan(
                    shift_plan(self._plan_pos, steps), shift_plan(self._plan_vel, steps)
                )
        return self.planner.hold_plan()


@dataclass(frozen=True)
class _ShiftedPlan:
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    slack_max: float = 0.0

    @property
    def status(self):
        from onboard.planner.types import SolveStatus

        return SolveStatus.ERROR


def _with_fields(msg, **changes):
    import dataclasses

    names = {f.name for f in dataclasses.fields(msg)}
    return dataclasses.replace(msg, **{k: v for k, v in changes.items() if k in names})
