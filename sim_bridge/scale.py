"""``swarm-bench scale``: the same mission at growing swarm sizes, and what each vehicle costs.

    swarm-bench scale [--counts 6,12,24,48] [--seed 0] [--out docs] [--runs DIR]
                      [--wall-timeout 3600] [--mavlink-base 17000] [--zenoh-base 18000]
                      [--render-only]

The mission is the ``swarm`` family (:func:`swarm_scenario`): a circular formation whose
radius grows with N (slots about ``SLOT_SPACING_M`` apart on the circle) flies through a wide
corridor (two walls leaving the formation 1.5 m on either side) and past two radio-blocking
towers, to a destination as far beyond. Each size's scenario is written as a TOML file beside its
run (``RUNS/n<N>/swarm-<N>.toml``) and flown by ``swarm-sim launch --lockstep`` in a child
process, one size at a time (on 2 cores one mission already uses both); a log line every
``PROGRESS_S`` wall seconds gives the mission's simulated time and arrivals.

Per size the result has: success, collisions, minimal separation, time to destination, the
real-time factor and the cores a real-time run needs (CPU of every process / simulated time),
and per vehicle and control update: the onboard process's CPU time during the flight (from
/proc, the clock's start to the process's end, so start-up and arming are left out), the
planner's compute (the update without its waits), their ratio, the messages and payload bytes
received and sent, and the peak resident memory of an onboard process. Written to
``OUT/scale.md``, ``OUT/scale.json`` and ``OUT/scale.png``.

The library: :func:`swarm_scenario` (the family), :func:`size_row` (one run's numbers, pure),
:func:`render_markdown`, :func:`run_scale`; :func:`main` parses the command line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from onboard.errors import ConfigError
from onboard.scenario import load_scenario, scenario_from_toml
from sim_bridge.launcher import LaunchOptions

log = logging.getLogger(__name__)

DEFAULT_COUNTS = (6, 12, 24, 48)
SLOT_SPACING_M = 1.5  # neighbouring slots on the formation circle at least this far apart
MIN_RADIUS_M = 3.0
PROGRESS_S = 30.0
PLANNER_STEPS = 25  # control updates of the in-process planner measurement
GRACE_S = 60.0  # beyond the launcher's wall timeout before the child is stopped


def formation_radius_m(n: int) -> float:
    """The formation radius of the ``swarm`` scenario with ``n`` vehicles [m]."""
    return max(MIN_RADIUS_M, n * SLOT_SPACING_M / (2.0 * math.pi))


def swarm_scenario(n: int, *, seed: int = 0) -> str:
    """The ``swarm`` scenario with ``n`` vehicles as TOML text (see the module docstring)."""
    if not (isinstance(n, int) and n >= 2):
        raise ConfigError(f"swarm scenario: n = {n!r}: expected an integer >= 2")
    r = round(formation_radius_m(n), 2)
    half_gap = r + 1.5
    world_half = r + 8.0
    wall_len = world_half - half_gap
    wall_x = r + 3.5
    tower_x = r + 9.0
    goal_x = 2.0 * r + 14.0

    def f(x: float) -> str:
        return f"{x:.2f}"

    return f"""# swarm-bench scale: the swarm family at n = {n} (sim_bridge/scale.py writes it)
name = "swarm"
description = "{n} vehicles through a wide corridor and past two radio towers"
swarm_id = "swarm"

[world]
bottom_left = [{f(-(r + 5.0))}, {f(-world_half)}]
top_right = [{f(goal_x + r + 5.0)}, {f(world_half)}]

[[obstacles]]
name = "wall_south"
center = [{f(wall_x)}, {f(-(half_gap + wall_len / 2))}]
size = [3.0, {f(wall_len)}]

[[obstacles]]
name = "wall_north"
center = [{f(wall_x)}, {f(half_gap + wall_len / 2)}]
size = [3.0, {f(wall_len)}]

[[obstacles]]
name = "tower_south"
center = [{f(tower_x)}, {f(-r / 2)}]
size = [2.0, 2.0]
blocks_radio = true

[[obstacles]]
name = "tower_north"
center = [{f(tower_x)}, {f(r / 2)}]
size = [2.0, 2.0]
blocks_radio = true

[vehicles]
count = {n}
radius_m = 0.3
max_speed_mps = 2.0
max_accel_mps2 = 2.0
formation = {{ center = [0.0, 0.0], radius_m = {f(r)} }}

[goal]
center = [{f(goal_x)}, 0.0]

[radio]
range_m = 20.0

