"""The ground station's higher-level controller: new formations after splits and merges.

The vehicles decide for themselves (with hysteresis) when their group splits or merges and report
their view of their group every control step (``Telemetry.members``, the view confirmed at that
step; or ``GroupReport.members``, one step later). The controller:

1. collects, per control step, every vehicle's view (members, the epoch it flies) and its
   position at that step;
2. takes the most recent step for which every live vehicle has reported (if vehicles drifted
   apart and no step has been complete for a few steps, everyone's latest view instead);
3. if a vehicle that flies the current epoch reports a view different from its group in the
   current partition (it confirmed a split or a merge), derives the new partition as the
   components of mutual membership (i lists j and j lists i; equal to the views when they
   agree), bumps the epoch, runs the allocator and publishes one :class:`onboard.wire.Assignment`
   per vehicle to ``gs/assign/<i>``. It answers even when the groups come out unchanged (a
   one-sided view): the vehicle that confirmed a change is waiting for an answer;
4. re-sends each assignment about every ``resend_s`` until that vehicle reports (telemetry or
   group report) an epoch at least as new.

Live vehicles are those of the scenario (and any other that reports) except the ones whose
liveliness token went away and those silent for ``stale_s`` seconds of the controller clock.

Everything that decides an assignment is a deterministic function of the views of one step and
the scenario, so a recording replayed through :class:`ControllerCore` reproduces it.

A restarted controller rebuilds its picture: the current epoch is the highest epoch the vehicles
report. If they all fly that epoch, it adopts the partition of their assignments (the members
each telemetry says it flies with) and then answers their views like any controller: nothing
to publish if the views match it, the next epoch if they have moved on (a merge during the
restart). From vehicles that do not report their assignment's members it adopts agreeing
views; otherwise it issues the next epoch.

:class:`ControllerCore` holds the logic and knows nothing of Zenoh; :class:`Controller` ties it
to a ``SwarmBus`` (signing, if a key is configured, is the bus's job).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from groundstation.allocator import allocate, named_formation
from onboard import wire
from onboard.auth import SwarmKey
from onboard.commands import CommandGate
from onboard.planner.grouping import Partition, change_kind, mutual_components, views_agree
from onboard.scenario import Scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import DEFAULT_BASE_PORT, ZenohTransport, open_transport
from onboard.world import Obstacle

log = logging.getLogger(__name__)


REBUILD_DEFER_STEPS = 5  # complete steps a restarted controller waits for telemetry views


@dataclass(frozen=True)
class View:
    """One vehicle's report for one control step."""

    sender: int
    step: int
    t_s: float
    members: tuple[int, ...]
    epoch: int
    mission: tuple[int, ...] = ()  # the members of the assignment it flies (() if unknown)


@dataclass(frozen=True)
class GroupEvent:
    """Something the operator should see: a split, a merge, a vehicle lost or back."""

    t_s: float
    kind: str  # "split" | "merge" | "regroup" | "lost" | "back" | "epoch"
    text: str


@dataclass
class _Pending:
    assignment: wire.Assignment
    last_sent_s: float
    sends: int = 1


