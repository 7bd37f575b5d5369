"""AgentCore: one vehicle's control update (the paper's Algorithm 2) as a sans-IO state machine.

The core decides; it never blocks, sleeps, reads a clock or touches a bus. A driver feeds it
what arrived and sends what it returns. One control update is a fixed sequence of phases, one
method each; every exchange phase returns an :class:`Outgoing` (the messages to send and the
senders whose answer the next phase consumes), so the driver knows whom to wait for::

    state = core.begin_update(k, t_s, pos_m, vel_mps, assignment)   # publish state
    core.states_arrived(states, alive, world)           # newest states of `alive` vehicles
    for it in range(core.iterations):
        out = core.predict()                            # send out.messages (the AdmmX) ...
        out = core.x_arrived(xs)                        # ... x of out.expect; send the duals
        core.duals_arrived(duals)                       # AdmmDuals of out.expect
    out = core.classify()                               # send the GroupReport (ground)
    telemetry = core.finish(timings, counters)          # send; fly core.plan

The group report of an update (the class of the plan flown and the vehicle's group view)
travels with the vehicle's state of its next update (``AgentState.report``): the others take
it from there at :meth:`AgentCore.states_arrived`, where the group view is updated, before the
plans that use it. That is the moment the report of an update was used anyway (its view shapes
the next update's neighbours and formation), without a message and a wait of its own. The same
report also goes out alone at :meth:`AgentCore.classify` for the ground tools (the ground
station assigns from it at once); no vehicle subscribes to that key.

With ``planner.duals_in_state`` the duals of an update's last ADMM iteration travel the same
way (``AgentState.duals``): they enter nothing of that update (the plan flown is the last
prediction's), only the warm start of the next, so :meth:`AgentCore.x_arrived` of the last
iteration sends and expects nothing, and :meth:`AgentCore.states_arrived` hands the neighbours'
carried duals to the planner before its step begins, where the last iteration's
``duals_arrived`` does otherwise. A vehicle receives and waits for one message per neighbour
and update less; the flight is the same unless a link goes down between two updates (the duals
then go missing with the state), and every state carries up to ``max_neighbours`` entries to
every vehicle (off by default for those bytes).

Calling a phase out of turn raises RuntimeError. What an update consumed (every message passed
in, named by sender and step or time; the world's t_s; the epoch flown) goes out in
``Telemetry.inputs``, so that ``swarm-onboard replay --verify`` can feed exactly those again.

**Late and lost messages.** A phase is fed, per expected sender, the message of this round if
it came and otherwise that sender's newest older one (the bus hands it over; see
``SwarmBus.wait_admm_x``). The core takes any message up to ``planner.keep_neighbour_steps``
control periods old: a neighbour heard that recently keeps its place in the formation and the
group, flown on its newest plan time-shifted to now, and a vehicle that has not heard a
neighbour's x of this round uses its older x (the ADMM iterates on stale copies, as an
asynchronous ADMM does). Older than that, the vehicle counts as unheard. Collision avoidance
never waits for a message: every vehicle heard within the window stays in the separation
rows with its newest plan, time-shifted, and a clearance that grows with the plan's age
(``AdmmAgent.stale_margin_m``); a plan that comes too close to the stopping path of a
vehicle whose process died (or whose autopilot took over) is not flown (brake instead, see
:meth:`AgentCore.classify`). An alive vehicle unheard beyond the window whose newest plan (or
position) puts it within radio range and line of sight now stays in the separation rows for up
to ``planner.unheard_avoid_s``: its silence is loss, not distance or a blocker.

**The radio hold.** Each update a vehicle counts the vehicles it expected to hear (alive,
heard within the last RADIO_WINDOW_STEPS periods, in radio reach by what it knows) and how many
of them a new state came from. When, over its newest RADIO_WINDOW_SAMPLES of these samples, the
share heard falls below ``planner.radio_hold_share`` it brakes to a hold (as an operator hold
does; ``HEALTH_RADIO_HOLD`` in its state) and flies on once the share is back at
``planner.radio_resume_share`` (an operator ``resume`` ends it too). Below that share the
vehicles plan on knowledge of each other seconds old, and at 90 % loss they flew into each
other (docs/faults.md).

The drivers: :class:`onboard.agent.OnboardAgent` (bus waits, the real-time budget of the
waits, wall-time measurement, the autopilot), :func:`onboard.replay.verify` (the recorded
inputs) and :class:`onboard.planner.harness.Harness` (M cores in one process with an emulated
radio). Wall times are measured by the driver and handed to :meth:`AgentCore.finish`.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from onboard import wire
from onboard.planner import geometry, hsignature
from onboard.planner.admm import AdmmAgent
from onboard.planner.grouping import GroupTracker
from onboard.planner.metrics import fitness_term_deg
from onboard.planner.types import SolveStatus
from onboard.scenario import Scenario
from onboard.world import Obstacle

log = logging.getLogger(__name__)


CONFLICT_ROWS = 5  # plan samples (1 s at the default period) checked against others' plans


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


def coast_then_brake_m(pos_m: np.ndarray, vel_mps: np.ndarray, times_s: np.ndarray, *,
                       coast_s: float, decel_mps2: float) -> np.ndarray:
    """Positions (len(times_s), 2) [m] of a vehicle that flies on at ``vel_mps`` from ``pos_m``
    for ``coast_s`` and then brakes at ``decel_mps2`` to a stop, ``times_s`` after the start
    (negative times: the start)."""
    pos = np.asarray(pos_m, dtype=float).reshape(2)
    vel = np.asarray(vel_mps, dtype=float).reshape(2)
    t = np.maximum(np.asarray(times_s, dtype=float), 0.0)
    speed = float(np.hypot(*vel))
    if speed < 1e-9 or not np.isfinite(speed):
        return np.repeat(pos[None, :], len(t), axis=0)
    t_brake = np.clip(t - coast_s, 0.0, speed / decel_mps2)
    dist = speed * np.minimum(t, coast_s) + speed * t_brake - 0.5 * decel_mps2 * t_brake**2
    return pos[None, :] + dist[:, None] * (vel / speed)[None, :]


def shift_plan(plan_m: np.ndarray, steps: int = 1) -> np.ndarray:
    """The plan moved ``steps`` samples forward in time, its last sample repeated."""
    if steps <= 0 or len(plan_m) == 0:
        return plan_m
    steps = min(steps, len(plan_m) - 1)
    return np.concatenate([plan_m[steps:], np.repeat(plan_m[-1:], steps, axis=0)])


# ---------------------------------------------------------------- what the core hands out


@dataclass(frozen=True)
class Outgoing:
    """What an exchange phase asks of the driver: publish ``messages`` (in order), then collect
    the answers of ``expect`` (the senders the next phase consumes) and pass them on."""

    messages: tuple[object, ...]
    expect: frozenset[int]


@dataclass(frozen=True)
class FlightPlan:
    """The plan to fly: row k at ``t0_s + k * ts_s`` (positions and velocities (H, 2), inputs
    (N, 2)); ``fallback`` when it is not this update's solver answer."""

    t0_s: float
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    inputs_mps2: np.ndarray
    status: SolveStatus
    slack_max: float
    fallback: bool


@dataclass
class UpdateTimings:
    """Wall times of one control update [ms], measured by the driver."""

    prediction_ms: float = 0.0
    coordination_ms: float = 0.0
    waiting_ms: float = 0.0
    hsignature_ms: float = 0.0
    total_ms: float = 0.0