[planner]
ts_s = 0.2
horizon = 20
admm_iterations = 2

[sim]
seed = {seed}
"""


def write_swarm_scenario(n: int, path: Path, *, seed: int = 0) -> Path:
    """Write the ``swarm`` scenario of ``n`` vehicles to ``path`` (checked by loading it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(swarm_scenario(n, seed=seed), encoding="utf-8")
    load_scenario(str(path))  # a ConfigError here is a bug of the family
    return path


# ---------------------------------------------------------------- one size's numbers


def _median(vals: Sequence[float | None]) -> float | None:
    v = [float(x) for x in vals if x is not None]
    return statistics.median(v) if v else None


def size_row(n: int, summary: Mapping, *, wall_s: float,
             planner_cpu_ms: float | None = None) -> dict:
    """The numbers of one size from its launcher ``summary`` and the planner's in-process CPU
    per update (pure)."""
    cpu = summary.get("cpu_s", {})
    per_agent = summary.get("per_agent", {})
    updates = [int(a.get("control_updates_total", a.get("control_updates", 0)))
               for _, a in sorted(per_agent.items(), key=lambda kv: int(kv[0]))]
    flight = cpu.get("onboard_flight_per_process") or []
    cpu_per_update = [c / u * 1e3 for c, u in zip(flight, updates, strict=False)
                      if c is not None and u > 0]
    compute_ms = (summary.get("control_compute_ms") or {}).get("median")
    cpu_ms = _median(cpu_per_update)
    total_updates = sum(updates)
    counters = (summary.get("messages") or {}).get("by_counter", {})

    def per_update(key: str) -> float | None:
        return counters.get(key, 0) / total_updates if total_updates else None

    rss = [m for m in cpu.get("onboard_rss_peak_mb") or [] if m]
    # the run's Zenoh router forwards what the vehicles publish (in a mesh of peers each vehicle
    # sent on a link per peer itself): its CPU, shared out per vehicle and update
    router_s = cpu.get("router")
    router_ms = (router_s / total_updates * 1e3) if router_s is not None and total_updates else None
    return {
        "n": n,
        "success": bool(summary.get("success")),
        "arrived": len(summary.get("arrived", [])),
        "collisions": len(summary.get("collisions", [])),
        "min_separation_m": summary.get("min_separation_m"),
        "min_obstacle_clearance_m": summary.get("min_obstacle_clearance_m"),
        "time_to_destination_s": summary.get("time_to_destination_s"),
        "splits": summary.get("splits"),
        "merges": summary.get("merges"),
        "realtime_factor": summary.get("realtime_factor"),
        "cores_for_realtime": cpu.get("cores_for_realtime"),
        "sim_s": summary.get("sim_s"),
        "wall_s": wall_s,
        "control_updates": total_updates,
        "cpu_ms_per_update": cpu_ms,
        "compute_ms_per_update": compute_ms,
        "planner_cpu_ms_per_update": planner_cpu_ms,
        "cpu_over_planner_cpu": (cpu_ms / planner_cpu_ms) if cpu_ms and planner_cpu_ms else None,
        "router_cpu_ms_per_update": router_ms,
        "received_per_update": per_update("received"),
        "sent_per_update": per_update("sent"),
        "received_bytes_per_update": per_update("received_bytes"),
        "sent_bytes_per_update": per_update("sent_bytes"),
        "rss_mb_median": _median(rss),
        "rss_mb_max": max(rss) if rss else None,
        "late_ticks": sum(summary.get("late_ticks") or []),
        "processes_exited": len(summary.get("problems") or []),  # unexpectedly (see its logs)
        "vehicles_flying": sum(1 for c in flight if c),  # used CPU after the clock started
        # the control thread's CPU by part, median over vehicles (onboard/cpu.py)
        "cpu_by_part_ms": cpu_parts(summary.get("cpu_by_part") or {}),
    }


# the parts of onboard/cpu.py's report, grouped for the table: (title, parts)
CPU_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("planner: prediction (QP)", ("core.predict",)),
    ("planner: the other phases (states, coordination, duals, class key, telemetry)",
     ("core.begin_update", "core.states_arrived", "core.x_arrived", "core.duals_arrived",
      "core.classify", "core.finish")),
    ("publishing (encode, sign, Zenoh put)", ("publish",)),
    ("waiting for messages (the wait's own CPU)", ("wait.states", "wait.x", "wait.duals")),
    ("MAVLink: positions in, setpoints out", ("mavlink.position", "mavlink.setpoint")),
    ("the rest of the control thread", ("update", "control_thread_other")),
    ("receiving: the bus's dispatch (decode, authentication, link filter, storage, wake-up)",
     ("receive.dispatch",)),
    ("receiving: Zenoh and zenoh-python (the rest of the other threads)", ("other_threads",)),
)


