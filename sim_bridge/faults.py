"""``swarm-bench faults``: a campaign of missions under faults, summarised per cell.

    swarm-bench faults [--seeds 3] [--jobs J] [--cells A,B] [--quick] [--list] [--render-only]
                       [--wall-timeout 300] [--out docs] [--runs DIR]

A *cell* is one fault condition (see :func:`cells`, ``--list``): independent radio loss of 0-50 %
and burst loss on ``tower`` and ``paper``; radio latency of 0-200 ms with jitter on ``tower`` in
lockstep and in real time; one and two vehicles SIGKILLed mid-mission; the ground station
killed and restarted; a hostile peer (:mod:`sim_bridge.hostile`) on the mesh of an open and of
an authenticated swarm. Each cell is flown with seeds 0 .. N-1, every run in a light wind
(``sim.disturbance_std_mps2=0.3``) from start positions jittered by up to 0.2 m
(``vehicles.start_jitter_m=0.2``), so that the seeds vary the flight and not only the radio's
draws. Every swarm is authenticated with a key of its own mission (the launcher's default),
except the open swarm of ``tower-hostile-open`` (``--no-auth``) and ``tower-hostile-key``,
whose missions share one key file made for the campaign.

Every mission is a ``swarm-sim launch`` child process with its own MAVLink and Zenoh ports
(taken from a pool, so missions flown at once never share one), the lockstep ones ``--jobs``
at a time, then the real-time ones one at a time (their result depends on the CPU they get),
each capped at ``--wall-timeout`` wall seconds (a mission that hits the cap fails, with that as
its reason). The run folders go to ``--runs`` (default ``OUT/faults-runs/<cell>/seed<k>``), and
the campaign writes ``faults.md``, ``faults.json`` and ``faults.png`` into ``--out``;
``--render-only`` rebuilds those from the run folders. Exit code 0 once the documents are
written (failed missions are results, not errors), 2 for bad arguments, 130 if interrupted
(Ctrl-C or SIGTERM stops the missions in flight, each of which still writes its summary).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import platform
import queue
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from onboard.auth import write_key_file
from onboard.core import RADIO_HOLD_CAUSES
from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from sim_bridge.hostile import ATTACK_CLASSES
from sim_bridge.launcher import (
    GsKillSpec,
    KillSpec,
    LaunchOptions,
    ephemeral_port_range,
    meets_range,
)
from sim_bridge.linkcut import BlackoutSpec
from sim_bridge.tables import default_jobs

log = logging.getLogger(__name__)

COMMON_OVERRIDES = ("sim.disturbance_std_mps2=0.3", "vehicles.start_jitter_m=0.2")
# up to 0.5 the swarm flies its mission; 0.9 is where it stops being safe (contacts, no
# arrival: docs/faults.md), the yardstick for flying on stale knowledge of the neighbours
LOSSES = (0.0, 0.1, 0.3, 0.5, 0.9)
# a radio dead from the start: nothing but the liveliness tokens (Zenoh's own) comes through,
# so a vehicle never hears a state of another; until 2026-12-25 it then expected no one and flew
# its plan blind (paper-deaf: 25 contacts in 3 missions), now it holds (AgentCore._unheard_at_start)
DEAF_LOSS = 0.999
BURST_OVERRIDES = ("radio.burst_loss_probability=0.1", "radio.mean_burst_length=5")
LATENCIES_MS = (0, 50, 100, 200)
JITTER_S = 0.02
TRANSPORT_LOSS = 0.01  # the transport cells' injected loss
TRANSPORT_RESEND_S = 0.5  # and their planner.lockstep_resend_s
QUICK_CELLS = ("tower-loss0", "tower-loss10", "tower-lat50-lockstep", "tower-hostile-key")
PORT_SLOTS = 40  # port plans of missions: MAVLink base + 20 k, Zenoh base + 200 k
GRACE_S = 90.0  # beyond the launcher's own wall cap, before the campaign kills the mission


# ---------------------------------------------------------------- cells


@dataclass(frozen=True)
class Cell:
    """One fault condition, flown once per seed."""

    name: str
    group: str  # "loss" | "burst" | "latency" | "transport" | "kill" | "ground station" | "hostile"
    scenario: str
    what: str  # what is done to the swarm, for the documents
    overrides: tuple[str, ...] = ()  # --set KEY=VALUE on top of COMMON_OVERRIDES
    lockstep: bool = True
    kills: tuple[KillSpec, ...] = ()  # onboard processes SIGKILLed mid-mission
    gs_kill: GsKillSpec | None = None  # the ground station killed (and restarted)
    blackouts: tuple[BlackoutSpec, ...] = ()  # vehicles' links to the router cut for a while
    hostile: bool = False  # a hostile peer on the mesh beside the launch
    keyed: bool = False  # every process uses the campaign's key file (else the run's own key)
    open_swarm: bool = False  # flown with --no-auth: no process has a key
    hostile_classes: tuple[str, ...] = ATTACK_CLASSES  # what the hostile peer sends
    # share of each vehicle's states and ADMM messages its transport loses (fault injection)
    transport_loss: float = 0.0


def cells() -> tuple[Cell, ...]:
    """Every cell of the campaign, in the order of the documents."""
    out: list[Cell] = []
    for sc in ("tower", "paper"):
        out += [Cell(f"{sc}-loss{round(100 * p)}", "loss", sc, f"{100 * p:.0f} % independent loss",
                     (f"radio.loss_probability={p:g}",)) for p in LOSSES]
        out.append(Cell(f"{sc}-deaf", "loss", sc,
                        f"{100 * DEAF_LOSS:.1f} % independent loss from the start (a radio dead "
                        "but for the liveliness tokens)", (f"radio.loss_probability={DEAF_LOSS:g}",)))
        out.append(Cell(f"{sc}-burst", "burst", sc,
                        "burst loss: 10 % of messages in bad periods, 5 messages long on average",
                        BURST_OVERRIDES))
    for ms in LATENCIES_MS:
        for lockstep in (True, False):
            mode = "lockstep" if lockstep else "rt"
            out.append(Cell(
                f"tower-lat{ms}-{mode}", "latency", "tower",
                f"latency {ms} ms + jitter {1e3 * JITTER_S:.0f} ms, "
                + ("lockstep" if lockstep else "real time"),
                (f"radio.latency_s={ms / 1e3:g}", f"radio.jitter_s={JITTER_S:g}"),
                lockstep=lockstep))
    out.append(Cell("paper-lat50-lockstep", "latency", "paper",
                    f"latency 50 ms + jitter {1e3 * JITTER_S:.0f} ms, lockstep",
                    ("radio.latency_s=0.05", f"radio.jitter_s={JITTER_S:g}")))
    # a lockstep transport must lose nothing; one lost message once stalled a mission for the
    # exchange timeout (through a Zenoh router): the vehicles resend (here after 0.5 s)
    for sc in ("tower", "paper"):
        out.append(Cell(
            f"{sc}-transport1", "transport", sc,
            f"{100 * TRANSPORT_LOSS:.0f} % of each vehicle's states and ADMM messages lost on "
            "their way out (for every receiver), lockstep, resent after "
            f"{TRANSPORT_RESEND_S:g} s", (f"planner.lockstep_resend_s={TRANSPORT_RESEND_S:g}",),
            transport_loss=TRANSPORT_LOSS))
    out += [
        Cell("tower-kill1", "kill", "tower", "vehicle 3 SIGKILLed at 10 s",
             kills=(KillSpec(3, 10.0),)),
        Cell("tower-kill2", "kill", "tower", "vehicles 1 and 4 SIGKILLed at 10 s",
             kills=(KillSpec(1, 10.0), KillSpec(4, 10.0))),
        Cell("tower-blackout", "blackout", "tower",
             "vehicle 3's link to the router cut at 10 s for 5 s (liveliness gone both ways)",
             blackouts=(BlackoutSpec(3, 10.0, 5.0),)),
        Cell("paper-blackout", "blackout", "paper",
             "vehicle 5's link to the router cut at 12 s for 5 s (liveliness gone both ways)",
             blackouts=(BlackoutSpec(5, 12.0, 5.0),)),
        Cell("paper-blackout-silent", "blackout", "paper",
             "vehicle 5's link to the router silent at 12 s for 5 s (nothing carried, nothing "
             "closed; in lockstep Zenoh's 20 s lease drops it before a 30 s wait gives up)",
             blackouts=(BlackoutSpec(5, 12.0, 5.0, silent=True),)),
        Cell("tower-blackout-silent-rt", "blackout", "tower",
             "vehicle 3's link to the router silent at 10 s for 5 s (Zenoh's 1 s lease drops "
             "it), real time", blackouts=(BlackoutSpec(3, 10.0, 5.0, silent=True),),
             lockstep=False),
        Cell("tower-gs-restart", "ground station", "tower",
             "ground station SIGKILLed at 8 s, restarted 3 s later",
             gs_kill=GsKillSpec(8.0, restart_after_s=3.0)),
        Cell("tower-hostile-open", "hostile", "tower", "hostile peer on the mesh, no swarm key",
             hostile=True, open_swarm=True),
        Cell("tower-hostile-open-nf", "hostile", "tower",
             "hostile peer on the mesh, no swarm key, corrupted and replayed copies only (no "
             "forgeries)", hostile=True, open_swarm=True,
             hostile_classes=tuple(c for c in ATTACK_CLASSES if c != "forged")),
        Cell("tower-hostile-key", "hostile", "tower", "hostile peer on the mesh, swarm key",
             hostile=True, keyed=True),
    ]
    return tuple(out)


def select_cells(names: Sequence[str] = (), *, quick: bool = False) -> tuple[Cell, ...]:
    """The cells named (in campaign order), the quick subset, or all; ConfigError naming an
    unknown cell."""
    every = cells()
    wanted = set(names) | (set(QUICK_CELLS) if quick else set())
    if not wanted:
        return every
    unknown = sorted(wanted - {c.name for c in every})
    if unknown:
        raise ConfigError(f"unknown cell(s) {', '.join(unknown)}: see swarm-bench faults --list")
    return tuple(c for c in every if c.name in wanted)


# ---------------------------------------------------------------- one mission


@dataclass(frozen=True)
class RunResult:
    """One mission of a cell: how it ended and its summary.json (None if it wrote none)."""

    cell: str
    seed: int
    exit_code: int | None
    wall_s: float
    reason: str | None  # why it failed; None: success
    summary: Mapping | None = field(default=None, repr=False)
    hostile: Mapping | None = None  # the hostile peer's result (HostileResult.to_dict)
    overrides: tuple[str, ...] = ()  # the campaign's own --set overrides it was flown with

    def flown_to_end(self) -> bool:
        """Whether the mission ended by itself (arrived, failed or timed out in simulated
        time) rather than at the campaign's wall-clock cap: only the cap depends on how fast
        the machine is, so only a capped mission is flown again by ``--resume``."""
        if self.summary is None:
            return False
        return not (self.reason or "").startswith(("hit the wall-clock cap", "no result within"))

    def record(self) -> dict:
        """What run.json keeps (the summary has its own file)."""
        d = asdict(self)
        d.pop("summary")
        return d


def failure_reason(summary: Mapping | None, exit_code: int | None, *, wall_timeout_s: float,
                   killed_at_cap: bool = False) -> str | None:
    """Why a mission failed, in words; None if it succeeded."""
    if killed_at_cap:
        return f"no result within the wall-clock cap ({wall_timeout_s:.0f} s + {GRACE_S:.0f} s): killed"
    if summary is None:
        return f"no summary.json (launcher exit code {exit_code})"
    if summary.get("success"):
        return None
    parts = []
    if float(summary.get("wall_s") or 0.0) >= wall_timeout_s:
        parts.append(f"hit the wall-clock cap ({wall_timeout_s:.0f} s)")
    if summary.get("collisions"):
        parts.append(f"{len(summary['collisions'])} collision(s)")
    live = int(summary.get("n_agents", 0)) - len(summary.get("killed") or [])
    arrived = len(summary.get("arrived") or [])
    if summary.get("time_to_destination_s") is None or arrived < live:
        parts.append(f"not arrived ({arrived}/{live} live vehicles "
                     f"at {float(summary.get('sim_s') or 0.0):.0f} s)")
    if summary.get("problems"):
        parts.append(f"{len(summary['problems'])} process(es) exited unexpectedly")
    return "; ".join(parts) or f"failed (launcher exit code {exit_code})"


def mission_options(cell: Cell, seed: int, out: Path, *, mavlink_base: int, zenoh_base: int,
                    wall_timeout_s: float, key_file: Path | None,
                    router: bool = True, extra: Sequence[str] = ()) -> LaunchOptions:
    """The ``swarm-sim launch`` of one mission of ``cell``; ``extra`` are the campaign's own
    ``--set`` overrides, applied after the cell's."""
    if cell.keyed and key_file is None:
        raise ValueError(f"cell {cell.name} needs a key file")
    return LaunchOptions(
        scenario=cell.scenario, overrides=(*COMMON_OVERRIDES, *cell.overrides, *extra),
        lockstep=cell.lockstep, out=out, seed=seed, kills=cell.kills, gs_kill=cell.gs_kill,
        blackouts=cell.blackouts,
        wall_timeout_s=wall_timeout_s, report=False, zenoh_base_port=zenoh_base,
        base_port=mavlink_base, key=str(key_file) if cell.keyed else None,
        no_auth=cell.open_swarm, router=router or bool(cell.blackouts),
        transport_loss=cell.transport_loss,
        log_level="WARNING", quiet=True)


