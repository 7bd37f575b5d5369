"""``swarm-onboard replay FILE --id I --verify``: re-run one vehicle's planner on a recording.

The recording (``traffic.mcap`` of a run) holds every Zenoh sample of the swarm. For vehicle I
this module rebuilds, control step by control step, what the vehicle consumed: its own state
(position, velocity, time), the states, plans, multipliers and group reports of the vehicles it
heard (its recorded group report lists them), the world and the assignments it flew. It drives
a fresh planner through the same control update code as the live process
(``OnboardAgent._control_update``) with a bus that serves those messages, and compares what the
re-run publishes (ADMM x and duals, group report, telemetry plan) with what the vehicle
published in flight.

Exact agreement is expected for lockstep recordings: the planner is deterministic given its
inputs. The tolerance is on positions [m] and multipliers.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from onboard import wire
from onboard.errors import ConfigError, DecodeError

log = logging.getLogger(__name__)


@dataclass
class _Recorded:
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
        return sorted(k for k, g in self.groups.items() if self.me in g and k in self.states
                      and self.me in self.states[k])


def load_recording(path: str, me: int, key=None) -> _Recorded:
    from onboard.recording import read_recording

    rec = _Recorded(me)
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


class ReplayBus:
    """Serves one vehicle's recorded inputs step by step, in the interface of ``SwarmBus``."""

    link = None

    def __init__(self, rec: _Recorded) -> None:
        self.rec = rec
        self.step = -1
        self.published: list[object] = []
        self.counters: dict[str, int] = {}

    # what the agent reads
    def _heard(self) -> set[int]:
        report = self.rec.groups.get(self.step, {}).get(self.rec.me)
        return set(report.visible) if report else set()

    def alive(self) -> set[int]:
        return set(self.rec.states.get(self.step, {})) | {self.rec.me}

    def latest_world(self):
        if not self.rec.worlds:
            return None
        t = self.rec.states[self.step][self.rec.me].t_s
        best = self.rec.worlds[0]
        for w in self.rec.worlds:
            if w.t_s <= t:
                best = w
        return best

    def _flown_epoch(self) -> int:
        report = self.rec.groups.get(self.step, {}).get(self.rec.me)
        return report.epoch if report else 0

    def latest_assignment(self):
        epoch = self._flown_epoch()
        found = [a for a in self.rec.assignments if a.epoch == epoch]
        return found[-1] if found else None

    def wait_states(self, step, peers, timeout_s):
        have = self.rec.states.get(step, {})
        heard = self._heard()
        got = {j: have[j] for j in peers if j in have and j in heard}
        return got, set(peers) - set(got)

    def wait_admm_x(self, step, iteration, peers, timeout_s):
        have = self.rec.xs.get((step, iteration), {})
        got = {j: have[j] for j in peers if j in have}
        return got, set(peers) - set(got)

    def wait_admm_dual(self, step, iteration, peers, timeout_s):
        have = self.rec.duals_in.get((step, iteration), {})
        got = {j: have[j] for j in peers if j in have}
        return got, set(peers) - set(got)

    def wait_group_reports(self, step, peers, timeout_s):
        have = self.rec.groups.get(step, {})
        got = {j: have[j] for j in peers if j in have}
        return got, set(peers) - set(got)

    def publish(self, msg: object) -> None:
        self.published.append(msg)


