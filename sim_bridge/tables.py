"""``swarm-bench tables``: the paper's Tables I and II on a scenario (default ``paper``).

    swarm-bench tables [--seeds 3] [--wind 0.3] [--start-jitter 0.2] [--jobs 1]
                       [--cells m1,rho1] [--only iterations|rho] [--render-only]
                       [--out docs] [--runs DIR]

Table I: fitness and time per control update for m in {1, 2, 3, 5, 7, 10} ADMM iterations per
control update, and for m = 1 without warm start. Table II: fitness, time to destination and
control effort for rho in {0.4, 0.6, 0.8, 1, 1.5, 2}. A *cell* (``m1`` .. ``m10``, ``m1-cold``,
``rho0.4`` .. ``rho2``; ``--cells`` picks some) is flown with seeds 0 .. N-1 (``--seeds``, the
launch's ``--seed K``), every run in a light wind (``sim.disturbance_std_mps2``, ``--wind``,
default 0.3 m/s^2) from start positions jittered by up to ``--start-jitter`` metres
(``vehicles.start_jitter_m``, default 0.2): both are drawn from the seed, and without them a
lossless lockstep mission flies the same whatever its seed. ``--seeds 1 --wind 0
--start-jitter 0`` gives the single-run tables of before.

Every mission is a lockstep ``swarm-sim launch`` child process with its own MAVLink and Zenoh
ports (a pool of port plans, so missions flown at once never share one), ``--jobs`` of them at
a time (default 1: on 2 cores one ``paper`` mission already uses both); a log line per finished
mission gives its wall time and an estimate of the time left. The runs go to
``RUNS/<cell>/seed<k>/`` (RUNS default ``OUT/paper-runs``). Per cell the tables give the mean
over its runs and the range (smallest to largest) of fitness, time to destination, control
effort, time per control update and compute per update, and the successes as k/N; they are
written to ``paper-tables.md``, and ``paper-tables.json`` keeps every run's numbers too.
``--render-only`` rebuilds both from a runs folder: of this layout, or of the older one with one
run a cell (``RUNS/<cell>/summary.json``).

The library takes typed options (:class:`TablesOptions`, :func:`run_tables`); :func:`main`
parses the command line into them. The aggregation (:func:`spread`, :func:`cell_row`) and the
rendering (:func:`render_markdown`) are pure.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import queue
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from sim_bridge.launcher import LaunchOptions

log = logging.getLogger(__name__)

ITERATIONS = (1, 2, 3, 5, 7, 10)
RHOS = (0.4, 0.6, 0.8, 1.0, 1.5, 2.0)
PLANS_PER_JOB = 2  # port plans per mission flown at once: a plan rests while another flies
FLIGHT_RECORD = "flight.json"  # in the runs folder: how the missions were flown
# (key in a run's numbers, row of the tables, decimals), in the order of the rows
METRICS: tuple[tuple[str, str, int], ...] = (
    ("fitness_deg", "overall fitness [deg]", 0),
    ("time_to_destination_s", "time to destination [s]", 1),
    ("control_effort", "control effort [m^2/s^3]", 1),
    ("update_ms", "time per control update [ms]", 1),
    ("compute_ms", "of which computing [ms]", 1),
)


def default_jobs() -> int:
    """Half the cores, at least 1 (each mission is N+3 processes)."""
    return max(1, (os.cpu_count() or 2) // 2)


@dataclass(frozen=True)
class Case:
    """One cell of the tables: the planner settings its missions fly with."""

    table: str  # "iterations" | "rho"
    label: str
    overrides: tuple[str, ...]
    m: int | None = None
    warm_start: bool = True
    rho: float | None = None


def cases(iterations: Sequence[int] = ITERATIONS, rhos: Sequence[float] = RHOS) -> list[Case]:
    out = [Case("iterations", f"m{m}", (f"planner.admm_iterations={m}",), m=m) for m in iterations]
    out.append(Case("iterations", "m1-cold", ("planner.admm_iterations=1",
                                              "planner.warm_start=false"), m=1, warm_start=False))
    out += [Case("rho", f"rho{r:g}", (f"planner.rho={r}",), rho=r) for r in rhos]
    return out


def select_cases(only: str | None = None, names: Sequence[str] = ()) -> list[Case]:
    """The cells of table ``only`` (None: both) that ``names`` lists (empty: all), in the order
    of the tables; ConfigError naming an unknown cell."""
    every = cases()
    unknown = [n for n in names if n not in {c.label for c in every}]
    if unknown:
        raise ConfigError(f"tables option cells: unknown cell(s) {', '.join(unknown)}; "
                          f"the cells are {', '.join(c.label for c in every)}")
    return [c for c in every
            if (only is None or c.table == only) and (not names or c.label in names)]


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_amount(v: object) -> bool:
    """A finite real number >= 0."""
    return (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and v >= 0)


@dataclass(frozen=True)
class TablesOptions:
    """What ``swarm-bench tables`` is asked to do (its flags, typed; validated on construction,
    a ConfigError (a ValueError) names the field).

    A mission takes a free port plan ``k`` of ``PLANS_PER_JOB * jobs``: MAVLink base port
    ``mavlink_base + 100 k``, Zenoh base port ``zenoh_base + 200 k``.
    """

    out: Path = Path("docs")  # folder for paper-tables.md / .json
    scenario: str = "paper"
    runs: Path | None = None  # folder for the runs (None: OUT/paper-runs)
    jobs: int = 1  # missions flown at once
    seeds: int = 3  # every cell flies with seeds 0 .. seeds-1
    wind_std_mps2: float = 0.3  # sim.disturbance_std_mps2 of every mission
    start_jitter_m: float = 0.2  # vehicles.start_jitter_m of every mission
    timeout_s: float | None = None  # simulated seconds per mission
    overrides: tuple[str, ...] = ()  # --set for every mission (after wind and jitter)
    only: str | None = None  # "iterations" | "rho" | None (both tables)
    cells: tuple[str, ...] = ()  # cell labels to fly (empty: all of the tables chosen)
    render_only: bool = False  # fly nothing: rebuild the tables from the summaries in runs
    mavlink_base: int = 20000
    zenoh_base: int = 30000

    def __post_init__(self) -> None:
        def invalid(name: str, value: object, expected: str) -> ConfigError:
            return ConfigError(f"tables option {name}={value!r}: expected {expected}")

        if not isinstance(self.out, Path):
            raise invalid("out", self.out, "a Path")
        if self.runs is not None and not isinstance(self.runs, Path):
            raise invalid("runs", self.runs, "a Path or None")
        if not _is_int(self.jobs) or self.jobs < 1:
            raise invalid("jobs", self.jobs, "a number of missions >= 1")
        if not _is_int(self.seeds) or self.seeds < 1:
            raise invalid("seeds", self.seeds, "a number of seeds >= 1")
        if not _is_amount(self.wind_std_mps2):
            raise invalid("wind_std_mps2", self.wind_std_mps2, "a finite number >= 0 (m/s^2)")
        if not _is_amount(self.start_jitter_m):
            raise invalid("start_jitter_m", self.start_jitter_m, "a finite distance >= 0 m")
        if self.only not in (None, "iterations", "rho"):
            raise invalid("only", self.only, "'iterations', 'rho' or None")
        if not isinstance(self.cells, tuple) or not all(isinstance(c, str) for c in self.cells):
            raise invalid("cells", self.cells, "a tuple of cell labels")
        if not self.todo:
            raise invalid("cells", self.cells, f"cells of table {self.only!r}")
        if not isinstance(self.render_only, bool):
            raise invalid("render_only", self.render_only, "True or False")
        plans = PLANS_PER_JOB * self.jobs
        for name, base, step, top in (("mavlink_base", self.mavlink_base, 100, 65000),
                                      ("zenoh_base", self.zenoh_base, 200, 65535)):
            if not _is_int(base) or base < 1024 or base + step * plans > top:
                raise invalid(name, base, f"a port >= 1024 leaving room for {plans} port plans "
                                          f"{step} apart below {top}")
        # the rest is what every mission's LaunchOptions checks (see launch_options)

    @property
    def run_root(self) -> Path:
        return self.runs if self.runs is not None else self.out / "paper-runs"

    @property
    def todo(self) -> list[Case]:
        """The cells asked for, in the order of the tables."""
        return select_cases(self.only, self.cells)

    @property
    def port_plans(self) -> int:
        return PLANS_PER_JOB * self.jobs

    def mission_overrides(self, case: Case) -> tuple[str, ...]:
        """The ``--set`` strings of a mission of ``case``: wind and jitter, then ``overrides``,
        then the case's planner settings (a later one wins)."""
        return (f"sim.disturbance_std_mps2={float(self.wind_std_mps2)!r}",
                f"vehicles.start_jitter_m={float(self.start_jitter_m)!r}",
                *self.overrides, *case.overrides)

    def launch_options(self, case: Case, seed: int, plan: int) -> LaunchOptions:
        """The lockstep mission of ``case`` with ``seed``, on port plan ``plan``."""
        return LaunchOptions(
            scenario=self.scenario, lockstep=True, out=self.run_root / case.label / f"seed{seed}",
            report=False, quiet=True, base_port=self.mavlink_base + 100 * plan,
            zenoh_base_port=self.zenoh_base + 200 * plan, log_level="WARNING", seed=seed,
            timeout_s=self.timeout_s, overrides=self.mission_overrides(case))


