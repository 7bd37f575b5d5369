"""``swarm-bench planner``: timings of the planner core and its distance to the central optimum.

Problem size as in the paper's setting: horizon N = 20, 5 agents (4 neighbours each) and 3
obstacles (a corridor of two walls and a block behind it), in-process exchanges
(:mod:`onboard.planner.harness`). Prints a table and optionally writes JSON with
``prediction_ms.{qp,ipopt}``, ``coordination_ms``, ``control_update_ms.{m1,m2,m5}``,
``control_update_ms_ipopt.m2``, ``hsignature_ms.{10,100,1000}``, ``admm_central_gap`` and the
machine and library versions. ``prediction_ms.qp`` is the prediction phase of a control
update (``AgentCore.predict``: the ADMM problem's assembly, ``QpPredictor.solve`` and the
message). ``qp_prediction_wall_ms`` / ``qp_prediction_cpu_ms`` time one prediction
(``QpPredictor.solve``: hyperplanes, the QP, the rollout and our residual check) and the QP
solver's own time inside it (PIQP's solve as CasADi's ``conic`` times it,
``t_wall_solver``/``t_proc_solver``); ``qp_call_ms`` is the solver call as Python sees it.
``prediction_over_solver`` is the median over predictions of their time over the solver's time
in them. Targets (checked here, reported, never asserted in tests): m=2 control update <= 3 ms
median per agent with qp and >= 4x faster than ipopt; one prediction <= 1.5x its solver; class
key with 1000 obstacles <= 1 ms; gap <= 2 %.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import platform
import sys
import time
from collections.abc import Iterator, Sequence

import casadi
import numpy as np
import scipy

from onboard.planner.admm import AdmmAgent
from onboard.planner.central import joint_cost, solve_central
from onboard.planner.harness import Harness
from onboard.planner.hsignature import ObstacleCache, plan_class_key
from onboard.planner.metrics import neighbour_set
from onboard.planner.prediction import QpPredictor
from onboard.scenario import ObstacleConfig, load_scenario
from onboard.world import Obstacle

log = logging.getLogger(__name__)


def _median_ratio(num: Sequence[float], den: Sequence[float]) -> float:
    """Median of num[i] / den[i] over the pairs with den[i] > 0 (NaN if none)."""
    r = [a / b for a, b in zip(num, den, strict=True) if b > 0.0]
    return float(np.median(r)) if r else float("nan")


def _stats(values: Sequence[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
            "n": int(arr.size)}


def bench_scenario(count: int = 5):
    """The benchmark's world: N = 20, ``count`` agents, two walls and a block."""

    sc = load_scenario("empty", count=count)
    obstacles = (
        ObstacleConfig(center=(10.0, -7.0), size=(2.0, 10.0), name="wall_west"),
        ObstacleConfig(center=(10.0, 7.0), size=(2.0, 10.0), name="wall_east"),
        ObstacleConfig(center=(17.0, 1.0), size=(1.5, 1.5), name="block"),
    )
    return dataclasses.replace(sc, name="bench", obstacles=obstacles,
                               vehicles=dataclasses.replace(sc.vehicles, count=count,
                                                            formation=dataclasses.replace(
                                                                sc.vehicles.formation,
                                                                radius_m=2.0)))


class SolverTimes:
    """Per call of a QP layout's CasADi ``conic`` Function: the solver's own wall and process
    time (its ``stats()``) and the whole call's wall time [ms]."""

    def __init__(self) -> None:
        self.solver_wall_ms: list[float] = []
        self.solver_proc_ms: list[float] = []
        self.call_ms: list[float] = []
        self.prediction_proc_ms: list[float] = []  # QpPredictor.solve, process CPU time
        self.prediction_solver_proc_ms: list[float] = []  # the solver's share of each one
        self.prediction_wall_ms: list[float] = []  # QpPredictor.solve, wall time
        self.prediction_solver_wall_ms: list[float] = []  # the solver's share of each one


