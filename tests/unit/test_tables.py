"""``swarm-bench tables``: the cases flown and the tables rebuilt from run summaries."""

from __future__ import annotations

import json

import pytest

from sim_bridge import tables

pytestmark = pytest.mark.unit


def test_cases_cover_both_tables():
    cs = tables.cases()
    it = [c for c in cs if c.table == "iterations"]
    rho = [c for c in cs if c.table == "rho"]
    assert sorted(c.m for c in it if c.warm_start) == [1, 2, 3, 5, 7, 10]
    assert [(c.m, c.warm_start) for c in it if not c.warm_start] == [(1, False)]
    assert "planner.warm_start=false" in next(c for c in it if not c.warm_start).overrides
    assert [c.rho for c in rho] == [0.4, 0.6, 0.8, 1.0, 1.5, 2.0]
    assert len({c.label for c in cs}) == len(cs)


def _summary(i: int) -> dict:
    return {"success": i != 3, "fitness_deg": 1000.0 + i, "splits": 1, "merges": 1,
            "collisions": [], "wall_s": 60.0 + i, "time_to_destination_s": 40.0 + i,
            "control_effort": 100.0 + i,
            "control_update_ms": {"median": 150.0 + i, "p95": 200.0 + i},
            "control_compute_ms": {"median": 10.0 + i, "p95": 20.0 + i}}


def test_render_only_rebuilds_json_and_markdown_from_summaries(tmp_path):
    runs = tmp_path / "runs"
    for i, c in enumerate(tables.cases()):
        (runs / c.label).mkdir(parents=True)
        (runs / c.label / "summary.json").write_text(json.dumps(_summary(i)))
    out = tmp_path / "docs"
    code = tables.main(["--out", str(out), "--runs", str(runs), "--render-only"])
    assert code == 1  # one case failed in the summaries above
    data = json.loads((out / "paper-tables.json").read_text())
    it, rho = data["iterations"], data["rho"]
    assert [r["m"] for r in it] == [1, 2, 3, 5, 7, 10, 1]
    assert it[-1]["warm_start"] is False
    for r in it:
        assert {"m", "warm_start", "fitness_deg", "update_ms", "compute_ms"} <= set(r)
    assert it[1]["fitness_deg"] == 1001.0 and it[1]["compute_ms"] == 11.0
    for r in rho:
        assert {"rho", "fitness_deg", "time_to_destination_s", "control_effort"} <= set(r)
    assert rho[0]["rho"] == 0.4 and rho[0]["control_effort"] == 107.0
    md = (out / "paper-tables.md").read_text()
    assert "Table I" in md and "Table II" in md and "NO" in md
    assert "render-only" in data["command"]


def test_render_only_names_a_missing_summary(tmp_path):
    with pytest.raises(SystemExit, match=r"summary\.json"):
        tables.main(["--out", str(tmp_path / "o"), "--runs", str(tmp_path / "none"),
                     "--render-only"])
