"""``swarm-bench tables``: the cells, the options, the aggregation over seeds, the markdown, and
the tables rebuilt from run folders (both layouts)."""

from __future__ import annotations

import json
import math

import pytest

from onboard.errors import ConfigError
from sim_bridge import tables
from sim_bridge.tables import Run, TablesOptions

pytestmark = pytest.mark.unit


def _case(label: str) -> tables.Case:
    return next(c for c in tables.cases() if c.label == label)


def _summary(i: int, *, success: bool = True, arrived: bool = True, wind: float = 0.3,
             jitter: float = 0.2, seed: int = 0) -> dict:
    return {"scenario": "paper", "n_agents": 12, "seed": seed, "success": success,
            "fitness_deg": 1000.0 + i, "splits": 1, "merges": 1,
            "collisions": [], "wall_s": 60.0 + i,
            "time_to_destination_s": 40.0 + i if arrived else None,
            "control_effort": 100.0 + i,
            "control_update_ms": {"median": 150.0 + i, "p95": 200.0 + i},
            "control_compute_ms": {"median": 10.0 + i, "p95": 20.0 + i},
            "parameters": {"sim": {"disturbance_std_mps2": wind, "seed": seed},
                           "vehicles": {"count": 12, "start_jitter_m": jitter}}}


# ---------------------------------------------------------------- cells and options


def test_cases_cover_both_tables():
    cs = tables.cases()
    it = [c for c in cs if c.table == "iterations"]
    rho = [c for c in cs if c.table == "rho"]
    assert sorted(c.m for c in it if c.warm_start) == [1, 2, 3, 5, 7, 10]
    assert [(c.m, c.warm_start) for c in it if not c.warm_start] == [(1, False)]
    assert "planner.warm_start=false" in next(c for c in it if not c.warm_start).overrides
    assert [c.rho for c in rho] == [0.4, 0.6, 0.8, 1.0, 1.5, 2.0]
    assert len({c.label for c in cs}) == len(cs)


def test_select_cases_by_table_and_name_in_table_order():
    assert [c.label for c in tables.select_cases()] == [c.label for c in tables.cases()]
    assert [c.label for c in tables.select_cases(names=("rho1", "m2", "m1"))] == ["m1", "m2", "rho1"]
    assert [c.label for c in tables.select_cases("rho", ("rho1", "m2"))] == ["rho1"]
    assert {c.table for c in tables.select_cases("iterations")} == {"iterations"}
    with pytest.raises(ConfigError, match=r"m4.*the cells are m1, m2"):
        tables.select_cases(names=("m4",))


def test_options_defaults_sample_seeds_in_a_light_wind():
    o = TablesOptions()
    assert (o.seeds, o.jobs, o.wind_std_mps2, o.start_jitter_m) == (3, 1, 0.3, 0.2)
    assert len(o.todo) == 13


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"seeds": 0}, "seeds="),
    ({"seeds": 2.0}, "seeds="),
    ({"jobs": 0}, "jobs="),
    ({"jobs": True}, "jobs="),
    ({"wind_std_mps2": -0.1}, "wind_std_mps2="),
    ({"wind_std_mps2": math.nan}, "wind_std_mps2="),
    ({"start_jitter_m": -1.0}, "start_jitter_m="),
    ({"start_jitter_m": math.inf}, "start_jitter_m="),
    ({"only": "both"}, "only="),
    ({"cells": ("m4",)}, "unknown cell"),
    ({"cells": "m1"}, "cells="),
    ({"cells": ("rho1",), "only": "iterations"}, "cells="),
    ({"render_only": 1}, "render_only="),
    ({"mavlink_base": 80}, "mavlink_base="),
    ({"zenoh_base": 65500}, "zenoh_base="),
    ({"zenoh_base": 60000, "jobs": 20}, "zenoh_base="),
])
def test_options_refuse_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        TablesOptions(**kwargs)