def cpu_parts(by_part: Mapping) -> dict[str, float] | None:
    """The grouped parts of a summary's ``cpu_by_part`` [ms per vehicle and update], and the
    process's total (``process``); None without reports (pure)."""
    med = by_part.get("median_ms_per_update") or {}
    if not by_part.get("vehicles") or not med:
        return None
    out = {title: round(sum(float(med.get(k) or 0.0) for k in parts), 4)
           for title, parts in CPU_GROUPS}
    out["process"] = float(med.get("process") or 0.0)
    return out


def planner_cpu_ms(scenario_path: Path, steps: int = PLANNER_STEPS,
                   overrides: Sequence[str] = ()) -> float:
    """The planner's own CPU per vehicle and control update [ms]: the mission's vehicles flown
    in this process by :class:`~onboard.planner.harness.Harness` (the same AgentCore as an
    onboard process, without transport, MAVLink or other processes) for ``steps`` updates;
    process CPU time, so robust to other load on the machine."""
    from onboard.planner.harness import Harness

    sc = load_scenario(str(scenario_path), overrides=overrides)
    h = Harness(sc)
    t0 = time.process_time()
    res = h.run(steps, stop_on_arrival=False)
    return (time.process_time() - t0) * 1e3 / max(1, res.steps * sc.vehicles.count)


# ---------------------------------------------------------------- documents