@dataclass(frozen=True)
class HostileSettings:
    rate_hz: float = 150.0
    duration_s: float = 40.0


def hostile_argv(cell: Cell, seed: int, out: Path, *, zenoh_base: int,
                 settings: HostileSettings) -> list[str]:
    """The hostile peer beside a mission (its result goes to ``out/hostile.json``)."""
    sc = load_scenario(cell.scenario)
    return [sys.executable, "-m", "sim_bridge.hostile", "--swarm-id", sc.swarm_id,
            "--zenoh-base-port", str(zenoh_base), "--agents", str(sc.vehicles.count),
            "--rate", f"{settings.rate_hz:g}", "--duration", f"{settings.duration_s:g}",
            "--seed", str(seed), "--role", "extra0", "--json", str(out / "hostile.json"),
            "--classes", ",".join(cell.hostile_classes)]


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "wb") as fh:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def _end(proc: subprocess.Popen, sig: int, wait_s: float) -> None:
    """Signal the process group of a child this campaign started, then reap it."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def fly(cell: Cell, seed: int, out: Path, *, slot: int, opts: FaultsOptions,
        key_file: Path | None, stop: threading.Event | None = None) -> RunResult:
    """Fly one mission of ``cell`` into ``out`` (emptied first) on the ports of ``slot``.
    ``stop`` set: end it early (SIGTERM; the launcher still writes its summary)."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    zenoh_base = opts.zenoh_base + 200 * slot
    mission = mission_options(cell, seed, out, mavlink_base=opts.mavlink_base + 20 * slot,
                              zenoh_base=zenoh_base, wall_timeout_s=opts.wall_timeout_s,
                              key_file=key_file, router=opts.router, extra=opts.overrides)
    t0 = time.monotonic()
    launch = _spawn([sys.executable, "-m", "sim_bridge.cli", "launch", *mission.to_argv()],
                    out / "launch.log")
    peer = None
    if cell.hostile:
        peer = _spawn(hostile_argv(cell, seed, out, zenoh_base=zenoh_base,
                                   settings=opts.hostile), out / "hostile.log")
    killed_at_cap = False
    try:
        while launch.poll() is None:
            if stop is not None and stop.is_set():
                _end(launch, signal.SIGTERM, 30.0)
            elif time.monotonic() - t0 > opts.wall_timeout_s + GRACE_S:
                killed_at_cap = True
                log.error("%s seed %d: no result after %.0f s: stopping it", cell.name, seed,
                          time.monotonic() - t0)
                _end(launch, signal.SIGTERM, 20.0)
            with contextlib.suppress(subprocess.TimeoutExpired):
                launch.wait(timeout=0.5)
    finally:
        if peer is not None:
            _end(peer, signal.SIGTERM, 10.0)
    wall_s = time.monotonic() - t0
    summary = _read_json(out / "summary.json")
    reason = failure_reason(summary, launch.returncode, wall_timeout_s=opts.wall_timeout_s,
                            killed_at_cap=killed_at_cap)
    res = RunResult(cell.name, seed, launch.returncode, wall_s, reason, summary,
                    _read_json(out / "hostile.json") if cell.hostile else None,
                    overrides=tuple(opts.overrides))
    (out / "run.json").write_text(json.dumps(res.record(), indent=2))
    return res


