"""A launcher run's recording describes itself: replays and the report take the scenario, the
swarm id and the key from the run folder, without ``--scenario`` (the tower mission that other
tests fly is reused)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from onboard.recording import read_recording_info
from onboard.scenario import load_scenario, scenario_to_toml

pytestmark = pytest.mark.sim


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                          timeout=180)


def test_the_recording_names_its_scenario(tower_mission):
    info = read_recording_info(tower_mission.out / "traffic.mcap")
    assert info is not None and info.swarm_id == "tower"
    assert info.vehicle_count == tower_mission.summary["n_agents"]
    assert info.seed == tower_mission.summary["seed"]
    base_port = tower_mission.summary["parameters"]["sim"]["base_port"]
    expected = load_scenario("tower", overrides=[f"sim.base_port={base_port}"])
    assert scenario_to_toml(info.scenario) == scenario_to_toml(expected)  # overrides applied


def test_replays_without_scenario_or_key(tower_mission, tmp_path):
    rec = tower_mission.out / "traffic.mcap"
    ok = _run("onboard.cli", "replay", str(rec), "--id", "2", "--verify")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "control updates match" in ok.stdout and "0 not in the recording" in ok.stdout
    assert "scenario 'tower' (6 vehicles, seed" in ok.stderr
    assert "authenticating with the run's key" in ok.stderr and "swarm.key" in ok.stderr

    # an explicit --scenario still wins, with a warning naming what differs
    other = _run("onboard.cli", "replay", str(rec), "--id", "2", "--verify", "--scenario", "paper")
    assert other.returncode == 1 and "MISMATCH" in other.stderr
    assert "--scenario paper differs from the recorded scenario 'tower' in" in other.stderr

    # the ground station's replay from the recording alone (no summary.json beside it)
    alone = tmp_path / "traffic.mcap"
    shutil.copy(rec, alone)
    gs = _run("groundstation.cli", "replay", str(alone), "--verify")
    assert gs.returncode == 0, gs.stdout + gs.stderr
    assert "replay verify: OK" in gs.stdout