def test_launch_options_give_each_seed_its_folder_and_each_plan_its_ports(tmp_path):
    t = TablesOptions(out=tmp_path, timeout_s=50.0, overrides=("sim.tick_s=0.05",), jobs=2)
    c = _case("m1-cold")
    lo = t.launch_options(c, 2, 3)
    assert lo.out == tmp_path / "paper-runs" / "m1-cold" / "seed2"
    assert lo.seed == 2 and lo.timeout_s == 50.0
    assert lo.base_port == 20300 and lo.zenoh_base_port == 30600
    assert lo.lockstep and not lo.report and lo.quiet
    assert lo.overrides == ("sim.disturbance_std_mps2=0.3", "vehicles.start_jitter_m=0.2",
                            "sim.tick_s=0.05", *c.overrides)
    assert t.port_plans == 4
    calm = TablesOptions(wind_std_mps2=0, start_jitter_m=0.0)
    assert calm.mission_overrides(c)[:2] == ("sim.disturbance_std_mps2=0.0",
                                              "vehicles.start_jitter_m=0.0")


def test_parse_options_reads_the_new_flags(tmp_path):
    o = tables.parse_options(["--seeds", "5", "--wind", "0", "--start-jitter", "0.1",
                              "--cells", "m1, rho1", "--jobs", "2", "--out", str(tmp_path)])
    assert (o.seeds, o.wind_std_mps2, o.start_jitter_m, o.jobs) == (5, 0.0, 0.1, 2)
    assert o.cells == ("m1", "rho1") and [c.label for c in o.todo] == ["m1", "rho1"]
    with pytest.raises(SystemExit):  # the single --seed of before is no abbreviation of --seeds
        tables.parse_options(["--seed", "1"])
    with pytest.raises(ConfigError, match="seeds="):
        tables.parse_options(["--seeds", "0"])


# ---------------------------------------------------------------- aggregation


def test_spread_over_values_leaves_out_missing_ones():
    s = tables.spread([1.0, None, 3.0, 2.0, math.nan])
    assert s == {"mean": 2.0, "sd": 1.0, "min": 1.0, "max": 3.0, "n": 3}
    assert tables.spread([5]) == {"mean": 5.0, "sd": None, "min": 5.0, "max": 5.0, "n": 1}
    assert tables.spread([None, None]) is None
    assert tables.spread([]) is None


def _runs(label: str) -> list[Run]:
    # seed 2 failed without arriving; given out of order
    return [Run(label, 2, 1, 70.0, _summary(9, success=False, arrived=False, seed=2)),
            Run(label, 0, 0, 61.0, _summary(0, seed=0)),
            Run(label, 1, 0, 62.0, _summary(3, seed=1))]


def test_cell_row_aggregates_seeds_and_keeps_every_run():
    row = tables.cell_row(_case("m2"), _runs("m2"))
    assert (row["label"], row["m"], row["warm_start"]) == ("m2", 2, True)
    assert (row["n_runs"], row["successes"], row["success"]) == (3, 2, "2/3")
    f = row["fitness_deg"]
    assert (f["mean"], f["min"], f["max"], f["n"]) == (1004.0, 1000.0, 1009.0, 3)
    assert f["sd"] == pytest.approx(math.sqrt(21.0))
    t = row["time_to_destination_s"]  # over the runs that arrived
    assert (t["mean"], t["min"], t["max"], t["n"]) == (41.5, 40.0, 43.0, 2)
    assert row["update_ms"]["mean"] == 154.0 and row["compute_ms"]["max"] == 19.0
    assert row["control_effort"]["min"] == 100.0
    assert [r["seed"] for r in row["runs"]] == [0, 1, 2]
    last = row["runs"][-1]
    assert last["success"] is False and last["exit_code"] == 1
    assert last["time_to_destination_s"] is None and last["update_ms_p95"] == 209.0
    assert last["collisions"] == 0 and last["wall_s"] == 70.0
    assert "rho" not in row
    rrow = tables.cell_row(_case("rho0.4"), [Run("rho0.4", 0, None, 0.0, {})])
    assert rrow["rho"] == 0.4 and rrow["success"] == "0/1" and rrow["fitness_deg"] is None
    assert rrow["runs"][0]["collisions"] is None