@contextlib.contextmanager
def timed_solvers() -> Iterator[SolverTimes]:
    """While open, every QP predictor records its solver calls' times (the predictor's code is
    left as it is: only its solver-call seam ``QpPredictor._evaluate`` and ``solve`` are
    wrapped)."""
    times = SolverTimes()
    original_eval = QpPredictor._evaluate
    original_solve = QpPredictor.solve

    def evaluate(self, ws):
        t = time.perf_counter()
        st = original_eval(self, ws)
        times.call_ms.append((time.perf_counter() - t) * 1e3)
        times.solver_wall_ms.append(float(st.get("t_wall_solver", float("nan"))) * 1e3)
        times.solver_proc_ms.append(float(st.get("t_proc_solver", float("nan"))) * 1e3)
        return st

    def solve(self, *args, **kwargs):
        before = len(times.solver_proc_ms)
        t = time.process_time()
        t_wall = time.perf_counter()
        out = original_solve(self, *args, **kwargs)
        times.prediction_wall_ms.append((time.perf_counter() - t_wall) * 1e3)
        times.prediction_proc_ms.append((time.process_time() - t) * 1e3)
        times.prediction_solver_proc_ms.append(float(sum(times.solver_proc_ms[before:])))
        times.prediction_solver_wall_ms.append(float(sum(times.solver_wall_ms[before:])))
        return out

    QpPredictor._evaluate = evaluate  # type: ignore[method-assign]
    QpPredictor.solve = solve  # type: ignore[method-assign]
    try:
        yield times
    finally:
        QpPredictor._evaluate = original_eval  # type: ignore[method-assign]
        QpPredictor.solve = original_solve  # type: ignore[method-assign]


def _harness_timings(scenario, *, backend: str, iterations: int, steps: int):

    h = Harness(scenario, backend=backend, iterations=iterations)
    res = h.run(steps, stop_on_arrival=False)
    return res


def _machine() -> dict[str, object]:

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"platform": platform.platform(), "python": sys.version.split()[0], "cpu": cpu,
            "cpu_count": os.cpu_count(), "numpy": np.__version__, "scipy": scipy.__version__,
            "casadi": casadi.__version__}


def hsignature_timings(counts=(10, 100, 1000), repeats: int = 50) -> dict[str, float]:
    """Median time [ms] of the class key of a 50-point plan among ``count`` obstacles (with a
    warm :class:`ObstacleCache`, as an agent keeps one)."""

    rng = np.random.default_rng(0)
    out = {}
    plan = np.c_[np.linspace(-20.0, 20.0, 48), 4.0 * np.sin(np.linspace(0.0, 3.0, 48))]
    for n in counts:
        obstacles = [Obstacle(i, rng.uniform([-60.0, -40.0], [60.0, 40.0]), [0.6, 0.6])
                     for i in range(n)]
        cache = ObstacleCache()
        plan_class_key([-22.0, 0.0], plan, [25.0, 0.0], obstacles, cache=cache)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            plan_class_key([-22.0, 0.0], plan, [25.0, 0.0], obstacles, cache=cache)
            times.append((time.perf_counter() - t) * 1e3)
        out[str(n)] = float(np.median(times))
    return out