def load_run(cell: Cell, folder: Path, *, wall_timeout_s: float) -> RunResult | None:
    """A mission flown before, from its run folder (run.json and summary.json); None if the
    folder holds neither."""
    rec = _read_json(folder / "run.json")
    summary = _read_json(folder / "summary.json")
    if rec is None and summary is None:
        return None
    if rec is None:
        seed = int(folder.name.removeprefix("seed")) if folder.name[4:].isdigit() else -1
        rec = {"seed": seed, "exit_code": None, "wall_s": float(summary.get("wall_s") or 0.0),
               "reason": failure_reason(summary, None, wall_timeout_s=wall_timeout_s),
               "hostile": _read_json(folder / "hostile.json")}
    return RunResult(cell.name, int(rec["seed"]), rec.get("exit_code"), float(rec["wall_s"]),
                     rec.get("reason"), summary, rec.get("hostile"),
                     overrides=tuple(rec.get("overrides") or ()))


# ---------------------------------------------------------------- a cell's row


def _values(summaries: Sequence[Mapping], key: str) -> list[float]:
    return [float(s[key]) for s in summaries if s.get(key) is not None]


def _median(vals: Sequence[float]) -> float | None:
    return float(statistics.median(vals)) if vals else None


def _mean(vals: Sequence[float]) -> float | None:
    return float(statistics.fmean(vals)) if vals else None


