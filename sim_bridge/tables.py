"""``swarm-bench tables``: the paper's Tables I and II on a scenario (default ``paper``).

Table I: fitness and time per control update for m in {1, 2, 3, 5, 7, 10} ADMM iterations per
control update, and for m = 1 without warm start. Table II: fitness, time to destination and
control effort for rho in {0.4, 0.6, 0.8, 1, 1.5, 2}. Every cell is one lockstep mission flown by
``swarm-sim launch`` in a child process (its own MAVLink and Zenoh ports, so several can run at
once); the numbers come from each run's ``summary.json``. Writes ``paper-tables.md`` and
``paper-tables.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

ITERATIONS = (1, 2, 3, 5, 7, 10)
RHOS = (0.4, 0.6, 0.8, 1.0, 1.5, 2.0)


@dataclass(frozen=True)
class Case:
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


def _run_case(case: Case, index: int, args: argparse.Namespace, run_root: Path) -> dict:
    out = run_root / case.label
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", args.scenario,
            "--lockstep", "--out", str(out), "--no-report", "--quiet",
            "--base-port", str(args.mavlink_base + 100 * index),
            "--zenoh-base-port", str(args.zenoh_base + 200 * index),
            "--log-level", "WARNING"]
    if args.seed is not None:
        argv += ["--seed", str(args.seed)]
    if args.timeout is not None:
        argv += ["--timeout", str(args.timeout)]
    for o in (*args.overrides, *case.overrides):
        argv += ["--set", o]
    t0 = time.monotonic()
    with open(run_root / f"{case.label}.log", "wb") as fh:
        code = subprocess.call(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as e:
        log.error("%s: no summary (exit %d): %s", case.label, code, e)
        summary = {}
    return {"case": case, "exit": code, "wall_s": wall, "summary": summary}


def _row(res: dict) -> dict:
    s = res["summary"]
    case: Case = res["case"]
    base = {
        "success": bool(s.get("success", False)),
        "fitness_deg": s.get("fitness_deg"),
        "splits": s.get("splits"),
        "merges": s.get("merges"),
        "collisions": len(s.get("collisions", [])) if s else None,
        "wall_s": round(res["wall_s"], 1),
    }
    if case.table == "iterations":
        return {"m": case.m, "warm_start": case.warm_start,
                "update_ms": (s.get("control_update_ms") or {}).get("median"),
                "update_ms_p95": (s.get("control_update_ms") or {}).get("p95"),
                "compute_ms": (s.get("control_compute_ms") or {}).get("median"),
                "time_to_destination_s": s.get("time_to_destination_s"), **base}
    return {"rho": case.rho, "time_to_destination_s": s.get("time_to_destination_s"),
            "control_effort": s.get("control_effort"), **base}


def _fmt(v, digits: int = 0) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def render_markdown(result: dict) -> str:
    it = result["iterations"]
    rho = result["rho"]
    head = [f"# The paper's Tables I and II on scenario `{result['scenario']}`", "",
            f"Made by `{result['command']}` on {result['date']} ({result['machine']}).",
            "Every cell is one lockstep mission; fitness is the paper's (sum over control updates, "
            "agents and neighbours of the angle to the desired neighbour direction, degrees). "
            "Time per control update is the median wall time of a whole update per vehicle "
            "(prediction, coordination and the waits for the neighbours' messages), with "
            f"{result['n_agents']} vehicle processes sharing {result['cores']} cores; 'of which "
            "computing' leaves the waits out (prediction, coordination, homology class, "
            "bookkeeping). The in-process planner benchmark (`swarm-bench planner`) measures the "
            "computation alone, without the sharing of cores.", ""]
    labels = [("1̂" if not r["warm_start"] else str(r["m"])) for r in it]
    t1 = ["## Table I: ADMM iterations per control update and warm start", "",
          "| no. of ADMM iterations | " + " | ".join(labels) + " |",
          "|---|" + "---|" * len(it),
          "| overall fitness [deg] | " + " | ".join(_fmt(r["fitness_deg"]) for r in it) + " |",
          "| time per control update [ms] | " + " | ".join(_fmt(r["update_ms"], 1) for r in it) + " |",
          "| of which computing [ms] | " + " | ".join(_fmt(r.get("compute_ms"), 1) for r in it) + " |",
          "| time to destination [s] | " + " | ".join(_fmt(r["time_to_destination_s"], 1) for r in it) + " |",
          "| success | " + " | ".join("yes" if r["success"] else "NO" for r in it) + " |",
          "", "1̂: m = 1 without warm start (cold start from a straight-line plan each update).", ""]
    t2 = ["## Table II: the penalty parameter rho", "",
          "| rho | " + " | ".join(f"{r['rho']:g}" for r in rho) + " |",
          "|---|" + "---|" * len(rho),
          "| overall fitness [deg] | " + " | ".join(_fmt(r["fitness_deg"]) for r in rho) + " |",
          "| time to destination [s] | " + " | ".join(_fmt(r["time_to_destination_s"], 1) for r in rho) + " |",
          "| control effort [m^2/s^3] | " + " | ".join(_fmt(r["control_effort"], 1) for r in rho) + " |",
          "| success | " + " | ".join("yes" if r["success"] else "NO" for r in rho) + " |", ""]
    return "\n".join(head + t1 + t2)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm-bench tables", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs", help="folder for paper-tables.md / .json")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--runs", default=None, help="folder for the runs (default OUT/paper-runs)")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                   help="missions flown at once (each is N+3 processes; default cores/2)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--timeout", type=float, default=None, help="simulated seconds per mission")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--only", choices=("iterations", "rho"), default=None)
    p.add_argument("--render-only", action="store_true",
                   help="fly nothing: rebuild the tables from the summaries already in --runs")
    p.add_argument("--mavlink-base", type=int, default=20000)
    p.add_argument("--zenoh-base", type=int, default=30000)
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    from onboard.scenario import load_scenario

    scenario = load_scenario(args.scenario, overrides=args.overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_root = Path(args.runs) if args.runs else out / "paper-runs"
    run_root.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cases() if args.only is None or c.table == args.only]
    log.info("%d missions of scenario %s, %d at a time", len(todo), args.scenario, args.jobs)
    results: dict[str, dict] = {}
    t0 = time.monotonic()
    if args.render_only:
        for c in todo:
            path = run_root / c.label / "summary.json"
            try:
                summary = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise SystemExit(f"swarm-bench tables: {path}: cannot read the run's summary: {e}"
                                 ) from e
            results[c.label] = {"case": c, "exit": 0 if summary.get("success") else 1,
                                "wall_s": float(summary.get("wall_s") or 0.0), "summary": summary}
        todo_fly: list[Case] = []
    else:
        todo_fly = todo
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futs = {pool.submit(_run_case, c, i, args, run_root): c for i, c in enumerate(todo_fly)}
        for done, fut in enumerate(as_completed(futs), 1):
            res = fut.result()
            c = res["case"]
            results[c.label] = res
            s = res["summary"]
            log.info("[%d/%d] %s: success=%s fitness=%s deg update=%s ms t=%s s (%.0f s wall)",
                     done, len(todo), c.label, s.get("success"), _fmt(s.get("fitness_deg")),
                     _fmt((s.get("control_update_ms") or {}).get("median"), 1),
                     _fmt(s.get("time_to_destination_s"), 1), res["wall_s"])
    order = [c.label for c in todo]
    cmd = "swarm-bench tables " + " ".join(list(sys.argv[1:] if argv is None else argv))
    result = {
        "scenario": args.scenario,
        "n_agents": scenario.vehicles.count,
        "command": cmd.strip(),
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "cores": os.cpu_count(),
        "wall_s": round(time.monotonic() - t0, 1),
        "iterations": [_row(results[k]) for k in order if results[k]["case"].table == "iterations"],
        "rho": [_row(results[k]) for k in order if results[k]["case"].table == "rho"],
    }
    (out / "paper-tables.json").write_text(json.dumps(result, indent=2))
    (out / "paper-tables.md").write_text(render_markdown(result))
    sys.stdout.write(render_markdown(result) + "\n")
    return 0 if all(r["success"] for r in result["iterations"] + result["rho"]) else 1