# ---------------------------------------------------------------- runs


@dataclass(frozen=True)
class Run:
    """One mission of a cell: its seed, how the launch ended (exit code None: not known) and its
    summary.json ({} if it wrote none)."""

    label: str
    seed: int | None
    exit_code: int | None
    wall_s: float
    summary: Mapping = field(default_factory=dict, repr=False)

    @property
    def success(self) -> bool:
        return bool(self.summary.get("success", False))


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def fly_mission(case: Case, launch: LaunchOptions) -> Run:
    """Fly one mission in a child ``swarm-sim launch`` into ``launch.out`` (emptied first),
    its output to ``launch.log`` there; ``run.json`` records the exit code and wall time."""
    folder = launch.out
    if folder is None:
        raise ValueError(f"{case.label}: a mission of the tables needs its own out folder")
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", *launch.to_argv()]
    t0 = time.monotonic()
    with open(folder / "launch.log", "wb") as fh:
        code = subprocess.call(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    wall_s = time.monotonic() - t0
    summary = _read_json(folder / "summary.json")
    if summary is None:
        log.error("%s seed %s: no summary.json (launch exit code %d), see %s", case.label,
                  launch.seed, code, folder / "launch.log")
    (folder / "run.json").write_text(json.dumps(
        {"label": case.label, "seed": launch.seed, "exit_code": code, "wall_s": wall_s}))
    return Run(case.label, launch.seed, code, wall_s, summary or {})


def remaining_s(elapsed_s: float, done: int, total: int) -> float:
    """The wall time the ``total - done`` missions left will take at the pace so far."""
    return elapsed_s / done * (total - done) if done > 0 else math.inf


def _minutes(seconds: float) -> str:
    return "?" if not math.isfinite(seconds) else f"{seconds / 60.0:.1f} min"


def progress_line(run: Run, done: int, total: int, elapsed_s: float) -> str:
    """The log line of the ``done``-th finished mission of ``total``."""
    n = run_numbers(run)
    return (f"[{done}/{total}] {run.label} seed {run.seed}: "
            f"{'success' if n['success'] else 'FAILED'}, fitness {_fmt(n['fitness_deg'])} deg, "
            f"arrival {_fmt(n['time_to_destination_s'], 1)} s, "
            f"update {_fmt(n['update_ms'], 1)} ms; {run.wall_s:.0f} s wall; "
            f"{_minutes(elapsed_s)} elapsed, about {_minutes(remaining_s(elapsed_s, done, total))}"
            " left")


def fly_all(options: TablesOptions) -> dict[str, list[Run]]:
    """Every (cell, seed) mission, ``options.jobs`` at a time; the runs per cell label."""
    missions = [(c, seed) for c in options.todo for seed in range(options.seeds)]
    free: queue.Queue[int] = queue.Queue()  # port plans, the least recently used first
    for plan in range(options.port_plans):
        free.put(plan)

    def one(case: Case, seed: int) -> Run:
        plan = free.get()
        try:
            return fly_mission(case, options.launch_options(case, seed, plan))
        finally:
            free.put(plan)

    log.info("%d missions (%d cells x %d seeds) of scenario %s, %d at a time, runs in %s",
             len(missions), len(options.todo), options.seeds, options.scenario, options.jobs,
             options.run_root)
    runs: dict[str, list[Run]] = {c.label: [] for c in options.todo}
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=options.jobs) as pool:
        futures = [pool.submit(one, c, seed) for c, seed in missions]
        for done, fut in enumerate(as_completed(futures), 1):
            run = fut.result()
            runs[run.label].append(run)
            log.info("%s", progress_line(run, done, len(missions), time.monotonic() - t0))
    return runs