def _worst_update_ms(s: Mapping) -> float | None:
    upd = s.get("control_update_ms") or {}
    v = upd.get("max", upd.get("p95"))
    return None if v is None or not math.isfinite(float(v)) else float(v)


def cell_row(cell: Cell, runs: Sequence[RunResult]) -> dict:
    """The row of one cell over its runs (see the column notes of :func:`render_markdown`)."""
    sums = [r.summary for r in runs if r.summary]
    arrived = [s for s in sums if s.get("time_to_destination_s") is not None]
    waits = [s["wait_timeouts"] for s in sums if s.get("wait_timeouts")]
    updates = sum(int(w["updates"]) for w in waits)
    worst = [w for w in (_worst_update_ms(s) for s in sums) if w is not None]
    hostile: dict[str, int] = dict.fromkeys(ATTACK_CLASSES, 0) if cell.hostile else {}
    for r in runs:
        for k, v in ((r.hostile or {}).get("sent") or {}).items():
            hostile[k] = hostile.get(k, 0) + int(v)
    t_arr = _values(arrived, "time_to_destination_s")
    successes = sum(1 for r in runs if r.reason is None)
    return {
        "cell": cell.name,
        "group": cell.group,
        "scenario": cell.scenario,
        "what": cell.what,
        "lockstep": cell.lockstep,
        "keyed": cell.keyed,
        "open_swarm": cell.open_swarm,
        "seeds": sorted(r.seed for r in runs),
        "runs": len(runs),
        "successes": successes,
        "success_rate": successes / len(runs) if runs else None,
        "collisions": sum(len(s.get("collisions") or []) for s in sums),
        "resent": sum(int((s.get("messages") or {}).get("resent") or 0) for s in sums),
        "runs_with_collisions": sum(1 for s in sums if s.get("collisions")),
        "min_separation_m": min(_values(sums, "min_separation_m"), default=None),
        "min_obstacle_clearance_m": min(_values(sums, "min_obstacle_clearance_m"), default=None),
        "arrived_runs": len(arrived),
        "time_to_destination_s": {"median": _median(t_arr), "max": max(t_arr, default=None)},
        "fitness_deg": _median(_values(sums, "fitness_deg")),
        "fitness_truth_deg": _median(_values(sums, "fitness_truth_deg")),
        "splits": _mean(_values(sums, "splits")),
        "merges": _mean(_values(sums, "merges")),
        "worst_update_ms": max(worst, default=None),
        "timeout_share": sum(int(w["timed_out"]) for w in waits) / updates if updates else None,
        # real time: control steps without an update, over the runs (the vehicles fell behind)
        "steps_skipped": sum(int((s.get("steps_skipped") or {}).get("total", 0)) for s in sums),
        # radio holds started, by cause, over the runs (summaries before the count: none)
        "radio_holds": {c: sum(int((s.get("radio_holds") or {}).get(c, 0)) for s in sums)
                        for c in RADIO_HOLD_CAUSES}
        if any("radio_holds" in s for s in sums) else None,
        "malformed": sum(int((s.get("messages") or {}).get("malformed", 0)) for s in sums),
        "rejected_auth": sum(int((s.get("messages") or {}).get("rejected_auth", 0)) for s in sums),
        # what the launcher kept out of its figures (summaries before the counts: None)
        "telemetry_duplicates": _count_sum(sums, "telemetry_duplicates"),
        "arrival_claims_refuted": _count_sum(sums, "arrival_claims_refuted"),
        "hostile_sent": hostile,
        "wall_s_median": _median([r.wall_s for r in runs]),
        "failures": [{"seed": r.seed, "reason": r.reason} for r in sorted(runs, key=lambda r: r.seed)
                     if r.reason is not None],
    }


