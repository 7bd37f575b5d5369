"""Whole missions: simulator + onboard processes + ground station + recorder, in lockstep."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from tests.sim.missions import fly

pytestmark = pytest.mark.sim


def _check_flown(m, *, expect_all: bool = True) -> None:
    s = m.summary
    assert s["collisions"] == [], f"collisions: {s['collisions']}\n{m.log_tail()}"
    if expect_all:
        assert s["success"] is True, f"mission failed: {s}\n{m.log_tail()}"
        assert m.exit_code == 0
        assert sorted(s["arrived"]) == list(range(s["n_agents"]))
    r = s["parameters"]["vehicles"]["radius_m"]
    assert s["min_separation_m"] >= 2 * r
    if s["min_obstacle_clearance_m"] is not None:
        assert s["min_obstacle_clearance_m"] > 0.0


def test_empty_four_vehicles_px4(tmp_path):
    m = fly(tmp_path / "run", "empty", "-n", "4", "--no-report")
    _check_flown(m)
    assert m.summary["splits"] == 0 and m.summary["merges"] == 0
    assert m.summary["late_ticks"] == [0, 0, 0, 0]
    # the formation arrives in shape: the paper's fitness stays small without obstacles
    assert m.summary["fitness_deg"] < 50.0 * m.summary["n_agents"]


def test_empty_four_vehicles_ardupilot(tmp_path):
    m = fly(tmp_path / "run", "empty", "-n", "4", "--no-report", "--set", "sim.autopilot=ardupilot")
    _check_flown(m)
    assert "GUIDED" in (tmp_path / "run" / "logs" / "onboard0.log").read_text() or \
        m.summary["success"]


def test_tower_splits_and_merges(tower_mission):
    m = tower_mission
    _check_flown(m)
    s = m.summary
    assert s["splits"] >= 1 and s["merges"] >= 1, s["events"]
    kinds = [e["kind"] for e in s["events"]]
    assert kinds.index("split") < len(kinds) - 1 - kinds[::-1].index("merge")
    assert (m.out / "trajectories.png").stat().st_size > 10_000
    assert (m.out / "traffic.mcap").stat().st_size > 10_000
    assert len(list(m.out.glob("vehicle*.tlog"))) == s["n_agents"]
    assert s["messages"]["dropped_link"] > 0  # the tower did block radio links
    assert s["realtime_factor"] and s["realtime_factor"] > 0


def test_lockstep_runs_are_repeatable(tower_mission, tower_mission_again):
    """The same flight from a mesh of peers and, the second time, through the run's Zenoh
    router with messages lost in the vehicles' own transports (and resent)."""
    a, b = tower_mission.summary, tower_mission_again.summary
    for key in ("success", "arrived", "collisions", "min_separation_m",
                "min_obstacle_clearance_m", "time_to_destination_s", "fitness_deg",
                "control_effort", "splits", "merges", "events", "formation_scale_min"):
        assert a[key] == b[key], f"{key}: {a[key]} != {b[key]}"
    assert tower_mission.ground_truth() == tower_mission_again.ground_truth()
    # what the second run went through: the router, and losses that the vehicles resent
    assert "router" not in a["cpu_s"] and b["cpu_s"]["router"] > 0
    assert (tower_mission_again.out / "logs" / "router.log").exists()
    lost = [int(n) for p in sorted((tower_mission_again.out / "logs").glob("onboard*.log"))
            for n in re.findall(r"fault injection: (\d+) of \d+", p.read_text())]
    assert len(lost) == a["n_agents"] and sum(lost) > 0, lost
    assert a["messages"]["resent"] == 0 and b["messages"]["resent"] > 0
    assert b["wait_timeouts"]["timed_out"] == 0 and b["late_ticks"] == a["late_ticks"]
    # lockstep: simulated time waits for every update, so no control step goes without one
    assert a["steps_skipped"] == b["steps_skipped"] == {"total": 0, "share": 0.0}


def test_corridor_squeezes_through(tmp_path):
    m = fly(tmp_path / "run", "corridor", "--no-report")
    _check_flown(m)
    assert m.summary["formation_scale_min"] < 0.8


def test_paper_experiment(tmp_path):
    """The paper's experiment: 12 vehicles squeeze through the corridor, dodge the crossing
    obstacle, split round the radio-blocking tower and merge again past it."""
    m = fly(tmp_path / "run", "paper", "--no-report", timeout_s=400.0)
    _check_flown(m)
    s = m.summary
    assert s["n_agents"] == 12
    assert s["splits"] >= 1 and s["merges"] >= 1, s["events"]
    assert s["formation_scale_min"] < 0.8
    split = next(e for e in s["events"] if e["kind"] == "split")
    assert len(split["groups"]) == 2 and all(len(g) >= 2 for g in split["groups"])
    assert s["messages"]["dropped_link"] > 0  # the tower cut links
    assert s["realtime_factor"] > 0 and s["cpu_s"]["total"] > 0
    # every vehicle reported where its CPU went; the planner's prediction is among the parts
    parts = s["cpu_by_part"]
    assert parts["vehicles"] == 12
    med = parts["median_ms_per_update"]
    assert 0 < med["core.predict"] < med["process"] and med["other_threads"] > 0
    # the crossing obstacle was met (some vehicle came within 2 m of its edge) and never touched
    from groundstation.allocator import point_rect_distance_m
    from onboard.scenario import load_scenario

    crossing = next(o for o in load_scenario("paper").obstacles_at_start() if o.name == "crossing")
    r = s["parameters"]["vehicles"]["radius_m"]
    gaps = [point_rect_distance_m((float(x), float(y)), crossing, float(t)) - r
            for t, _i, x, y, *_ in (ln.split(",") for ln in m.ground_truth())]
    assert 0.0 < min(gaps) < 2.0, min(gaps)
    assert s["control_compute_ms"]["median"] <= s["control_update_ms"]["median"]


