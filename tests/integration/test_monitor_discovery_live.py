"""``swarm-gs monitor --once`` without ``--scenario`` finds the swarm on a real Zenoh network:
two (fake) swarms publish there; the monitor refuses to guess between them, shows the one asked
for, with its built-in scenario when its swarm id names one, else with what it hears."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from onboard.scenario import load_scenario
from tests.integration.gs_fake_swarm import FakeSwarm, SteppingSwarm

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PORT_TOWER = 17870
PORT_LAB = 17871
PORT_MONITOR = 17872


@pytest.fixture(scope="module")
def two_swarms():
    tower = load_scenario("tower")
    lab = dataclasses.replace(load_scenario("empty", count=3), swarm_id="lab-2")
    swarms = [FakeSwarm(tower, PORT_TOWER), FakeSwarm(lab, PORT_LAB, connect=(PORT_TOWER,))]
    steppers = []
    for swarm in swarms:
        base = swarm.sc.start_positions()
        everyone = list(range(swarm.sc.vehicles.count))

        def plan(k: int, base=base, everyone=everyone):
            return [everyone], {i: p + np.array([0.1 * k, 0.0]) for i, p in enumerate(base)}, 0

        steppers.append(SteppingSwarm(swarm, plan, period_s=0.1))
    try:
        yield tower, lab
    finally:
        for s in steppers:
            s.stop()
        for s in swarms:
            s.close()


def _monitor(tmp_path, *extra: str) -> subprocess.CompletedProcess:
    cfg = tmp_path / "monitor.json5"
    cfg.write_text(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{PORT_MONITOR}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT_TOWER}", f"tcp/127.0.0.1:{PORT_LAB}"]},
        "scouting": {"multicast": {"enabled": False}},
    }))
    return subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "monitor", "--once", "--zenoh-config",
         str(cfg), "--wait", "20", *extra], capture_output=True, text=True, timeout=60)


def _vehicle_lines(stdout: str) -> list[int]:
    return sorted(int(m.group(1)) for line in stdout.splitlines()
                  if (m := re.match(r"^(\d+) group=\d+ members=[\d,]+ mode=flying pos=", line)))


def test_monitor_finds_the_swarm_or_asks_which(two_swarms, tmp_path) -> None:
    tower, lab = two_swarms
    both = _monitor(tmp_path)
    assert both.returncode == 2, both.stdout + both.stderr
    assert "2 swarms heard: lab-2 (3 vehicles), tower (6 vehicles): pass --swarm-id" in both.stderr

    res = _monitor(tmp_path, "--swarm-id", "tower")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("# swarm tower scenario tower ")
    assert _vehicle_lines(res.stdout) == list(range(tower.vehicles.count)), res.stdout + res.stderr
    assert "drawn with the built-in scenario 'tower'" in res.stderr

    res = _monitor(tmp_path, "--swarm-id", "lab-2")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("# swarm lab-2 scenario unknown ")
    assert _vehicle_lines(res.stdout) == list(range(lab.vehicles.count)), res.stdout + res.stderr
    assert "showing the 3 vehicles heard" in res.stderr

    gone = _monitor(tmp_path, "--swarm-id", "nobody", "--wait", "2")
    assert gone.returncode == 1
    assert "no vehicle of swarm nobody heard within 2 s" in gone.stderr  # the last --wait