def _seed_of(folder: Path) -> int | None:
    tail = folder.name.removeprefix("seed")
    return int(tail) if folder.name.startswith("seed") and tail.isdigit() else None


def load_runs(todo: Sequence[Case], root: Path) -> dict[str, list[Run]]:
    """The runs already in ``root`` (``--render-only``): every ``<cell>/seed<k>/`` folder, or
    the one run ``<cell>/summary.json`` of the older layout; ConfigError naming what is missing.
    A seed folder with neither run.json nor summary.json (a mission cut short) is left out."""
    out: dict[str, list[Run]] = {}
    for c in todo:
        folder = root / c.label
        seeded = sorted(((s, p) for p in folder.glob("seed*")
                         if p.is_dir() and (s := _seed_of(p)) is not None), key=lambda sp: sp[0])
        runs: list[Run] = []
        for seed, path in seeded:
            rec = _read_json(path / "run.json")
            summary = _read_json(path / "summary.json")
            if rec is None and summary is None:
                log.warning("%s: neither run.json nor summary.json: left out", path)
                continue
            rec = rec or {}
            summary = summary or {}
            runs.append(Run(c.label, seed, rec.get("exit_code"),
                            float(rec.get("wall_s", summary.get("wall_s")) or 0.0), summary))
        if not seeded:  # the older layout: one run a cell
            path = folder / "summary.json"
            try:
                summary = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise ConfigError(f"{path}: cannot read the run's summary (and no "
                                  f"{folder}/seed<k>/ folders): {e}") from e
            runs.append(Run(c.label, summary.get("seed"), None,
                            float(summary.get("wall_s") or 0.0), summary))
        if not runs:
            raise ConfigError(f"{folder}: no seed<k>/ folder holds a summary.json or run.json")
        out[c.label] = runs
    return out