def _count_sum(sums: Sequence[Mapping], key: str) -> int | None:
    """The per-vehicle counts of ``key`` summed over the runs; None if no summary has it."""
    if not any(key in s for s in sums):
        return None
    return sum(int(v) for s in sums for v in (s.get(key) or {}).values())


# ---------------------------------------------------------------- documents


def _holds(h: Mapping[str, int] | None) -> str:
    """``3 / 0 / 1``: the radio holds of a cell by cause; ``-`` for rows made before the count."""
    return "-" if not h else " / ".join(str(int(h.get(c, 0))) for c in RADIO_HOLD_CAUSES)


def _f(v: float | None, digits: int = 1, scale: float = 1.0) -> str:
    return "-" if v is None else f"{scale * v:.{digits}f}"


def _base_cell(base: Mapping, name: str) -> str:
    b = base["cells"].get(name)
    return "-" if b is None else f"{b['successes']}/{b['runs']} ({b['collisions']})"


def render_markdown(result: Mapping) -> str:
    """faults.md from the campaign result (what faults.json holds)."""
    rows = result["cells"]
    seeds = result["seeds"]
    base = result.get("baseline")
    head = [
        "# Fault campaign",
        "",
        f"Made by `{result['command']}` on {result['date']} ({result['machine']}): "
        f"{sum(r['runs'] for r in rows)} missions in {len(rows)} cells (lockstep ones "
        f"{result['jobs']} at a time, real-time ones alone), "
        f"{_f(result.get('wall_s'), 0, 1 / 60)} min of wall time.",
        "",
        "Every mission is one `swarm-sim launch` with its own ports; each cell is flown with seeds "
        f"{', '.join(map(str, seeds))}. Every run flies in a light wind "
        f"(`{COMMON_OVERRIDES[0]}`: random accelerations of the vehicles) from start positions "
        f"jittered by up to 0.2 m (`{COMMON_OVERRIDES[1]}`), so that the seeds vary the flight and "
        "not only the radio's random draws. Cells are in lockstep unless they say real time. A "
        f"mission is capped at {result['wall_timeout_s']:.0f} s of wall time; one that hits the "
        "cap fails. A success is what `swarm-sim launch` calls one: every vehicle not killed "
        "arrived in formation, and no collision."
        + ("" if not result.get("overrides") else
           " Every mission of this campaign also flew with "
           + ", ".join(f"`--set {o}`" for o in result["overrides"]) + "."),
        "",
        "![The cells at a glance](faults.png)",
        "",
        "| cell | fault | success | collisions | min. separation [m] | min. clearance [m] | "
        "time to destination [s] | fitness [deg] | true fitness [deg] | splits / merges | "
        "worst update [ms] | waits timed out [%] | radio holds (share / gone / silent) |"
        + (" baseline: success (collisions) |" if base else ""),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if base else ""),
    ]
    for r in rows:
        t = r["time_to_destination_s"]
        arr = "-" if t["median"] is None else (
            f"{t['median']:.1f} (max {t['max']:.1f}"
            + (f", {r['arrived_runs']}/{r['runs']} arrived)" if r["arrived_runs"] < r["runs"] else ")"))
        head.append(
            f"| `{r['cell']}` | {r['what']} | {r['successes']}/{r['runs']} | {r['collisions']} | "
            f"{_f(r['min_separation_m'], 2)} | {_f(r['min_obstacle_clearance_m'], 2)} | {arr} | "
            f"{_f(r['fitness_deg'], 0)} | {_f(r.get('fitness_truth_deg'), 0)} | "
            f"{_f(r['splits'])} / {_f(r['merges'])} | "
            f"{_f(r['worst_update_ms'], 0)} | {_f(r['timeout_share'], 1, 100.0)} | "
            f"{_holds(r.get('radio_holds'))} |"
            + (f" {_base_cell(base, r['cell'])} |" if base else ""))
    notes = [
        "",
        "Columns: *min. separation* is the smallest distance between two vehicle centres over all "
        "runs of the cell (twice the vehicle radius is a contact), *min. clearance* the smallest "
        "distance from a vehicle's disc to an obstacle, both up to the arrival; *time to "
        "destination* the median (and the largest) over the runs that arrived; *fitness* the "
        "paper's as the vehicles report it (the median over runs; it sums over control updates, "
        "so a run that does not arrive collects more), from where each vehicle believes its "
        "neighbours are (a lost state's older stand-in included); *true fitness* the same from "
        "the ground truth's positions at each update; *splits / merges* the mean number per "
        "run; *worst update* the longest wall time of one control update of any vehicle in any run (waits included); "
        "*waits timed out* the share of control updates in which the vehicle waited for other "
        "vehicles' messages as long as one exchange timeout (lockstep: "
        "`planner.lockstep_exchange_timeout_s`; real time: the smaller of "
        "`planner.exchange_timeout_s` and the update's wait budget, "
        "`planner.update_budget_fraction` x `planner.ts_s`), i.e. at least one wait ran out; "
        "*radio holds* the holds the vehicles started over all runs, by cause: too small a share "
        "of the vehicles in reach heard, most vehicles gone at once (the vehicle's own link "
        "taken for dead), or none heard for a few updates (`planner.radio_silence_updates`).",
        "",
    ]
    if base:
        notes += [f"*baseline*: the same cell in `{base['file']}` (`{base['command']}`): "
                  "successes of its runs and their collisions.", ""]
    failures = [f"- `{r['cell']}` seed {f['seed']}: {f['reason']}" for r in rows
                for f in r["failures"]]
    fail = ["## Failed missions", "", *(failures or ["None."]), ""]
    hostile = [r for r in rows if r["group"] == "hostile"]
    host = []
    if hostile:
        host = ["## The hostile peer", "",
                "`swarm-bench hostile` beside the launch (rate "
                f"{result['hostile']['rate_hz']:g}/s for {result['hostile']['duration_s']:g} s "
                "after listening to the traffic; see `sim_bridge/hostile.py`). Messages it sent "
                "per class over the cell's runs, what the vehicles counted as malformed or "
                "refused by authentication (their drop counters at the end of each run, summed), "
                "and what the launcher kept out of the run's figures: telemetry beyond the first "
                "of a vehicle and step, and claims of arrival the ground truth refuted:",
                "",
                "| cell | " + " | ".join(ATTACK_CLASSES)
                + " | malformed | refused (auth) | telemetry duplicates | arrivals refuted |",
                "|---|" + "---|" * (len(ATTACK_CLASSES) + 4)]
        host += [f"| `{r['cell']}` | " + " | ".join(str(r["hostile_sent"].get(c, 0))
                                                      for c in ATTACK_CLASSES)
                 + f" | {r['malformed']} | {r['rejected_auth']} | "
                 + f"{_f(r.get('telemetry_duplicates'), 0)} | "
                 + f"{_f(r.get('arrival_claims_refuted'), 0)} |" for r in hostile]
        host.append("")
    return "\n".join(head + notes + fail + host)