@dataclass
class ControllerStats:
    epochs_issued: int = 0
    assignments_sent: int = 0
    resends: int = 0
    steps_complete: int = 0
    allocation_errors: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class ControllerCore:
    """The controller's logic, fed with decoded messages; returns assignments to publish.

    ``views_from`` selects which message carries a vehicle's group view of a step:
    ``"telemetry"`` (``Telemetry.members``: the view confirmed at that step, so the answer can
    reach the vehicles before their next step), ``"group"`` (``GroupReport.members``: the view
    the vehicle flew that step with, one step later) or ``"auto"``: group reports until the
    first telemetry that carries a view, telemetry from then on.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        resend_s: float = 0.5,
        stale_s: float = 10.0,
        sync_steps: int = 5,
        keep_steps: int = 64,
        views_from: str = "auto",
    ) -> None:
        if views_from not in ("auto", "group", "telemetry"):
            raise ValueError(f"views_from must be 'auto', 'group' or 'telemetry', got {views_from!r}")
        self.views_from = views_from
        self.scenario = scenario
        self.n = scenario.vehicles.count
        self.resend_s = resend_s
        self.stale_s = stale_s
        self.sync_steps = sync_steps
        self.now_s = 0.0  # controller clock [s], advanced by set_time()
        self.keep_steps = keep_steps
        self.epoch = 0
        self.partition: Partition = (tuple(range(self.n)),)
        # the destination each vehicle was last assigned (slots kept when the partition stays)
        self._destinations: dict[int, np.ndarray] = {}
        self.rebuilt = False  # True once the picture of the current epoch is known
        self._rebuild_deferred: set[int] = set()  # steps left undecided awaiting telemetry
        self.views: dict[int, dict[int, View]] = {}  # step -> sender -> view
        self.step_pos: dict[tuple[int, int], np.ndarray] = {}  # (sender, step) -> pos [m]
        self.latest_pos: dict[int, np.ndarray] = {}
        self.acked: dict[int, int] = {}  # vehicle -> highest epoch it reported
        self.last_step_of: dict[int, int] = {}  # vehicle -> newest step it reported a view for
        self.last_done_step = -(10**9)
        self.pending: dict[int, _Pending] = {}
        self.last_sent: dict[int, wire.Assignment] = {}  # newest assignment of each vehicle
        self.alive: set[int] | None = None  # None: liveliness unknown (treat reporters as live)
        self.world: wire.WorldMsg | None = None
        self.events: list[GroupEvent] = []
        self.history: list[tuple[int, Partition]] = [(0, self.partition)]
        self.stats = ControllerStats()
        self._lost: set[int] = set()
        self._first_view_s: float | None = None
        self.last_view_s: dict[int, float] = {}  # vehicle -> controller time of its newest view
        # operator goto/return: the goal the allocator places the formations at, and the
        # command not yet turned into assignments
        self.goal_scenario = scenario
        self.command_seq = 0
        self._goto: wire.Command | None = None

    def on_command(self, cmd: wire.Command) -> bool:
        """An accepted operator command (:mod:`onboard.commands`): a ``goto`` or ``return`` to
        every vehicle becomes the next epoch of assignments (every group re-allocated at the
        new goal, as after a split or merge) at the first complete step from which its
        vehicles can fly it by its ``apply_step``. True if taken."""
        if cmd.kind not in ("goto", "return") or cmd.targets or cmd.cmd_seq <= self.command_seq:
            return False
        self.command_seq = cmd.cmd_seq
        self._goto = cmd
        return True

    # ------------------------------------------------------------ inputs

    def on_state(self, msg: wire.AgentState) -> None:
        p = np.asarray(msg.pos_m, dtype=float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            return
        self.latest_pos[msg.sender] = p
        if msg.step >= 0:
            # the first state of a step is the one at the control update
            self.step_pos.setdefault((msg.sender, msg.step), p)
            self._prune_positions(msg.step)

    def on_telemetry(self, msg: wire.Telemetry) -> None:
        p = np.asarray(msg.pos_m, dtype=float)
        if p.shape == (2,) and np.all(np.isfinite(p)):
            self.latest_pos[msg.sender] = p
            if msg.step >= 0:
                self.step_pos[(msg.sender, msg.step)] = p  # the position of the control update
        self._ack(msg.sender, msg.epoch)
        members = tuple(getattr(msg, "members", ()) or ())
        if members and self.views_from == "auto":
            log.debug("group views from telemetry from now on")
            self.views_from = "telemetry"
            self.views.clear()
        if members and self.views_from == "telemetry":
            self._add_view(View(msg.sender, msg.step, msg.t_s, members, msg.epoch,
                                tuple(msg.mission_members)))

    def on_group_report(self, msg: wire.GroupReport) -> None:
        self._ack(msg.sender, msg.epoch)
        if self.views_from in ("group", "auto"):
            self._add_view(View(msg.sender, msg.step, msg.t_s, tuple(msg.members), msg.epoch))

    def on_world(self, msg: wire.WorldMsg) -> None:
        self.world = msg

    def set_alive(self, alive: Iterable[int] | None, t_s: float = 0.0) -> None:
        """Liveliness of vehicle processes (ids); ``None`` when unknown."""
        if alive is None:
            self.alive = None
            return
        new = {int(i) for i in alive if 0 <= int(i) < 65534}
        if self.alive is not None:
            for i in sorted(self.alive - new):
                if i in self.last_step_of:
                    self._event(t_s, "lost", f"vehicle {i} lost")
            for i in sorted(new - self.alive):
                if i in self.last_step_of and i in self._lost:
                    self._event(t_s, "back", f"vehicle {i} back")
        self._lost |= (self.alive or set()) - new
        self._lost -= new
        self.alive = new

    # ------------------------------------------------------------ bookkeeping

    def _ack(self, sender: int, epoch: int) -> None:
        if epoch < self.acked.get(sender, -1) and sender in self.last_sent:
            # it flies an older epoch than it once acknowledged: a restarted vehicle process.
            # Give it its current assignment again (due at once).
            a = self.last_sent[sender]
            log.warning("vehicle %d reports epoch %d after acknowledging %d: re-sending epoch %d",
                        sender, epoch, self.acked[sender], a.epoch)
            self.acked[sender] = epoch
            self.pending[sender] = _Pending(a, -float("inf"), 0)
            self.stats.extra["restarted_vehicles"] = self.stats.extra.get("restarted_vehicles", 0) + 1
            return
        if epoch > self.acked.get(sender, -1):
            self.acked[sender] = epoch
        p = self.pending.get(sender)
        if p is not None and epoch >= p.assignment.epoch:
            del self.pending[sender]

    def _add_view(self, v: View) -> None:
        if v.step <= self.last_done_step:
            return  # a step already decided (or older)
        self.views.setdefault(v.step, {})[v.sender] = v
        if self._first_view_s is None:
            self._first_view_s = self.now_s
        self.last_view_s[v.sender] = self.now_s
        if v.step > self.last_step_of.get(v.sender, -(10**9)):
            self.last_step_of[v.sender] = v.step
        if len(self.views) > self.keep_steps:
            for k in sorted(self.views)[: len(self.views) - self.keep_steps]:
                del self.views[k]
        self._prune_positions(v.step)

    def _prune_positions(self, newest_step: int) -> None:
        if len(self.step_pos) > 4 * self.keep_steps * max(self.n, 1):
            cutoff = newest_step - self.keep_steps
            for key in [key for key in self.step_pos if key[1] < cutoff]:
                del self.step_pos[key]

    def _event(self, t_s: float, kind: str, text: str) -> None:
        self.events.append(GroupEvent(t_s, kind, text))
        if len(self.events) > 200:
            del self.events[:100]
        log.info("%s at t=%.2f s: %s", kind, t_s, text)

    def set_time(self, now_s: float) -> None:
        """Advance the controller clock [s] (monotonic in flight, recorded time in a replay)."""
        self.now_s = max(self.now_s, float(now_s))

    def live_reporters(self) -> set[int]:
        """Vehicles that must have reported for a step to count as complete.

        Every vehicle of the scenario (and any other that reports) unless it is known lost
        (its liveliness token was seen and went away), has sent no view for ``stale_s`` seconds,
        or has never sent one although ``stale_s`` seconds have passed since the first view
        seen. Liveliness only ever removes vehicles: at start-up the tokens may arrive after the
        first reports, and deciding on a step before every vehicle had its say would split the
        swarm for nothing. Staleness is judged on the clock, not on step numbers, because
        vehicles that fall behind skip steps.
        """
        if self._first_view_s is None:
            return set()
        live: set[int] = set()
        for i in set(range(self.n)) | set(self.last_view_s):
            if i in self._lost:
                continue
            seen = self.last_view_s.get(i, self._first_view_s)
            if self.now_s - seen <= self.stale_s:
                live.add(i)
        return live

    # ------------------------------------------------------------ decisions

    def process(self) -> list[wire.Assignment]:
        """Decide on the most recent complete step not yet decided; return new assignments.

        A step is complete when every live vehicle has reported it. If vehicles have drifted
        apart so that no step has been complete for ``sync_steps`` steps although every live
        vehicle reported since the last decision, each vehicle's latest view is used instead.
        """
        live = self.live_reporters()
        if not live:
            return []
        complete = [k for k, vs in self.views.items()
                    if k > self.last_done_step and live <= set(vs)]
        if complete:
            k = max(complete)
            views = {i: self.views[k][i] for i in sorted(live)}
        else:
            newest = max(self.views, default=self.last_done_step)
            latest: dict[int, View] = {}
            for step in sorted(self.views):
                for i, v in self.views[step].items():
                    if i in live:
                        latest[i] = v
            if newest - max(self.last_done_step, min(self.views, default=newest)) < self.sync_steps \
                    or set(latest) != live:
                return []
            k = newest
            views = {i: latest[i] for i in sorted(live)}
            self.stats.extra["unsynchronised_decisions"] = (
                self.stats.extra.get("unsynchronised_decisions", 0) + 1)
        if (not self.rebuilt and self.views_from == "auto"
                and not all(v.mission for v in views.values())
                and len(self._rebuild_deferred | {k}) <= REBUILD_DEFER_STEPS):
            # group reports come before the telemetry that says which assignment each vehicle
            # flies: leave the step undecided and rebuild from the telemetry (whose first one
            # replaces these views), unless the vehicles never send it
            self._rebuild_deferred.add(k)
            return []
        self.last_done_step = k
        for old in [s for s in self.views if s <= k]:
            del self.views[old]
        for key in [key for key in self.step_pos if key[1] < k - self.keep_steps]:
            del self.step_pos[key]
        self.stats.steps_complete += 1
        return self._decide(k, views)

    def _decide(self, k: int, views: Mapping[int, View]) -> list[wire.Assignment]:
        member_views = {i: v.members for i, v in views.items()}
        if not self.rebuilt:
            self.rebuilt = True
            top = max(v.epoch for v in views.values())
            if top > self.epoch:
                self.epoch = top
                same = all(v.epoch == top for v in views.values())
                missions = {i: v.mission for i, v in views.items()}
                if same and all(missions.values()) and views_agree(missions):
                    # the partition the vehicles fly, from their assignments; a change of view
                    # that has happened meanwhile is answered below as any other
                    self.partition = mutual_components(missions)
                    self.history.append((top, self.partition))
                    log.info("rebuilt: epoch %d, groups %s", top, list(self.partition))
                elif same and not any(missions.values()) and views_agree(member_views):
                    self.partition = mutual_components(member_views)
                    self.history.append((top, self.partition))
                    log.info("rebuilt: epoch %d, groups %s", top, list(self.partition))
                    return []
                else:
                    log.info("rebuilt: epoch %d with views in transition; issuing the next "
                             "epoch", top)
                    return self._issue(k, views, mutual_components(member_views))
        delay = self.scenario.planner.assignment_delay_steps
        goto = self._goto
        if goto is not None and (goto.apply_step < 0 or k + delay >= goto.apply_step):
            self._goto = None
            goal = (goto.goal_m if goto.kind == "goto"
                    else np.asarray(self.scenario.vehicles.formation.center, dtype=float))
            self.goal_scenario = dataclasses.replace(
                self.scenario, goal=dataclasses.replace(
                    self.scenario.goal, center=(float(goal[0]), float(goal[1]))))
            self.goal_scenario = self._with_formation(self.goal_scenario, goto, goal)
            log.info("step %d: %s to %s: re-allocating every group", k, goto.kind,
                     np.round(goal, 2).tolist())
            return self._issue(k, views, mutual_components(member_views), kind=goto.kind,
                               apply_step=max(k + delay, goto.apply_step))
        group_of = {i: g for g in self.partition for i in g}
        # a change confirmed by a vehicle that flies the current epoch (older views predate it)
        confirmed = [i for i, v in views.items()
                     if v.epoch >= self.epoch and set(v.members) | {i} != set(group_of.get(i, ()))]
        if not confirmed:
            return []
        return self._issue(k, views, mutual_components(member_views))

    def _with_formation(self, scenario: Scenario, cmd: wire.Command,
                        goal_m: np.ndarray) -> Scenario:
        """The formation a ``goto --formation NAME`` names (allocator.FORMATIONS), oriented by
        the way from the swarm's centre to the new goal; the scenario's own for none or an
        unknown name (logged). A ``return`` flies the scenario's formation."""
        if cmd.kind != "goto" or not cmd.formation:
            return scenario
        here = (np.mean(list(self.latest_pos.values()), axis=0) if self.latest_pos
                else np.asarray(scenario.vehicles.formation.center, dtype=float))
        try:
            out = named_formation(scenario, cmd.formation, np.asarray(goal_m, dtype=float) - here)
        except ValueError as e:
            log.warning("goto: %s; flying the scenario's formation", e)
            return scenario
        log.info("goto: formation %s", cmd.formation)
        return out

    def _positions_at(self, steps: Mapping[int, int]) -> dict[int, np.ndarray] | None:
        """Each vehicle's position at the step of its view (else its latest)."""
        out: dict[int, np.ndarray] = {}
        for i, k in steps.items():
            p = self.step_pos.get((i, k))
            if p is None:
                p = self.latest_pos.get(i)
                if p is None:
                    return None
                self.stats.extra["position_fallbacks"] = self.stats.extra.get("position_fallbacks", 0) + 1
            out[i] = p
        return out

    def _obstacles(self, t_s: float) -> tuple[Obstacle, ...]:
        obstacles = self.world.obstacles if self.world is not None else self.scenario.obstacles_at_start()
        return tuple(o.at(t_s) for o in obstacles)

    def _issue(self, k: int, views: Mapping[int, View], partition: Partition, *,
               kind: str | None = None, apply_step: int | None = None) -> list[wire.Assignment]:
        t_s = max(v.t_s for v in views.values())
        ids = [i for g in partition for i in g]
        pos = self._positions_at({i: views[i].step if i in views else k for i in ids})
        if pos is None:
            log.warning("step %d: no positions for every vehicle of %s; not allocating", k,
                        list(partition))
            self.stats.allocation_errors += 1
            return []
        obstacles = self._obstacles(t_s)
        # the same partition again (a confirmation): every vehicle keeps its slot's place
        keep = self._destinations if kind is None and partition == self.partition else None
        try:
            plans = allocate(partition, pos, self.goal_scenario,
                             blocking_obstacles=[o for o in obstacles if o.blocks_radio],
                             obstacles=obstacles, t_s=t_s, keep_slots=keep)
        except ValueError as e:
            log.error("step %d: allocation failed: %s", k, e)
            self.stats.allocation_errors += 1
            return []
        old = self.partition
        self.epoch += 1
        self.partition = partition
        self._destinations = {i: np.asarray(p.destination_m, dtype=float) for i, p in plans.items()}
        self.history.append((self.epoch, partition))
        self.stats.epochs_issued += 1
        kind = kind or ("confirm" if partition == old else change_kind(old, partition))
        self._event(t_s, kind, f"epoch {self.epoch}: groups {[list(g) for g in partition]}")
        out = []
        for i in sorted(plans):
            p = plans[i]
            out.append(wire.Assignment(
                sender=wire.GROUND_ID,
                t_s=float(t_s),
                receiver=i,
                epoch=self.epoch,
                group_id=p.group_id,
                members=p.members,
                destination_m=np.asarray(p.destination_m, dtype=float),
                group_center_m=np.asarray(p.group_center_m, dtype=float),
                offsets_m={int(j): np.asarray(v, dtype=float) for j, v in p.offsets_m.items()},
                apply_step=int(k) + self.scenario.planner.assignment_delay_steps
                if apply_step is None else int(apply_step),
            ))
        return out

    def sent(self, assignments: Iterable[wire.Assignment], now_s: float) -> None:
        """Record that ``assignments`` went out at ``now_s`` (controller clock)."""
        for a in assignments:
            self.last_sent[a.receiver] = a
            if self.acked.get(a.receiver, -1) >= a.epoch:
                continue
            self.pending[a.receiver] = _Pending(a, now_s)
            self.stats.assignments_sent += 1

    def due_resends(self, now_s: float) -> list[wire.Assignment]:
        """Unacknowledged assignments whose re-send is due; marks them sent."""
        out = []
        for i in sorted(self.pending):
            p = self.pending[i]
            if i in self._lost:
                continue  # lost: keep it pending in case it comes back
            if now_s - p.last_sent_s >= self.resend_s:
                p.last_sent_s = now_s
                p.sends += 1
                self.stats.resends += 1
                out.append(p.assignment)
        return out