# ---------------------------------------------------------------- aggregation


def run_numbers(run: Run) -> dict:
    """The numbers of one run that the tables and paper-tables.json keep."""
    s = run.summary
    update = s.get("control_update_ms") or {}
    compute = s.get("control_compute_ms") or {}
    return {
        "seed": run.seed,
        "success": run.success,
        "exit_code": run.exit_code,
        "fitness_deg": s.get("fitness_deg"),
        "time_to_destination_s": s.get("time_to_destination_s"),
        "control_effort": s.get("control_effort"),
        "update_ms": update.get("median"),
        "update_ms_p95": update.get("p95"),
        "compute_ms": compute.get("median"),
        "splits": s.get("splits"),
        "merges": s.get("merges"),
        "collisions": len(s.get("collisions") or []) if s else None,
        "wall_s": round(run.wall_s, 1),
    }


def spread(values: Sequence[float | None]) -> dict | None:
    """Mean, sample standard deviation (None below two values), smallest, largest and number of
    the finite values among ``values`` (None and non-finite ones left out); None if there are
    none."""
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return None
    return {"mean": statistics.fmean(vals),
            "sd": statistics.stdev(vals) if len(vals) > 1 else None,
            "min": min(vals), "max": max(vals), "n": len(vals)}


def cell_row(case: Case, runs: Sequence[Run]) -> dict:
    """One column of a table: the cell, the spread of each metric over its runs (the time to
    destination over the runs that arrived), its successes, and every run's numbers."""
    numbers = [run_numbers(r) for r in sorted(runs, key=lambda r: (r.seed is None, r.seed or 0))]
    successes = sum(1 for n in numbers if n["success"])
    what = ({"m": case.m, "warm_start": case.warm_start} if case.table == "iterations"
            else {"rho": case.rho})
    return {"label": case.label, **what, "n_runs": len(numbers), "successes": successes,
            "success": f"{successes}/{len(numbers)}",
            **{key: spread([n[key] for n in numbers]) for key, _, _ in METRICS},
            "runs": numbers}