def test_flown_values_from_the_summaries_parameters():
    sums = [_summary(0), _summary(1, wind=0.5), {"success": True}]
    assert tables.flown_values(sums, "sim", "disturbance_std_mps2") == [0.3, 0.5]
    old = {"parameters": {"vehicles": {"count": 6}}}  # from before start_jitter_m existed
    assert tables.flown_values([old], "vehicles", "start_jitter_m") == [0.0]
    assert tables.flown_values([{"success": True}], "sim", "disturbance_std_mps2") == []


def test_progress_line_estimates_the_time_left():
    assert tables.remaining_s(120.0, 2, 6) == 240.0
    assert tables.remaining_s(0.0, 0, 6) == math.inf
    run = Run("m2", 1, 0, 61.4, _summary(3, seed=1))
    line = tables.progress_line(run, 2, 6, 120.0)
    assert line.startswith("[2/6] m2 seed 1: success, fitness 1003 deg, arrival 43.0 s")
    assert "61 s wall" in line and "2.0 min elapsed, about 4.0 min left" in line
    failed = tables.progress_line(Run("m2", 0, 1, 5.0, {}), 1, 6, 5.0)
    assert "FAILED" in failed and "fitness - deg" in failed


# ---------------------------------------------------------------- markdown


def _result(options: TablesOptions, runs: dict, **kw) -> dict:
    return tables.tables_result(options, runs, command="swarm-bench tables --test", flight=None,
                                n_agents=12, **kw)


def test_format_cell_shows_mean_range_and_missing_runs():
    assert tables.format_cell(None, 1, 3) == "-"
    assert tables.format_cell(tables.spread([40.0, 43.0]), 1, 3) == "41.5 (40.0–43.0) [2 of 3]"
    assert tables.format_cell(tables.spread([1000.4]), 0, 1) == "1000"
    assert tables.format_cell(tables.spread([1.0, 1.0, 1.0]), 0, 3) == "1 (1–1)"


def test_markdown_gives_mean_range_and_successes_per_cell():
    o = TablesOptions(cells=("m1", "m1-cold", "rho1"))
    result = _result(o, {c: _runs(c) for c in ("m1", "m1-cold", "rho1")})
    assert result["seeds"] == [0, 1, 2] and result["spread"] == "min-max"
    assert result["wind_std_mps2"] == [0.3] and result["start_jitter_m"] == [0.2]
    assert [r["label"] for r in result["iterations"]] == ["m1", "m1-cold"]
    md = tables.render_markdown(result)
    assert "Table I" in md and "Table II" in md
    assert "seeds 0, 1, 2" in md
    assert "`sim.disturbance_std_mps2=0.3`" in md and "`vehicles.start_jitter_m=0.2`" in md
    assert "| no. of ADMM iterations | 1 | 1̂ |" in md and "| rho | 1 |" in md
    assert "| overall fitness [deg] | 1004 (1000–1009) | 1004 (1000–1009) |" in md
    assert "| time to destination [s] | 41.5 (40.0–43.0) [2 of 3] |" in md
    assert "| success | 2/3 | 2/3 |" in md and "| success | 2/3 |" in md
    assert "range (smallest–largest)" in md and "1̂: m = 1 without warm start" in md
    assert "12 vehicle processes" in md


def test_markdown_leaves_out_an_empty_table_and_says_when_runs_are_calm():
    o = TablesOptions(only="rho", seeds=1)
    calm = {c.label: [Run(c.label, 0, 0, 60.0, _summary(1, wind=0.0, jitter=0.0))] for c in o.todo}
    md = tables.render_markdown(_result(o, calm))
    assert "Table I:" not in md and "Table II:" in md
    assert "without wind and from the nominal start positions" in md
    assert "| overall fitness [deg] | 1001 | 1001 |" in md  # one run: the value alone
    assert "| success | 1/1 |" in md


