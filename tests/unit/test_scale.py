"""swarm-bench scale: the scenario family, one size's numbers and the documents (pure parts)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from sim_bridge import scale

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("n", [6, 12, 24, 48])
def test_swarm_family_loads_and_grows_with_n(tmp_path, n):
    sc = load_scenario(str(scale.write_swarm_scenario(n, tmp_path / f"swarm-{n}.toml")))
    assert sc.vehicles.count == n
    assert sc.vehicles.formation.radius_m == pytest.approx(scale.formation_radius_m(n), abs=0.01)
    start = sc.start_positions()
    gaps = np.linalg.norm(start[:, None] - start[None], axis=2) + np.eye(n) * 1e9
    assert gaps.min() >= 1.45  # slots about SLOT_SPACING_M apart, never crowded
    assert sum(o.blocks_radio for o in sc.obstacles) == 2
    # no obstacle overlaps a start or goal slot
    for o in sc.obstacles_at_start():
        for p in np.vstack([start, sc.goal_positions()]):
            assert np.any(np.abs(p - o.center_m) > o.size_m / 2 + sc.vehicles.radius_m)


def test_swarm_family_refuses_a_bad_count():
    with pytest.raises(ConfigError):
        scale.swarm_scenario(1)


def _summary(n: int) -> dict:
    return {
        "success": True, "arrived": list(range(n)), "collisions": [],
        "min_separation_m": 0.9, "time_to_destination_s": 20.0, "realtime_factor": 0.5,
        "control_compute_ms": {"median": 12.0}, "late_ticks": [0] * n, "sim_s": 21.0,
        "cpu_s": {"cores_for_realtime": 1.5,
                  "onboard_flight_per_process": [2.0] * n,
                  "onboard_rss_peak_mb": [120.0] * n},
        "per_agent": {str(i): {"control_updates_total": 100} for i in range(n)},
        "messages": {"by_counter": {"received": 50 * 100 * n, "sent": 8 * 100 * n,
                                    "received_bytes": 40000 * 100 * n,
                                    "sent_bytes": 6000 * 100 * n}},
    }


def test_size_row_per_vehicle_and_update():
    row = scale.size_row(4, _summary(4), wall_s=60.0, planner_cpu_ms=10.0)
    assert row["cpu_ms_per_update"] == pytest.approx(20.0)  # 2 CPU-s over 100 updates
    assert row["cpu_over_planner_cpu"] == pytest.approx(2.0)
    assert row["received_per_update"] == pytest.approx(50.0)
    assert row["sent_bytes_per_update"] == pytest.approx(6000.0)
    assert row["rss_mb_median"] == 120.0
    assert row["success"] and row["collisions"] == 0
    assert row["router_cpu_ms_per_update"] is None  # a mesh of peers: no router
    with_router = _summary(4)
    with_router["cpu_s"]["router"] = 2.0
    row = scale.size_row(4, with_router, wall_s=60.0, planner_cpu_ms=10.0)
    assert row["router_cpu_ms_per_update"] == pytest.approx(5.0)  # 2 CPU-s over 400 updates


def test_cpu_parts_are_grouped_for_the_table():
    assert scale.size_row(4, _summary(4), wall_s=60.0)["cpu_by_part_ms"] is None  # no reports
    s = _summary(4)
    s["cpu_by_part"] = {"vehicles": 4, "median_ms_per_update": {
        "core.predict": 4.0, "core.states_arrived": 1.0, "core.x_arrived": 0.5, "publish": 2.0,
        "wait.x": 0.25, "wait.duals": 0.25, "mavlink.position": 1.0, "mavlink.setpoint": 0.5,
        "update": 0.1, "control_thread_other": 0.2, "receive.dispatch": 2.5,
        "other_threads": 6.5, "process": 19.0}}
    parts = scale.size_row(4, s, wall_s=60.0)["cpu_by_part_ms"]
    by = dict(zip((t for t, _ in scale.CPU_GROUPS), parts.values(), strict=False))
    assert list(by.values()) == pytest.approx([4.0, 1.5, 2.0, 0.5, 1.5, 0.3, 2.5, 6.5])
    assert parts["process"] == 19.0


def test_documents(tmp_path):
    opts = scale.ScaleOptions(counts=(12, 24), out=tmp_path)
    flown = {12: (_summary(12), 50.0, 10.0), 24: (_summary(24), 90.0, 11.0)}
    result = scale.scale_result(opts, flown, command="swarm-bench scale --counts 12,24")
    scale.write_documents(result, tmp_path)
    md = (tmp_path / "scale.md").read_text()
    assert "| N = 12 | N = 24 |" in md and "onboard CPU per vehicle and update" in md
    assert json.loads((tmp_path / "scale.json").read_text())["sizes"][1]["n"] == 24
    assert (tmp_path / "scale.png").stat().st_size > 0
    assert result["cpu_growth"]["ratio"] == pytest.approx(1.0)
    assert "Where one vehicle's CPU goes" not in md  # no CPU reports in these summaries
    with_parts = {n: (dict(s, cpu_by_part={"vehicles": n, "median_ms_per_update": {
        "core.predict": 3.0, "other_threads": 7.0, "process": 15.0}}), w, p)
        for n, (s, w, p) in flown.items()}
    result = scale.scale_result(opts, with_parts, command="swarm-bench scale --counts 12,24")
    md = scale.render_markdown(result)
    assert "Where one vehicle's CPU goes" in md
    assert "| planner: prediction (QP) | 3.00 | 3.00 |" in md
    assert "| the whole process | 15.00 | 15.00 |" in md


def test_each_size_flies_through_its_router_unless_mesh():
    assert scale.ScaleOptions(counts=(6,)).router
    assert scale.build_parser().parse_args(["--mesh"]).mesh
    assert not scale.build_parser().parse_args([]).mesh


def test_options_are_validated():
    with pytest.raises(ConfigError):
        scale.ScaleOptions(counts=())
    with pytest.raises(ConfigError):
        scale.ScaleOptions(counts=(6,), wall_timeout_s=0.0)


def test_set_overrides_every_size_and_a_bad_one_is_refused_first(tmp_path, monkeypatch):
    args = scale.build_parser().parse_args(["--set", "planner.burst_receive=true"])
    assert args.overrides == ["planner.burst_receive=true"]
    opts = scale.ScaleOptions(counts=(6,), out=tmp_path, overrides=("planner.burst_receive=true",))
    launch = scale.size_launch(tmp_path / "swarm-6.toml", tmp_path, opts)
    argv = launch.to_argv()
    assert argv[argv.index("planner.burst_receive=true") - 1] == "--set" and launch.lockstep
    result = scale.scale_result(opts, {6: (_summary(6), 20.0, 5.0)}, command="swarm-bench scale")
    assert result["overrides"] == ["planner.burst_receive=true"]
    assert "`--set planner.burst_receive=true`" in scale.render_markdown(result)
    flown = []
    monkeypatch.setattr(scale, "fly_size", lambda *a, **kw: flown.append(a))
    bad = scale.ScaleOptions(counts=(6,), out=tmp_path, overrides=("planner.no_such_key=1",))
    with pytest.raises(ConfigError, match="no_such_key"):
        scale.run_scale(bad)
    assert flown == []


def test_growth_in_units_of_each_flights_own_prediction():
    """A machine 1.25x slower during the 12-vehicle flight: its prediction and everything else
    cost 1.25x, the raw ratio shrinks, the ratio per prediction does not."""
    opts = scale.ScaleOptions(counts=(12, 48))
    parts = {12: {"core.predict": 5.0, "other_threads": 5.0, "process": 25.0},
             48: {"core.predict": 4.0, "other_threads": 13.0, "process": 40.0}}
    flown = {n: (dict(_summary(n), cpu_by_part={"vehicles": n, "median_ms_per_update": p}),
                 50.0, 6.0) for n, p in parts.items()}
    result = scale.scale_result(opts, flown, command="swarm-bench scale --counts 12,48")
    growth = result["cpu_growth"]
    assert growth["ratio"] == pytest.approx(1.0)  # /proc's figure: _summary's 2 CPU-s each
    assert growth["per_prediction"] == pytest.approx((40.0 / 4.0) / (25.0 / 5.0))
    assert "In units of each flight's own prediction CPU" in scale.render_markdown(result)
    no_parts = scale.scale_result(opts, {n: (_summary(n), 50.0, 6.0) for n in parts},
                                  command="swarm-bench scale")
    assert "per_prediction" not in no_parts["cpu_growth"]