def test_kill_one_vehicle_mid_flight(tmp_path):
    m = fly(tmp_path / "run", "tower", "--kill", "3@12", "--no-report")
    s = m.summary
    assert s["killed"] == [3]
    assert s["killed_at_s"] == {"3": pytest.approx(12.0)}  # lockstep: at the tick of its time
    assert s["collisions"] == [], s["collisions"]
    assert sorted(s["arrived"]) == [0, 1, 2, 4, 5], f"{s['arrived']}\n{m.log_tail()}"
    assert s["success"] is True and m.exit_code == 0


def test_a_ground_station_killed_and_restarted_in_lockstep_changes_nothing(tower_mission,
                                                                           tmp_path):
    """``--kill-gs 8:3``: the ground station is killed at the tick of 8 s and a new one started
    at 11 s; lockstep holds the clock until the new one is up, and its clock is the swarm's
    steps (not the wall clock), so it rebuilds the picture from every vehicle's view and the
    flight is the one without the fault, to the last digit, however long its start-up took."""
    m = fly(tmp_path / "run", "tower", "--kill-gs", "8:3", "--no-report")
    _check_flown(m)
    s = m.summary
    assert s["ground_station_fault"] == {"killed_at_s": pytest.approx(8.0),
                                         "restarted_at_s": pytest.approx(11.0)}
    assert (m.out / "logs" / "gs-restart.log").is_file()
    assert s["fitness_deg"] == tower_mission.summary["fitness_deg"]
    assert s["time_to_destination_s"] == tower_mission.summary["time_to_destination_s"]


def test_a_vehicle_whose_link_is_cut_holds_and_flies_on_when_it_is_back(tmp_path):
    """Vehicle 3's link to the router is cut at 10 s for 5 s (a TCP relay that closes it):
    it sees every other vehicle gone at once, holds, and flies on once it hears them again;
    the mission succeeds without contact."""
    m = fly(tmp_path / "run", "tower", "--blackout", "3@10+5", "--no-report")
    _check_flown(m)
    s = m.summary
    assert [b["agent"] for b in s["blackouts"]] == [3]
    b = s["blackouts"][0]
    # lockstep: cut and restored at the ticks of their times, whatever the machine's load
    assert b["cut_at_s"] == pytest.approx(10.0) and b["restored_at_s"] == pytest.approx(15.0)
    assert b["rejoined_at_s"] == pytest.approx(15.0)  # the clock held until it was heard again
    log3 = (m.out / "logs" / "onboard3.log").read_text()
    held = re.search(r"step (\d+): 5 vehicles gone at once", log3)
    back = re.search(r"step (\d+): heard \d+ % of the vehicles in radio reach again", log3)
    assert held and back, m.log_tail()
    ts = s["parameters"]["planner"]["ts_s"]
    assert b["cut_at_s"] <= int(held.group(1)) * ts <= b["cut_at_s"] + 0.5
    assert b["restored_at_s"] < int(back.group(1)) * ts < b["restored_at_s"] + 5.0
    for i in (0, 1, 2, 4, 5):  # one vehicle gone of five: no hold (until the run stops them)
        text = (m.out / "logs" / f"onboard{i}.log").read_text()
        steps = [int(k) for k in re.findall(r"step (\d+): \d+ vehicles gone at once", text)]
        assert all(k * ts > s["time_to_destination_s"] for k in steps), (i, steps)


def test_onboard_replay_verify(tower_mission, tmp_path):
    """Every vehicle's flight replays exactly, and a lockstep recording lacks nothing that a
    vehicle sent or used, however loaded the machine was (the transports are lossless)."""
    rec = tower_mission.out / "traffic.mcap"
    for i in range(tower_mission.summary["n_agents"]):
        ok = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(rec), "--id",
                             str(i), "--scenario", "tower", "--verify", "--log-level", "WARNING"],
                            capture_output=True, text=True, timeout=120)
        assert ok.returncode == 0, f"vehicle {i}:\n{ok.stdout}{ok.stderr}"
        m = re.search(r"(\d+) control updates match \((\d+) messages compared, (\d+) not in the "
                      r"recording", ok.stdout)
        assert m, ok.stdout
        updates, compared, missing = map(int, m.groups())
        assert updates > 50 and compared > updates and missing == 0, ok.stdout
    # an altered copy: one vehicle's recorded plan moved by 1 cm
    from tests.sim.mcap_edit import shift_one_plan

    bad = tmp_path / "altered.mcap"
    shutil.copy(rec, bad)
    shift_one_plan(rec, bad, sender=1, delta_m=0.01)
    res = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(bad), "--id", "1",
                          "--scenario", "tower", "--verify"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "MISMATCH" in res.stderr