def test_markdown_names_the_flight_when_rendered_later():
    o = TablesOptions(cells=("m1",))
    flight = {"command": "swarm-bench tables --seeds 3", "date": "2027-01-02",
              "machine": "x86_64, 8 cores, Python 3.11", "cores": 8, "jobs": 2, "wall_s": 900.0}
    result = tables.tables_result(o, {"m1": _runs("m1")}, command="swarm-bench tables "
                                  "--render-only", flight=flight, n_agents=12)
    md = tables.render_markdown(result)
    assert "Flown by `swarm-bench tables --seeds 3` on 2027-01-02" in md
    assert "rendered by `swarm-bench tables --render-only`" in md and "sharing 8 cores" in md
    assert result["wall_s"] == 900.0


# ---------------------------------------------------------------- --render-only


def test_render_only_rebuilds_from_seed_folders(tmp_path):
    runs = tmp_path / "runs"
    for i, c in enumerate(tables.cases()):
        for seed in range(2):
            folder = runs / c.label / f"seed{seed}"
            folder.mkdir(parents=True)
            ok = not (i == 3 and seed == 1)
            (folder / "summary.json").write_text(json.dumps(_summary(i + seed, success=ok,
                                                                     seed=seed)))
            (folder / "run.json").write_text(json.dumps({"seed": seed, "exit_code": 0 if ok else 1,
                                                         "wall_s": 50.0 + seed}))
    (runs / "m1" / "seed7").mkdir()  # a mission cut short: left out
    out = tmp_path / "docs"
    code = tables.main(["--out", str(out), "--runs", str(runs), "--render-only"])
    assert code == 1  # one mission failed
    data = json.loads((out / "paper-tables.json").read_text())
    it, rho = data["iterations"], data["rho"]
    assert [r["m"] for r in it] == [1, 2, 3, 5, 7, 10, 1] and it[-1]["warm_start"] is False
    assert [r["rho"] for r in rho] == [0.4, 0.6, 0.8, 1.0, 1.5, 2.0]
    assert data["seeds"] == [0, 1] and all(r["n_runs"] == 2 for r in it + rho)
    assert it[3]["success"] == "1/2" and it[3]["runs"][1]["exit_code"] == 1
    assert it[1]["fitness_deg"]["mean"] == 1001.5 and it[1]["runs"][0]["wall_s"] == 50.0
    assert rho[0]["control_effort"]["max"] == 108.0
    md = (out / "paper-tables.md").read_text()
    assert "| success | 2/2 | 2/2 | 2/2 | 1/2 |" in md
    assert "render-only" in data["command"]


def test_render_only_reads_the_older_layout_of_one_run_a_cell(tmp_path):
    runs = tmp_path / "runs"
    for i, c in enumerate(tables.cases()):
        (runs / c.label).mkdir(parents=True)
        old = _summary(i, success=i != 3, seed=i % 2)  # the scenario's seed, whatever it was
        old["parameters"]["vehicles"].pop("start_jitter_m")  # predates the field
        old["parameters"]["sim"]["disturbance_std_mps2"] = 0.0
        (runs / c.label / "summary.json").write_text(json.dumps(old))
    out = tmp_path / "docs"
    assert tables.main(["--out", str(out), "--runs", str(runs), "--render-only",
                        "--only", "iterations"]) == 1
    data = json.loads((out / "paper-tables.json").read_text())
    assert data["rho"] == [] and len(data["iterations"]) == 7
    assert data["iterations"][1]["fitness_deg"]["mean"] == 1001.0
    assert data["iterations"][3]["success"] == "0/1"
    assert data["wind_std_mps2"] == [0.0] and data["start_jitter_m"] == [0.0]
    md = (out / "paper-tables.md").read_text()
    assert "Table II:" not in md and "| overall fitness [deg] | 1000 | 1001 |" in md
    assert "seeds among 0, 1 (each cell's in paper-tables.json)" in md
    assert "without wind and from the nominal start positions" in md


def test_render_only_names_a_missing_summary(tmp_path):
    with pytest.raises(SystemExit, match=r"summary\.json"):
        tables.main(["--out", str(tmp_path / "o"), "--runs", str(tmp_path / "none"),
                     "--render-only"])


def test_bad_cells_on_the_command_line_exit_with_a_message(tmp_path):
    with pytest.raises(SystemExit, match="unknown cell"):
        tables.main(["--out", str(tmp_path), "--cells", "m4", "--render-only"])