class _Phase(enum.Enum):
    IDLE = "begin_update"
    STATES = "states_arrived"
    PREDICT = "predict"
    X = "x_arrived"
    DUALS = "duals_arrived"
    CLASSIFY = "classify"
    FINISH = "finish"


RADIO_WINDOW_SAMPLES = 60  # the radio hold judges the newest this many (vehicle, update) samples
RADIO_MIN_SAMPLES = 20  # fewer (the first updates, a group of two or three): no verdict
RADIO_WINDOW_STEPS = 25  # samples of updates older than this are forgotten
# vehicles whose liveliness went within this long of each other went "at once"; when at least
# two did, and at least as many as are left, the radio hold takes this vehicle's own link for the
# likelier cause than as many processes dying together (see AgentCore._isolated)
VANISH_WINDOW_S = 1.0
# a silence (updates running without a fresh state from any vehicle expected in reach) holds
# once it spans planner.radio_silence_updates updates and this many samples of live vehicles
# heard within RADIO_SILENCE_RECENT_S: at 50 % independent loss 16 samples all lost happen once
# in 65536 (three updates with 11 vehicles in reach, four with five, six with three). Only the
# recently heard count: a vehicle heard seconds ago is "in reach" where its old plan ends, and
# may have gone behind a radio blocker since (a vehicle alone behind a tower in real time held
# for want of hearing three such vehicles, 2026-12-25)
RADIO_SILENCE_SAMPLES = 16
RADIO_SILENCE_RECENT_S = 1.5
RADIO_HOLD_CAUSES = ("share", "isolated", "silence")


class HeardShare:
    """The share of the vehicles one vehicle expected to hear (alive and, by what it knows, in
    radio reach) that it heard anew, one sample per expected vehicle and update, over its newest
    ``max_samples`` samples of the last ``max_steps`` updates; no verdict (None) on fewer than
    ``min_samples``. Whole updates are counted, the oldest of them possibly past
    ``max_samples``."""

    def __init__(self, max_samples: int = RADIO_WINDOW_SAMPLES,
                 min_samples: int = RADIO_MIN_SAMPLES, max_steps: int = RADIO_WINDOW_STEPS) -> None:
        if not 1 <= min_samples <= max_samples or max_steps < 1:
            raise ValueError(f"HeardShare: min_samples {min_samples}, max_samples {max_samples}, "
                             f"max_steps {max_steps}: expected 1 <= min <= max and max_steps >= 1")
        self.max_samples, self.min_samples, self.max_steps = max_samples, min_samples, max_steps
        self._rows: list[tuple[int, int, int]] = []  # (step, expected, heard), oldest first

    def add(self, step: int, expected: int, heard: int) -> None:
        if not 0 <= heard <= expected:
            raise ValueError(f"HeardShare.add: heard {heard} of {expected}: expected 0 <= heard "
                             "<= expected")
        self._rows.append((int(step), int(expected), int(heard)))
        floor = int(step) - self.max_steps
        while self._rows and (self._rows[0][0] <= floor or self._over(self._rows[1:])):
            del self._rows[0]

    def _over(self, rows: list[tuple[int, int, int]]) -> bool:
        return sum(e for _, e, _ in rows) >= self.max_samples

    def share(self) -> float | None:
        expected = sum(e for _, e, _ in self._rows)
        if expected < self.min_samples:
            return None
        return sum(h for _, _, h in self._rows) / expected

    def clear(self) -> None:
        self._rows.clear()