def flown_values(summaries: Sequence[Mapping], section: str, key: str,
                 default: float = 0.0) -> list[float]:
    """The distinct values of scenario field ``section.key`` the runs flew with (from the
    ``parameters`` of their summaries; ``default`` where a run's parameters lack the field, i.e.
    it predates it), smallest first; empty if no summary records its parameters."""
    found = {float((s["parameters"].get(section) or {}).get(key, default)) for s in summaries
             if isinstance(s.get("parameters"), Mapping)}
    return sorted(found)


def _recorded(summaries: Sequence[Mapping], key: str, fallback: object) -> object:
    """The value of ``key`` the summaries agree on, else ``fallback``."""
    found = {s[key] for s in summaries if s.get(key) is not None}
    return found.pop() if len(found) == 1 else fallback


def tables_result(options: TablesOptions, runs: Mapping[str, Sequence[Run]], *, command: str,
                  flight: Mapping | None, n_agents: int) -> dict:
    """What paper-tables.json holds: how the tables were made and one row per cell."""
    todo = [c for c in options.todo if c.label in runs]
    every = [r for c in todo for r in runs[c.label]]
    summaries = [r.summary for r in every if r.summary]
    rows = [cell_row(c, runs[c.label]) for c in todo]
    return {
        "scenario": _recorded(summaries, "scenario", options.scenario),
        "n_agents": _recorded(summaries, "n_agents", n_agents),
        "command": command.strip(),
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "cores": os.cpu_count(),
        "flight": dict(flight) if flight else None,
        "wall_s": (flight or {}).get("wall_s"),
        "seeds": sorted({r.seed for r in every if r.seed is not None}),
        "wind_std_mps2": flown_values(summaries, "sim", "disturbance_std_mps2"),
        "start_jitter_m": flown_values(summaries, "vehicles", "start_jitter_m"),
        "spread": "min-max",
        "iterations": [r for r in rows if "m" in r],
        "rho": [r for r in rows if "rho" in r],
    }


# ---------------------------------------------------------------- rendering


def _fmt(v: object, digits: int = 0) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def format_cell(stats: Mapping | None, digits: int, n_runs: int) -> str:
    """``mean (min–max)`` of a metric over a cell's runs; just the value for one run; ``[k of
    N]`` when only k of the N runs have the number; ``-`` when none has."""
    if stats is None:
        return "-"
    text = f"{stats['mean']:.{digits}f}"
    if stats["n"] > 1:
        text += f" ({stats['min']:.{digits}f}–{stats['max']:.{digits}f})"
    if stats["n"] < n_runs:
        text += f" [{stats['n']} of {n_runs}]"
    return text