def _f(v: object, digits: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{float(v):.{digits}f}" if digits else f"{round(float(v)):d}"
    return str(v)


ROWS: tuple[tuple[str, str, int], ...] = (
    ("success", "success", 0),
    ("arrived", "vehicles arrived", 0),
    ("collisions", "collisions", 0),
    ("min_separation_m", "min separation [m]", 2),
    ("time_to_destination_s", "time to destination [s]", 1),
    ("realtime_factor", "real-time factor (lockstep, under load)", 2),
    ("cores_for_realtime", "cores for real time", 1),
    ("cpu_ms_per_update", "onboard CPU per vehicle and update [ms]", 1),
    ("planner_cpu_ms_per_update", "planner CPU per vehicle and update, in process [ms]", 1),
    ("cpu_over_planner_cpu", "onboard CPU / planner CPU", 2),
    ("router_cpu_ms_per_update", "the run's Zenoh router, CPU per vehicle and update [ms]", 2),
    ("compute_ms_per_update", "update minus waits, wall clock (median, under load) [ms]", 1),
    ("received_per_update", "messages received per vehicle and update", 0),
    ("sent_per_update", "messages sent per vehicle and update", 1),
    ("received_bytes_per_update", "bytes received per vehicle and update", 0),
    ("sent_bytes_per_update", "bytes sent per vehicle and update", 0),
    ("rss_mb_median", "resident memory per onboard process (median peak) [MB]", 0),
    ("late_ticks", "late lockstep ticks", 0),
    ("processes_exited", "processes that exited unexpectedly", 0),
    ("vehicles_flying", "onboard processes that flew (CPU after the clock started)", 0),
    ("wall_s", "wall time of the mission [s]", 0),
)


def render_markdown(result: Mapping) -> str:
    sizes = result["sizes"]
    head = "| | " + " | ".join(f"N = {r['n']}" for r in sizes) + " |"
    lines = [
        "# Scale: the `swarm` mission at growing sizes",
        "",
        f"Written by `{result['command']}` on {result['date']} ({result['machine']}); "
        "every size a lockstep mission of the `swarm` family (sim_bridge/scale.py: formation "
        f"radius growing with N, slots {SLOT_SPACING_M} m apart, a wide corridor and two "
        f"radio-blocking towers), seed {result['seed']}, one mission at a time."
        + ("" if not result.get("overrides") else
           " Every size flew with " + ", ".join(f"`--set {o}`" for o in result["overrides"])
           + " (the planner in process too)."),
        "",
        "The machine is shared with other work while these run: the real-time factors and "
        "cores are measured under that load; the CPU-time figures (user + system time of each "
        "onboard process from /proc, during the flight) and their ratio to the planner's "
        "compute are robust to it.",
        "",
        head,
        "|---|" + "---|" * len(sizes),
    ]
    for key, title, digits in ROWS:
        lines.append(f"| {title} | " + " | ".join(_f(r.get(key), digits) for r in sizes) + " |")
    with_parts = [r for r in sizes if r.get("cpu_by_part_ms")]
    if with_parts:
        lines += ["", "Where one vehicle's CPU goes, per control update [ms] (each part the "
                  "median over the vehicles, from the thread CPU clocks each onboard process "
                  "reads around the parts of its control loop, onboard/cpu.py; the parts' "
                  "medians need not add up to the process's):", "",
                  "| | " + " | ".join(f"N = {r['n']}" for r in with_parts) + " |",
                  "|---|" + "---|" * len(with_parts)]
        for title, _ in CPU_GROUPS:
            lines.append(f"| {title} | " + " | ".join(
                _f(r["cpu_by_part_ms"].get(title), 2) for r in with_parts) + " |")
        lines.append("| the whole process | " + " | ".join(
            _f(r["cpu_by_part_ms"].get("process"), 2) for r in with_parts) + " |")
    flat = result.get("cpu_growth")
    if flat:
        lines += ["", f"CPU per vehicle and update at N = {flat['n']} is {flat['ratio']:.2f}x "
                  f"the figure at N = {flat['ref_n']}."]
        if flat.get("per_prediction") is not None:
            lines[-1] += (f" In units of each flight's own prediction CPU (nearly the same work "
                          f"at every size, so a gauge of the machine's speed during that "
                          f"flight): {flat['per_prediction']:.2f}x.")
    missing = result.get("missing") or []
    if missing:
        lines += ["", "Not flown (no result): " + ", ".join(f"N = {n}" for n in missing) + "."]
    for note in result.get("notes") or []:
        lines += ["", note]
    lines += ["", "![scale](scale.png)", ""]
    return "\n".join(lines)


def render_picture(result: Mapping, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["sizes"]
    ns = [r["n"] for r in rows]
    panels = (
        ("CPU per vehicle and update [ms]",
         (("onboard process CPU", "cpu_ms_per_update"),
          ("planner CPU in process", "planner_cpu_ms_per_update"))),
        ("messages per vehicle and update",
         (("received", "received_per_update"), ("sent", "sent_per_update"))),
        ("resident memory per process [MB]", (("median peak", "rss_mb_median"),)),
        ("real time (under load)",
         (("real-time factor", "realtime_factor"), ("cores for real time", "cores_for_realtime"))),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.4))
    for ax, (title, series) in zip(axes, panels, strict=True):
        for label, key in series:
            ys = [r.get(key) for r in rows]
            ax.plot([n for n, y in zip(ns, ys, strict=True) if y is not None],
                    [y for y in ys if y is not None], marker="o", label=label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("vehicles N", fontsize=8)
        ax.set_xticks(ns)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_documents(result: Mapping, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "scale.json").write_text(json.dumps(result, indent=2), encoding="utf-8")
    (out / "scale.md").write_text(render_markdown(result), encoding="utf-8")
    render_picture(result, out / "scale.png")


# ---------------------------------------------------------------- the campaign


@dataclass(frozen=True)
class ScaleOptions:
    counts: tuple[int, ...] = DEFAULT_COUNTS
    seed: int = 0
    out: Path = Path("docs")
    runs: Path | None = None  # default OUT/scale-runs
    wall_timeout_s: float = 3600.0
    mavlink_base: int = 17000
    zenoh_base: int = 18000
    render_only: bool = False
    router: bool = True  # each run through its Zenoh router (False: swarm-sim launch --mesh)
    notes: tuple[str, ...] = ()  # written under the table (what the numbers do not say)
    overrides: tuple[str, ...] = ()  # --set KEY=VALUE for every size's mission and planner

    def __post_init__(self) -> None:
        if not self.counts or not all(isinstance(n, int) and 2 <= n <= 99 for n in self.counts):
            raise ConfigError(f"--counts {self.counts!r}: expected vehicle counts in [2, 99]")
        if not (math.isfinite(self.wall_timeout_s) and self.wall_timeout_s > 0):
            raise ConfigError(f"--wall-timeout {self.wall_timeout_s!r}: expected seconds > 0")
        for name, port in (("--mavlink-base", self.mavlink_base), ("--zenoh-base", self.zenoh_base)):
            if not 1024 <= port <= 65000 - 200:
                raise ConfigError(f"{name} {port!r}: expected a port in [1024, 64800]")

    @property
    def run_root(self) -> Path:
        return self.runs if self.runs is not None else self.out / "scale-runs"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _last_progress(log_path: Path) -> str:
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for line in reversed(lines):
        if " t=" in line and "arrived" in line:
            return line.split("launcher: ", 1)[-1].strip()
    return ""


def size_launch(toml: Path, out: Path, opts: ScaleOptions) -> LaunchOptions:
    """The ``swarm-sim launch`` of one size: its scenario file, lockstep, the options' ports,
    router and ``--set`` overrides."""
    return LaunchOptions(scenario=str(toml), lockstep=True, out=out, seed=opts.seed,
                         wall_timeout_s=opts.wall_timeout_s, report=False,
                         zenoh_base_port=opts.zenoh_base, base_port=opts.mavlink_base,
                         log_level="INFO", router=opts.router, overrides=opts.overrides)


def fly_size(n: int, opts: ScaleOptions) -> tuple[dict | None, float]:
    """Fly the ``swarm`` mission of ``n`` vehicles into RUNS/n<N>; (summary or None, wall s)."""
    out = opts.run_root / f"n{n}"
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "ground_truth.csv"):
        (out / stale).unlink(missing_ok=True)
    toml = write_swarm_scenario(n, out / f"swarm-{n}.toml", seed=opts.seed)
    launch = size_launch(toml, out, opts)
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", *launch.to_argv()]
    t0 = time.monotonic()
    with open(out / "launch.log", "wb") as fh:
        proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    # the launcher's progress lines (INFO) are read back from its log
    next_line = t0 + PROGRESS_S
    try:
        while proc.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=1.0)
            now = time.monotonic()
            if now >= next_line:
                next_line = now + PROGRESS_S
                log.info("N = %d: %.0f s wall  %s", n, now - t0, _last_progress(out / "launch.log"))
            if now - t0 > opts.wall_timeout_s + GRACE_S:
                log.error("N = %d: no result after %.0f s: stopping it", n, now - t0)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=60.0)
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=60.0)
        raise
    wall_s = time.monotonic() - t0
    (out / "wall_s.txt").write_text(f"{wall_s:.1f}\n")
    return _read_json(out / "summary.json"), wall_s


