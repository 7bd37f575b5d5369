"""``swarm-onboard replay FILE --id I --verify``: re-run one vehicle's control updates on a recording.

The recording (``traffic.mcap`` of a run) holds every Zenoh sample of the swarm. Every control
update of vehicle I says in its telemetry (``Telemetry.inputs``) what it consumed: the live
vehicles it counted, and each state (by sender and t_s), ADMM x and AdmmDuals (per iteration,
by sender, step and iteration) and group report (by sender and step) it used, which may be
older messages standing in for late or lost ones; the ``t_s`` of the world message it planned
with and the assignment epoch it flew. :func:`verify` drives a fresh :class:`onboard.core.AgentCore`
through the same phases as the live process (:class:`onboard.agent.OnboardAgent`), feeding each
phase exactly the recorded messages that list names, and compares what the re-run publishes
(ADMM x and AdmmDuals, group report, telemetry plan, neighbours and inputs) with what the vehicle
published in flight.

Exact agreement is expected for lockstep recordings: the core is deterministic given its
inputs. The tolerance is on positions [m] and multipliers. The outcome is one of: every update
matches (exit code 0), a MISMATCH (1), or INCOMPLETE (3): the recording lacks a message that
the vehicle used (or the inputs list itself), so that update cannot be judged. A message that
the radio emulation dropped at the vehicle is not listed, so it is not fed either.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from onboard import wire
from onboard.auth import SwarmKey
from onboard.core import AgentCore, UpdateTimings
from onboard.errors import ConfigError, DecodeError
from onboard.recording import read_recording, read_recording_info, recording_key, resolve_scenario
from onboard.scenario import Scenario, load_scenario

log = logging.getLogger(__name__)

EXIT_MATCH = 0
EXIT_MISMATCH = 1
EXIT_INCOMPLETE = 3

_M = TypeVar("_M")


@dataclass
class Recording:
    """Every decoded message of a recording, indexed for one vehicle's replay."""

    me: int
    states: dict[tuple[int, float], wire.AgentState] = field(default_factory=dict)
    update_steps: set[int] = field(default_factory=set)  # steps of the vehicle's own states
    xs: dict[tuple[int, int], dict[int, wire.AdmmX]] = field(default_factory=lambda: defaultdict(dict))
    duals: dict[tuple[int, int], dict[int, wire.AdmmDuals]] = field(
        default_factory=lambda: defaultdict(dict))
    groups: dict[int, dict[int, wire.GroupReport]] = field(default_factory=lambda: defaultdict(dict))
    telemetry: dict[int, wire.Telemetry] = field(default_factory=dict)
    assignments: list[wire.Assignment] = field(default_factory=list)
    worlds: list[wire.WorldMsg] = field(default_factory=list)
    commands: dict[int, wire.Command] = field(default_factory=dict)  # by cmd_seq
    malformed: int = 0

    def add(self, msg: object) -> None:
        if isinstance(msg, wire.AgentState):
            self.states.setdefault((msg.sender, msg.t_s), msg)
            if msg.sender == self.me and msg.step >= 0:
                self.update_steps.add(msg.step)
        elif isinstance(msg, wire.AdmmX):
            self.xs[(msg.step, msg.iteration)][msg.sender] = msg
        elif isinstance(msg, wire.AdmmDuals):
            self.duals[(msg.step, msg.iteration)][msg.sender] = msg
        elif isinstance(msg, wire.GroupReport):
            self.groups[msg.step][msg.sender] = msg
        elif isinstance(msg, wire.Telemetry):
            if msg.sender == self.me:
                self.telemetry[msg.step] = msg
        elif isinstance(msg, wire.Assignment):
            if msg.receiver == self.me:
                self.assignments.append(msg)
        elif isinstance(msg, wire.WorldMsg):
            self.worlds.append(msg)
        elif isinstance(msg, wire.Command):
            self.commands.setdefault(msg.cmd_seq, msg)

    def my_steps(self) -> list[int]:
        """The steps at which the vehicle ran a control update (its telemetry, or the state it
        publishes at an update, was recorded)."""
        return sorted(self.update_steps | set(self.telemetry))


def load_recording(path: str, me: int, key: SwarmKey | None = None) -> Recording:
    rec = Recording(me)
    for sample in read_recording(path):
        if "/alive/" in sample.key:
            continue
        try:
            decoded = wire.decode(sample.payload, key=key)
        except DecodeError:
            rec.malformed += 1
            continue
        rec.add(decoded.msg)
    return rec