def _table(title: str, corner: str, heads: Sequence[str], rows: Sequence[Mapping]) -> list[str]:
    lines = [title, "", f"| {corner} | " + " | ".join(heads) + " |", "|---|" + "---|" * len(rows)]
    lines += [f"| {name} | " + " | ".join(format_cell(r[key], digits, r["n_runs"]) for r in rows)
              + " |" for key, name, digits in METRICS]
    lines += ["| success | " + " | ".join(r["success"] for r in rows) + " |", ""]
    return lines


def _values_text(values: Sequence[float]) -> str:
    return " / ".join(f"{v:g}" for v in values)


def _conditions(result: Mapping) -> str:
    """The sentence on the seeds, the wind and the start jitter the runs flew with."""
    seeds = result["seeds"]
    listed = ", ".join(str(s) for s in seeds)
    uniform = all([r["seed"] for r in row["runs"]] == seeds
                  for row in result["iterations"] + result["rho"])
    runs = ("with the scenario's seed" if not seeds
            else f"with seeds {listed} (`swarm-sim launch --seed K`)" if uniform
            else f"with seeds among {listed} (each cell's in paper-tables.json)")
    wind, jitter = result["wind_std_mps2"], result["start_jitter_m"]
    if not wind and not jitter:
        return f"The cells are flown {runs}; the runs' summaries do not record wind or jitter."
    if wind == [0.0] and jitter == [0.0]:
        return (f"The cells are flown {runs}, without wind and from the nominal start positions "
                "(a lockstep mission without radio loss then flies the same whatever its seed).")
    return (f"The cells are flown {runs}, in a light wind (`sim.disturbance_std_mps2="
            f"{_values_text(wind)}`: random accelerations of that standard deviation in m/s^2) "
            f"from start positions jittered by up to {_values_text(jitter)} m "
            f"(`vehicles.start_jitter_m={_values_text(jitter)}`), both drawn from the seed, so that "
            "the seeds sample real variation of the flight.")


def render_markdown(result: Mapping) -> str:
    flight = result.get("flight") or {}
    made = f"Made by `{result['command']}` on {result['date']} ({result['machine']})."
    if flight and flight.get("command") != result["command"]:
        made = (f"Flown by `{flight['command']}` on {flight['date']} ({flight['machine']}, "
                f"{flight['jobs']} mission(s) at a time); rendered by `{result['command']}` on "
                f"{result['date']}.")
    cores = flight.get("cores", result["cores"])
    head = [f"# The paper's Tables I and II on scenario `{result['scenario']}`", "", made,
            "", _conditions(result),
            "A cell gives the mean over its runs and, in parentheses, their range (smallest–"
            "largest); `[k of N]` when only k of the N runs have the number (time to destination: "
            "the runs that arrived); success is the number of successful runs of the cell "
            "(every vehicle arrived in formation, no collision). paper-tables.json keeps every "
            "run's numbers and the standard deviations.",
            "",
            "Fitness is the paper's (sum over control updates, agents and neighbours of the angle "
            "to the desired neighbour direction, degrees). Time per control update is the median "
            "wall time of a whole update per vehicle (prediction, coordination and the waits for "
            f"the neighbours' messages), with {result['n_agents']} vehicle processes sharing "
            f"{cores} cores; 'of which computing' leaves the waits out (prediction, coordination, "
            "homology class, bookkeeping). The in-process planner benchmark (`swarm-bench "
            "planner`) measures the computation alone, without the sharing of cores.", ""]
    it, rho = result["iterations"], result["rho"]
    body: list[str] = []
    if it:
        body += _table("## Table I: ADMM iterations per control update and warm start",
                       "no. of ADMM iterations",
                       [str(r["m"]) if r["warm_start"] else "1̂" for r in it], it)
        if any(not r["warm_start"] for r in it):
            body += ["1̂: m = 1 without warm start (cold start from a straight-line plan each "
                     "update).", ""]
    if rho:
        body += _table("## Table II: the penalty parameter rho", "rho",
                       [f"{r['rho']:g}" for r in rho], rho)
    return "\n".join(head + body)


# ---------------------------------------------------------------- the command