Flown = tuple  # (summary or None, wall seconds, planner CPU ms per update or None)


def scale_result(opts: ScaleOptions, flown: Mapping[int, Flown], *, command: str) -> dict:
    sizes = [size_row(n, s, wall_s=w, planner_cpu_ms=pc)
             for n, (s, w, pc) in sorted(flown.items()) if s is not None]
    result: dict = {
        "command": command,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "seed": opts.seed,
        "counts": list(opts.counts),
        "sizes": sizes,
        "missing": [n for n in opts.counts if flown.get(n, (None, 0.0, None))[0] is None],
        "notes": list(opts.notes),
        "overrides": list(opts.overrides),
    }
    ref = next((r for r in sizes if r["n"] == 12), sizes[0] if sizes else None)
    top = sizes[-1] if sizes else None
    if (ref and top and ref is not top and ref["success"] and top["success"]
            and ref["cpu_ms_per_update"] and top["cpu_ms_per_update"]):
        result["cpu_growth"] = {"n": top["n"], "ref_n": ref["n"],
                                "ratio": top["cpu_ms_per_update"] / ref["cpu_ms_per_update"]}
        per = per_prediction_growth(ref, top)
        if per is not None:
            result["cpu_growth"]["per_prediction"] = per
    return result


PREDICTION_PART = CPU_GROUPS[0][0]


def per_prediction_growth(ref: Mapping, top: Mapping) -> float | None:
    """``top``'s process CPU over its own in-flight prediction CPU, against the same for
    ``ref`` (size rows with ``cpu_by_part_ms``); None without both. The prediction is nearly
    the same work at every size, so the ratio gauges each flight against the machine's speed
    during that flight, which on a shared machine drifts within one campaign (pure)."""
    parts = [r.get("cpu_by_part_ms") or {} for r in (ref, top)]
    vals = [(p.get("process"), p.get(PREDICTION_PART)) for p in parts]
    if not all(proc and pred for proc, pred in vals):
        return None
    (ref_proc, ref_pred), (top_proc, top_pred) = vals
    return (top_proc / top_pred) / (ref_proc / ref_pred)


def _read_float(path: Path) -> float | None:
    try:
        return float(path.read_text())
    except (OSError, ValueError):
        return None