def central_gap(scenario, iterations: int = 200, rho: float = 20.0) -> dict[str, float]:
    """Relative gap of the distributed solution to the centralised IPOPT optimum on the
    benchmark world's first (static) problem, after ``iterations`` ADMM iterations."""

    n = scenario.vehicles.count
    cfg = dataclasses.replace(scenario.planner, rho=rho)
    pos = scenario.start_positions() + np.array([4.0, 0.0])
    dest = scenario.goal_positions()
    heard = {i: set(range(n)) - {i} for i in range(n)}
    nb = neighbour_set({i: pos[i] for i in range(n)}, heard, dict.fromkeys(range(n), 0))
    agents = [AdmmAgent(i, cfg, scenario.vehicles) for i in range(n)]
    obstacles = scenario.obstacles_at_start()
    for i, a in enumerate(agents):
        a.freeze_linearisation = True
        a.set_goal(dest[i])
        a.set_neighbours({j: dest[i] - dest[j] for j in nb[i]})
        a.begin_step(0, 0.0, pos[i], [1.5, 0.0], obstacles, {j: pos[j] for j in range(n)})
    for _ in range(iterations):
        xs = {a.agent_id: a.predict() for a in agents}
        for a in agents:
            a.receive_x({j: xs[j] for j in a.neighbours})
        duals = {a.agent_id: a.coordinate() for a in agents}
        for a in agents:
            a.receive_dual({j: duals[j][a.agent_id] for j in a.neighbours})
    central = solve_central(agents)
    admm = joint_cost(agents, {a.agent_id: a.plan.inputs_mps2 for a in agents})
    return {"gap": abs(admm - central.cost) / abs(central.cost), "admm_cost": admm,
            "central_cost": central.cost, "iterations": iterations, "rho": rho,
            "primal_residual": max(a.residuals[0] for a in agents)}


def run(steps: int = 80, ipopt_steps: int = 25, repeats: int = 3) -> dict[str, object]:
    """All measurements; the m = 2 qp run is repeated ``repeats`` times, the best reported."""
    sc = bench_scenario()
    out: dict[str, object] = {"problem": {"horizon": sc.planner.horizon,
                                          "agents": sc.vehicles.count, "neighbours": 4,
                                          "obstacles": len(sc.obstacles)}}
    runs = {}
    m2_medians = []
    m2_solver: SolverTimes | None = None
    for m in (1, 2, 5):
        for _ in range(repeats if m == 2 else 1):
            t = time.perf_counter()
            with timed_solvers() as times:
                res = _harness_timings(sc, backend="qp", iterations=m, steps=steps)
            log.info("qp m=%d: %d steps in %.1f s", m, steps, time.perf_counter() - t)
            med = float(np.median(res.update_ms))
            if m == 2:
                m2_medians.append(med)
            if m not in runs or med < float(np.median(runs[m].update_ms)):
                runs[m] = res  # on a shared machine the least disturbed run is reported
                if m == 2:
                    m2_solver = times
    ip = _harness_timings(sc, backend="ipopt", iterations=2, steps=ipopt_steps)
    out["prediction_ms"] = {"qp": _stats(runs[2].prediction_ms),
                            "ipopt": _stats(ip.prediction_ms)}
    assert m2_solver is not None
    out["qp_solver_ms"] = {"wall": _stats(m2_solver.solver_wall_ms),
                           "proc": _stats(m2_solver.solver_proc_ms)}
    out["qp_call_ms"] = _stats(m2_solver.call_ms)
    # in process CPU time (robust to other load): QpPredictor.solve and the solver inside it
    out["qp_prediction_cpu_ms"] = {"prediction": _stats(m2_solver.prediction_proc_ms),
                                   "solver": _stats(m2_solver.prediction_solver_proc_ms)}
    out["qp_prediction_wall_ms"] = {"prediction": _stats(m2_solver.prediction_wall_ms),
                                    "solver": _stats(m2_solver.prediction_solver_wall_ms)}
    # one prediction (QpPredictor.solve: hyperplanes, QP, rollout and residual check) over the
    # solver's time inside it, prediction by prediction (both measured in the same call, so a
    # disturbance of the machine hits both), median
    out["prediction_over_solver"] = _median_ratio(m2_solver.prediction_wall_ms,
                                                  m2_solver.prediction_solver_wall_ms)
    out["predictor_solve_over_solver_cpu"] = _median_ratio(m2_solver.prediction_proc_ms,
                                                           m2_solver.prediction_solver_proc_ms)
    solver_med = out["qp_solver_ms"]["wall"]["median"]
    # the whole prediction phase of a control update (AgentCore.predict: the ADMM problem's
    # assembly and the message besides QpPredictor.solve) over the solver's median
    out["prediction_phase_over_solver"] = (out["prediction_ms"]["qp"]["median"] / solver_med
                                           if solver_med > 0 else float("nan"))
    out["coordination_ms"] = _stats(runs[2].coordination_ms)
    out["control_update_ms"] = {f"m{m}": _stats(r.update_ms) for m, r in runs.items()}
    out["control_update_ms_ipopt"] = {"m2": _stats(ip.update_ms)}
    out["control_update_ms_m2_run_medians"] = m2_medians
    out["hsignature_ms"] = hsignature_timings()
    gap = central_gap(sc)
    out["admm_central_gap"] = gap["gap"]
    out["admm_central"] = gap
    q2 = out["control_update_ms"]["m2"]["median"]
    i2 = out["control_update_ms_ipopt"]["m2"]["median"]
    out["targets"] = {
        "m2_update_le_3ms": bool(q2 <= 3.0),
        "qp_4x_faster_than_ipopt": bool(i2 >= 4.0 * q2),
        "hsignature_1000_le_1ms": bool(out["hsignature_ms"]["1000"] <= 1.0),
        "gap_le_2pct": bool(gap["gap"] <= 0.02),
        "prediction_le_1p5x_solver": bool(out["prediction_over_solver"] <= 1.5),
        "qp_speedup": i2 / q2 if q2 > 0 else float("nan"),
    }
    out["machine"] = _machine()
    return out