PANELS = (
    ("success rate [%]", lambda r: None if r["success_rate"] is None else 100 * r["success_rate"]),
    ("min. separation [m]", lambda r: r["min_separation_m"]),
    ("min. clearance [m]", lambda r: r["min_obstacle_clearance_m"]),
    ("time to destination [s]", lambda r: r["time_to_destination_s"]["median"]),
    ("worst update [ms]", lambda r: r["worst_update_ms"]),
    ("waits timed out [%]", lambda r: None if r["timeout_share"] is None else 100 * r["timeout_share"]),
)


def render_picture(result: Mapping, path: Path) -> None:
    """faults.png: one small panel per metric, a bar per cell, coloured by the kind of fault."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["cells"]
    groups = list(dict.fromkeys(r["group"] for r in rows))
    colours = {g: plt.get_cmap("tab10")(k % 10) for k, g in enumerate(groups)}
    y = list(range(len(rows)))
    fig, axes = plt.subplots(1, len(PANELS), figsize=(2.6 * len(PANELS) + 1.5,
                                                      0.28 * len(rows) + 1.6), sharey=True)
    for ax, (title, value) in zip(axes, PANELS, strict=True):
        vals = [value(r) for r in rows]
        ax.barh(y, [0.0 if v is None else v for v in vals],
                color=[colours[r["group"]] for r in rows])
        for k, v in enumerate(vals):
            if v is None:
                ax.text(0, k, " -", va="center", fontsize=7)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(axis="x", alpha=0.3)
        if title.startswith("worst update") and any(v for v in vals):
            ax.set_xscale("log")
        elif title.endswith("[%]"):
            ax.set_xlim(0, 100 if title.startswith("success") else max(1.0, *(v or 0 for v in vals)))
    axes[0].set_yticks(y, [r["cell"] for r in rows])
    axes[0].invert_yaxis()
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[g]) for g in groups]
    fig.legend(handles, groups, loc="lower center", ncol=len(groups), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_documents(result: Mapping, out: Path) -> None:
    """faults.json, faults.md and faults.png into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "faults.json").write_text(json.dumps(result, indent=2))
    (out / "faults.md").write_text(render_markdown(result))
    render_picture(result, out / "faults.png")


# ---------------------------------------------------------------- the campaign