@dataclass(frozen=True)
class Difference:
    step: int
    what: str
    detail: str

    def __str__(self) -> str:
        return f"step {self.step}: {self.what}: {self.detail}"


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
    recorder never received (Zenoh may drop a sample under congestion), which cannot be judged."""

    steps: int = 0
    messages: int = 0
    unrecorded: int = 0


def verify(scenario, rec: _Recorded, *, tol: float, max_steps: int | None = None,
           counts: VerifyCounts | None = None) -> tuple[int, Difference | None]:
    """Re-run the vehicle's control updates; return (steps compared, first difference).

    An outbound message absent from the recording is counted in ``counts.unrecorded`` and not
    compared; an input absent from the recording makes the re-run diverge, which is reported."""
    from onboard.agent import OnboardAgent

    bus = ReplayBus(rec)
    agent = OnboardAgent(rec.me, scenario, autopilot=None, bus=bus, lockstep=True)
    # the last update is left out: the end of the run (the recorder stops with the vehicles)
    # may cut the inputs it consumed
    steps = rec.my_steps()[:-1]
    if max_steps is not None:
        steps = steps[:max_steps]
    if not steps:
        return 0, Difference(-1, "recording", f"no control updates of vehicle {rec.me} recorded")
    counts = counts if counts is not None else VerifyCounts()
    compared = 0
    for n_done, k in enumerate(steps):
        bus.step = k
        bus.published.clear()
        st = rec.states[k][rec.me]
        agent.step = k
        agent._control_update(k, st.t_s, np.asarray(st.pos_m), np.asarray(st.vel_mps),
                              first=n_done == 0)
        diff = _compare_step(k, bus.published, rec, tol, counts)
        if diff is not None:
            return compared, diff
        compared += 1
        counts.steps = compared
    if counts.messages == 0:
        return compared, Difference(-1, "recording", "no outbound message could be compared")
    return compared, None


_NOT_COMPARED = object()


def _recorded_twin(msg: object, k: int, rec: _Recorded) -> object:
    """The recorded message that the re-run's ``msg`` of step ``k`` must equal: None if the
    recorder never got it, ``_NOT_COMPARED`` for kinds that are not compared (states)."""
    if isinstance(msg, wire.AdmmX):
        return rec.xs.get((k, msg.iteration), {}).get(rec.me)
    if isinstance(msg, wire.AdmmDual):
        return rec.duals_out.get((k, msg.iteration), {}).get(msg.receiver)
    if isinstance(msg, wire.GroupReport):
        return rec.groups.get(k, {}).get(rec.me)
    if isinstance(msg, wire.Telemetry):
        return rec.telemetry.get(k)
    return _NOT_COMPARED


def _difference(k: int, msg: object, ref: object, tol: float) -> Difference | None:
    if isinstance(msg, wire.AdmmX):
        ok, err = _close(msg.positions_m, ref.positions_m, tol)
        if not ok:
            return Difference(k, f"admm/x iteration {msg.iteration}",
                              f"plan differs by {err:.3g} m (tolerance {tol:g})")
    elif isinstance(msg, wire.AdmmDual):
        for name in ("z_m", "lam"):
            ok, err = _close(getattr(msg, name), getattr(ref, name), tol)
            if not ok:
                return Difference(k, f"admm/dual/{msg.receiver} iteration {msg.iteration}",
                                  f"{name} differs by {err:.3g} (tolerance {tol:g})")
    elif isinstance(msg, wire.GroupReport):
        if tuple(msg.hclass) != tuple(ref.hclass):
            return Difference(k, "group", f"class {msg.hclass} != recorded {ref.hclass}")
        if tuple(msg.members) != tuple(ref.members):
            return Difference(k, "group", f"members {msg.members} != recorded {ref.members}")
    elif isinstance(msg, wire.Telemetry):
        ok, err = _close(msg.plan_m, ref.plan_m, tol)
        if not ok:
            return Difference(k, "telemetry plan", f"differs by {err:.3g} m (tolerance {tol:g})")
        if tuple(msg.neighbours) != tuple(ref.neighbours):
            return Difference(k, "neighbours", f"{msg.neighbours} != recorded {ref.neighbours}")
    return None


def _compare_step(k: int, published: list[object], rec: _Recorded, tol: float,
                  counts: VerifyCounts) -> Difference | None:
    for msg in published:
        ref = _recorded_twin(msg, k, rec)
        if ref is _NOT_COMPARED:
            continue
        if ref is None:
            counts.unrecorded += 1
            continue
        counts.messages += 1
        diff = _difference(k, msg, ref, tol)
        if diff is not None:
            return diff
    return None


def replay_main(args: argparse.Namespace) -> int:
    from onboard.auth import SwarmKey
    from onboard.scenario import load_scenario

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
        return 0
    counts = VerifyCounts()
    compared, diff = verify(scenario, rec, tol=args.tol, counts=counts)
    if diff is None:
        print(f"replay verify: vehicle {args.id}: {compared} control updates match "
              f"({counts.messages} messages compared, {counts.unrecorded} not in the recording; "
              f"tolerance {args.tol:g})")
        return 0
    print(f"replay verify: vehicle {args.id}: MISMATCH after {compared} matching updates: {diff}",
          file=sys.stderr)
    return 1