def _table(res: dict) -> str:
    rows = [("prediction phase qp [ms]", res["prediction_ms"]["qp"]),
            ("one prediction (QpPredictor) [ms]", res["qp_prediction_wall_ms"]["prediction"]),
            ("  of which QP solver (PIQP) [ms]", res["qp_prediction_wall_ms"]["solver"]),
            ("  the solver call [ms]", res["qp_call_ms"]),
            ("one prediction, CPU [ms]", res["qp_prediction_cpu_ms"]["prediction"]),
            ("  of which QP solver, CPU [ms]", res["qp_prediction_cpu_ms"]["solver"]),
            ("prediction ipopt [ms]", res["prediction_ms"]["ipopt"]),
            ("coordination [ms]", res["coordination_ms"])]
    rows += [(f"control update qp {k} [ms]", v) for k, v in res["control_update_ms"].items()]
    rows.append(("control update ipopt m2 [ms]", res["control_update_ms_ipopt"]["m2"]))
    lines = [f"{'quantity':34s} {'median':>10s} {'p95':>10s}"]
    lines += [f"{name:34s} {v['median']:10.3f} {v['p95']:10.3f}" for name, v in rows]
    for n, v in res["hsignature_ms"].items():
        lines.append(f"{'class key, ' + n + ' obstacles [ms]':34s} {v:10.3f}")
    lines.append(f"{'one prediction / QP solver':34s} {res['prediction_over_solver']:10.2f}")
    lines.append(f"{'one prediction / solver (CPU)':34s} "
                 f"{res['predictor_solve_over_solver_cpu']:10.2f}")
    lines.append(f"{'prediction phase / solver':34s} "
                 f"{res['prediction_phase_over_solver']:10.2f}")
    lines.append(f"{'ADMM / central gap':34s} {res['admm_central_gap']:10.4f}")
    for k, v in res["targets"].items():
        lines.append(f"target {k}: {v}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="swarm-bench planner",
        description="Time the planner core and measure its gap to the centralised optimum.")
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--steps", type=int, default=80, help="control steps per qp run")
    parser.add_argument("--ipopt-steps", type=int, default=25, help="control steps of the ipopt run")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of the m=2 qp case; the least disturbed one is reported")
    args = parser.parse_args(argv)
    if args.steps < 2 or args.ipopt_steps < 2 or args.repeats < 1:
        parser.error("--steps and --ipopt-steps must be >= 2, --repeats >= 1")
    res = run(args.steps, args.ipopt_steps, args.repeats)
    sys.stdout.write(_table(res) + "\n")
    if args.json:
        try:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(res, f, indent=2)
        except OSError as e:
            sys.stderr.write(f"swarm-bench planner: cannot write {args.json}: {e.strerror}\n")
            return 1
    return 0