@dataclass
class _Update:
    """The scratch state of the update in progress."""

    step: int
    t_s: float
    pos_m: np.ndarray
    vel_mps: np.ndarray
    alive: set[int] = field(default_factory=set)  # alive and flying their plans
    alive_raw: set[int] = field(default_factory=set)  # alive, as the driver said (recorded)
    states_used: tuple[tuple[int, float], ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    world_t_s: float | None = None
    proposal: tuple[int, ...] = ()
    # whom this step's later x and every duals bundle are sent to (empty: every vehicle)
    recipients: tuple[int, ...] = ()
    iteration: int = 0
    iterations: int = 0
    expect: frozenset[int] = frozenset()
    xs_used: list[tuple[tuple[int, int, int], ...]] = field(default_factory=list)
    duals_used: list[tuple[tuple[int, int, int], ...]] = field(default_factory=list)
    reports_used: tuple[tuple[int, int], ...] = ()


# ---------------------------------------------------------------- the core


class AgentCore:
    """Vehicle ``agent_id``'s decisions, one control update at a time (see the module doc).

    ``planner`` defaults to an :class:`AdmmAgent` of the scenario. ``key_blocking_only``: the
    class key counts the radio-blocking obstacles only (see ``hsignature.key_obstacles``).
    """

    def __init__(self, agent_id: int, scenario: Scenario, *, planner: AdmmAgent | None = None,
                 key_blocking_only: bool = True) -> None:
        self.id = int(agent_id)
        self.scenario = scenario
        self.cfg = scenario.planner
        self.key_blocking_only = key_blocking_only
        self.planner = planner or AdmmAgent(agent_id, scenario.planner, scenario.vehicles)
        self.key_cache = hsignature.ObstacleCache()  # the class keys' arrays per obstacle set
        # the scenario's obstacles, made once: planned with while no world message has come
        # (one set of objects, so the key cache, which matches obstacles by identity, hits)
        self._start_obstacles = scenario.obstacles_at_start()
        n = scenario.vehicles.count
        self.groups = GroupTracker(agent_id, self.cfg.split_hysteresis,
                                   self.cfg.merge_hysteresis, initial_members=range(n))
        self.mission = initial_mission(scenario, agent_id)
        self.planner.set_goal(self.mission.destination_m)
        self.goal_center_m = np.asarray(scenario.goal.center, dtype=float)
        # the mission axis (start centre -> goal centre), the same for every vehicle
        self.axis_m = self.goal_center_m - np.asarray(scenario.vehicles.formation.center,
                                                      dtype=float)
        self.step = -1
        self.updates = 0  # control updates finished
        self.mode = "init"
        self.health = wire.HEALTH_OK
        self.arrived = False
        self.group_members: tuple[int, ...] = tuple(range(n))
        self.group_id = 0
        self.neighbours: tuple[int, ...] = ()
        self.heard: set[int] = set()
        self.last_plans: dict[int, np.ndarray] = {}  # j -> its newest plan (H, 2) ...
        self.plan_times: dict[int, tuple[float, int]] = {}  # ... (t_s, iteration) it began at
        # per neighbour the (t_s, iteration) of the newest duals handed to the planner: an older
        # bundle standing in for a lost one is not handed over (it would undo newer duals)
        self.dual_times: dict[int, tuple[float, int]] = {}
        self.last_positions: dict[int, np.ndarray] = {}
        # j -> t_s of its newest state used, or of its newest first x when that is newer (an
        # x of the first iteration begins where j was then: a vehicle whose x come while its
        # states are lost is still heard, and still avoided)
        self.heard_at: dict[int, float] = {}
        self.last_velocities: dict[int, np.ndarray] = {}
        # vehicles whose process died -> (position [m], velocity [m/s], t_s) when last heard
        self.lost_agents: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        # vehicles whose newest state says their autopilot no longer takes setpoints: treated
        # as lost (avoided along their stopping path, out of the formation and the group)
        self.out_of_control: set[int] = set()
        self.hclass: tuple[tuple[int, int], ...] = ()
        # the group report of the newest classified update (carried by the next state); the
        # class relation it was made with (the group view's pairwise class test), and the
        # vehicles heard then and their positions (where the plans of those reports began)
        self.report: wire.GroupReport | None = None
        # the duals of the last ADMM iteration of the newest update: they go with the next state
        self.last_duals: wire.AdmmDuals | None = None
        self._relation: hsignature.ClassRelation | None = None
        self._report_heard: frozenset[int] = frozenset()
        self._report_where: dict[int, np.ndarray] = {}
        self.fitness_deg = 0.0
        self.fallbacks = 0
        self.conflict_brakes = 0  # plans not flown because they came too close to another's
        self.plan: FlightPlan | None = None
        # operator commands (onboard.commands): the newest one flown and what it asks
        self.command_seq = 0
        self.command_kind = ""
        self.held = False  # hold (or land): brake and keep a hold point until resumed
        # the radio hold (see HeardShare): held for want of hearing the vehicles in reach
        self.radio_held = False
        # radio holds started, by cause: "share" (too few heard), "isolated" (everyone gone at
        # once), "silence" (no one heard for a few updates); in the telemetry's counters
        self.radio_holds: dict[str, int] = dict.fromkeys(RADIO_HOLD_CAUSES, 0)
        self.heard_share = HeardShare()
        self._newest_state_t: dict[int, float] = {}  # the newest state's t_s of each vehicle
        # a radio dead from the start (see _unheard_at_start): the first update's time, the
        # vehicles ever seen alive, and where the mission starts each vehicle [m]
        self._first_t_s: float | None = None
        self._ever_alive: set[int] = set()
        self._start_m = self.scenario.start_positions()
        # vehicles gone at once (see _isolated): the live set of the update before, and
        # j -> t_s of the update that first missed it, for VANISH_WINDOW_S
        self._alive_before: set[int] = set()
        self._silent_updates = self._silent_samples = 0  # of a silence (see _silent)
        self._vanished: dict[int, float] = {}
        self.landing = False  # land: the driver hands over to the autopilot's land mode
        self.hold_point_m: np.ndarray | None = None
        # while held: j -> (own hold point - j's), the formation the vehicles brake into
        self.hold_offsets: dict[int, np.ndarray] = {}
        self._hold_started = False  # a hold began at this update: its offsets are still due
        # this vehicle's neighbour proposals of the last keep_neighbour_steps + 1 steps: another
        # vehicle may decide the pair from any x of that window (see _recipients)
        self._proposals: dict[int, tuple[int, ...]] = {}
        self._phase = _Phase.IDLE
        self._u: _Update | None = None

    # ------------------------------------------------------------ outside an update

    def state_message(self, step: int, t_s: float, pos_m: np.ndarray, vel_mps: np.ndarray,
                      report: wire.GroupReport | None = None,
                      duals: wire.AdmmDuals | None = None) -> wire.AgentState:
        """The vehicle's state to publish (at an update, with the previous update's group
        ``report`` and last ``duals``, and between updates)."""
        return wire.AgentState(sender=self.id, t_s=float(t_s), pos_m=pos_m, vel_mps=vel_mps,
                               mode=self.mode, health=int(self.health), step=int(step),
                               report=report, duals=duals)

    def took_control(self) -> None:
        """The driver has taken control of the autopilot: the vehicle flies."""
        self.mode = "flying"

    def stopping(self) -> None:
        self.mode = "stopping"

    def handed_to_land(self) -> None:
        """The driver switched the autopilot to its land mode (command ``land``): the vehicle
        descends and disarms on the ground; it stays held where it is."""
        self.mode = "landing"

    def control_changed(self, in_control: bool) -> None:
        """The driver's view of the autopilot once the mission runs: ``in_control`` False when
        it left offboard / guided (its failsafe, the pilot, or a land handed over). Published
        in the state's health, so that the others stop waiting for this vehicle in the
        formation and avoid it where it is. A land this vehicle handed over itself (command
        ``land``) is not a loss of control: it holds where it is on the way down."""
        lost = not in_control and self.mode != "landing"
        if lost and not self.health & wire.HEALTH_NOT_IN_CONTROL:
            log.warning("agent %d: the autopilot no longer takes setpoints: out of the "
                        "formation", self.id)
            self.health |= wire.HEALTH_NOT_IN_CONTROL
        elif not lost and self.health & wire.HEALTH_NOT_IN_CONTROL:
            log.warning("agent %d: the autopilot takes setpoints again", self.id)
            self.health &= ~wire.HEALTH_NOT_IN_CONTROL

    def autopilot_lost(self, t_s: float) -> wire.AgentState:
        """No heartbeat of the autopilot: planning stops; returns the state to publish, stamped
        ``t_s`` (the driver's estimate of the time now: later than any state published
        before, so that peers take it for the newest)."""
        if not self.health & wire.HEALTH_AUTOPILOT_LOST:
            log.error("agent %d: autopilot heartbeat lost; planning stopped", self.id)
            self.health |= wire.HEALTH_AUTOPILOT_LOST
            self.mode = "no_autopilot"
        p = self.last_positions.get(self.id, np.zeros(2))
        return self.state_message(self.step, t_s, p, np.zeros(2))

    def autopilot_back(self) -> None:
        """A position came: if the autopilot had been lost, the vehicle flies again."""
        if self.health & wire.HEALTH_AUTOPILOT_LOST:
            log.warning("agent %d: autopilot heartbeat back", self.id)
            self.health &= ~wire.HEALTH_AUTOPILOT_LOST
            self.mode = "holding" if self.held else "flying"

    @property
    def iterations(self) -> int:
        """ADMM iterations of the update in progress (more at the first update)."""
        return self._current().iterations

    # ------------------------------------------------------------ phases of one update

    def begin_update(self, step: int, t_s: float, pos_m: np.ndarray, vel_mps: np.ndarray,
                     assignment: wire.Assignment | None,
                     command: wire.Command | None = None) -> wire.AgentState:
        """Start control step ``step`` from the vehicle's own position and velocity at ``t_s``;
        fly ``assignment`` (the newest one received, if any) once its step has come, and the
        operator ``command`` (the newest accepted one due, if any). Returns the state of this
        step to publish (carrying the group report of the previous update); the driver then
        collects the states of this step."""
        self._advance(_Phase.IDLE, _Phase.STATES)
        self._u = _Update(step, t_s, pos_m, vel_mps)
        self.step = step
        self.last_positions[self.id] = pos_m
        if assignment is not None:
            self._apply_assignment(step, assignment)
        if command is not None:
            self._apply_command(step, command, pos_m, vel_mps)
        if self.held and not self._hold_started:
            # the hold point follows the vehicle: where it stops braking from now. A point
            # fixed once is overshot by the autopilot's lag and then flown back to at speed.
            self.hold_point_m = self._stop_point(pos_m, vel_mps)
            self.planner.set_goal(self.hold_point_m)
        report = self.report if self.report is not None and self.report.step < step else None
        duals = self.last_duals if self.last_duals is not None and self.last_duals.step < step \
            else None
        return self.state_message(step, t_s, pos_m, vel_mps, report, duals)

    def states_arrived(self, states: Mapping[int, wire.AgentState], alive: Iterable[int],
                       world: wire.WorldMsg | None) -> None:
        """The newest state of each vehicle (of this step, or older where this step's is late
        or lost), the vehicles whose process is alive, and the newest world message (None:
        plan with the scenario's obstacles). The vehicles heard: alive, with a state at most
        ``keep_neighbour_steps`` periods old. The group reports those states carry update the
        group view. Starts the planner's step (time-shift warm start)."""
        self._advance(_Phase.STATES, _Phase.PREDICT)
        u = self._current()
        u.alive_raw = set(alive) - {self.id}
        used = [j for j in sorted(states) if j in u.alive_raw]
        u.states_used = tuple((j, float(states[j].t_s)) for j in used)
        if world is None:
            u.obstacles = self._start_obstacles
            self.health |= wire.HEALTH_NO_WORLD
        else:
            u.obstacles, u.world_t_s = world.obstacles, world.t_s
            self.health &= ~wire.HEALTH_NO_WORLD
        # judged on what this vehicle knew before this update's states
        memory_s = RADIO_WINDOW_STEPS * self.cfg.ts_s
        self._ever_alive |= u.alive_raw
        if self._first_t_s is None:
            self._first_t_s = u.t_s
        expected = set()
        if self.cfg.radio_hold_share > 0.0:
            expected = {j for j in u.alive_raw if self._in_reach(u, j, memory_s)}
            if u.t_s - self._first_t_s <= memory_s:
                expected |= self._unheard_at_start(u)
        for j in used:
            if states[j].t_s >= self.heard_at.get(j, -np.inf):
                self.last_positions[j] = np.asarray(states[j].pos_m, dtype=float)
                self.last_velocities[j] = np.asarray(states[j].vel_mps, dtype=float)
                self.heard_at[j] = float(states[j].t_s)
                if int(states[j].health) & wire.HEALTH_NOT_IN_CONTROL:
                    if j not in self.out_of_control:
                        log.warning("agent %d: vehicle %d no longer flies its plans: avoided "
                                    "as lost", self.id, j)
                    self.out_of_control.add(j)
                else:
                    self.out_of_control.discard(j)
        # a vehicle its autopilot took over counts as gone (its process may live on)
        u.alive = u.alive_raw - self.out_of_control
        # a state newer than any before (of this step, or one that came late): one message per
        # vehicle and update, so the share heard is one minus the loss
        fresh = {j for j in used if j in expected
                 and states[j].t_s > self._newest_state_t.get(j, -np.inf)}
        for j in used:
            self._newest_state_t[j] = max(float(states[j].t_s),
                                          self._newest_state_t.get(j, -np.inf))
        # a silence counts the live vehicles expected that it was hearing until lately (see
        # _silent), and ends with a state from any vehicle expected
        recent = [j for j in expected & u.alive_raw
                  if u.t_s - self.heard_at.get(j, -math.inf) <= RADIO_SILENCE_RECENT_S]
        self._judge_radio(u, len(expected), len(fresh), isolated=self._isolated(u),
                          silent=self._silent(len(recent), len(fresh)))
        self.heard = {j for j in u.alive if j in self.heard_at and self._recent(self.heard_at[j])}
        # vehicles whose process died: keep clear of where their autopilot takes them from where
        # they were last heard (on at their last velocity until its offboard failsafe, then
        # braking to a hold)
        for j in list(self.last_positions):
            if j != self.id and j not in u.alive and j not in self.lost_agents:
                self.lost_agents[j] = (self.last_positions[j],
                                       self.last_velocities.get(j, np.zeros(2)),
                                       self.heard_at.get(j, u.t_s))
        for j in u.alive:
            self.lost_agents.pop(j, None)
        for j in self.out_of_control & u.alive_raw:  # still heard: avoided where it is now
            if self._recent(self.heard_at.get(j, -np.inf)):
                self.lost_agents[j] = (self.last_positions[j],
                                       self.last_velocities.get(j, np.zeros(2)), self.heard_at[j])
        self._update_group(u, {j: states[j].report for j in used})
        if self._hold_started:
            self._set_hold_offsets(u)
        others: dict[int, np.ndarray] = {}
        ages: dict[int, float] = {}
        # and the alive ones unheard beyond the window yet in reach by what is known: lost
        # messages, not distance or a blocker, keep them quiet
        silent = [j for j in sorted(u.alive - self.heard - set(self.lost_agents))
                  if self._in_reach(u, j, self.cfg.unheard_avoid_s)]
        for j in [*self.heard, *silent]:
            others[j], ages[j] = self._newest_path(u, j)
        for j in self.lost_agents:
            others[j] = self._lost_path(j, u.t_s)
        # the duals of the last iteration of the update before, carried by the neighbours'
        # states: they enter the warm start before the planner's step shifts it
        prev = self.planner.step
        carried = {j: states[j].duals for j in used
                   if j in self.neighbours and states[j].duals is not None
                   and states[j].duals.step == prev}
        self._hand_duals(carried)
        u.proposal = self._propose_neighbours(u.pos_m, set(self.group_members))
        self._proposals[u.step] = u.proposal
        for k in [k for k in self._proposals if k < u.step - self.cfg.keep_neighbour_steps]:
            del self._proposals[k]
        self.planner.begin_step(u.step, u.t_s, u.pos_m, u.vel_mps, u.obstacles, others, ages)
        first = self.updates == 0
        u.iterations = self.cfg.admm_iterations + (self.cfg.init_iterations if first else 0)

    def predict(self) -> Outgoing:
        """ADMM step 1: the prediction. Send the AdmmX; collect the x of ``expect`` (at the
        first iteration every live vehicle, then the neighbours)."""
        self._advance(_Phase.PREDICT, _Phase.X)
        u = self._current()
        x = self.planner.predict()
        msg = wire.AdmmX(sender=self.id, t_s=x.t_s, step=x.step, iteration=x.iteration,
                         positions_m=x.positions_m, proposed_neighbours=u.proposal,
                         group_id=self.group_id,
                         recipients=u.recipients if u.iteration > 0 else ())
        # the first x goes to every vehicle: taken from every live one, so that a vehicle whose
        # states were lost stays heard (see x_arrived)
        peers = u.alive if u.iteration == 0 else set(self.neighbours)
        u.expect = frozenset(peers - {self.id})
        return Outgoing((msg,), u.expect)

    def x_arrived(self, xs: Mapping[int, wire.AdmmX]) -> Outgoing:
        """ADMM steps 2-4: the x of this round, or each sender's newest older one (a neighbour
        with neither keeps its last x); at the first iteration the neighbour relation. Send
        this vehicle's AdmmDuals (one message, its duals for every neighbour); collect the
        AdmmDuals of ``expect``. With ``planner.duals_in_state`` the last iteration's bundle is
        kept for the next state (``last_duals``): nothing to send or collect.

        At the first iteration the x of a live vehicle not heard (its states of the window
        lost) counts as hearing it: its plan and where it began (the sender's position then)
        are kept, so that the next update has it in the separation rows. It takes no part in
        this update's neighbour relation, which the states heard decided. Before, a vehicle
        whose states were lost for ``keep_neighbour_steps`` updates dropped out of every row
        although its plans kept coming: under 50 % loss two vehicles of the `paper` mission
        touched in the gap 1 s after one of them stopped hearing the other's states."""
        self._advance(_Phase.X, _Phase.DUALS)
        u = self._current()
        got = {j: xs[j] for j in sorted(xs) if j in u.expect and self._recent(xs[j].t_s)}
        u.xs_used.append(tuple((j, int(m.step), int(m.iteration)) for j, m in got.items()))
        for j, m in got.items():
            if (m.t_s, m.iteration) >= self.plan_times.get(j, (-np.inf, 0)):
                self.last_plans[j] = np.asarray(m.positions_m, dtype=float)
                self.plan_times[j] = (float(m.t_s), int(m.iteration))
            if u.iteration == 0 and m.iteration == 0 and m.t_s > self.heard_at.get(j, -np.inf):
                self.last_positions[j] = np.asarray(m.positions_m[0], dtype=float)
                self.heard_at[j] = float(m.t_s)
        got = {j: m for j, m in got.items() if j in self.heard}
        if u.iteration == 0:
            self._set_neighbours(u.proposal, got)
            u.recipients = self._recipients(u, got)
        self.planner.receive_x({j: m for j, m in got.items() if j in self.neighbours})
        duals = self.planner.coordinate()
        bundle = wire.AdmmDuals(sender=self.id, t_s=u.t_s, step=u.step, iteration=u.iteration,
                                duals=tuple(duals[j] for j in sorted(duals)),
                                recipients=u.recipients)
        if u.iteration + 1 >= u.iterations and self.cfg.duals_in_state:
            # the last iteration's duals matter only to the next update's warm start: they go
            # with this vehicle's next state (nothing to send or wait for now)
            self.last_duals = bundle
            u.expect = frozenset()
            return Outgoing((), u.expect)
        u.expect = frozenset(self.neighbours)
        return Outgoing((bundle,), u.expect)

    def duals_arrived(self, duals: Mapping[int, wire.AdmmDuals]) -> None:
        """ADMM step 5: the AdmmDuals of this round (or each sender's newest older one); the
        entries addressed to this vehicle are used."""
        u = self._current()
        last = u.iteration + 1 >= u.iterations
        self._advance(_Phase.DUALS, _Phase.CLASSIFY if last else _Phase.PREDICT)
        got = {j: duals[j] for j in sorted(duals) if j in u.expect and self._recent(duals[j].t_s)}
        u.duals_used.append(tuple((j, int(b.step), int(b.iteration)) for j, b in got.items()))
        self._hand_duals(got)
        u.iteration += 1

    def _hand_duals(self, bundles: Mapping[int, wire.AdmmDuals]) -> None:
        """The entries for this vehicle of ``bundles`` (sender -> bundle) to the planner, each
        unless older than the sender's duals it has (with ``duals_in_state`` the stand-in for a
        lost bundle, the newest on the duals key, can be older than the carried ones)."""
        mine = {}
        for j, b in bundles.items():
            when = (float(b.t_s), int(b.iteration))
            d = b.for_receiver(self.id)
            if d is not None and when >= self.dual_times.get(j, (-np.inf, 0)):
                mine[j] = d
                self.dual_times[j] = when
        self.planner.receive_dual(mine)

    def classify(self) -> Outgoing:
        """The plan to fly (the solver's, else a fallback), its homology class, and arrival.
        Send the group report of this update to the ground tools (nothing to wait for); the
        other vehicles take the same report from this vehicle's next state."""
        self._advance(_Phase.CLASSIFY, _Phase.FINISH)
        u = self._current()
        self.plan = self._plan_to_fly(u)
        self.last_plans[self.id] = self.plan.positions_m
        key_obs = hsignature.key_obstacles(u.obstacles, blocking_only=self.key_blocking_only)
        self.hclass = hsignature.agent_class_key(self.plan.positions_m, self.goal_center_m,
                                                 key_obs, axis_m=self.axis_m, t_s=u.t_s,
                                                 cache=self.key_cache)
        self._relation = hsignature.ClassRelation(self.goal_center_m, key_obs, axis_m=self.axis_m,
                                                  t_s=u.t_s, cache=self.key_cache)
        self._report_heard = frozenset(self.heard)
        self._report_where = {j: self.last_positions[j] for j in self.heard | {self.id}}
        self.report = wire.GroupReport(sender=self.id, t_s=u.t_s, step=u.step, hclass=self.hclass,
                                       visible=tuple(sorted(self.heard)),
                                       members=self.group_members, group_id=self.group_id,
                                       epoch=self.mission.epoch)
        # at the destination, slow, and flying a formation that holds every live vehicle (a
        # sub-formation of a split has not arrived; a vehicle whose process died is not waited for)
        dist = float(np.hypot(*(u.pos_m - self.mission.destination_m)))
        speed = float(np.hypot(*u.vel_mps))
        self.arrived = (
            dist <= self.scenario.goal.arrival_tolerance_m
            and speed <= self.scenario.goal.arrival_speed_mps
            and u.alive | {self.id} <= set(self.mission.members)
        )
        if self.arrived and self.mode == "flying":
            self.mode = "arrived"
        elif not self.arrived and self.mode == "arrived":
            self.mode = "flying"
        return Outgoing((self.report,), frozenset())

    def finish(self, timings: UpdateTimings, counters: Mapping[str, int]) -> wire.Telemetry:
        """End the update: the telemetry to publish (with the driver's ``timings`` and the
        bus's ``counters``, to which the radio holds started so far are added by cause,
        ``radio_hold.<cause>``), which lists the inputs the update used."""
        self._advance(_Phase.FINISH, _Phase.IDLE)
        u = self._current()
        nb_pos = {j: self.last_positions[j] for j in self.neighbours if j in self.last_positions}
        self.fitness_deg = fitness_term_deg(u.pos_m, nb_pos, self.mission.offsets_m)
        primal, dual = self.planner.residuals
        plan = self.plan
        assert plan is not None
        inputs = wire.UpdateInputs(
            alive=tuple(sorted(u.alive_raw)), states=u.states_used,
            xs=tuple(u.xs_used), duals=tuple(u.duals_used), reports=u.reports_used,
            world_t_s=u.world_t_s, epoch=self.mission.epoch, command_seq=self.command_seq)
        self.updates += 1
        self._u = None
        log.debug("agent %d step %d: predict %.2f coord %.2f wait %.2f total %.2f ms, nb %s, "
                  "group %s", self.id, u.step, timings.prediction_ms, timings.coordination_ms,
                  timings.waiting_ms, timings.total_ms, self.neighbours, self.group_members)
        return wire.Telemetry(
            sender=self.id, t_s=u.t_s, step=u.step, mode=self.mode, pos_m=u.pos_m,
            vel_mps=u.vel_mps, plan_m=plan.positions_m, neighbours=self.neighbours,
            group_id=self.group_id, epoch=self.mission.epoch,
            prediction_ms=timings.prediction_ms, coordination_ms=timings.coordination_ms,
            waiting_ms=timings.waiting_ms, update_ms=timings.total_ms,
            primal_residual=float(primal), dual_residual=float(dual),
            fitness_deg=self.fitness_deg, solver_status=plan.status.name.lower(),
            slack=float(plan.slack_max), arrived=self.arrived,
            counters={**{str(a): int(b) for a, b in counters.items()},
                      **{f"radio_hold.{c}": n for c, n in self.radio_holds.items() if n}},
            members=tuple(self.group_members), inputs=inputs,
            mission_members=tuple(self.mission.members),
        )

    # ------------------------------------------------------------ helpers

    def _update_group(self, u: _Update, carried: Mapping[int, wire.GroupReport | None]) -> None:
        """The group view (with hysteresis) from this vehicle's class of its previous update
        and the group reports of the vehicles it heard then, carried by their states of this
        update (``carried``: sender -> the report its state carries, if any). The view is made
        as of the previous update, with the vehicles heard and the positions known then: a
        class key describes a loop from where its plan began, and positions of another moment
        can flip the pairwise class test next to an obstacle. Nothing before the first
        classified update."""
        # a report is one period older than the state that carries it: judged by that state
        got = {j: r for j, r in sorted(carried.items())
               if r is not None and j in self._report_heard
               and self._recent(r.t_s + self.cfg.ts_s)}
        u.reports_used = tuple((j, int(r.step)) for j, r in got.items())
        if self._relation is None:
            return
        view = self.groups.update(
            self.hclass, {j: (r.hclass, set(r.visible)) for j, r in got.items()},
            self._report_heard, positions=self._report_where, same=self._relation.same,
        )
        if view.changed and tuple(view.members) != self.group_members:
            log.info("agent %d step %d: group %s -> %s", self.id, u.step, self.group_members,
                     view.members)
            self.group_members = tuple(view.members)
            self.group_id = view.group_id

    def _advance(self, expected: _Phase, then: _Phase) -> None:
        if self._phase is not expected:
            raise RuntimeError(f"AgentCore {self.id}: {expected.value}() called while "
                               f"{self._phase.value}() is due")
        self._phase = then

    def _current(self) -> _Update:
        if self._u is None:
            raise RuntimeError(f"AgentCore {self.id}: no control update in progress")
        return self._u

    def _conflict(self, u: _Update, plan_m: np.ndarray) -> tuple[int, float] | None:
        """(j, distance [m]) if ``plan_m`` comes closer than two vehicle radii, within the next
        CONFLICT_ROWS samples, to the stopping path of a vehicle whose process died or whose
        autopilot took over (``lost_agents``); None if it does not.

        A live vehicle is left to the separation rows, whatever the age of its plan there (the
        stale margin grows with it): it plans against this vehicle's x, so braking for it here
        would make this vehicle fly what it told no one. In the `paper` corridor under 30 %
        loss, a vehicle braked twice for a neighbour's older plan, and the neighbour, planning
        on the x the braking one did not fly, touched it (0.599 m, fault campaign seed 1); the
        same flight without that brake keeps 0.65 m."""
        rows = min(CONFLICT_ROWS, len(plan_m) - 1)
        limit = 2.0 * self.scenario.vehicles.radius_m
        worst: tuple[int, float] | None = None
        for j in sorted(self.lost_agents):
            theirs = self._lost_path(j, u.t_s)[1:rows + 1]
            d = float(np.min(np.hypot(*(plan_m[1:rows + 1] - theirs).T)))
            if d < limit and (worst is None or d < worst[1]):
                worst = (j, d)
        return worst

    def _hold_conflict(self, u: _Update, plan_m: np.ndarray) -> int | None:
        """A vehicle whose newest plan (time-shifted to now; its position if none) the braking
        path ``plan_m`` comes within the vehicle clearance of, over the horizon; None if none."""
        limit = 2.0 * self.scenario.vehicles.radius_m + self.cfg.safety_margin_m
        for j in sorted(self.heard | set(self.lost_agents)):
            if j in self.lost_agents:
                theirs = self._lost_path(j, u.t_s)
            elif j in self.last_plans:
                theirs = shift_plan(self.last_plans[j], max(0, self._plan_age_steps(j, u.t_s)))
            else:
                theirs = np.repeat(self.last_positions[j][None, :], len(plan_m), axis=0)
            rows = min(len(theirs), len(plan_m))
            if float(np.min(np.hypot(*(plan_m[:rows] - theirs[:rows]).T))) < limit:
                return j
        return None

    def _plan_age_steps(self, j: int, t_s: float) -> int:
        """Control periods from the start of ``j``'s newest known plan to ``t_s``."""
        return round((t_s - self.plan_times[j][0]) / self.cfg.ts_s)

    def _lost_path(self, j: int, t_s: float) -> np.ndarray:
        """Where vehicle ``j``, whose process died, is at ``t_s + k ts_s`` (H, 2) [m]."""
        pos, vel, t0 = self.lost_agents[j]
        times = t_s - t0 + self.cfg.ts_s * np.arange(self.cfg.horizon + 1)
        return coast_then_brake_m(pos, vel, times, coast_s=self.cfg.lost_vehicle_coast_s,
                                  decel_mps2=self.scenario.vehicles.max_accel_mps2)

    def _newest_path(self, u: _Update, j: int) -> tuple[np.ndarray, float]:
        """Vehicle ``j``'s newest plan time-shifted to now (H, 2) [m] and how old it is [s]
        beyond the usual one period (the previous step's plan is the first prediction's usual
        input; older is stale), or its last known position (2,) and that one's age."""
        plan = self.last_plans.get(j)
        if plan is None:
            return self.last_positions[j], u.t_s - self.heard_at[j]
        steps = max(1, self._plan_age_steps(j, u.t_s))
        return shift_plan(plan, steps), (steps - 1) * self.cfg.ts_s

    def _in_reach(self, u: _Update, j: int, memory_s: float) -> bool:
        """True iff vehicle ``j``, heard at most ``memory_s`` ago, is within radio range and
        line of sight of this vehicle now, where its newest known plan (else its last known
        position) puts it."""
        heard = self.heard_at.get(j)
        if heard is None or j == self.id or u.t_s - heard > memory_s:
            return False
        plan = self.last_plans.get(j)
        times = self.plan_times.get(j)
        if plan is not None and len(plan) and times is not None:  # its row of now
            age = round((u.t_s - times[0]) / self.cfg.ts_s)
            where = plan[min(max(0, age), len(plan) - 1)]
        else:
            where = self.last_positions[j]
        return self._reachable(u, where)

    def _reachable(self, u: _Update, where: np.ndarray) -> bool:
        """True iff ``where`` [m] is within radio range and line of sight of this vehicle now."""
        # plain floats: this runs for every live vehicle at every update
        if math.hypot(float(where[0]) - float(u.pos_m[0]),
                      float(where[1]) - float(u.pos_m[1])) > self.scenario.radio.range_m:
            return False
        return geometry.line_of_sight(u.pos_m, where, u.obstacles, u.t_s)

    def _unheard_at_start(self, u: _Update) -> set[int]:
        """The vehicles of the mission not heard yet, and not gone (seen alive, then not), whose
        start position is in radio range and line of sight of this vehicle now. In the first
        updates they count as expected by the radio hold: a vehicle that hears no one from the
        start (its radio dead, the swarm's liveliness and states lost with it) would otherwise
        expect no one, fly its plan blind and into the others (the `paper-deaf` fault cell,
        99.9 % loss from the start: 25 contacts in 3 missions before)."""
        gone = self._ever_alive - u.alive_raw
        return {j for j in range(self.scenario.vehicles.count)
                if j != self.id and j not in self.heard_at and j not in gone
                and self._reachable(u, self._start_m[j])}

    def _isolated(self, u: _Update) -> bool:
        """True iff at least two vehicles, and at least as many as are still alive, went (their
        liveliness tokens gone) within VANISH_WINDOW_S of each other: this vehicle's own link
        (its radio, its connection to the router) is then the likelier cause. Zenoh drops a
        link it cannot reach within its lease (1 s in flight), sooner than the share heard can
        fall (about a second of silence at 11 peers), so a radio that dies shows as everyone
        gone; the others see this one gone, and avoid it as a vehicle that brakes to a hold."""
        for j in self._alive_before - u.alive_raw:
            self._vanished.setdefault(j, u.t_s)
        for j, t in list(self._vanished.items()):
            if j in u.alive_raw or u.t_s - t > VANISH_WINDOW_S:
                del self._vanished[j]
        self._alive_before = set(u.alive_raw)
        return len(self._vanished) >= max(2, len(u.alive_raw))

    def _silent(self, recent: int, heard: int) -> bool:
        """Count the updates running in which no vehicle expected in reach was heard anew
        (``heard`` 0) while ``recent`` live ones of them had been heard within
        RADIO_SILENCE_RECENT_S, and those samples; True once they are ``radio_silence_updates``
        updates (never when that is 0) and RADIO_SILENCE_SAMPLES samples."""
        if recent > 0 and heard == 0:
            self._silent_updates += 1
            self._silent_samples += recent
        else:
            self._silent_updates = self._silent_samples = 0
        n = self.cfg.radio_silence_updates
        return n > 0 and self._silent_updates >= n and self._silent_samples >= RADIO_SILENCE_SAMPLES

    def _judge_radio(self, u: _Update, expected: int, heard: int, *,
                     isolated: bool = False, silent: bool = False) -> None:
        """The radio hold: brake to a hold when the share of the expected vehicles heard falls
        below ``radio_hold_share`` (planning on knowledge seconds old flew vehicles into each
        other), when ``isolated`` (most vehicles gone at once, see :meth:`_isolated`), or when
        ``silent`` (no one heard for a few updates, see :meth:`_silent`); fly on once the share
        is back at ``radio_resume_share`` (unless the operator holds), after an isolation or a
        silence judged only on what is heard after it."""
        self.heard_share.add(u.step, expected, heard)
        if self.cfg.radio_hold_share <= 0.0:
            return
        if isolated and not self.radio_held:
            log.warning("agent %d step %d: %d vehicles gone at once (%s), %d left alive: more "
                        "likely this vehicle's own link than theirs; braking to a hold until it "
                        "hears them again", self.id, u.step, len(self._vanished),
                        sorted(self._vanished), len(u.alive_raw))
            self.heard_share.clear()
            self._start_radio_hold(u, "isolated")
            return
        if silent:
            if not self.radio_held:
                log.warning("agent %d step %d: heard none of the vehicles in radio reach for %d "
                            "updates (%d samples of vehicles heard lately): braking to a hold "
                            "until the radio is back", self.id, u.step, self._silent_updates,
                            self._silent_samples)
                self._start_radio_hold(u, "silence")
            self.heard_share.clear()  # what the silence added does not delay the resume
            return
        share = self.heard_share.share()
        if share is None:
            return
        if not self.radio_held and share < self.cfg.radio_hold_share:
            log.warning("agent %d step %d: heard %.0f %% of the vehicles in radio reach lately: "
                        "braking to a hold until the radio is back", self.id, u.step, 100 * share)
            self._start_radio_hold(u, "share")
        elif self.radio_held and share >= self.cfg.radio_resume_share:
            log.warning("agent %d step %d: heard %.0f %% of the vehicles in radio reach again: "
                        "flying on", self.id, u.step, 100 * share)
            self._end_radio_hold()
            if self.command_kind not in ("hold", "land"):
                self._release_hold()
                self.planner.set_goal(self._goal_m())

    def _start_radio_hold(self, u: _Update, cause: str) -> None:
        self.radio_holds[cause] += 1
        self.radio_held = True
        self.health |= wire.HEALTH_RADIO_HOLD
        if not self.held:
            self.hold_point_m = self._stop_point(u.pos_m, u.vel_mps)
            self._hold_started = True
            self.held = True
            if self.mode in ("flying", "arrived"):
                self.mode = "holding"
            self.planner.set_goal(self._goal_m())

    def _end_radio_hold(self) -> None:
        self.radio_held = False
        self.health &= ~wire.HEALTH_RADIO_HOLD

    def _release_hold(self) -> None:
        self.held = False
        self.hold_point_m = None
        self.hold_offsets = {}
        self._hold_started = False
        if self.mode == "holding":
            self.mode = "flying"

    def _recent(self, t_s: float) -> bool:
        """True for information of time ``t_s`` at most ``keep_neighbour_steps`` periods
        older than the update in progress."""
        keep_s = (self.cfg.keep_neighbour_steps + 0.5) * self.cfg.ts_s
        return self._current().t_s - t_s <= keep_s

    def _propose_neighbours(self, p: np.ndarray, members: set[int]) -> tuple[int, ...]:
        cands = [j for j in self.heard if j in members and j in self.last_positions]
        cands.sort(key=lambda j: (float(np.hypot(*(self.last_positions[j] - p))), j))
        return tuple(sorted(cands[: self.cfg.max_neighbours]))

    def _set_neighbours(self, proposal: tuple[int, ...], xs: Mapping[int, wire.AdmmX]) -> None:
        # the pair (i, j) is decided from both proposals alone, so both sides agree even while
        # their group views differ for a period or two (hysteresis)
        mine = set(proposal)
        nbrs = {j for j, m in xs.items() if j in mine or self.id in set(m.proposed_neighbours)}
        self.neighbours = tuple(sorted(nbrs))
        self.planner.set_neighbours({j: self._offset(j) for j in self.neighbours})

    def _recipients(self, u: _Update, xs: Mapping[int, wire.AdmmX]) -> tuple[int, ...]:
        """Whom this step's later x and its duals go to: every vehicle that may count this
        one as its neighbour. Vehicle j decides the pair from this vehicle's proposal in the x
        it uses (this step's, or an older one within ``keep_neighbour_steps``) and from its
        own proposal. So j is left out only when its x of this step came (its proposal known)
        and does not propose this vehicle, and no proposal of this vehicle in the window
        names j; every other vehicle of the swarm, heard or not, is a recipient. A vehicle
        that counts this one as its neighbour therefore always gets its messages (and a wait
        for them ends), while in a swarm that hears itself well each vehicle gets the later
        x and the duals of its neighbours only (``wire.vehicle_admm_keys``)."""
        named = set().union(*map(set, self._proposals.values()))
        left_out = {j for j, m in xs.items()
                    if m.step == u.step and self.id not in m.proposed_neighbours
                    and j not in named}
        everyone = set(range(self.scenario.vehicles.count)) | set(self.last_positions) | set(xs)
        return wire.fit_recipients(self.id, everyone - left_out)

    def _offset(self, j: int) -> np.ndarray:
        if self.held and j in self.hold_offsets:
            return self.hold_offsets[j]
        off = self.mission.offsets_m.get(j)
        if off is not None:
            return np.asarray(off, dtype=float)
        # a neighbour outside the current assignment (e.g. just merged): nominal slots
        slots = self.scenario.goal_positions()
        return slots[self.id] - slots[j]

    def _apply_assignment(self, k: int, a: wire.Assignment) -> None:
        """Fly assignment ``a`` once its ``apply_step`` has come. The ground station names a
        step a few periods ahead, so every vehicle of a group switches at the same step; one
        that arrives after its step is flown at once (and said so)."""
        if a.epoch <= self.mission.epoch or (0 <= k < a.apply_step):
            return
        if a.apply_step >= 0 and k > a.apply_step:
            log.warning("agent %d step %d: assignment epoch %d arrived late (for step %d)",
                        self.id, k, a.epoch, a.apply_step)
        self.mission = mission_from_assignment(a)
        self.planner.set_goal(self._goal_m())
        # the group view stays the vehicle's own (it may already have moved on); the assignment
        # gives the destination and the formation offsets
        log.info("agent %d: assignment epoch %d: group %d %s, destination %s", self.id, a.epoch,
                 a.group_id, self.mission.members, np.round(self.mission.destination_m, 2))

    def _goal_m(self) -> np.ndarray:
        """Where the planner steers: the hold point while held, else the mission's slot."""
        if self.held and self.hold_point_m is not None:
            return self.hold_point_m
        return self.mission.destination_m

    def _apply_command(self, k: int, c: wire.Command, pos_m: np.ndarray,
                       vel_mps: np.ndarray) -> None:
        """Fly operator command ``c`` (newer than the one flown, addressed to this vehicle, its
        step come). ``hold`` and ``land``: the hold point is where braking at the acceleration
        limit stops the vehicle; the planner steers there with its collision rows and formation
        terms as ever. ``resume``, ``takeoff``, ``goto`` and ``return`` end a hold: the vehicle
        flies its mission (a ``goto`` or ``return`` comes as the controller's new assignments)."""
        if c.cmd_seq <= self.command_seq or (0 <= k < c.apply_step):
            return
        if c.targets and self.id not in c.targets:
            return
        # a takeoff was flown before the mission (onboard.takeoff): it comes here only to be noted
        if c.apply_step >= 0 and k > c.apply_step and c.kind != "takeoff":
            log.warning("agent %d step %d: command %d (%s) arrived late (for step %d)",
                        self.id, k, c.cmd_seq, c.kind, c.apply_step)
        self.command_seq = c.cmd_seq
        self.command_kind = c.kind
        if c.kind in ("hold", "land"):
            if not self.held:
                self.hold_point_m = self._stop_point(pos_m, vel_mps)
                self._hold_started = True
            self.held = True
            self.landing = self.landing or c.kind == "land"
            if self.mode in ("flying", "arrived"):
                self.mode = "holding"
        else:
            if c.kind in ("goto", "return"):
                # the classes of the plans are taken towards the new goal (every vehicle
                # switches at the same step); the controller's assignments bring the slots
                new = (np.asarray(c.goal_m, dtype=float) if c.kind == "goto" else
                       np.asarray(self.scenario.vehicles.formation.center, dtype=float))
                if float(np.hypot(*(new - self.goal_center_m))) > 1e-6:
                    self.axis_m = new - self.goal_center_m
                self.goal_center_m = new
            self._release_hold()
            if self.radio_held:  # the operator's word: judged afresh from the next samples
                self._end_radio_hold()
                self.heard_share.clear()
        self.planner.set_goal(self._goal_m())
        log.info("agent %d step %d: command %d: %s%s", self.id, k, c.cmd_seq, c.kind,
                 f", holding at {np.round(self.hold_point_m, 2)}" if self.held else "")

    def _stop_point(self, pos_m: np.ndarray, vel_mps: np.ndarray) -> np.ndarray:
        """Where braking at the acceleration limit from ``pos_m``, ``vel_mps`` stops [m]."""
        stop = coast_then_brake_m(pos_m, vel_mps, np.array([1e3]), coast_s=0.0,
                                  decel_mps2=self.scenario.vehicles.max_accel_mps2)
        return stop[0].copy()

    def _set_hold_offsets(self, u: _Update) -> None:
        """At the update a hold began: the formation to hold is where every vehicle stops, each
        braking from its state of this step as this one does (the same rule on the same
        states gives every vehicle the same offsets)."""
        self._hold_started = False
        assert self.hold_point_m is not None
        self.hold_offsets = {}
        for j in sorted(self.heard):
            if j in self.last_positions and j in self.last_velocities:
                stop_j = self._stop_point(self.last_positions[j], self.last_velocities[j])
                self.hold_offsets[j] = self.hold_point_m - stop_j

    def _plan_to_fly(self, u: _Update) -> FlightPlan:
        """The planner's answer if usable; else the time-shifted previous plan while it lasts,
        else brake and hold. Held (operator hold or land): brake at the acceleration limit and
        stay, unless that comes too close to another vehicle's plan: then the planner's answer
        (steered to the hold point, with its separation rows) is flown."""
        result = self.planner.plan
        if self.held:
            brake = self.planner.hold_plan()
            path = np.asarray(brake.positions_m, dtype=float)
            if not result.ok or self._hold_conflict(u, path) is None:
                return FlightPlan(u.t_s, path, np.asarray(brake.velocities_mps, dtype=float),
                                  brake.inputs_mps2, SolveStatus.CONVERGED, 0.0, False)
            log.info("agent %d step %d: braking would come too close to another vehicle; "
                     "flying the planner's avoiding plan", self.id, u.step)
        if result.ok:
            blocker = self._conflict(u, np.asarray(result.positions_m, dtype=float))
            if blocker is None:
                self.health &= ~wire.HEALTH_SOLVER_FALLBACK
                return FlightPlan(u.t_s, np.asarray(result.positions_m, dtype=float),
                                  np.asarray(result.velocities_mps, dtype=float),
                                  result.inputs_mps2, result.status, result.slack_max, False)
            self.conflict_brakes += 1
            log.warning("agent %d step %d: the plan comes within %.2f m of the stopping path of "
                        "vehicle %d (lost); braking instead", self.id, u.step, blocker[1],
                        blocker[0])
            self.health |= wire.HEALTH_SOLVER_FALLBACK
            hold = self.planner.hold_plan()
            return FlightPlan(u.t_s, np.asarray(hold.positions_m, dtype=float),
                              np.asarray(hold.velocities_mps, dtype=float), hold.inputs_mps2,
                              SolveStatus.ERROR, hold.slack_max, True)
        self.fallbacks += 1
        self.health |= wire.HEALTH_SOLVER_FALLBACK
        log.warning("agent %d step %d: planner status %s; flying fallback", self.id, u.step,
                    result.status.name)
        prev = self.plan
        if prev is not None:
            steps = max(1, round((u.t_s - prev.t0_s) / self.cfg.ts_s))
            if steps < len(prev.positions_m) - 1:
                u_prev = prev.inputs_mps2
                inputs = np.vstack([u_prev[steps:], np.zeros((min(steps, len(u_prev)), 2))])
                return FlightPlan(u.t_s, shift_plan(prev.positions_m, steps),
                                  shift_plan(prev.velocities_mps, steps), inputs,
                                  SolveStatus.ERROR, 0.0, True)
        hold = self.planner.hold_plan()
        return FlightPlan(u.t_s, np.asarray(hold.positions_m, dtype=float),
                          np.asarray(hold.velocities_mps, dtype=float), hold.inputs_mps2,
                          hold.status, hold.slack_max, True)