@dataclass(frozen=True)
class Difference:
    """Why a replay stopped at ``step``: a re-run message differs from the recorded one, or
    (``incomplete``) the recording lacks an input the vehicle used."""

    step: int
    what: str
    detail: str
    incomplete: bool = False

    def __str__(self) -> str:
        if self.incomplete:
            return f"step {self.step}: {self.detail}"
        return f"step {self.step}: {self.what}: {self.detail}"


class _Stop(Exception):
    """The replay cannot go on: ``diff`` says why."""

    def __init__(self, diff: Difference) -> None:
        super().__init__(str(diff))
        self.diff = diff


def _lacks(k: int, what: str, senders: Iterable[int]) -> _Stop:
    who = sorted(senders)
    noun = "vehicle" if len(who) == 1 else "vehicles"
    return _Stop(Difference(k, what, f"the recording lacks {what} of {noun} "
                                     f"{', '.join(map(str, who))}, which the vehicle used",
                            incomplete=True))


def _pick(k: int, what: str, refs: Sequence[tuple], lookup: Callable[[tuple], _M | None]
          ) -> dict[int, _M]:
    """The recorded messages that ``refs`` (sender first) name, by sender, or _Stop."""
    out: dict[int, _M] = {}
    lacking = []
    for ref in refs:
        msg = lookup(ref)
        if msg is None:
            lacking.append(ref[0])
        else:
            out[ref[0]] = msg
    if lacking:
        raise _lacks(k, what, lacking)
    return out


class _Feed:
    """The inputs of vehicle ``rec.me``'s update at step ``k``, as its telemetry lists them."""

    def __init__(self, rec: Recording, k: int) -> None:
        self.rec, self.k = rec, k
        tel = rec.telemetry.get(k)
        if tel is None:
            raise _Stop(Difference(k, "telemetry", f"the recording lacks the telemetry of "
                                      f"vehicle {rec.me}, which lists the update's inputs",
                                      incomplete=True))
        if tel.inputs is None:
            raise _Stop(Difference(k, "telemetry", f"the telemetry of vehicle {rec.me} "
                                      "lists no inputs (recorded by an older version)",
                                      incomplete=True))
        self.tel, self.used = tel, tel.inputs

    def assignment(self, flying_epoch: int) -> wire.Assignment | None:
        """The assignment of the epoch the vehicle flew (None: it flies the epoch already)."""
        epoch = self.used.epoch
        found = [a for a in self.rec.assignments if a.epoch == epoch]
        if found:
            return found[-1]
        if epoch > flying_epoch:
            raise _lacks(self.k, f"the assignment of epoch {epoch}", (self.rec.me,))
        return None

    def command(self, flying_seq: int) -> wire.Command | None:
        """The operator command the vehicle flew (None: it flies that one already)."""
        seq = self.used.command_seq
        if seq <= flying_seq:
            return None
        found = self.rec.commands.get(seq)
        if found is None:
            raise _lacks(self.k, f"the operator command {seq}", (wire.GROUND_ID,))
        return found

    def world(self) -> wire.WorldMsg | None:
        t = self.used.world_t_s
        if t is None:
            return None
        for w in self.rec.worlds:
            if w.t_s == t:
                return w
        raise _Stop(Difference(self.k, "world", f"the recording lacks the world message of "
                                                f"t = {t!r} s, which the vehicle used",
                               incomplete=True))

    def states(self) -> dict[int, wire.AgentState]:
        return _pick(self.k, "the state", self.used.states, self.rec.states.get)

    def xs(self, it: int) -> dict[int, wire.AdmmX]:
        return _pick(self.k, f"admm/x iteration {it}", self.used.xs[it],
                     lambda r: self.rec.xs.get((r[1], r[2]), {}).get(r[0]))

    def duals(self, it: int) -> dict[int, wire.AdmmDuals]:
        return _pick(self.k, f"admm/duals iteration {it}", self.used.duals[it],
                     lambda r: self.rec.duals.get((r[1], r[2]), {}).get(r[0]))


def _close(a: np.ndarray, b: np.ndarray, tol: float) -> tuple[bool, float]:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return False, float("inf")
    err = float(np.max(np.abs(a - b))) if a.size else 0.0
    return err <= tol, err


