"""The monitor's command keys in a real terminal (tmux, 80x24): ``h`` sends hold to every vehicle
(command channels on Zenoh, as the onboard processes have) and the dashboard shows who
answered; ``l`` asks for a confirmation, ``y`` sends land."""

from __future__ import annotations

import os
import shutil
import sys

import pytest

from onboard.auth import SwarmKey, write_key_file
from tests.integration.gs_fake_swarm import wait_until
from tests.integration.test_gs_commands import vehicles
from tests.integration.test_gs_monitor import Tmux

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

BASE = 12700  # vehicles BASE + id, the monitor BASE + 103


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_monitor_hold_key_holds_every_vehicle(tmp_path) -> None:
    key_file = write_key_file(tmp_path / "swarm.key")
    with vehicles(range(3), SwarmKey.from_file(key_file), base=BASE) as chans:
        tmux = Tmux()
        cmd = (f"{sys.executable} -m groundstation.cli monitor --scenario tower -n 3 "
               f"--zenoh-base-port {BASE} --key {key_file} ; echo MONITOR-EXIT=$? ; sleep 60")
        tmux.start(f"cd {os.getcwd()} && TERM=xterm-256color {cmd}")
        try:
            tmux.wait_screen(lambda s: "h hold" in s, 30.0, "the command keys' help")
            tmux.keys("h")
            wait_until(lambda: all(ch.due(0) is not None for ch in chans.values()), 20.0,
                       "every vehicle to accept the hold")
            assert all(ch.due(0).kind == "hold" for ch in chans.values())
            screen = tmux.wait_screen(lambda s: "cmd hold: acked 3/3" in s, 15.0,
                                      "the answers on the dashboard")
            assert all(len(line) <= 80 for line in screen.splitlines())
            # land asks first; another key cancels, y sends
            tmux.keys("l")
            tmux.wait_screen(lambda s: "land every vehicle? y confirms" in s, 10.0, "the prompt")
            tmux.keys("n")
            tmux.wait_screen(lambda s: "cmd hold: acked 3/3" in s, 10.0, "the prompt gone")
            assert all(ch.due(0).kind == "hold" for ch in chans.values())
            tmux.keys("l")
            tmux.wait_screen(lambda s: "y confirms" in s, 10.0, "the prompt again")
            tmux.keys("y")
            tmux.wait_screen(lambda s: "cmd land: acked 3/3" in s, 15.0, "the land answers")
            assert all(ch.due(0).kind == "land" for ch in chans.values())
            tmux.keys("q")
            after = tmux.wait_screen(lambda s: "MONITOR-EXIT=" in s, 15.0, "the monitor to exit")
            assert "MONITOR-EXIT=0" in after
        finally:
            tmux.kill()
