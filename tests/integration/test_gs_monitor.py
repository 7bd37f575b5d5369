"""``swarm-gs monitor`` against a live (fake) swarm on Zenoh: the dashboard in a real terminal
(tmux, 80x24) read back from the screen, q and Ctrl-C quitting cleanly, and ``--once`` parsed."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from onboard import wire
from onboard.scenario import load_scenario
from tests.integration.gs_fake_swarm import FakeSwarm, SteppingSwarm

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PORT_SWARM = 17830
PORT_MONITOR = 17831
PORT_ONCE = 17832

ROW = re.compile(r"^\s*(\d+)\s+(\d+)\s+(flying)\s+(-?\d+\.\d)\s+(-?\d+\.\d)\s")


@pytest.fixture(scope="module")
def live_swarm():
    sc = load_scenario("tower")
    n = sc.vehicles.count
    swarm = FakeSwarm(sc, PORT_SWARM)
    base = sc.start_positions()
    left = [i for i in range(n) if base[i][1] > 1e-9]
    right = [i for i in range(n) if i not in left]

    def plan(k: int):
        pos = {i: p + np.array([0.1 * k, 0.0]) for i, p in enumerate(base)}
        return [left, right], pos, 1

    stepper = SteppingSwarm(swarm, plan, period_s=0.1)
    try:
        yield sc, left, right, swarm
    finally:
        stepper.stop()
        swarm.close()


def _zenoh_config(tmp_path, listen_port: int) -> str:
    cfg = {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{listen_port}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT_SWARM}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    path = tmp_path / f"zenoh-{listen_port}.json5"
    path.write_text(json.dumps(cfg))
    return str(path)


class Tmux:
    def __init__(self) -> None:
        self.socket = f"gs-test-{uuid.uuid4().hex[:8]}"
        self.session = "mon"

    def _run(self, *args: str) -> str:
        return subprocess.run(["tmux", "-L", self.socket, *args], check=True,
                              capture_output=True, text=True, timeout=10).stdout

    def start(self, command: str) -> None:
        self._run("new-session", "-d", "-s", self.session, "-x", "80", "-y", "24", command)

    def screen(self) -> str:
        return self._run("capture-pane", "-p", "-t", self.session)

    def keys(self, *keys: str) -> None:
        self._run("send-keys", "-t", self.session, *keys)

    def wait_screen(self, pred, timeout_s: float, what: str) -> str:
        deadline = time.monotonic() + timeout_s
        text = ""
        while time.monotonic() < deadline:
            text = self.screen()
            if pred(text):
                return text
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}; screen:\n{text}")

    def kill(self) -> None:
        subprocess.run(["tmux", "-L", self.socket, "kill-server"], capture_output=True, timeout=10)


def _rows(screen: str) -> dict[int, int]:
    out = {}
    for line in screen.splitlines():
        m = ROW.match(line)
        if m:
            out[int(m.group(1))] = int(m.group(2))
    return out


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
@pytest.mark.parametrize("quit_key", ["q", "C-c"])
def test_monitor_dashboard_in_a_terminal(live_swarm, tmp_path, quit_key) -> None:
    sc, left, right, swarm = live_swarm
    cfg = _zenoh_config(tmp_path, PORT_MONITOR)
    tmux = Tmux()
    cmd = (f"{sys.executable} -m groundstation.cli monitor --scenario tower --zenoh-config {cfg}"
           f" ; echo MONITOR-EXIT=$? ; stty -a | tr ' ;' '\\n\\n' | grep -x -- '-\\?icanon' ;"
           f" echo STTY-DONE ; sleep 60")
    env_cmd = f"cd {os.getcwd()} && TERM=xterm-256color {cmd}"
    tmux.start(env_cmd)
    try:
        screen = tmux.wait_screen(lambda s: len(_rows(s)) == sc.vehicles.count, 30.0,
                                  "a row per vehicle")
        rows = _rows(screen)
        assert sorted(rows) == list(range(sc.vehicles.count))
        for i in left:
            assert rows[i] == min(left)
        for i in right:
            assert rows[i] == min(right)
        assert "groups" in screen and "events" in screen
        assert f"{min(left)}: {','.join(map(str, left))}" in screen
        assert all(len(line) <= 80 for line in screen.splitlines())
        # an assignment from the ground station shows up as an event (monitor has its own id)
        for i in range(sc.vehicles.count):
            swarm.bus.publish(wire.Assignment(
                sender=wire.GROUND_ID, t_s=1.0, receiver=i, epoch=7, group_id=0,
                members=tuple(range(sc.vehicles.count)), destination_m=np.zeros(2),
                group_center_m=np.zeros(2), offsets_m={}))
        tmux.wait_screen(lambda s: "epoch 7 assigned" in s, 15.0, "the assignment event")
        tmux.keys(quit_key)
        after = tmux.wait_screen(lambda s: "STTY-DONE" in s, 15.0, "the monitor to exit")
        assert "MONITOR-EXIT=0" in after
        # the terminal is back in canonical (line) mode, not left in cbreak
        modes = [line.strip() for line in after.splitlines() if line.strip().endswith("icanon")]
        assert modes == ["icanon"], after
        # the alternate screen is gone: the dashboard is no longer on the terminal
        assert not _rows(after)
    finally:
        tmux.kill()


def test_monitor_once_prints_a_line_per_vehicle(live_swarm, tmp_path) -> None:
    sc, left, right, _swarm = live_swarm
    cfg = _zenoh_config(tmp_path, PORT_ONCE)
    res = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "monitor", "--once", "--scenario", "tower",
         "--zenoh-config", cfg, "--wait", "20"],
        capture_output=True, text=True, timeout=60,
    )
    assert res.returncode == 0, res.stderr
    lines = [line for line in res.stdout.splitlines() if line and not line.startswith("#")]
    parsed = {}
    for line in lines:
        m = re.match(r"^(\d+) group=(\d+) members=([\d,]+) mode=(\w+) pos=\((-?[\d.]+),(-?[\d.]+)\)",
                     line)
        assert m, line
        parsed[int(m.group(1))] = (int(m.group(2)), tuple(int(x) for x in m.group(3).split(",")))
    assert sorted(parsed) == list(range(sc.vehicles.count))
    for i, (gid, members) in parsed.items():
        expect = left if i in left else right
        assert gid == min(expect) and members == tuple(expect)
    assert any(line.startswith("# group") for line in res.stdout.splitlines())


def test_monitor_once_without_a_swarm_fails_clearly(tmp_path) -> None:
    cfg = tmp_path / "alone.json5"
    cfg.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:17833"]},
                               "scouting": {"multicast": {"enabled": False}}}))
    res = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "monitor", "--once", "--scenario", "tower",
         "--swarm-id", "nobody", "--zenoh-config", str(cfg), "--wait", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert res.returncode == 1
    assert "no vehicle of swarm nobody heard within 1 s" in res.stderr