@dataclass
class VerifyCounts:
    """What a verification compared: control updates, messages, and outbound messages that the
    recorder never received, which cannot be judged."""

    steps: int = 0
    messages: int = 0
    unrecorded: int = 0


class _Judge:
    """Compares what the re-run publishes at step ``k`` with the recording."""

    def __init__(self, rec: Recording, tol: float, counts: VerifyCounts) -> None:
        self.rec, self.tol, self.counts = rec, tol, counts

    def check(self, k: int, messages: Iterable[object]) -> None:
        for msg in messages:
            ref = self._twin(msg, k)
            if ref is None:
                self.counts.unrecorded += 1
                continue
            self.counts.messages += 1
            diff = _difference(k, msg, ref, self.tol)
            if diff is not None:
                raise _Stop(diff)

    def _twin(self, msg: object, k: int) -> object:
        """The recorded message that the re-run's ``msg`` of step ``k`` must equal (None if the
        recorder never got it)."""
        rec = self.rec
        if isinstance(msg, wire.AdmmX):
            return rec.xs.get((k, msg.iteration), {}).get(rec.me)
        if isinstance(msg, wire.AdmmDuals):
            return rec.duals.get((k, msg.iteration), {}).get(rec.me)
        if isinstance(msg, wire.GroupReport):
            return rec.groups.get(k, {}).get(rec.me)
        if isinstance(msg, wire.Telemetry):
            return rec.telemetry.get(k)
        raise TypeError(f"not an outbound message of a control update: {type(msg).__name__}")


def _difference(k: int, msg: object, ref: object, tol: float) -> Difference | None:
    if (isinstance(msg, (wire.AdmmX, wire.AdmmDuals)) and type(ref) is type(msg)
            and ref.recipients and tuple(msg.recipients) != tuple(ref.recipients)):
        # (a recording made before messages were addressed has none to compare)
        return Difference(k, f"{wire.KIND_OF_TYPE[type(msg)]} iteration {msg.iteration}",
                          f"sent to {list(msg.recipients)}, recorded to {list(ref.recipients)}")
    if isinstance(msg, wire.AdmmX) and isinstance(ref, wire.AdmmX):
        ok, err = _close(msg.positions_m, ref.positions_m, tol)
        if not ok:
            return Difference(k, f"admm/x iteration {msg.iteration}",
                              f"plan differs by {err:.3g} m (tolerance {tol:g})")
    elif isinstance(msg, wire.AdmmDuals) and isinstance(ref, wire.AdmmDuals):
        what = f"admm/duals iteration {msg.iteration}"
        mine_to = [d.receiver for d in msg.duals]
        if mine_to != [d.receiver for d in ref.duals]:
            return Difference(k, what, f"duals for {mine_to}, recorded for "
                                       f"{[d.receiver for d in ref.duals]}")
        for d, r in zip(msg.duals, ref.duals, strict=True):
            for name, mine, theirs in (("z_m", d.z_m, r.z_m), ("lam", d.lam, r.lam)):
                ok, err = _close(mine, theirs, tol)
                if not ok:
                    return Difference(k, f"{what} for {d.receiver}",
                                      f"{name} differs by {err:.3g} (tolerance {tol:g})")
    elif isinstance(msg, wire.GroupReport) and isinstance(ref, wire.GroupReport):
        if tuple(msg.hclass) != tuple(ref.hclass):
            return Difference(k, "group", f"class {msg.hclass} != recorded {ref.hclass}")
        if tuple(msg.members) != tuple(ref.members):
            return Difference(k, "group", f"members {msg.members} != recorded {ref.members}")
    elif isinstance(msg, wire.Telemetry) and isinstance(ref, wire.Telemetry):
        ok, err = _close(msg.plan_m, ref.plan_m, tol)
        if not ok:
            return Difference(k, "telemetry plan", f"differs by {err:.3g} m (tolerance {tol:g})")
        if tuple(msg.neighbours) != tuple(ref.neighbours):
            return Difference(k, "neighbours", f"{msg.neighbours} != recorded {ref.neighbours}")
        if msg.inputs != ref.inputs:
            return Difference(k, "inputs", f"the re-run used {msg.inputs}, the vehicle "
                                           f"{ref.inputs}")
    return None