@dataclass(frozen=True)
class FaultsOptions:
    out: Path = Path("docs")
    runs: Path | None = None  # default out / "faults-runs"
    seeds: int = 3
    jobs: int = field(default_factory=default_jobs)
    cells: tuple[str, ...] = ()
    quick: bool = False
    render_only: bool = False
    resume: bool = False  # keep the missions already flown to their end in the run folders
    wall_timeout_s: float = 300.0
    mavlink_base: int = 23000
    zenoh_base: int = 24000
    hostile: HostileSettings = field(default_factory=HostileSettings)
    baseline: Path | None = None  # faults.json of an earlier campaign, shown beside this one
    router: bool = True  # every mission through its Zenoh router (False: swarm-sim launch --mesh)
    overrides: tuple[str, ...] = ()  # --set KEY=VALUE for every mission, after the cell's own

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ConfigError(f"--seeds {self.seeds}: expected at least 1")
        if self.jobs < 1:
            raise ConfigError(f"--jobs {self.jobs}: expected at least 1")
        if not self.wall_timeout_s > 0:
            raise ConfigError(f"--wall-timeout {self.wall_timeout_s}: expected > 0 s")
        top = max(last for _, _, last in self.port_ranges())
        if min(self.mavlink_base, self.zenoh_base) < 1024 or top > 65535:
            raise ConfigError(f"--mavlink-base/--zenoh-base {self.mavlink_base}/{self.zenoh_base}: "
                              f"the {self.port_slots} port plans must fit in 1024..65535")

    @property
    def port_slots(self) -> int:
        """Port plans in use: four per job, so that a plan rests for several missions (its
        sockets' TIME_WAIT) before it is flown again."""
        return min(PORT_SLOTS, 4 * self.jobs)

    def port_ranges(self) -> tuple[tuple[str, int, int], ...]:
        """(flag, first, last) of the ports the campaign's missions may listen on."""
        n = self.port_slots
        return (("--mavlink-base", self.mavlink_base, self.mavlink_base + 20 * n - 1),
                ("--zenoh-base", self.zenoh_base, self.zenoh_base + 200 * n - 1))

    def check_ports(self, ephemeral: tuple[int, int] | None) -> None:
        """ConfigError when a port the missions listen on lies in the kernel's ephemeral range
        ``ephemeral`` (any outgoing connection may hold it, and a mission then loses a process
        to 'Address already in use'); None: the range is unknown, nothing is checked."""
        for flag, first, last in self.port_ranges():
            if meets_range(first, last, ephemeral):
                lo, hi = ephemeral
                raise ConfigError(
                    f"{flag} {first}: the campaign's ports {first}..{last} ({self.port_slots} "
                    f"port plans for --jobs {self.jobs}) overlap the kernel's ephemeral range "
                    f"{lo}..{hi} (net.ipv4.ip_local_port_range); expected a base with all of "
                    f"them below {lo}")

    @property
    def run_root(self) -> Path:
        return self.runs if self.runs is not None else self.out / "faults-runs"

    @property
    def seed_list(self) -> tuple[int, ...]:
        return (0,) if self.quick else tuple(range(self.seeds))


def _progress(done: int, total: int, r: RunResult) -> None:
    s = r.summary or {}
    w = s.get("wait_timeouts") or {}
    share = (f"{100 * w['timed_out'] / w['updates']:.1f} %" if w.get("updates") else "-")
    verdict = "ok" if r.reason is None else f"FAILED ({r.reason})"
    log.info("[%d/%d] %s seed %d: %s; arrival %s s, min. separation %s m, waits timed out %s, "
             "%.0f s wall", done, total, r.cell, r.seed, verdict,
             _f(s.get("time_to_destination_s")), _f(s.get("min_separation_m"), 2), share, r.wall_s)


def run_campaign(todo: Sequence[Cell], opts: FaultsOptions) -> dict[str, list[RunResult]]:
    """Fly every (cell, seed) mission, ``opts.jobs`` at a time; results per cell name."""
    opts.check_ports(ephemeral_port_range())
    root = opts.run_root
    root.mkdir(parents=True, exist_ok=True)
    key_file = None
    if any(c.keyed for c in todo):
        key_file = write_key_file(root / "swarm.key")
    for c in todo if opts.overrides else ():  # a bad --set is refused before anything flies
        try:
            load_scenario(c.scenario, overrides=(*COMMON_OVERRIDES, *c.overrides, *opts.overrides))
        except ConfigError as e:
            raise ConfigError(f"--set {' '.join(opts.overrides)} on cell {c.name}: {e}") from e
    missions = [(c, s) for c in todo for s in opts.seed_list]
    results: dict[str, list[RunResult]] = {c.name: [] for c in todo}
    done = 0
    if opts.resume:
        kept = []
        for c, s in missions:
            old = load_run(c, root / c.name / f"seed{s}", wall_timeout_s=opts.wall_timeout_s)
            if (old is not None and old.seed == s and old.flown_to_end()
                    and old.overrides == opts.overrides):
                kept.append((c, s))
                results[c.name].append(old)
        log.info("--resume: %d of %d missions already flown to their end are kept", len(kept),
                 len(missions))
        total = len(missions)
        missions = [m for m in missions if m not in kept]
        done = total - len(missions)
    total = done + len(missions)
    slots: queue.Queue[int] = queue.Queue()
    for k in range(opts.port_slots):
        slots.put(k)

    stop = threading.Event()

    def one(cell: Cell, seed: int) -> RunResult:
        slot = slots.get()  # the least recently used port plan
        try:
            return fly(cell, seed, root / cell.name / f"seed{seed}", slot=slot, opts=opts,
                       key_file=key_file, stop=stop)
        finally:
            slots.put(slot)

    # a real-time mission's result depends on the CPU it gets: those fly one at a time, after
    # the lockstep ones (whose result does not depend on the load)
    lockstep = [(c, s) for c, s in missions if c.lockstep]
    realtime = [(c, s) for c, s in missions if not c.lockstep]
    log.info("%d missions (%d cells x %d seeds): %d in lockstep, %d at a time, then %d in real "
             "time, one at a time; runs in %s", len(missions), len(todo), len(opts.seed_list),
             len(lockstep), opts.jobs, len(realtime), root)
    for batch, jobs in ((lockstep, opts.jobs), (realtime, 1)):
        pool = ThreadPoolExecutor(max_workers=jobs)
        try:
            futures = [pool.submit(one, c, s) for c, s in batch]
            for fut in as_completed(futures):
                r = fut.result()
                results[r.cell].append(r)
                done += 1
                _progress(done, total, r)
        except KeyboardInterrupt:
            log.warning("interrupted: stopping the missions in flight")
            stop.set()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    return results


