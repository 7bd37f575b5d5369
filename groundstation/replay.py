"""Re-running the controller on a recording and comparing its assignments with the recorded ones.

The recorded inputs (states, group reports, telemetry, world, liveliness) are fed in recorded
order through a ``ReplayTransport`` and a ``SwarmBus`` to a :class:`~groundstation.controller.
Controller` deciding inline, whose clock is the recorded time of the sample being delivered.
Its assignments are then compared with the ``gs/assign/*`` samples of the recording: for every
(vehicle, epoch) the first one sent, by epoch, group id, members and destination (within
``tol_m``).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.controller import Controller
from groundstation.report import scenario_from_summary
from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError, DecodeError
from onboard.recording import (
    SOURCE_DATA,
    SOURCE_LIVELINESS,
    RecordedSample,
    ReplayTransport,
    read_recording,
    read_recording_info,
)
from onboard.scenario import Scenario, builtin_scenarios, load_scenario
from onboard.transport.bus import SwarmBus

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VerifyResult:
    ok: bool
    compared: int  # (vehicle, epoch) pairs compared
    recorded: int
    replayed: int
    first_difference: str  # "" when ok


def recorded_assignments(
    samples: Iterable[RecordedSample], key: SwarmKey | None = None
) -> list[wire.Assignment]:
    """The ``gs/assign/*`` messages of a recording, in recorded order (undecodable ones skipped)."""
    out = []
    for s in samples:
        if s.source != SOURCE_DATA or "/gs/assign/" not in s.key:
            continue
        try:
            msg = wire.decode(s.payload, key=key).msg
        except DecodeError as e:
            log.warning("recorded assignment on %s not decodable: %s", s.key, e)
            continue
        if isinstance(msg, wire.Assignment):
            out.append(msg)
    return out


def first_per_epoch(assignments: Iterable[wire.Assignment]) -> dict[tuple[int, int], wire.Assignment]:
    """The first assignment of each (epoch, receiver): re-sends are copies of it."""
    out: dict[tuple[int, int], wire.Assignment] = {}
    for a in assignments:
        out.setdefault((a.epoch, a.receiver), a)
    return out


def compare_assignments(
    recorded: Sequence[wire.Assignment], replayed: Sequence[wire.Assignment], tol_m: float = 1e-6
) -> VerifyResult:
    rec = first_per_epoch(recorded)
    rep = first_per_epoch(replayed)
    for key in sorted(set(rec) | set(rep)):
        epoch, i = key
        a, b = rec.get(key), rep.get(key)
        if a is None:
            return VerifyResult(False, 0, len(rec), len(rep),
                                f"epoch {epoch} vehicle {i}: replay assigns "
                                f"{list(b.members)} -> {np.round(b.destination_m, 6).tolist()}, "
                                "recording has no such assignment")
        if b is None:
            return VerifyResult(False, 0, len(rec), len(rep),
                                f"epoch {epoch} vehicle {i}: recorded {list(a.members)} -> "
                                f"{np.round(a.destination_m, 6).tolist()}, replay made none")
        if tuple(a.members) != tuple(b.members) or a.group_id != b.group_id:
            return VerifyResult(False, 0, len(rec), len(rep),
                                f"epoch {epoch} vehicle {i}: members/group recorded "
                                f"{list(a.members)}/{a.group_id}, replayed {list(b.members)}/{b.group_id}")
        err = float(np.max(np.abs(np.asarray(a.destination_m) - np.asarray(b.destination_m))))
        if not err <= tol_m:
            return VerifyResult(False, 0, len(rec), len(rep),
                                f"epoch {epoch} vehicle {i}: destination recorded "
                                f"{np.asarray(a.destination_m).tolist()}, replayed "
                                f"{np.asarray(b.destination_m).tolist()} (differs by {err:.3g} m)")
    return VerifyResult(True, len(rec), len(rec), len(rep), "")


def replay_controller(
    samples: Sequence[RecordedSample],
    scenario: Scenario,
    *,
    key: SwarmKey | None = None,
    swarm_id: str | None = None,
    tick_s: float = 0.1,
) -> list[wire.Assignment]:
    """Run the controller over the recorded inputs; returns every assignment it published.

    The controller runs while the recorded ground station was alive (its liveliness token
    ``alive/<GROUND_ID>``): a fresh one for every such window, as a restarted ground station
    starts afresh. A recording without the ground station's token is replayed whole.
    """
    sid = swarm_id or scenario.swarm_id
    gs_key = wire.key_alive(sid, wire.GROUND_ID)
    inputs = [s for s in samples if "/gs/assign/" not in s.key]
    windowed = any(s.source == SOURCE_LIVELINESS and s.key == gs_key for s in inputs)
    transport = ReplayTransport(samples=inputs)
    now = [0.0]
    published: list[wire.Assignment] = []
    active: list = []  # [(bus, controller)] while a window is open
    gs_tokens = 0

    def open_window() -> None:
        bus = SwarmBus(transport, sid, wire.GROUND_ID, key=key, subscribe_admm=False)
        ctl = Controller(scenario, bus, clock=lambda: now[0], inline=True)
        ctl.start()
        bus.start()
        active.append((bus, ctl))

    def close_window() -> None:
        bus, ctl = active.pop()
        ctl.tick()
        bus.close()
        published.extend(ctl.published)

    if not windowed:
        open_window()
    next_tick = 0.0
    for s in inputs:
        now[0] = s.t_s
        transport.step()
        if windowed and s.source == SOURCE_LIVELINESS and s.key == gs_key:
            before = gs_tokens
            gs_tokens = max(0, gs_tokens + (1 if s.alive else -1))
            if before == 0 and gs_tokens > 0:
                log.debug("ground station alive at %.3f s: controller starts", s.t_s)
                open_window()
            elif before > 0 and gs_tokens == 0 and active:
                log.debug("ground station gone at %.3f s: controller stops", s.t_s)
                close_window()
            continue
        if active and s.t_s >= next_tick:
            active[0][1].tick()
            next_tick = s.t_s + tick_s
    while active:
        close_window()
    transport.close()
    return published


def infer_scenario(path: str | os.PathLike[str]) -> Scenario:
    """The scenario of a recording: the one it names itself (see
    :func:`onboard.recording.read_recording_info`), else (older recordings) the parameters in a
    ``summary.json`` beside it (a launcher run folder), else the built-in scenario named like
    the swarm id of its keys."""
    p = Path(path)
    info = read_recording_info(p)
    if info is not None and info.scenario is not None:
        return info.scenario
    summary = p.parent / "summary.json"
    if summary.exists():
        try:
            sc = scenario_from_summary(json.loads(summary.read_text(encoding="utf-8")))
        except (OSError, ValueError) as e:
            raise ConfigError(f"{summary}: not readable JSON: {e}") from e
        if sc is not None:
            return sc
    for s in read_recording(p):
        parts = s.key.split("/")
        if len(parts) > 1 and parts[0] == "swarm":
            if parts[1] in builtin_scenarios():
                return load_scenario(parts[1])
            break
    raise ConfigError(f"{p}: cannot tell its scenario (no summary.json beside it and its swarm id "
                      "is not a built-in scenario): pass --scenario")


def verify_recording(
    path: str | os.PathLike[str],
    scenario: Scenario,
    *,
    key: SwarmKey | None = None,
    swarm_id: str | None = None,
    tol_m: float = 1e-6,
) -> VerifyResult:
    samples = list(read_recording(path))
    recorded = recorded_assignments(samples, key)
    replayed = replay_controller(samples, scenario, key=key, swarm_id=swarm_id)
    return compare_assignments(recorded, replayed, tol_m)