def _replay_update(core: AgentCore, feed: _Feed, judge: _Judge) -> None:
    """One control update of the re-run: the core's phases with the recorded inputs."""
    k, tel = feed.k, feed.tel
    pos, vel = np.asarray(tel.pos_m, dtype=float), np.asarray(tel.vel_mps, dtype=float)
    core.begin_update(k, tel.t_s, pos, vel, feed.assignment(core.mission.epoch),
                      feed.command(core.command_seq))
    core.states_arrived(feed.states(), feed.used.alive, feed.world())
    if core.iterations != len(feed.used.xs):
        raise _Stop(Difference(k, "admm", f"{core.iterations} iterations, the vehicle ran "
                                              f"{len(feed.used.xs)}"))
    for it in range(core.iterations):
        judge.check(k, core.predict().messages)
        judge.check(k, core.x_arrived(feed.xs(it)).messages)
        core.duals_arrived(feed.duals(it))
    judge.check(k, core.classify().messages)
    judge.check(k, (core.finish(UpdateTimings(), {}),))


def verify(scenario: Scenario, rec: Recording, *, tol: float, max_steps: int | None = None,
           counts: VerifyCounts | None = None) -> tuple[int, Difference | None]:
    """Re-run the vehicle's control updates; return (steps compared, first difference).

    An outbound message absent from the recording is counted in ``counts.unrecorded`` and not
    compared; an input the vehicle used that is absent from the recording stops the replay with
    an ``incomplete`` difference."""
    core = AgentCore(rec.me, scenario)
    # the last update is left out: the end of the run (the recorder stops with the vehicles)
    # may cut the inputs it consumed
    steps = rec.my_steps()[:-1]
    if max_steps is not None:
        steps = steps[:max_steps]
    if not steps:
        return 0, Difference(-1, "recording", f"no control updates of vehicle {rec.me} recorded")
    counts = counts if counts is not None else VerifyCounts()
    judge = _Judge(rec, tol, counts)
    compared = 0
    for k in steps:
        try:
            _replay_update(core, _Feed(rec, k), judge)
        except _Stop as e:
            return compared, e.diff
        compared += 1
        counts.steps = compared
    if counts.messages == 0:
        return compared, Difference(-1, "recording", "no outbound message could be compared")
    return compared, None


DEFAULT_SCENARIO = "paper"  # for a recording that does not name its own (older versions)


def replay_scenario(path: str, given: str | None, *, count: int | None = None,
                    overrides: Sequence[str] = ()) -> Scenario:
    """The scenario to replay ``path`` with: ``given`` (warning if it differs from the recorded
    one), else the recording's own, else :data:`DEFAULT_SCENARIO` (a recording without one)."""
    scenario = resolve_scenario(read_recording_info(path), given, count=count,
                                overrides=overrides, label=path)
    if scenario is None:
        log.info("%s: the recording does not name its scenario: replaying with %r (--scenario "
                 "overrides)", path, DEFAULT_SCENARIO)
        scenario = load_scenario(DEFAULT_SCENARIO, count=count, overrides=overrides)
    return scenario


def replay_main(args: argparse.Namespace) -> int:
    scenario = replay_scenario(args.file, args.scenario, count=args.count,
                               overrides=args.overrides)
    if not 0 <= args.id < scenario.vehicles.count:
        raise ConfigError(f"--id {args.id}: expected a vehicle id in [0, "
                          f"{scenario.vehicles.count - 1}] (scenario {scenario.name!r})")
    key = recording_key(args.file, args.key)
    try:
        rec = load_recording(args.file, args.id, key=key)
    except OSError as e:
        raise ConfigError(f"{args.file}: cannot read recording: {e}") from e
    if not args.verify:
        steps = rec.my_steps()
        print(f"{args.file}: vehicle {args.id}: {len(steps)} control updates recorded"
              + (f" (steps {steps[0]}..{steps[-1]})" if steps else ""))
        return EXIT_MATCH
    counts = VerifyCounts()
    compared, diff = verify(scenario, rec, tol=args.tol, counts=counts)
    if diff is None:
        print(f"replay verify: vehicle {args.id}: {compared} control updates match "
              f"({counts.messages} messages compared, {counts.unrecorded} not in the recording; "
              f"tolerance {args.tol:g})")
        return EXIT_MATCH
    if diff.incomplete:
        print(f"replay verify: vehicle {args.id}: INCOMPLETE after {compared} matching updates: "
              f"{diff}", file=sys.stderr)
        return EXIT_INCOMPLETE
    print(f"replay verify: vehicle {args.id}: MISMATCH after {compared} matching updates: {diff}",
          file=sys.stderr)
    return EXIT_MISMATCH