def run_scale(opts: ScaleOptions, *, command: str = "swarm-bench scale") -> dict:
    flown: dict[int, Flown] = {}
    if opts.overrides and not opts.render_only:  # refused before anything flies
        text = swarm_scenario(opts.counts[0], seed=opts.seed)
        scenario_from_toml(text, source=f"swarm scenario of {opts.counts[0]}",
                           overrides=opts.overrides)
    t0 = time.monotonic()
    for k, n in enumerate(opts.counts):
        folder = opts.run_root / f"n{n}"
        if opts.render_only:
            summary = _read_json(folder / "summary.json")
            wall = _read_float(folder / "wall_s.txt")
            flown[n] = (summary, wall if wall is not None else float((summary or {}).get("wall_s")
                                                                       or 0.0),
                        _read_float(folder / "planner_cpu_ms.txt"))
            continue
        log.info("N = %d (%d/%d): flying the swarm mission", n, k + 1, len(opts.counts))
        summary, wall_s = fly_size(n, opts)
        if summary is None:
            flown[n] = (None, wall_s, None)
            log.error("N = %d: no summary.json (see %s)", n, folder / "launch.log")
            continue
        log.info("N = %d: the planner's own CPU, %d updates in process", n, PLANNER_STEPS)
        planner_ms = planner_cpu_ms(folder / f"swarm-{n}.toml", overrides=opts.overrides)
        (folder / "planner_cpu_ms.txt").write_text(f"{planner_ms:.3f}\n")
        flown[n] = (summary, wall_s, planner_ms)
        row = size_row(n, summary, wall_s=wall_s, planner_cpu_ms=planner_ms)
        log.info("N = %d done in %.0f s (total %.0f s): success %s, collisions %d, rtf %.2f, "
                 "CPU %.1f ms / update (%.2fx the planner's %.1f ms), %.0f msgs in / update",
                 n, wall_s, time.monotonic() - t0, row["success"], row["collisions"],
                 row["realtime_factor"] or 0.0, row["cpu_ms_per_update"] or 0.0,
                 row["cpu_over_planner_cpu"] or 0.0, planner_ms,
                 row["received_per_update"] or 0.0)
    result = scale_result(opts, flown, command=command)
    write_documents(result, opts.out)
    log.info("wrote %s, %s and %s", opts.out / "scale.md", opts.out / "scale.json",
             opts.out / "scale.png")
    return result


def _counts(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as e:
        raise ConfigError(f"--counts {text!r}: expected numbers like 6,12,24,48") from e


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-bench scale",
                                description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--counts", default=",".join(map(str, DEFAULT_COUNTS)))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs", help="where scale.md/json/png go")
    p.add_argument("--runs", default=None, help="run folders (default OUT/scale-runs)")
    p.add_argument("--wall-timeout", type=float, default=3600.0,
                   help="wall seconds cap of one mission")
    p.add_argument("--mavlink-base", type=int, default=17000)
    p.add_argument("--zenoh-base", type=int, default=18000)
    p.add_argument("--mesh", action="store_true",
                   help="fly each size as a mesh of peers (swarm-sim launch --mesh), not through "
                        "the run's Zenoh router")
    p.add_argument("--render-only", action="store_true",
                   help="rebuild the documents from the run folders")
    p.add_argument("--note", action="append", default=[],
                   help="a paragraph written under the table (repeatable)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field for every size (repeatable), e.g. "
                        "--set planner.burst_receive=false")
    p.add_argument("--write-scenario", type=int, default=None, metavar="N",
                   help="print the swarm scenario of N vehicles (TOML) and exit")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        if args.write_scenario is not None:
            sys.stdout.write(swarm_scenario(args.write_scenario, seed=args.seed))
            return 0
        opts = ScaleOptions(counts=_counts(args.counts), seed=args.seed, out=Path(args.out),
                            runs=Path(args.runs) if args.runs else None,
                            wall_timeout_s=args.wall_timeout, mavlink_base=args.mavlink_base,
                            zenoh_base=args.zenoh_base, render_only=args.render_only,
                            router=not args.mesh, notes=tuple(args.note),
                            overrides=tuple(args.overrides))
        words = list(argv if argv is not None else sys.argv[1:])
        shown = [w for k, w in enumerate(words)  # the notes are printed on their own
                 if w != "--note" and not (k > 0 and words[k - 1] == "--note")]
        result = run_scale(opts, command=" ".join(["swarm-bench scale", *shown]))
    except ConfigError as e:
        sys.stderr.write(f"swarm-bench scale: {e}\n")
        return 2
    return 0 if result["sizes"] and all(r["success"] for r in result["sizes"]) else 1
