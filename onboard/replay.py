"""``swarm-onboard replay FILE --id I --verify``: re-run one vehicle's control updates on a recording.

The recording (``traffic.mcap`` of a run) holds every Zenoh sample of the swarm. Every control
update of vehicle I says in its telemetry (``Telemetry.inputs``) what it consumed: the live
vehicles it counted, the senders of the states, the ADMM x (per iteration), the duals (per
iteration) and the group reports it used, the ``t_s`` of the world message it planned with
and the assignment epoch it flew. :func:`verify` drives a fresh :class:`onboard.core.AgentCore`
through the same phases as the live process (:class:`onboard.agent.OnboardAgent`), feeding each
phase exactly the recorded messages that list names, and compares what the re-run publishes
(ADMM x and duals, group report, telemetry plan, neighbours and inputs) with what the vehicle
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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from onboard import wire
from onboard.auth import SwarmKey
from onboard.core import AgentCore, UpdateTimings
from onboard.errors import ConfigError, DecodeError
from onboard.recording import read_recording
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
    states: dict[int, dict[int, wire.AgentState]] = field(default_factory=lambda: defaultdict(dict))
    xs: dict[tuple[int, int], dict[int, wire.AdmmX]] = field(default_factory=lambda: defaultdict(dict))
    duals_in: dict[tuple[int, int], dict[int, wire.AdmmDual]] = field(
        default_factory=lambda: defaultdict(dict))
    duals_out: dict[tuple[int, int], dict[int, wire.AdmmDual]] = field(
        default_factory=lambda: defaultdict(dict))
    groups: dict[int, dict[int, wire.GroupReport]] = field(default_factory=lambda: defaultdict(dict))
    telemetry: dict[int, wire.Telemetry] = field(default_factory=dict)
    assignments: list[wire.Assignment] = field(default_factory=list)
    worlds: list[wire.WorldMsg] = field(default_factory=list)
    malformed: int = 0

    def add(self, msg: object) -> None:
        if isinstance(msg, wire.AgentState):
            if msg.step >= 0:
                # the first state of a step is the one published at its control update
                self.states[msg.step].setdefault(msg.sender, msg)
        elif isinstance(msg, wire.AdmmX):
            self.xs[(msg.step, msg.iteration)][msg.sender] = msg
        elif isinstance(msg, wire.AdmmDual):
            if msg.receiver == self.me:
                self.duals_in[(msg.step, msg.iteration)][msg.sender] = msg
            if msg.sender == self.me:
                self.duals_out[(msg.step, msg.iteration)][msg.receiver] = msg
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

    def my_steps(self) -> list[int]:
        """The steps at which the vehicle ran a control update (its telemetry, or the state it
        publishes at an update, was recorded)."""
        mine = {k for k, by in self.states.items() if self.me in by}
        return sorted(mine | set(self.telemetry))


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


def _pick(k: int, what: str, have: Mapping[int, _M], senders: Sequence[int]) -> dict[int, _M]:
    """The recorded messages of ``senders`` (the ones the vehicle used), or _Stop."""
    lacking = [j for j in senders if j not in have]
    if lacking:
        raise _lacks(k, what, lacking)
    return {j: have[j] for j in senders}


def _first_from(by_step: Mapping[int, Mapping[int, _M]], k: int, senders: Sequence[int]
                ) -> dict[int, _M]:
    """Per sender, its message of step ``k``, else of its next recorded step (a vehicle that
    fell behind in real time skips steps; the bus then hands over a later one)."""
    at_k = by_step.get(k, {})
    out = {j: at_k[j] for j in senders if j in at_k}
    missing = {j for j in senders if j not in out}
    for s in sorted(s for s in by_step if s > k) if missing else ():
        for j in missing & set(by_step[s]):
            out[j] = by_step[s][j]
        missing -= set(by_step[s])
        if not missing:
            break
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
        have = _first_from(self.rec.states, self.k, self.used.states)
        return _pick(self.k, "the state", have, self.used.states)

    def xs(self, it: int) -> dict[int, wire.AdmmX]:
        have = self.rec.xs.get((self.k, it), {})
        return _pick(self.k, f"admm/x iteration {it}", have, self.used.xs[it])

    def duals(self, it: int) -> dict[int, wire.AdmmDual]:
        have = self.rec.duals_in.get((self.k, it), {})
        return _pick(self.k, f"admm/dual iteration {it}", have, self.used.duals[it])

    def reports(self) -> dict[int, wire.GroupReport]:
        have = _first_from(self.rec.groups, self.k, self.used.reports)
        return _pick(self.k, "the group report", have, self.used.reports)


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
        if isinstance(msg, wire.AdmmDual):
            return rec.duals_out.get((k, msg.iteration), {}).get(msg.receiver)
        if isinstance(msg, wire.GroupReport):
            return rec.groups.get(k, {}).get(rec.me)
        if isinstance(msg, wire.Telemetry):
            return rec.telemetry.get(k)
        raise TypeError(f"not an outbound message of a control update: {type(msg).__name__}")


def _difference(k: int, msg: object, ref: object, tol: float) -> Difference | None:
    if isinstance(msg, wire.AdmmX) and isinstance(ref, wire.AdmmX):
        ok, err = _close(msg.positions_m, ref.positions_m, tol)
        if not ok:
            return Difference(k, f"admm/x iteration {msg.iteration}",
                              f"plan differs by {err:.3g} m (tolerance {tol:g})")
    elif isinstance(msg, wire.AdmmDual) and isinstance(ref, wire.AdmmDual):
        for name, mine, theirs in (("z_m", msg.z_m, ref.z_m), ("lam", msg.lam, ref.lam)):
            ok, err = _close(mine, theirs, tol)
            if not ok:
                return Difference(k, f"admm/dual/{msg.receiver} iteration {msg.iteration}",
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
    core.begin_update(k, tel.t_s, pos, vel, feed.assignment(core.mission.epoch))
    core.states_arrived(feed.states(), feed.used.alive, feed.world())
    if core.iterations != len(feed.used.xs):
        raise _Stop(Difference(k, "admm", f"{core.iterations} iterations, the vehicle ran "
                                              f"{len(feed.used.xs)}"))
    for it in range(core.iterations):
        judge.check(k, core.predict().messages)
        judge.check(k, core.x_arrived(feed.xs(it)).messages)
        core.duals_arrived(feed.duals(it))
    judge.check(k, core.classify().messages)
    core.reports_arrived(feed.reports())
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


def replay_main(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, count=args.count, overrides=args.overrides)
    if not 0 <= args.id < scenario.vehicles.count:
        raise ConfigError(f"--id {args.id}: expected a vehicle id in [0, "
                          f"{scenario.vehicles.count - 1}]")
    key = SwarmKey.load(args.key) if args.key else None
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
