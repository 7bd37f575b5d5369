"""``swarm-gs report`` on synthetic run folders (every part of the folder optional)."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from groundstation.cli import main
from groundstation.report import load_run, render_report, snapshot_times
from onboard import wire
from onboard.errors import ConfigError
from onboard.recording import Recorder, ReplayTransport
from onboard.scenario import load_scenario, scenario_to_dict

pytestmark = pytest.mark.unit

TS = 0.2


def synthetic_trajectory(sc, t_s: np.ndarray):
    """The paper's experiment, idealised: squeeze through the corridor, split around the tower
    (left half north of it... east side y > 0, right half y < 0), merge behind it."""
    n = sc.vehicles.count
    offs = sc.formation_offsets()
    speed = 1.5
    cx = np.minimum(speed * t_s, 60.0)  # (T,)
    squeeze = 1.0 - 0.55 * np.clip(1.0 - np.abs(cx - 16.0) / 6.0, 0.0, 1.0)  # corridor at x=16
    apart = np.clip(1.0 - np.abs(cx - 46.0) / 9.0, 0.0, 1.0) * 1.6  # tower at x=46
    pos = np.zeros((len(t_s), n, 2))
    for i in range(n):
        side = 1.0 if offs[i, 1] > 1e-9 or (abs(offs[i, 1]) <= 1e-9 and offs[i, 0] < 0) else -1.0
        pos[:, i, 0] = cx + offs[i, 0] * squeeze * (1.0 - 0.5 * apart / 1.6)
        pos[:, i, 1] = offs[i, 1] * squeeze * (1.0 - 0.5 * apart / 1.6) + side * apart * 2.5
    split_t, merge_t = (46.0 - 9.0 * 0.7) / speed, (46.0 + 9.0 * 0.7) / speed
    left = tuple(i for i in range(n) if offs[i, 1] > 1e-9 or (abs(offs[i, 1]) <= 1e-9 and offs[i, 0] < 0))
    right = tuple(i for i in range(n) if i not in left)
    return pos, split_t, merge_t, left, right


def make_run(tmp_path, parts=("summary", "ground_truth", "traffic")):
    sc = load_scenario("paper")
    n = sc.vehicles.count
    run = tmp_path / "run"
    run.mkdir()
    t = np.arange(0.0, 44.0, 0.1)
    pos, split_t, merge_t, left, right = synthetic_trajectory(sc, t)
    whole = tuple(range(n))

    def members(i: int, tt: float) -> tuple[int, ...]:
        if split_t <= tt < merge_t:
            return left if i in left else right
        return whole

    if "ground_truth" in parts:
        with (run / "ground_truth.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "id", "x", "y", "vx", "vy", "ax", "ay", "armed", "mode"])
            for k, tt in enumerate(t):
                for i in range(n):
                    w.writerow([f"{tt:.3f}", i, pos[k, i, 0], pos[k, i, 1], 0, 0, 0, 0, 1, "offboard"])
    if "summary" in parts:
        summary = {
            "scenario": "paper", "n_agents": n, "success": True, "arrived": list(range(n)),
            "collisions": [], "min_separation_m": 0.9, "min_obstacle_clearance_m": 0.4,
            "time_to_destination_s": None, "fitness_deg": 1234.5, "splits": 1, "merges": 1,
            "events": [{"t": split_t, "kind": "split", "groups": [list(right), list(left)]},
                       {"t": merge_t, "kind": "merge", "groups": [list(whole)]}],
            "parameters": scenario_to_dict(sc),
        }
        (run / "summary.json").write_text(json.dumps(summary))
    if "traffic" in parts:
        rt = ReplayTransport(samples=())
        rec = Recorder(rt, sc.swarm_id, run / "traffic.mcap")
        seq = [0]

        def pub(msg) -> None:
            seq[0] += 1
            rt.publish(wire.key_for(sc.swarm_id, msg), wire.encode(msg, seq=seq[0]))

        pub(wire.WorldMsg(sender=wire.SIM_ID, t_s=0.0, bottom_left_m=np.array(sc.world.bottom_left),
                          top_right_m=np.array(sc.world.top_right),
                          obstacles=sc.obstacles_at_start()))
        h = sc.planner.horizon
        for k in range(0, len(t) - 1, 2):  # every control step (0.2 s)
            tt = float(t[k])
            for i in range(n):
                m = members(i, tt)
                plan = pos[k + 1: k + 1 + 2 * h: 2, i]
                if len(plan) < 2:
                    plan = np.tile(pos[-1, i], (2, 1))
                pub(wire.AgentState(sender=i, t_s=tt, pos_m=pos[k, i], vel_mps=np.zeros(2),
                                    mode="flying", step=k // 2))
                pub(wire.GroupReport(sender=i, t_s=tt, step=k // 2, hclass=(), visible=m,
                                     members=m, group_id=min(m), epoch=0))
                pub(wire.Telemetry(
                    sender=i, t_s=tt, step=k // 2, mode="flying", pos_m=pos[k, i],
                    vel_mps=np.zeros(2), plan_m=plan, neighbours=(), group_id=min(m), epoch=0,
                    prediction_ms=1.0, coordination_ms=0.1, waiting_ms=0.1, update_ms=1.5,
                    primal_residual=0.0, dual_residual=0.0, fitness_deg=0.0,
                    solver_status="converged", slack=0.0, arrived=False, members=m))
        rec.close()
    return run, sc, split_t, merge_t


def test_report_from_full_run_folder(tmp_path, capsys) -> None:
    run, sc, split_t, merge_t = make_run(tmp_path)
    assert main(["report", str(run)]) == 0
    out = capsys.readouterr().out
    png = run / "trajectories.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "splits 1, merges 1" in out
    assert "summary.json" in out and "ground_truth" in out and "traffic.mcap" in out
    data = load_run(run)
    assert data.scenario is not None and data.scenario.name == "paper"
    assert len(data.paths) == sc.vehicles.count and len(data.plans) == sc.vehicles.count
    times = snapshot_times(data, 3)
    # a snapshot just after the split and one after the merge, as in the paper's figures
    assert any(split_t < tt < split_t + 2.0 for tt in times)
    assert any(merge_t < tt < merge_t + 2.0 for tt in times)


def test_report_from_traffic_only_derives_events_and_paths(tmp_path) -> None:
    run, sc, split_t, merge_t = make_run(tmp_path, parts=("traffic",))
    res = render_report(run, scenario=sc)
    assert res.png.exists()
    kinds = [e["kind"] for e in res.events]
    assert kinds == ["split", "merge"]
    assert abs(res.events[0]["t"] - split_t) <= 0.3 and abs(res.events[1]["t"] - merge_t) <= 0.3
    assert res.sources == ("traffic.mcap",)


def test_report_from_ground_truth_only(tmp_path) -> None:
    run, _sc, _s, _m = make_run(tmp_path, parts=("ground_truth",))
    res = render_report(run, out=tmp_path / "gt.png")
    assert (tmp_path / "gt.png").exists()
    assert res.snapshot_times_s == ()  # no plans: overview only
    assert any("min separation" in line for line in res.lines)


def test_report_refuses_an_empty_folder(tmp_path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="nothing to report"):
        load_run(empty)
    assert main(["report", str(empty)]) == 2
    assert "nothing to report" in capsys.readouterr().err


def test_report_names_a_bad_ground_truth_line(tmp_path) -> None:
    run, _sc, _s, _m = make_run(tmp_path, parts=("ground_truth",))
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    with (bad / "ground_truth.csv").open("a") as fh:
        fh.write("oops,0,1,2,0,0,0,0,1,offboard\n")
    with pytest.raises(ConfigError, match=r"ground_truth.csv: line \d+"):
        load_run(bad)


def test_report_reads_ground_truth_npz(tmp_path) -> None:
    run, sc, _s, _m = make_run(tmp_path, parts=("ground_truth",))
    data_csv = load_run(run, sc)
    rows = list(csv.DictReader((run / "ground_truth.csv").open()))
    np.savez(run / "ground_truth.npz", **{k: np.array([float(r[k]) for r in rows])
                                         for k in ("t", "id", "x", "y")})
    (run / "ground_truth.csv").unlink()
    data_npz = load_run(run, sc)
    assert sorted(data_npz.paths) == sorted(data_csv.paths)
    for i in data_csv.paths:
        assert np.allclose(data_npz.paths[i][1], data_csv.paths[i][1])


def test_groups_come_from_the_ground_station_assignments_when_recorded(tmp_path) -> None:
    from groundstation.report import members_at

    sc = load_scenario("tower")
    run = tmp_path / "gsrun"
    run.mkdir()
    rt = ReplayTransport(samples=())
    rec = Recorder(rt, sc.swarm_id, run / "traffic.mcap")
    pos = sc.start_positions()
    for seq, (k, view) in enumerate([(0, (0, 1, 2)), (5, (0, 1, 2, 3))], start=1):
        # vehicle 0 reports a one-sided view; the ground station decided (0, 1, 2) at t = 0.5
        m = wire.Telemetry(
            sender=0, t_s=k * TS, step=k, mode="flying", pos_m=pos[0], vel_mps=np.zeros(2),
            plan_m=np.tile(pos[0], (2, 1)), neighbours=(), group_id=0, epoch=1,
            prediction_ms=0.0, coordination_ms=0.0, waiting_ms=0.0, update_ms=0.0,
            primal_residual=0.0, dual_residual=0.0, fitness_deg=0.0, solver_status="ok",
            slack=0.0, arrived=False, members=view)
        rt.publish(wire.key_telemetry(sc.swarm_id, 0), wire.encode(m, seq=seq))
    a = wire.Assignment(sender=wire.GROUND_ID, t_s=0.5, receiver=0, epoch=1, group_id=0,
                        members=(0, 1, 2), destination_m=np.zeros(2), group_center_m=np.zeros(2),
                        offsets_m={1: np.ones(2), 2: np.ones(2)})
    rt.publish(wire.key_assign(sc.swarm_id, 0), wire.encode(a, seq=9))
    rec.close()
    data = load_run(run, sc)
    assert members_at(data, 0, 0.1) == tuple(range(6))  # before the first assignment: everyone
    assert members_at(data, 0, 1.0) == (0, 1, 2)  # the station's groups, not the view (0,1,2,3)
