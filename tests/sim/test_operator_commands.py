"""Operator commands in a lockstep flight: ``swarm-sim launch --cmd hold@8 --cmd resume@12`` on
``tower``. Every vehicle brakes to below 0.1 m/s within 1.5 s of the hold and stays there until
the resume; the mission then succeeds without a collision; the commands are in summary.json's
events and in the recording, and a replay of a vehicle through the hold matches."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from onboard.auth import SwarmKey
from onboard.recording import read_recording
from onboard.replay import load_recording, verify
from onboard.scenario import load_scenario

pytestmark = [pytest.mark.sim, pytest.mark.timeout(900)]  # lockstep flights: slow under load

MAV_BASE, ZENOH_BASE = 12000, 12200  # this file's ports


def _fly(out: Path, scenario: str, *extra: str) -> dict:
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", scenario,
            "--lockstep", "--out", str(out), "--quiet", "--log-level", "WARNING",
            "--base-port", str(MAV_BASE), "--zenoh-base-port", str(ZENOH_BASE), "--no-report",
            *extra]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600,
                          stdin=subprocess.DEVNULL)
    try:
        return json.loads((out / "summary.json").read_text())
    except OSError:
        pytest.fail(f"no summary.json; launcher said:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def _speeds(out: Path) -> dict[float, list[float]]:
    by_t: dict[float, list[float]] = defaultdict(list)
    with (out / "ground_truth.csv").open() as fh:
        for r in csv.DictReader(fh):
            by_t[float(r["t"])].append(math.hypot(float(r["vx"]), float(r["vy"])))
    return by_t


@pytest.fixture(scope="module")
def held_tower(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("hold") / "run"
    return out, _fly(out, "tower", "--cmd", "hold@8", "--cmd", "resume@12")


def test_hold_brakes_every_vehicle_and_the_mission_then_succeeds(held_tower) -> None:
    out, s = held_tower
    assert s["success"], s["problems"]
    assert s["collisions"] == []
    speeds = _speeds(out)
    held = [max(v) for t, v in speeds.items() if 8.0 + 1.5 <= t <= 12.0]
    assert held and max(held) < 0.1, f"fastest vehicle while held: {max(held):.3f} m/s"
    moving = [max(v) for t, v in speeds.items() if 7.0 <= t <= 8.0]
    assert max(moving) > 1.0  # it was flying when told to hold
    after = [max(v) for t, v in speeds.items() if 13.0 <= t <= 15.0]
    assert max(after) > 0.5  # and flies on after the resume


def test_commands_are_in_the_summary_and_the_recording(held_tower) -> None:
    out, s = held_tower
    cmds = [e for e in s["events"] if e["kind"] == "command"]
    assert [(e["command"], e["t"], e["step"]) for e in cmds] == [("hold", 8.0, 40),
                                                                 ("resume", 12.0, 60)]
    for e in cmds:
        assert e["acknowledged"] == list(range(s["n_agents"])) and e["missing"] == []
    assert s["messages"]["by_counter"]["commands.accepted"] == 2 * s["n_agents"]
    keys = {smp.key.rsplit("/", 2)[-1] for smp in read_recording(str(out / "traffic.mcap"))}
    assert {"cmd", "cmd_ack"} <= keys


def test_replay_through_the_hold_matches(held_tower) -> None:
    out, _s = held_tower
    key = SwarmKey.from_file(out / "swarm.key")
    rec = load_recording(str(out / "traffic.mcap"), 2, key=key)
    assert len(rec.commands) == 2
    compared, diff = verify(load_scenario("tower"), rec, tol=1e-6, max_steps=66)
    assert diff is None, str(diff)
    assert compared == 66


def test_goto_replans_to_the_new_goal_and_land_ends_disarmed(tmp_path) -> None:
    """``goto 30 8`` mid-flight: the controller's next epoch places the formation at the new
    goal, the swarm arrives there without a collision; ``land`` then: every vehicle holds,
    hands over to the autopilot's land mode and ends disarmed on the ground."""
    out = tmp_path / "run"
    s = _fly(out, "tower", "--cmd", "goto 30 8@10", "--cmd", "land@36")
    assert s["success"], s["problems"]
    assert s["collisions"] == []
    cmds = [e for e in s["events"] if e["kind"] == "command"]
    assert [e["command"] for e in cmds] == ["goto", "land"]
    assert all(e["missing"] == [] for e in cmds)
    assert s["disarmed_at_end"] == list(range(s["n_agents"]))
    final: dict[int, tuple[float, float, str]] = {}
    with (out / "ground_truth.csv").open() as fh:
        for r in csv.DictReader(fh):
            final[int(r["id"])] = (float(r["x"]), float(r["y"]), r["armed"])
    cx = sum(p[0] for p in final.values()) / len(final)
    cy = sum(p[1] for p in final.values()) / len(final)
    assert math.hypot(cx - 30.0, cy - 8.0) < 0.5, (cx, cy)
    assert {p[2] for p in final.values()} == {"0"}
