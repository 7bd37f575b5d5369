"""Vehicles that start on the ground: ``swarm-sim launch --scenario tower --lockstep --set
sim.start_on_ground=true --cmd takeoff@2``. Until the command every vehicle stays disarmed where
it stands; then each arms, climbs through PX4's AUTO.TAKEOFF to the mission altitude (its
LOCAL_POSITION_NED, as the simulator sent it, in the vehicle's telemetry log), takes OFFBOARD
only up there, all at the same tick, and the mission succeeds without a collision.

The command is sent at its own time (``sim.command_lead_s = 0``), so it cannot reach the vehicles
before the tick of its step: the lockstep clock must hold there until every vehicle has answered
it, and every vehicle then leaves the ground at the same tick however loaded the machine."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest
from pymavlink import mavutil

from onboard.scenario import load_scenario

pytestmark = [pytest.mark.sim, pytest.mark.timeout(600)]

MAV_BASE, ZENOH_BASE = 16000, 16400  # this file's ports (below the ephemeral range)
PX4_MAIN_OFFBOARD = 6


@pytest.fixture(scope="module")
def ground_tower(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("takeoff") / "run"
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", "tower",
            "--lockstep", "--out", str(out), "--quiet", "--log-level", "WARNING",
            "--base-port", str(MAV_BASE), "--zenoh-base-port", str(ZENOH_BASE), "--no-report",
            "--set", "sim.start_on_ground=true", "--set", "sim.command_lead_s=0",
            "--cmd", "takeoff@2"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=500,
                          stdin=subprocess.DEVNULL)
    try:
        return out, json.loads((out / "summary.json").read_text())
    except OSError:
        pytest.fail(f"no summary.json; launcher said:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def _telemetry(tlog: Path) -> tuple[list[tuple[int, float]], int | None]:
    """(time_boot_ms, altitude [m]) of every LOCAL_POSITION_NED the vehicle sent, and the
    time_boot_ms of the first position after its first OFFBOARD heartbeat."""
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    positions: list[tuple[int, float]] = []
    offboard_seen, offboard_ms = False, None
    while (msg := log.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"])) is not None:
        if msg.get_type() == "HEARTBEAT":
            offboard_seen |= (msg.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        else:
            positions.append((int(msg.time_boot_ms), -float(msg.z)))
            if offboard_seen and offboard_ms is None:
                offboard_ms = int(msg.time_boot_ms)
    return positions, offboard_ms


def test_vehicles_take_off_to_the_mission_altitude_and_the_mission_succeeds(ground_tower) -> None:
    out, s = ground_tower
    assert s["success"], s["problems"]
    assert s["collisions"] == []
    assert s["arrived"] == list(range(s["n_agents"]))
    cmds = [e for e in s["events"] if e["kind"] == "command"]
    assert [(e["command"], e["step"]) for e in cmds] == [("takeoff", 10)]
    assert cmds[0]["acknowledged"] == list(range(s["n_agents"]))
    assert s["command_held_ticks"] >= 1 and s["commands_given_up"] == []
    alt = load_scenario("tower").vehicles.altitude_m
    climb_s = alt / 1.5  # PX4's takeoff speed in the simulator
    assert s["time_to_destination_s"] > 2.0 + climb_s + 15.0  # the mission flew after the climb
    starts, lift_offs = set(), set()
    for i in range(s["n_agents"]):
        positions, offboard_ms = _telemetry(out / f"vehicle{i}.tlog")
        ground = [a for ms, a in positions if 0 < ms <= 2000]
        assert ground and max(ground) == 0.0, f"vehicle {i} left the ground before the command"
        lift_offs.add(next(ms for ms, a in positions if a > 0.0))
        reached = [ms for ms, a in positions if a >= alt - 1e-9]
        assert reached, f"vehicle {i} never reached {alt} m"
        assert 2000 + 1000 * climb_s - 100 <= reached[0] <= 2000 + 1000 * climb_s + 1000
        # offboard only once up there, and the altitude kept until the arrival
        assert offboard_ms is not None and offboard_ms >= reached[0]
        flown = [a for ms, a in positions if reached[0] <= ms <= 1000 * s["time_to_destination_s"]]
        assert min(flown) == pytest.approx(alt)
        starts.add(offboard_ms)
    assert len(lift_offs) == 1, lift_offs  # every vehicle left the ground at the same tick
    assert len(starts) == 1, starts  # and took control at the same tick


def test_nothing_moves_or_arms_before_the_takeoff(ground_tower) -> None:
    out, _s = ground_tower
    rows = defaultdict(list)
    with (out / "ground_truth.csv").open() as fh:
        for r in csv.DictReader(fh):
            if float(r["t"]) <= 2.0:
                rows[int(r["id"])].append(r)
    assert rows
    for i, rs in rows.items():
        assert {r["armed"] for r in rs} == {"0"}, f"vehicle {i} armed before the command"
        assert len({(r["x"], r["y"]) for r in rs}) == 1, f"vehicle {i} moved on the ground"