def load_campaign(todo: Sequence[Cell], opts: FaultsOptions) -> dict[str, list[RunResult]]:
    """The missions already in the run folders of ``todo`` (--render-only)."""
    out: dict[str, list[RunResult]] = {}
    for c in todo:
        folders = sorted((opts.run_root / c.name).glob("seed*"))
        runs = [r for r in (load_run(c, f, wall_timeout_s=opts.wall_timeout_s) for f in folders)
                if r is not None]
        if runs:
            out[c.name] = runs
        else:
            log.warning("%s: no runs in %s", c.name, opts.run_root / c.name)
    if not out:
        raise ConfigError(f"{opts.run_root}: no run folders of the selected cells")
    return out


def campaign_result(todo: Sequence[Cell], results: Mapping[str, Sequence[RunResult]], *,
                    opts: FaultsOptions, command: str, wall_s: float | None) -> dict:
    """What faults.json holds: the campaign's settings and one row per cell flown."""
    return {
        "command": command,
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "jobs": opts.jobs,
        "seeds": sorted({r.seed for runs in results.values() for r in runs}),
        "wall_s": None if wall_s is None else round(wall_s, 1),
        "wall_timeout_s": opts.wall_timeout_s,
        "common_overrides": list(COMMON_OVERRIDES),
        "overrides": list(opts.overrides),
        "hostile": asdict(opts.hostile),
        "cells": [cell_row(c, results[c.name]) for c in todo if c.name in results],
        "baseline": None if opts.baseline is None else baseline_summary(opts.baseline),
    }


def baseline_summary(path: Path) -> dict:
    """Per cell of an earlier campaign's faults.json: successes, runs, collisions."""
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("cells"), list):
        raise ConfigError(f"--baseline {path}: not the faults.json of a campaign")
    return {"file": path.name, "command": data.get("command", ""),
            "cells": {r["cell"]: {k: r[k] for k in ("successes", "runs", "collisions")}
                      for r in data["cells"]}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-bench faults", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs", help="folder for faults.md / .json / .png")
    p.add_argument("--runs", default=None, help="folder of the run folders (default OUT/faults-runs)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell: 0 .. N-1")
    p.add_argument("--jobs", type=int, default=default_jobs(),
                   help="missions flown at once (default: cores // 2, at least 1)")
    p.add_argument("--cells", default="", help="comma-separated cell names (see --list)")
    p.add_argument("--quick", action="store_true",
                   help=f"one seed of {', '.join(QUICK_CELLS)} (with --cells: those too)")
    p.add_argument("--list", action="store_true", help="list the cells and exit")
    p.add_argument("--render-only", action="store_true",
                   help="fly nothing: rebuild the documents from the run folders")
    p.add_argument("--resume", action="store_true",
                   help="keep the missions of the run folders that were flown to their end "
                        "(fly the missing ones and those stopped at the wall-clock cap)")
    p.add_argument("--wall-timeout", type=float, default=300.0, help="wall seconds per mission")
    p.add_argument("--hostile-rate", type=float, default=150.0, help="hostile messages a second")
    p.add_argument("--hostile-duration", type=float, default=40.0, help="hostile seconds of sending")
    p.add_argument("--mavlink-base", type=int, default=23000)
    p.add_argument("--zenoh-base", type=int, default=24000)
    p.add_argument("--baseline", default=None,
                   help="faults.json of an earlier campaign: its successes beside these")
    p.add_argument("--mesh", action="store_true",
                   help="fly every mission as a mesh of peers (swarm-sim launch --mesh), not "
                        "through the run's Zenoh router")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field in every mission, after the cell's own "
                        "(repeatable), e.g. --set planner.burst_receive=false")
    return p


def parse_options(argv: Sequence[str]) -> tuple[FaultsOptions, bool]:
    """(options, list only) from the command line; ConfigError for bad values."""
    a = build_parser().parse_args(list(argv))
    opts = FaultsOptions(
        out=Path(a.out), runs=Path(a.runs) if a.runs else None, seeds=a.seeds, jobs=a.jobs,
        cells=tuple(c.strip() for c in a.cells.split(",") if c.strip()), quick=a.quick,
        render_only=a.render_only, resume=a.resume, wall_timeout_s=a.wall_timeout, mavlink_base=a.mavlink_base,
        zenoh_base=a.zenoh_base, baseline=Path(a.baseline) if a.baseline else None,
        router=not a.mesh, overrides=tuple(a.overrides), hostile=HostileSettings(rate_hz=a.hostile_rate, duration_s=a.hostile_duration))
    return opts, bool(a.list)


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        opts, list_only = parse_options(args)
        todo = select_cells(opts.cells, quick=opts.quick)
        if list_only:
            sys.stdout.write("".join(f"{c.name:22s} {c.what}\n" for c in todo))
            return 0
        t0 = time.monotonic()
        signal.signal(signal.SIGTERM, _interrupt)  # like Ctrl-C: stop the missions in flight
        if opts.render_only:
            results = load_campaign(todo, opts)
            wall_s = (_read_json(opts.run_root / "campaign.json") or {}).get("wall_s")
        else:
            results = run_campaign(todo, opts)
            wall_s = time.monotonic() - t0
            (opts.run_root / "campaign.json").write_text(json.dumps({"wall_s": wall_s}))
        result = campaign_result(todo, results, opts=opts, wall_s=wall_s,
                                 command=" ".join(["swarm-bench faults", *args]))
    except ConfigError as e:
        sys.stderr.write(f"swarm-bench faults: {e}\n")
        return 2
    except KeyboardInterrupt:
        return 130
    write_documents(result, opts.out)
    sys.stdout.write(render_markdown(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
