"""The onboard control loop: :class:`onboard.core.AgentCore` driven over MAVLink and Zenoh.

:class:`OnboardAgent` is the driver and the only place that ties the decisions of the core,
the bus, the autopilot and time together. The loop is driven by the autopilot's
LOCAL_POSITION_NED stream: every position is answered with a velocity setpoint stamped with
the position's ``time_boot_ms`` (which is what a lockstep simulator waits for), and at every
control period ``planner.ts_s`` a control update (:meth:`OnboardAgent.control_update`) runs
first. It calls the core's phases in order and does what they ask: publish their messages,
wait (bounded) for the answers of the senders they name, hand what came to the next phase:

1. ``begin_update`` (newer assignment, own state) -> publish the state, wait for the states of
   this step of every live vehicle -> ``states_arrived`` (with the newest world message);
2. per ADMM iteration: ``predict`` -> publish x, wait for x -> ``x_arrived`` -> publish the
   duals, wait for duals -> ``duals_arrived`` (with ``planner.duals_in_state`` nothing to
   publish or wait for at the last iteration: those duals go with the next state);
3. ``classify`` -> publish the group report for the ground tools (the other vehicles take it
   from this vehicle's next state; nothing to wait for);
4. ``finish`` -> publish the telemetry; fly ``core.plan``.

In real time all the waits of one update share a budget (:class:`WaitBudget`); in lockstep
only the timeout against a dead peer applies. The driver measures the wall time of each phase
and of the waits and hands them to ``finish``. Between control updates the setpoint follows
the plan with position feedback (:func:`follow_plan`).

In real time the setpoint stream does not pause while an update runs: a
:class:`SetpointKeeper` thread takes the autopilot link for the length of the update and answers
each position with a setpoint of the plan in force, so that an update longer than the
autopilot's offboard timeout (PX4 ``COM_OF_LOSS_T``, 0.5 s by default; a slow first update on a
loaded machine) never lets its watchdog take the vehicle over. The link is used by one thread at
a time: the keeper from its start to its join, the loop otherwise. In lockstep the simulator
waits for the setpoints instead, time does not run during an update, and no keeper is used.
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ParamSpec, TypeVar

import numpy as np

from onboard import wire
from onboard.commands import CommandChannel
from onboard.core import AgentCore, Outgoing, UpdateTimings
from onboard.cpu import CpuAccount, summary_line
from onboard.errors import AutopilotError
from onboard.protocols import AgentBus, AutopilotLink, PositionSample
from onboard.scenario import PlannerConfig, Scenario
from onboard.takeoff import (
    LANDED_ON_GROUND,
    GroundLink,
    LinkView,
    Phase,
    TakeoffSequence,
    all_started,
    health_of,
)

log = logging.getLogger(__name__)

LAND_BELOW_MPS = 0.1  # command land: the autopilot lands the vehicle once it is this slow

_P = ParamSpec("_P")
_R = TypeVar("_R")


# ---------------------------------------------------------------- setpoints between updates


class SetpointKeeper:
    """While a control update runs (real time): answer the autopilot's positions from a thread.

    ``answer(pos)`` turns a position into the setpoint to send (the plan in force, with position
    feedback). Used as a context manager around the update: the thread owns the autopilot link
    from ``__enter__`` to ``__exit__`` (which joins it), so the link is never used by two threads
    at once. ``sent`` counts the setpoints it sent, over all the updates it kept; ``last`` is the
    newest position it answered during the latest update (None if none)."""

    def __init__(self, autopilot: AutopilotLink,
                 answer: Callable[[PositionSample], np.ndarray], *,
                 poll_s: float = 0.02) -> None:
        self.autopilot = autopilot
        self.answer = answer
        self.poll_s = poll_s
        self.sent = 0
        self.last: PositionSample | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> SetpointKeeper:
        self._stop.clear()
        self.last = None
        self._thread = threading.Thread(target=self._run, name="setpoint-keeper", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.autopilot.send_heartbeat_if_due()
                pos = self.autopilot.next_position(timeout_s=self.poll_s)
                if pos is None:
                    continue
                self.autopilot.send_velocity(self.answer(pos), time_boot_ms=pos.time_boot_ms)
                self.sent += 1
                self.last = pos
        except Exception:  # the loop takes the link back after the update and sees the fault
            log.exception("setpoint keeper stopped")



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


# ---------------------------------------------------------------- timings


def timed_ms(fn: Callable[_P, _R], *args: _P.args, **kwargs: _P.kwargs) -> tuple[_R, float]:
    """``fn(*args, **kwargs)`` and the wall time it took [ms]."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, (time.perf_counter() - t0) * 1e3


