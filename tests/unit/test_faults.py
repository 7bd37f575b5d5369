"""``swarm-bench faults``: the cells, a cell's row from run summaries, and the documents."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from onboard.errors import ConfigError
from sim_bridge import faults
from sim_bridge.cli import build_launch_parser, launch_options
from sim_bridge.hostile import ATTACK_CLASSES
from sim_bridge.launcher import GsKillSpec, KillSpec, LaunchOptions, parse_kill_gs
from sim_bridge.linkcut import BlackoutSpec

pytestmark = pytest.mark.unit


def _cell(name: str) -> faults.Cell:
    return next(c for c in faults.cells() if c.name == name)


def _mission(cell: faults.Cell, key: Path | None = None) -> LaunchOptions:
    return faults.mission_options(cell, 2, Path("/tmp/x"), mavlink_base=23000,
                                  zenoh_base=24000, wall_timeout_s=300.0, key_file=key)


def test_cells_cover_the_campaign():
    cs = faults.cells()
    names = [c.name for c in cs]
    assert len(set(names)) == len(names)
    for sc in ("tower", "paper"):
        loss = [c for c in cs if c.scenario == sc and c.group == "loss"]
        assert [c.overrides for c in loss] == [(f"radio.loss_probability={p}",)
                                               for p in ("0", "0.1", "0.3", "0.5", "0.9", "0.999")]
        burst = _cell(f"{sc}-burst")
        assert set(burst.overrides) == {"radio.burst_loss_probability=0.1",
                                        "radio.mean_burst_length=5"}
    lat = [c for c in cs if c.group == "latency" and c.scenario == "tower"]
    assert len(lat) == 8
    assert _cell("paper-lat50-lockstep").lockstep
    assert _cell("paper-lat50-lockstep").overrides == ("radio.latency_s=0.05", "radio.jitter_s=0.02")
    assert {(c.overrides[0], c.lockstep) for c in lat} == {
        (f"radio.latency_s={s}", ls) for s in ("0", "0.05", "0.1", "0.2") for ls in (True, False)}
    assert all("radio.jitter_s=0.02" in c.overrides for c in lat)
    assert _cell("tower-kill1").kills == (KillSpec(3, 10.0),)
    assert len(_cell("tower-kill2").kills) == 2
    assert _cell("tower-gs-restart").gs_kill == GsKillSpec(8.0, 3.0)
    assert _cell("tower-blackout").blackouts == (BlackoutSpec(3, 10.0, 5.0),)
    assert [c.name for c in cs if c.blackouts] == [
        "tower-blackout", "paper-blackout", "paper-blackout-silent", "tower-blackout-silent-rt"]
    assert _cell("tower-blackout-silent-rt").blackouts[0].silent
    assert not _cell("tower-blackout-silent-rt").lockstep
    assert _cell("tower-hostile-open").hostile and not _cell("tower-hostile-open").keyed
    assert _cell("tower-hostile-key").hostile and _cell("tower-hostile-key").keyed
    # only the open swarm flies unauthenticated; the others with the run's own key or the
    # campaign's
    assert [c.name for c in cs if c.open_swarm] == ["tower-hostile-open", "tower-hostile-open-nf"]
    assert "forged" not in _cell("tower-hostile-open-nf").hostile_classes
    assert _cell("tower-hostile-open").hostile_classes == faults.ATTACK_CLASSES
    h = faults.hostile_argv(_cell("tower-hostile-open-nf"), 1, Path("/tmp/x"), zenoh_base=24400,
                            settings=faults.HostileSettings())
    assert h[h.index("--classes") + 1] == "random,bitflip,truncated,oversized,replay"
    assert all(c.lockstep for c in cs if c.group != "latency" and not c.name.endswith("-rt"))
    for sc in ("tower", "paper"):  # loss inside the vehicles' own transports, resent
        t = _cell(f"{sc}-transport1")
        assert t.group == "transport" and t.transport_loss == 0.01 and t.lockstep
        assert t.overrides == ("planner.lockstep_resend_s=0.5",)
    assert [c.name for c in cs if c.transport_loss] == ["tower-transport1", "paper-transport1"]


def test_every_mission_flies_in_wind_with_jittered_starts_on_its_own_ports():
    for c in faults.cells():
        key = Path("/tmp/k") if c.keyed else None
        m = _mission(c, key)
        assert m.overrides == (*faults.COMMON_OVERRIDES, *c.overrides)
        assert m.seed == 2 and m.base_port == 23000 and m.zenoh_base_port == 24000
        assert m.lockstep == c.lockstep and m.kills == c.kills and m.gs_kill == c.gs_kill
        assert m.blackouts == c.blackouts and (m.router or not c.blackouts)
        assert (m.key is not None) == c.keyed
        assert m.no_auth == c.open_swarm and ("--no-auth" in m.to_argv()) == c.open_swarm
        assert m.wall_timeout_s == 300.0 and m.quiet and not m.report
        assert m.transport_loss == c.transport_loss and m.router  # the run's router
    argv = _mission(_cell("tower-gs-restart")).to_argv()
    assert argv[argv.index("--kill-gs") + 1] == "8.0:3.0"
    with pytest.raises(ValueError, match="key file"):
        _mission(_cell("tower-hostile-key"))
    h = faults.hostile_argv(_cell("tower-hostile-open"), 1, Path("/tmp/x"), zenoh_base=24400,
                            settings=faults.HostileSettings(rate_hz=150.0, duration_s=40.0))
    assert h[h.index("--swarm-id") + 1] == "tower" and h[h.index("--agents") + 1] == "6"
    assert h[h.index("--zenoh-base-port") + 1] == "24400" and "--json" in h


def test_missions_fly_through_the_runs_router_unless_mesh():
    assert faults.parse_options([])[0].router
    opts = faults.parse_options(["--mesh"])[0]
    assert not opts.router
    m = faults.mission_options(_cell("tower-loss0"), 0, Path("/tmp/x"), mavlink_base=23000,
                               zenoh_base=24000, wall_timeout_s=300.0, key_file=None,
                               router=opts.router)
    assert "--mesh" in m.to_argv()


def test_select_cells_quick_named_and_unknown():
    assert faults.select_cells() == faults.cells()
    quick = faults.select_cells(quick=True)
    assert tuple(c.name for c in quick) == faults.QUICK_CELLS
    both = faults.select_cells(["paper-burst", "tower-loss0"])
    assert [c.name for c in both] == ["tower-loss0", "paper-burst"]  # campaign order
    with pytest.raises(ConfigError, match="nope"):
        faults.select_cells(["tower-loss0", "nope"])
    assert faults.FaultsOptions(quick=True, seeds=3).seed_list == (0,)
    assert faults.FaultsOptions(seeds=3).seed_list == (0, 1, 2)
    with pytest.raises(ConfigError):
        faults.FaultsOptions(jobs=0)
    with pytest.raises(ConfigError):
        faults.FaultsOptions(zenoh_base=65000)


def test_campaign_ports_are_refused_where_they_meet_the_ephemeral_range():
    # four port plans per job, each 20 MAVLink and 200 Zenoh ports wide
    opts = faults.FaultsOptions(jobs=2, mavlink_base=26000, zenoh_base=20000)
    assert opts.port_slots == 8
    assert opts.port_ranges() == (("--mavlink-base", 26000, 26159),
                                  ("--zenoh-base", 20000, 21599))
    assert faults.FaultsOptions(jobs=64).port_slots == faults.PORT_SLOTS
    opts.check_ports((32768, 60999))  # below: accepted
    opts.check_ports(None)  # unknown range: nothing to check
    with pytest.raises(ConfigError, match=r"--zenoh-base 20000: .*20000\.\.21599.*21000\.\.25999"):
        opts.check_ports((21000, 25999))
    high = faults.FaultsOptions(jobs=2, mavlink_base=26000, zenoh_base=30000)
    with pytest.raises(ConfigError, match="--zenoh-base 30000"):  # 30000..31599 meets 31000..
        high.check_ports((31000, 60999))
    with pytest.raises(ConfigError, match="--mavlink-base 26000"):
        opts.check_ports((26100, 60999))


def _summary(*, success: bool = True, sep: float = 1.5, clear: float = 0.2,
             t: float | None = 21.0, updates: int = 100, timed_out: int = 0,
             worst_ms: float = 150.0, collisions: int = 0, malformed: int = 0,
             rejected: int = 0, wall_s: float = 20.0) -> dict:
    return {"success": success, "n_agents": 6, "arrived": list(range(6)) if t else [],
            "killed": [], "collisions": [{"t": 1.0}] * collisions, "min_separation_m": sep,
            "min_obstacle_clearance_m": clear, "time_to_destination_s": t,
            "fitness_deg": 10000.0 + sep, "splits": 1, "merges": 1 if t else 0,
            "control_update_ms": {"median": 50.0, "p95": 90.0, "max": worst_ms},
            "wait_timeouts": {"updates": updates, "timed_out": timed_out, "threshold_ms": 3000.0},
            "messages": {"malformed": malformed, "rejected_auth": rejected},
            "sim_s": 90.0 if t is None else t, "wall_s": wall_s, "problems": []}


def _run(cell: str, seed: int, summary: dict | None, **kw) -> faults.RunResult:
    reason = faults.failure_reason(summary, 0 if summary and summary["success"] else 1,
                                   wall_timeout_s=300.0)
    return faults.RunResult(cell, seed, 0, 20.0 + seed, reason, summary, kw.get("hostile"))


def test_failure_reasons():
    assert faults.failure_reason(_summary(), 0, wall_timeout_s=300.0) is None
    r = faults.failure_reason(_summary(success=False, collisions=2), 1, wall_timeout_s=300.0)
    assert r == "2 collision(s)"
    r = faults.failure_reason(_summary(success=False, t=None), 1, wall_timeout_s=300.0)
    assert r == "not arrived (0/6 live vehicles at 90 s)"
    r = faults.failure_reason(_summary(success=False, t=None, wall_s=301.0), 1,
                              wall_timeout_s=300.0)
    assert r.startswith("hit the wall-clock cap (300 s); not arrived")
    # the swarm arrived, one vehicle short of its slot
    short = dict(_summary(success=False), arrived=[1, 2, 3, 4, 5], sim_s=28.2)
    assert faults.failure_reason(short, 1, wall_timeout_s=300.0) == \
        "not arrived (5/6 live vehicles at 28 s)"
    assert "no summary.json" in faults.failure_reason(None, -9, wall_timeout_s=300.0)
    assert "killed" in faults.failure_reason(None, -9, wall_timeout_s=300.0, killed_at_cap=True)


def test_cell_row_aggregates_the_runs_of_a_cell():
    cell = _cell("tower-loss30")
    runs = [
        _run(cell.name, 0, dict(_summary(sep=1.4, t=20.0, timed_out=2, worst_ms=300.0),
                                steps_skipped={"total": 7, "share": 0.05})),
        _run(cell.name, 1, _summary(sep=0.9, clear=0.1, t=24.0, worst_ms=120.0)),
        _run(cell.name, 2, _summary(success=False, sep=1.1, t=None, timed_out=8,
                                    collisions=1, malformed=3)),
        _run(cell.name, 3, None),
    ]
    row = faults.cell_row(cell, runs)
    assert row["runs"] == 4 and row["successes"] == 2 and row["success_rate"] == 0.5
    assert row["seeds"] == [0, 1, 2, 3]
    assert row["collisions"] == 1 and row["runs_with_collisions"] == 1
    assert row["min_separation_m"] == 0.9 and row["min_obstacle_clearance_m"] == 0.1
    assert row["arrived_runs"] == 2
    assert row["time_to_destination_s"] == {"median": 22.0, "max": 24.0}
    assert row["worst_update_ms"] == 300.0
    assert row["timeout_share"] == pytest.approx(10 / 300)
    assert row["steps_skipped"] == 7  # an older summary without the count: none
    assert row["splits"] == 1.0 and row["merges"] == pytest.approx(2 / 3)
    assert row["malformed"] == 3 and row["hostile_sent"] == {}
    assert [f["seed"] for f in row["failures"]] == [2, 3]
    assert "collision" in row["failures"][0]["reason"]
    assert "no summary.json" in row["failures"][1]["reason"]


def test_cell_row_of_a_hostile_cell_sums_what_the_peer_sent():
    cell = _cell("tower-hostile-key")
    sent = dict.fromkeys(ATTACK_CLASSES, 10)
    runs = [_run(cell.name, s, _summary(rejected=40, malformed=20), hostile={"sent": sent})
            for s in range(2)]
    row = faults.cell_row(cell, runs)
    assert row["hostile_sent"] == dict.fromkeys(ATTACK_CLASSES, 20)
    assert row["rejected_auth"] == 80 and row["malformed"] == 40
    assert row["telemetry_duplicates"] is None and row["arrival_claims_refuted"] is None
    # the launcher's verdicts, per vehicle in each summary, summed over the runs
    runs = [_run(cell.name, s, dict(_summary(), telemetry_duplicates={"0": 2, "3": s},
                                    arrival_claims_refuted={} if s else {"1": 4}))
            for s in range(2)]
    row = faults.cell_row(cell, runs)
    assert row["telemetry_duplicates"] == 5 and row["arrival_claims_refuted"] == 4
    # without the launcher's wait counter and update maximum: no share, the p95 instead
    bare = _summary()
    del bare["wait_timeouts"]
    del bare["control_update_ms"]["max"]
    row = faults.cell_row(cell, [_run(cell.name, 0, bare)])
    assert row["timeout_share"] is None and row["worst_update_ms"] == 90.0


def _result(tmp_runs: dict[str, list[faults.RunResult]]) -> dict:
    todo = faults.select_cells(list(tmp_runs))
    return faults.campaign_result(todo, tmp_runs, opts=faults.FaultsOptions(), command="cmd",
                                  wall_s=123.0)


def test_documents_markdown_json_and_picture(tmp_path):
    hostile = {"sent": dict.fromkeys(ATTACK_CLASSES, 7)}
    results = {
        "tower-loss0": [_run("tower-loss0", s, _summary()) for s in range(3)],
        "tower-lat200-rt": [_run("tower-lat200-rt", 0, _summary(success=False, t=None))],
        "tower-hostile-open": [_run("tower-hostile-open", 0, _summary(malformed=5),
                                    hostile=hostile)],
    }
    result = _result(results)
    faults.write_documents(result, tmp_path / "docs")
    data = json.loads((tmp_path / "docs" / "faults.json").read_text())
    assert [r["cell"] for r in data["cells"]] == ["tower-loss0", "tower-lat200-rt",
                                                  "tower-hostile-open"]
    assert data["seeds"] == [0, 1, 2] and data["wall_s"] == 123.0
    assert data["common_overrides"] == list(faults.COMMON_OVERRIDES)
    md = (tmp_path / "docs" / "faults.md").read_text()
    assert md == faults.render_markdown(data)
    assert "| `tower-loss0` | 0 % independent loss | 3/3 | 0 | 1.50 | 0.20 | 21.0 (max 21.0) |" in md
    assert "- `tower-lat200-rt` seed 0: not arrived (0/6 live vehicles at 90 s)" in md
    assert "vehicles.start_jitter_m=0.2" in md and "sim.disturbance_std_mps2=0.3" in md
    assert "| `tower-hostile-open` | 7 | 7 | 7 | 7 | 7 | 7 | 5 | 0 | - | - |" in md  # no counts
    png = (tmp_path / "docs" / "faults.png").read_bytes()
    assert png.startswith(b"\x89PNG")


def test_render_only_rebuilds_the_documents_from_run_folders(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in range(2):
        r = _run("tower-kill1", seed, _summary(sep=1.0 + seed))
        folder = runs / "tower-kill1" / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps(r.summary))
        if seed == 0:  # one with the campaign's record, one with the summary alone
            (folder / "run.json").write_text(json.dumps(r.record()))
    out = tmp_path / "docs"
    code = faults.main(["--render-only", "--cells", "tower-kill1,tower-kill2", "--runs", str(runs),
                        "--out", str(out)])
    assert code == 0
    data = json.loads((out / "faults.json").read_text())
    assert [r["cell"] for r in data["cells"]] == ["tower-kill1"]
    assert data["cells"][0]["seeds"] == [0, 1] and data["cells"][0]["min_separation_m"] == 1.0
    assert "render-only" in data["command"]
    assert "tower-kill1" in capsys.readouterr().out
    # beside an earlier campaign: its successes and collisions per cell
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"command": "swarm-bench faults", "cells": [
        {"cell": "tower-kill1", "successes": 0, "runs": 3, "collisions": 2}]}))
    assert faults.main(["--render-only", "--cells", "tower-kill1", "--runs", str(runs),
                        "--out", str(out), "--baseline", str(base)]) == 0
    md = (out / "faults.md").read_text()
    assert "baseline: success (collisions) |" in md and "| 0/3 (2) |" in md
    assert "*baseline*: the same cell in `base.json`" in md
    base.write_text("[]")
    assert faults.main(["--render-only", "--cells", "tower-kill1", "--runs", str(runs),
                        "--out", str(out), "--baseline", str(base)]) == 2
    assert faults.main(["--render-only", "--cells", "tower-kill2", "--runs", str(runs),
                        "--out", str(out)]) == 2


def test_list_names_every_cell(capsys):
    assert faults.main(["--list"]) == 0
    listed = [ln.split()[0] for ln in capsys.readouterr().out.splitlines()]
    assert listed == [c.name for c in faults.cells()]
    assert faults.main(["--cells", "nope", "--list"]) == 2


def test_the_launcher_flag_that_kills_and_restarts_the_ground_station():
    o = launch_options(build_launch_parser().parse_args(["--kill-gs", "8:3"]))
    assert o.gs_kill == GsKillSpec(8.0, 3.0)
    assert launch_options(build_launch_parser().parse_args(o.to_argv())) == o
    assert parse_kill_gs("5") == GsKillSpec(5.0, None)
    for bad in ("x:1", "-1", "3:inf"):
        with pytest.raises(ConfigError, match="--kill-gs"):
            parse_kill_gs(bad)
    with pytest.raises(ValueError, match="gs_kill="):
        LaunchOptions(gs_kill=GsKillSpec(1.0), ground_station=False)


def test_resume_flies_only_the_missions_not_flown_to_their_end(tmp_path, monkeypatch):
    """--resume keeps a mission that ended by itself (a success or a real failure) and flies
    again the missing ones and those stopped at the wall-clock cap of a loaded machine."""
    runs = tmp_path / "runs"
    kept = {0: _run("tower-kill1", 0, _summary()),  # arrived
            1: _run("tower-kill1", 1, _summary(success=False, collisions=1)),  # failed for real
            2: _run("tower-kill1", 2, _summary(success=False, t=None, wall_s=301.0))}  # capped
    assert kept[0].flown_to_end() and kept[1].flown_to_end() and not kept[2].flown_to_end()
    for seed, r in kept.items():
        folder = runs / "tower-kill1" / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps(r.summary))
        (folder / "run.json").write_text(json.dumps(r.record()))
    flown = []

    def fake_fly(cell, seed, out, **kw):
        flown.append((cell.name, seed))
        return _run(cell.name, seed, _summary(sep=2.0))

    monkeypatch.setattr(faults, "fly", fake_fly)
    monkeypatch.setattr(faults, "ephemeral_port_range", lambda: None)  # whatever this kernel's
    opts = faults.FaultsOptions(out=tmp_path / "docs", runs=runs, seeds=4, jobs=1, resume=True)
    results = faults.run_campaign(faults.select_cells(["tower-kill1"]), opts)
    assert sorted(flown) == [("tower-kill1", 2), ("tower-kill1", 3)]
    by_seed = {r.seed: r for r in results["tower-kill1"]}
    assert sorted(by_seed) == [0, 1, 2, 3]
    assert by_seed[1].reason == "1 collision(s)" and by_seed[2].reason is None
    # without --resume every mission is flown again
    flown.clear()
    faults.run_campaign(faults.select_cells(["tower-kill1"]),
                        faults.FaultsOptions(out=tmp_path / "docs", runs=runs, seeds=2, jobs=1))
    assert sorted(flown) == [("tower-kill1", 0), ("tower-kill1", 1)]
    assert faults.parse_options(["--resume"])[0].resume


def test_set_overrides_every_mission_after_the_cells_own_and_is_recorded(tmp_path, monkeypatch):
    opts = faults.parse_options(["--set", "planner.burst_receive=true",
                                 "--set", "planner.max_iterations=4"])[0]
    assert opts.overrides == ("planner.burst_receive=true", "planner.max_iterations=4")
    cell = _cell("tower-transport1")
    m = faults.mission_options(cell, 0, Path("/tmp/x"), mavlink_base=23000, zenoh_base=24000,
                               wall_timeout_s=300.0, key_file=None, extra=opts.overrides)
    assert m.overrides == (*faults.COMMON_OVERRIDES, *cell.overrides, *opts.overrides)
    argv = m.to_argv()
    assert argv[argv.index("planner.burst_receive=true") - 1] == "--set"
    # a key no scenario has is refused before anything flies, naming the key
    monkeypatch.setattr(faults, "ephemeral_port_range", lambda: None)
    flown = []
    monkeypatch.setattr(faults, "fly", lambda *a, **kw: flown.append(a))
    bad = faults.FaultsOptions(out=tmp_path / "docs", runs=tmp_path / "runs", seeds=1, jobs=1,
                               overrides=("planner.no_such_key=1",))
    with pytest.raises(ConfigError, match="no_such_key"):
        faults.run_campaign(faults.select_cells(["tower-loss0"]), bad)
    assert flown == []
    # --resume keeps only the missions flown with the same overrides
    runs = tmp_path / "runs2"
    folder = runs / "tower-loss0" / "seed0"
    folder.mkdir(parents=True)
    old = _run("tower-loss0", 0, _summary())
    (folder / "summary.json").write_text(json.dumps(old.summary))
    (folder / "run.json").write_text(json.dumps(old.record()))
    assert faults.load_run(_cell("tower-loss0"), folder, wall_timeout_s=300.0).overrides == ()
    refly = []

    def fake_fly(cell, seed, out, **kw):
        refly.append((cell.name, seed, kw["opts"].overrides))
        return faults.RunResult(cell.name, seed, 0, 1.0, None, _summary(),
                                overrides=kw["opts"].overrides)

    monkeypatch.setattr(faults, "fly", fake_fly)
    burst = faults.FaultsOptions(out=tmp_path / "docs", runs=runs, seeds=1, jobs=1, resume=True,
                                 overrides=("planner.burst_receive=true",))
    results = faults.run_campaign(faults.select_cells(["tower-loss0"]), burst)
    assert refly == [("tower-loss0", 0, ("planner.burst_receive=true",))]
    doc = faults.campaign_result(faults.select_cells(["tower-loss0"]), results, opts=burst,
                                 command="swarm-bench faults --set planner.burst_receive=true",
                                 wall_s=1.0)
    assert doc["overrides"] == ["planner.burst_receive=true"]
    assert "`--set planner.burst_receive=true`" in faults.render_markdown(doc)