def run_tables(options: TablesOptions, *, command: str = "swarm-bench tables") -> dict:
    """Fly (or, with ``render_only``, read back) the cells' missions and write
    ``paper-tables.json`` and ``paper-tables.md`` into ``options.out``; return the tables.
    ``command`` is recorded as how they were made. ConfigError if the options do not fit or the
    runs to render are missing."""
    scenario = load_scenario(options.scenario, overrides=options.overrides)
    for c in options.todo:  # every mission's settings are checked before the first flies
        load_scenario(options.scenario, overrides=options.mission_overrides(c))
    root = options.run_root
    if options.render_only:
        runs = load_runs(options.todo, root)
        flight = _read_json(root / FLIGHT_RECORD)
    else:
        root.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        runs = fly_all(options)
        flight = {"command": command.strip(), "date": time.strftime("%Y-%m-%d"),
                  "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                             f"Python {platform.python_version()}",
                  "cores": os.cpu_count(), "jobs": options.jobs,
                  "wall_s": round(time.monotonic() - t0, 1)}
        (root / FLIGHT_RECORD).write_text(json.dumps(flight, indent=2))
    result = tables_result(options, runs, command=command, flight=flight,
                           n_agents=scenario.vehicles.count)
    options.out.mkdir(parents=True, exist_ok=True)
    (options.out / "paper-tables.json").write_text(json.dumps(result, indent=2))
    (options.out / "paper-tables.md").write_text(render_markdown(result))
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-bench tables", description=__doc__.split("\n\n")[0],
                                allow_abbrev=False)
    p.add_argument("--out", default="docs", help="folder for paper-tables.md / .json")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--runs", default=None, help="folder for the runs (default OUT/paper-runs)")
    p.add_argument("--jobs", type=int, default=1,
                   help="missions flown at once (each is N+3 processes; default 1)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell: 0 .. N-1 (default 3)")
    p.add_argument("--wind", type=float, default=0.3, metavar="MPS2",
                   help="sim.disturbance_std_mps2 of every mission (default 0.3)")
    p.add_argument("--start-jitter", type=float, default=0.2, metavar="M",
                   help="vehicles.start_jitter_m of every mission (default 0.2)")
    p.add_argument("--timeout", type=float, default=None, help="simulated seconds per mission")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--only", choices=("iterations", "rho"), default=None)
    p.add_argument("--cells", default="",
                   help="comma-separated cells, e.g. m1,m2,rho1 (default: every cell)")
    p.add_argument("--render-only", action="store_true",
                   help="fly nothing: rebuild the tables from the runs already in --runs")
    p.add_argument("--mavlink-base", type=int, default=20000)
    p.add_argument("--zenoh-base", type=int, default=30000)
    return p


def parse_options(argv: Sequence[str]) -> TablesOptions:
    """The options of a command line; ConfigError for bad values."""
    a = build_parser().parse_args(list(argv))
    return TablesOptions(
        out=Path(a.out), scenario=a.scenario, runs=Path(a.runs) if a.runs else None,
        jobs=a.jobs, seeds=a.seeds, wind_std_mps2=a.wind, start_jitter_m=a.start_jitter,
        timeout_s=a.timeout, overrides=tuple(a.overrides), only=a.only,
        cells=tuple(c.strip() for c in a.cells.split(",") if c.strip()),
        render_only=a.render_only, mavlink_base=a.mavlink_base, zenoh_base=a.zenoh_base)


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm-bench tables``: exit 0 if every mission succeeded, 1 otherwise; SystemExit with
    a message on bad options or missing runs."""
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        result = run_tables(parse_options(argv),
                            command=" ".join(["swarm-bench tables", *argv]))
    except ConfigError as e:
        raise SystemExit(f"swarm-bench tables: {e}") from e
    sys.stdout.write(render_markdown(result) + "\n")
    rows = result["iterations"] + result["rho"]
    return 0 if all(r["successes"] == r["n_runs"] for r in rows) else 1