@dataclass
class TimingLog:
    updates: list[UpdateTimings] = field(default_factory=list)

    def add(self, t: UpdateTimings) -> None:
        self.updates.append(t)
        if len(self.updates) > 100_000:
            del self.updates[:50_000]

    def summary(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        columns = {
            "prediction_ms": [u.prediction_ms for u in self.updates],
            "coordination_ms": [u.coordination_ms for u in self.updates],
            "waiting_ms": [u.waiting_ms for u in self.updates],
            "hsignature_ms": [u.hsignature_ms for u in self.updates],
            "total_ms": [u.total_ms for u in self.updates],
        }
        for name, column in columns.items():
            vals = sorted(column)
            if vals:
                out[name] = {
                    "median": statistics.median(vals),
                    "p95": vals[min(len(vals) - 1, int(0.95 * len(vals)))],
                    "max": vals[-1],
                }
        return out


@dataclass
class WaitBudget:
    """How long each exchange of a control update may wait [s].

    Every wait gets the per-exchange ``timeout_s``; in real time also cut to what is left of
    the update's ``budget_s`` (started by :meth:`start`), so a slow or silent neighbour delays
    an update by a bounded amount, not per exchange. In lockstep simulated time waits for the
    vehicles, so only the wall-clock timeout against a dead peer applies.
    """

    timeout_s: float
    budget_s: float
    lockstep: bool
    clock: Callable[[], float] = time.perf_counter
    deadline: float = math.inf

    @classmethod
    def for_planner(cls, cfg: PlannerConfig, *, lockstep: bool,
                    clock: Callable[[], float] = time.perf_counter) -> WaitBudget:
        timeout = cfg.lockstep_exchange_timeout_s if lockstep else cfg.exchange_timeout_s
        return cls(timeout, cfg.update_budget_fraction * cfg.ts_s, lockstep, clock)

    def start(self) -> None:
        self.deadline = self.clock() + self.budget_s

    def wait_s(self) -> float:
        if self.lockstep:
            return self.timeout_s
        return min(self.timeout_s, max(0.0, self.deadline - self.clock()))


# ---------------------------------------------------------------- the agent


class OnboardAgent:
    """One vehicle's companion program: drives an :class:`AgentCore` with a bus and an autopilot.

    ``autopilot`` is an :class:`onboard.protocols.AutopilotLink` (the MAVLink adapter), ``bus``
    an :class:`onboard.protocols.AgentBus` (a ``SwarmBus``). ``clock`` selects the time base of
    control steps: ``"autopilot"`` (time_boot_ms; the simulator's simulated time) or
    ``"system"`` (the companion computer's wall clock, for real vehicles whose autopilot clocks
    differ; keep the computers' clocks synchronised).
    """

    def __init__(
        self,
        agent_id: int,
        scenario: Scenario,
        autopilot: AutopilotLink,
        bus: AgentBus,
        *,
        lockstep: bool = False,
        clock: str = "autopilot",
        core: AgentCore | None = None,
        stop_event: threading.Event | None = None,
        wall_time: Callable[[], float] = time.monotonic,
        wait_for: tuple[int | str, ...] = (),
    ) -> None:
        if clock not in ("autopilot", "system"):
            raise ValueError(f"clock must be 'autopilot' or 'system', got {clock!r}")
        self.id = agent_id
        self.scenario = scenario
        self.cfg = scenario.planner
        self.autopilot = autopilot
        self.bus = bus
        self.lockstep = lockstep
        self.clock = clock
        self.core = core or AgentCore(agent_id, scenario)
        self.stop_event = stop_event or threading.Event()
        self.wait_for = tuple(wait_for)  # liveliness tokens (services) to see before taking off
        self._wall = wall_time
        self.budget = WaitBudget.for_planner(self.cfg, lockstep=lockstep)
        self.timings = TimingLog()
        # the control thread's CPU by part, from the first control step on (onboard.cpu)
        self.cpu = CpuAccount()
        self.cpu_report: dict | None = None  # set on the way out (_shutdown)
        self._step = -1  # the step of the latest control update
        # real time: control steps that had no update (the update before overran the period)
        self.steps_skipped = 0
        self._skip_warn_at = 1  # the next count of skipped steps to warn at (then doubled)
        self._last_state_pub = -1.0
        self._last_state_wall = wall_time()
        self._state_period = 1.0 / 10.0
        self._connect_timeout_s = 30.0
        self.control_retakes = 0  # control taken again before the mission started
        # operator commands (gs/cmd), judged and answered; started with the bus in run()
        self.commands: CommandChannel | None = None
        self._step_t_s = 0.0  # t_s of the latest control update
        self._land_sent = False  # command land: the autopilot was told to land
        # real time: the setpoint stream goes on while an update runs (lockstep: not needed)
        self.keeper: SetpointKeeper | None = (
            None if lockstep else SetpointKeeper(autopilot, self._answer))

    # ------------------------------------------------------------ time

    def _time_s(self, pos: PositionSample) -> float:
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
            self.commands = CommandChannel(self.bus, self.id,
                                           clock=lambda: (self._step, self._step_t_s))
            self.commands.start()
            self._wait_ready(connect_timeout_s)
            self._connect_timeout_s = connect_timeout_s
            if self.on_ground():
                self.ground_start()  # onboard.takeoff: wait for `takeoff`, climb, take control
            else:
                self.autopilot.start_control(connect_timeout_s)
        except AutopilotError as e:
            log.error("agent %d: cannot take control of the autopilot: %s", self.id, e)
            return 3
        self.core.took_control()
        log.info("agent %d: in control; flying to %s", self.id,
                 np.round(self.core.mission.destination_m, 2))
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

    # ------------------------------------------------------------ on the ground (onboard.takeoff)

    def on_ground(self, timeout_s: float = 2.0) -> bool:
        """Does the autopilot report the vehicle on the ground (EXTENDED_SYS_STATE)? Waits up
        to ``timeout_s`` for its first report; an autopilot that gives none, or a link that
        cannot command a takeoff, counts as in the air (control is then taken at once)."""
        ap = self.autopilot
        if not isinstance(ap, GroundLink):
            return False
        deadline = self._wall() + timeout_s
        state = ap.status().landed_state
        while state == 0 and self._wall() < deadline and not self.stop_event.is_set():
            ap.send_heartbeat_if_due()
            self.stop_event.wait(0.05)
            state = ap.status().landed_state
        return state == LANDED_ON_GROUND

    def ground_start(self) -> None:
        """The vehicle is on the ground: answer each position with zero velocity until a
        ``takeoff`` command for it is due, then climb to ``vehicles.altitude_m`` through the
        autopilot's own takeoff and take control; return at the step after the one at which
        every vehicle taking off is ready (see :mod:`onboard.takeoff`). Raises AutopilotError
        when the takeoff is not done within its bound."""
        ap = self.autopilot
        assert isinstance(ap, GroundLink)
        alt = self.scenario.vehicles.altitude_m
        seq = TakeoffSequence(ap.flavour, alt)
        log.info("agent %d: on the ground; waiting for a takeoff command", self.id)
        step, start_step = -1, None
        while not self.stop_event.is_set():
            ap.send_heartbeat_if_due()
            pos = ap.next_position(timeout_s=0.5)
            if pos is None:
                if self.lockstep:
                    self.bus.resend_if_stalled()
                continue
            if pos.time_boot_ms <= 0 and self.clock == "autopilot":  # lockstep, not yet running
                ap.send_velocity(np.zeros(2), time_boot_ms=pos.time_boot_ms)
                continue
            t_s = self._time_s(pos)
            k = self._step_of(t_s)
            if start_step is not None and k > start_step:
                ap.send_velocity(np.zeros(2), time_boot_ms=pos.time_boot_ms)
                log.info("agent %d: at %.1f m and in control; the mission starts at step %d",
                         self.id, -float(pos.z_m), k)
                return
            st = ap.status()
            if k > step:
                step = k
                command = self.commands.due(k) if self.commands is not None else None
                if seq.phase is Phase.GROUND and command is not None and command.kind == "takeoff":
                    log.info("agent %d: takeoff to %.1f m (command %d, step %d)", self.id, alt,
                             command.cmd_seq, k)
                    seq.start(t_s)
                if self._ground_exchange(k, t_s, pos, seq.state_mode):
                    start_step = k
            request = seq.step(t_s, LinkView(st.armed, st.mode_name, st.in_control,
                                             -float(pos.z_m)))  # LocalPosition.z_m: down
            if seq.error is not None:
                raise AutopilotError(seq.error)
            if request is not None:  # before the setpoint: lockstep handles it at this tick
                if request.kind == "arm":
                    ap.request_arm()
                elif request.kind == "takeoff":
                    ap.request_takeoff(request.alt_m)
                else:
                    ap.request_mode(request.mode)
            refusal = ap.take_refusal()
            if refusal is not None:
                log.warning("agent %d: %s; asking again", self.id, refusal)
            ap.send_velocity(np.zeros(2), time_boot_ms=pos.time_boot_ms)

    def _ground_exchange(self, k: int, t_s: float, pos: PositionSample, mode: str) -> bool:
        """Before the mission, once a step: publish this vehicle's state (``mode``), collect
        every live vehicle's state of step ``k``; True when the mission may start."""
        p = np.asarray(pos.pos_m, dtype=float)
        self._step, self._step_t_s = k, t_s
        self.bus.set_own_position(p)
        self._publish_state(wire.AgentState(
            sender=self.id, t_s=float(t_s), pos_m=p, vel_mps=np.asarray(pos.vel_mps, dtype=float),
            mode=mode, health=health_of(mode), step=k))
        self.budget.start()
        states, _ = self.bus.wait_states(k, self.bus.alive() - {self.id}, self.budget.wait_s())
        return all_started(mode, states, k)

    def _loop(self) -> None:
        started = False
        while not self.stop_event.is_set():
            pos = self.cpu.measure("mavlink.position", self._next_position)
            if pos is None:
                if self.lockstep:  # the tick does not come: a peer may lack one of ours
                    self.bus.resend_if_stalled()
                if self.autopilot.lost:
                    # no autopilot time: the last one, advanced by the wall time since
                    t_now = self._last_state_pub + (self._wall() - self._last_state_wall)
                    self._publish_state(self.core.autopilot_lost(t_now))
                continue
            self.core.autopilot_back()
            t_s = self._time_s(pos)
            p = np.asarray(pos.pos_m, dtype=float)
            v = np.asarray(pos.vel_mps, dtype=float)
            if not started:
                # control steps start once simulated time has begun to run (lockstep: all armed)
                if pos.time_boot_ms <= 0 and self.clock == "autopilot":
                    if not self.autopilot.in_control:
                        self._take_control_again()
                    self.autopilot.send_velocity(np.zeros(2), time_boot_ms=pos.time_boot_ms)
                    continue
                started = True
                self.cpu.start()
                self._step = self._step_of(t_s) - 1
            k = self._step_of(t_s)
            if k > self._step:
                self._count_skipped(k)
                self._step = k
                # a failsafe (or the pilot) that took the vehicle out of offboard in flight is
                # not undone here; the others are told, and fly on without it
                self.core.control_changed(self.autopilot.in_control)
                if self.keeper is None:
                    self.control_update(k, t_s, p, v)
                else:
                    with self.keeper:
                        self.control_update(k, t_s, p, v)
                    # the update's own position is as old as the update (200-400 ms on a
                    # loaded machine): answer the newest one the keeper saw, with the new plan
                    newer = self.keeper.last
                    if newer is not None and newer.time_boot_ms > pos.time_boot_ms:
                        pos, t_s = newer, self._time_s(newer)
                        p = np.asarray(newer.pos_m, dtype=float)
                        v = np.asarray(newer.vel_mps, dtype=float)
            elif t_s - self._last_state_pub >= self._state_period:
                self._publish_state(self.core.state_message(k, t_s, p, v), between=True)
            self.cpu.measure("mavlink.setpoint", self._answer_position, t_s, p, pos.time_boot_ms)
            if (self.core.landing and not self._land_sent
                    and float(np.hypot(*v)) < LAND_BELOW_MPS):
                self._land()

    def _count_skipped(self, k: int) -> None:
        """Count the control steps between the latest update and step ``k`` that had none (the
        update before ran past their start: in real time, a computer too slow or too loaded for
        the mission). Warned about at 1, 2, 4, 8, ... skipped steps."""
        missed = k - self._step - 1
        if self._step < 0 or missed <= 0:
            return
        self.steps_skipped += missed
        if self.steps_skipped >= self._skip_warn_at:
            while self._skip_warn_at <= self.steps_skipped:
                self._skip_warn_at *= 2
            log.warning("agent %d: %d control steps skipped so far (step %d): its updates overran "
                        "the %.0f ms control period; this computer cannot keep up with the mission "
                        "in real time", self.id, self.steps_skipped, k, self.cfg.ts_s * 1e3)

    def _land(self) -> None:
        """Command ``land``, once held and slow: hand over to the autopilot's own land mode
        (PX4 AUTO.LAND, ArduPilot LAND), which descends and disarms on the ground."""
        self._land_sent = True
        ok = bool(self.autopilot.land())
        if ok:
            log.info("agent %d: landing (autopilot land mode)", self.id)
            self.core.handed_to_land()
        else:
            log.error("agent %d: the autopilot did not take the land mode; holding", self.id)

    def _take_control_again(self) -> None:
        """Before the mission has started (a lockstep simulator frozen at t = 0 until every
        vehicle is in control), an autopilot that left offboard (its watchdog fired while this
        process was starved of CPU) is taken back: time has not run, so the flight is the same.
        Once the mission runs, a failsafe is left to the autopilot and the operator."""
        self.control_retakes += 1
        log.warning("agent %d: the autopilot left offboard before the mission started; "
                    "taking control again", self.id)
        try:
            self.autopilot.start_control(self._connect_timeout_s)
        except AutopilotError as e:  # keep answering: the simulator starts without this one
            log.error("agent %d: cannot take control again: %s", self.id, e)

    def _next_position(self) -> PositionSample | None:
        self.autopilot.send_heartbeat_if_due()
        return self.autopilot.next_position(timeout_s=0.5)

    def _answer_position(self, t_s: float, p: np.ndarray, time_boot_ms: int) -> None:
        self.autopilot.send_velocity(self._setpoint(t_s, p), time_boot_ms=time_boot_ms)

    def _answer(self, pos: PositionSample) -> np.ndarray:
        """The setpoint answering ``pos`` (the keeper's, during an update)."""
        return self._setpoint(self._time_s(pos), np.asarray(pos.pos_m, dtype=float))

    def _setpoint(self, t_s: float, p: np.ndarray) -> np.ndarray:
        plan = self.core.plan
        if plan is None:
            return np.zeros(2)
        return follow_plan(
            t_s,
            plan.t0_s,
            self.cfg.ts_s,
            plan.positions_m,
            plan.velocities_mps,
            p,
            gain=self.cfg.position_gain,
            max_speed_mps=self.scenario.vehicles.max_speed_mps,
            lead_s=self.cfg.velocity_lead_s,
        )

    def _shutdown(self) -> None:
        log.info("agent %d: stopping: hold", self.id)
        self.cpu_report = self.cpu.report()  # the flight's, before the way out
        log.info("agent %d: %s", self.id, summary_line(self.cpu_report))
        if self.commands is not None:
            self.commands.close()
        self.core.stopping()
        try:
            self.autopilot.hold()
        except Exception as e:  # best effort on the way out
            log.warning("agent %d: hold failed: %s", self.id, e)
        s = self.timings.summary()
        if s:
            log.info(
                "agent %d: %d control updates, total ms median %.2f p95 %.2f; %d setpoints "
                "sent while an update ran; the longest pause of the setpoint stream %d ms "
                "(%d long ones)",
                self.id,
                len(self.timings.updates),
                s["total_ms"]["median"],
                s["total_ms"]["p95"],
                self.keeper.sent if self.keeper is not None else 0,
                self.autopilot.counters.get("setpoint_gap_max_ms", 0),
                self.autopilot.counters.get("setpoint_gaps_long", 0),
            )

    # ------------------------------------------------------------ one control update

    def _publish_state(self, msg: wire.AgentState, *, between: bool = False) -> None:
        self._last_state_pub = msg.t_s
        self._last_state_wall = self._wall()
        self.cpu.measure("publish", self.bus.publish, msg, between=between)

    def _send(self, out: Outgoing) -> frozenset[int]:
        for msg in out.messages:
            self.cpu.measure("publish", self.bus.publish, msg)
        return out.expect

    def _timed(self, part: str, fn: Callable[_P, _R], *args: _P.args,
               **kwargs: _P.kwargs) -> tuple[_R, float]:
        """``fn(*args, **kwargs)`` and its wall time [ms]; its CPU charged to ``part`` of the
        vehicle's :class:`~onboard.cpu.CpuAccount`."""
        t0 = time.perf_counter()
        out = self.cpu.measure(part, fn, *args, **kwargs)
        return out, (time.perf_counter() - t0) * 1e3

    def control_update(self, k: int, t_s: float, p: np.ndarray, v: np.ndarray) -> None:
        """One control update at step ``k`` from the vehicle's position ``p`` and velocity
        ``v`` at ``t_s``: the core's phases, the exchanges they ask for, their wall times (and
        the CPU of each, :attr:`cpu`)."""
        self.cpu.measure("update", self._control_update, k, t_s, p, v)
        self.cpu.update_done()

    def _control_update(self, k: int, t_s: float, p: np.ndarray, v: np.ndarray) -> None:
        core, bus, budget, cpu = self.core, self.bus, self.budget, self.cpu
        tm = UpdateTimings()
        t_start = time.perf_counter()
        budget.start()
        bus.set_own_position(p)
        self._step_t_s = t_s
        command = self.commands.due(k) if self.commands is not None else None
        self._publish_state(cpu.measure("core.begin_update", core.begin_update, k, t_s, p, v,
                                        bus.latest_assignment(), command))
        alive = bus.alive() - {self.id}
        (states, _), tm.waiting_ms = self._timed("wait.states", bus.wait_states, k, alive,
                                                 budget.wait_s())
        # a vehicle whose token went during the wait is gone for this update, as one gone before
        # it: a killed or cut-off peer's step is always waited for until its token goes, so
        # where in that wait the loss was seen no longer changes the flight (lockstep repeats)
        alive &= bus.alive()
        cpu.measure("core.states_arrived", core.states_arrived, states, alive, bus.latest_world())
        for it in range(core.iterations):
            out, ms = self._timed("core.predict", core.predict)
            tm.prediction_ms += ms
            expect = self._send(out)
            (xs, _), ms = self._timed("wait.x", bus.wait_admm_x, k, it, expect, budget.wait_s())
            tm.waiting_ms += ms
            out, ms = self._timed("core.x_arrived", core.x_arrived, xs)
            tm.coordination_ms += ms
            ds: dict[int, wire.AdmmDuals] = {}
            if out.messages or out.expect:  # (none: the duals go with the next state)
                expect = self._send(out)
                (ds, _), ms = self._timed("wait.duals", bus.wait_admm_duals, k, it, expect,
                                          budget.wait_s())
                tm.waiting_ms += ms
            cpu.measure("core.duals_arrived", core.duals_arrived, ds)
        # the group report goes to the ground tools now, to the vehicles with the next state
        out, tm.hsignature_ms = self._timed("core.classify", core.classify)
        self._send(out)
        tm.total_ms = (time.perf_counter() - t_start) * 1e3
        self.timings.add(tm)
        counters = {**bus.counters, "steps_skipped": self.steps_skipped}
        if self.commands is not None:
            counters = {**counters, **self.commands.counters}
        cpu.measure("publish", bus.publish, cpu.measure("core.finish", core.finish, tm, counters))