class Controller:
    """:class:`ControllerCore` on a ``SwarmBus``: subscribes, decides promptly, re-sends.

    ``clock`` returns seconds (monotonic in flight; recorded times in a replay). With
    ``inline=True`` decisions are taken inside the bus callback (in-process replay); otherwise
    the callback only wakes :meth:`run`'s thread, which decides and publishes at once, so that
    no transport thread ever blocks on a publish.
    """

    def __init__(
        self,
        scenario: Scenario,
        bus: SwarmBus,
        *,
        clock: Callable[[], float] = time.monotonic,
        resend_s: float = 0.5,
        views_from: str = "auto",
        inline: bool = False,
        swarm_clock: bool = False,
    ) -> None:
        """``swarm_clock``: the controller's clock (staleness, re-sends) is the swarm's own
        time, the newest control step any vehicle reported times the control period, instead of
        ``clock``: in a lockstep simulation a stall of any wall-clock length (a vehicle that
        falls silent until Zenoh's lease drops it, a loaded machine) then changes nothing."""
        self.scenario = scenario
        self.bus = bus
        self.clock = self._event_time if swarm_clock else clock
        self.swarm_clock = bool(swarm_clock)
        self.inline = inline
        self.core = ControllerCore(scenario, resend_s=resend_s, views_from=views_from)
        self._lock = threading.RLock()
        self._publish_lock = threading.Lock()  # keeps each batch of assignments in order
        self._wake = threading.Event()
        self.published: list[wire.Assignment] = []  # every assignment sent (incl. re-sends)
        self._started = False

    # ------------------------------------------------------------ wiring

    def start(self) -> None:
        """Register the callbacks (the bus itself is started by its owner)."""
        if self._started:
            return
        self._started = True
        self.bus.on(wire.AgentState, self._on_state)
        self.bus.on(wire.GroupReport, self._on_report)
        self.bus.on(wire.Telemetry, self._on_telemetry)
        self.bus.on(wire.WorldMsg, self._on_world)
        self.bus.on_liveliness(lambda _ident, _alive: self._wake.set())
        # operator commands: a goto or return becomes a new epoch (judged as a vehicle does)
        self._gate = CommandGate(wire.GROUND_ID, key=self.bus.key)
        try:
            self._cmd_sub = self.bus.transport.subscribe(wire.key_command(self.bus.swarm_id),
                                                         self._on_command)
        except Exception as e:  # a transport without subscriptions (a test double)
            log.warning("no operator commands: %s", e)

    def _on_command(self, _key: str, payload: bytes) -> None:
        try:
            cmd, _ack = self._gate.judge(payload)
            if cmd is not None:
                with self._lock:
                    self.core.on_command(cmd)
                self._wake.set()
        except Exception:  # never into the transport's thread
            log.exception("operator command could not be handled")

    def _alive(self) -> set[int] | None:
        try:
            return {int(i) for i in self.bus.alive()}
        except Exception as e:  # liveliness is best effort
            log.debug("alive() failed: %s", e)
            return None

    def _on_state(self, msg: wire.AgentState) -> None:
        with self._lock:
            self.core.set_time(self.clock())
            self.core.on_state(msg)

    def _on_world(self, msg: wire.WorldMsg) -> None:
        with self._lock:
            self.core.on_world(msg)

    def _on_report(self, msg: wire.GroupReport) -> None:
        self._on_view(lambda: self.core.on_group_report(msg), msg.t_s)

    def _on_telemetry(self, msg: wire.Telemetry) -> None:
        self._on_view(lambda: self.core.on_telemetry(msg), msg.t_s)

    def _on_view(self, take: Callable[[], None], t_s: float) -> None:
        """``take`` a vehicle's view (group report or telemetry, of time ``t_s``) into the core
        under the lock; decide at once if inline."""
        out: list[wire.Assignment] = []
        with self._lock:
            # on the swarm's clock the view is seen at its own time at the latest (the first
            # view of a restarted controller included, which the steps heard do not date yet)
            self.core.set_time(max(self.clock(), float(t_s)) if self.swarm_clock
                               else self.clock())
            take()
            if self.inline:
                out = self._decide()
        self._publish(out)
        self._wake.set()

    def _decide(self) -> list[wire.Assignment]:
        """New assignments of a completed step (call with the lock held; publish after)."""
        self.core.set_alive(self._alive(), self._event_time())
        out = self.core.process()
        if out:
            self.core.sent(out, self.clock())
        return out

    def _event_time(self) -> float:
        steps = self.core.last_step_of
        if not steps:
            return 0.0
        return max(steps.values()) * self.scenario.planner.ts_s

    def _publish(self, msgs: Iterable[wire.Assignment]) -> None:
        with self._publish_lock:
            self._publish_locked(msgs)

    def _publish_locked(self, msgs: Iterable[wire.Assignment]) -> None:
        for m in msgs:
            try:
                self.bus.publish(m)
            except Exception as e:  # a failed put must not kill the controller
                log.warning("publishing assignment to %d failed: %s", m.receiver, e)
                continue
            self.published.append(m)
            if len(self.published) > 10_000:
                del self.published[:5_000]

    # ------------------------------------------------------------ periodic work

    def tick(self) -> None:
        """Decide if a step completed and re-send unacknowledged assignments.

        Publishing happens outside the lock, so that a slow put never holds up the bus
        callbacks."""
        with self._lock:
            self.core.set_time(self.clock())
            out = self._decide()
            out += self.core.due_resends(self.clock())
        self._publish(out)

    def run(self, stop: threading.Event, period_s: float = 0.1) -> None:
        """Until ``stop`` is set: decide on every wake-up, re-send at least every ``period_s``."""
        self.start()
        while not stop.is_set():
            self._wake.wait(period_s)
            self._wake.clear()
            self.tick()

    # ------------------------------------------------------------ views for tools

    @property
    def epoch(self) -> int:
        return self.core.epoch

    @property
    def partition(self) -> Partition:
        return self.core.partition


def open_ground_bus(
    scenario: Scenario,
    *,
    role: str = "gs",
    self_id: int = wire.GROUND_ID,
    zenoh_config: str | None = None,
    zenoh_router: str | None = None,
    base_port: int = DEFAULT_BASE_PORT,
    key: SwarmKey | None = None,
    swarm_id: str | None = None,
    subscribe_telemetry: bool = True,
    lossless: bool = False,
) -> tuple[SwarmBus, ZenohTransport]:
    """A ``SwarmBus`` (not started) for a ground tool on the one-machine mesh (or a Zenoh file,
    or as a client of ``zenoh_router``), signing and checking with ``key`` (None:
    unauthenticated; the caller loads the key).

    Returns ``(bus, transport)``; close both (bus first) when done.
    """
    transport = open_transport(config_file=zenoh_config, base_port=base_port,
                               count=scenario.vehicles.count, role=role, lossless=lossless,
                               router=zenoh_router)
    try:
        bus = SwarmBus(transport, swarm_id or scenario.swarm_id, self_id, key=key,
                       subscribe_admm=False, subscribe_telemetry=subscribe_telemetry)
    except Exception:
        transport.close()
        raise
    return bus, transport
