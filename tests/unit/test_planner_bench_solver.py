"""swarm-bench planner: the QP solver's own time is recorded beside the whole prediction, and the
predictor is left as it was afterwards."""

from __future__ import annotations

import pytest

from onboard.planner import bench
from onboard.planner.prediction import QpPredictor

pytestmark = pytest.mark.unit


def test_timed_solvers_records_every_solve_and_restores_the_predictor():
    evaluate, solve = QpPredictor._evaluate, QpPredictor.solve
    sc = bench.bench_scenario()
    with bench.timed_solvers() as t:
        bench._harness_timings(sc, backend="qp", iterations=1, steps=3)
    assert QpPredictor._evaluate is evaluate and QpPredictor.solve is solve
    n = len(t.call_ms)
    assert n >= 3 * sc.vehicles.count  # one QP per prediction (hyperplane_updates = 1)
    assert len(t.solver_wall_ms) == len(t.solver_proc_ms) == n
    assert len(t.prediction_proc_ms) == len(t.prediction_solver_proc_ms) >= 3 * sc.vehicles.count
    assert all(0.0 < s <= c + 1e-6 for s, c in zip(t.solver_wall_ms, t.call_ms, strict=True))
    # the solver's share of a prediction is part of it (process CPU, clock granularity aside)
    assert sum(t.prediction_solver_proc_ms) <= sum(t.prediction_proc_ms) + 1.0
    assert len(t.prediction_wall_ms) == len(t.prediction_solver_wall_ms) == len(t.prediction_proc_ms)
    assert all(0.0 < s <= p + 1e-6 for s, p in zip(t.prediction_solver_wall_ms,
                                                   t.prediction_wall_ms, strict=True))
