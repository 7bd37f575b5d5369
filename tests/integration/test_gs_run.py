"""``swarm-gs run`` as a process: answers a split over Zenoh and stops cleanly on signals."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from onboard.auth import SwarmKey
from onboard.scenario import load_scenario
from tests.integration.gs_fake_swarm import FakeSwarm, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PORT_SWARM = 17850
PORT_GS = 17851


@pytest.mark.parametrize(("sig", "signed"), [(signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["SIGTERM-unsigned", "SIGINT-signed"])
def test_run_answers_a_split_and_stops_on_signal(tmp_path, sig, signed) -> None:
    sc = load_scenario("tower")
    n = sc.vehicles.count
    cfg = tmp_path / "gs.json5"
    cfg.write_text(json.dumps({
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{PORT_GS}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT_SWARM}"]},
        "scouting": {"multicast": {"enabled": False}},
    }))
    key_args = ["--insecure"]
    key = None
    if signed:
        key_file = tmp_path / "swarm.key"
        key_file.write_text("00112233445566778899aabbccddeeff0123456789abcdef")
        key = SwarmKey.from_file(key_file)
        key_args = ["--key", str(key_file)]
    swarm = FakeSwarm(sc, PORT_SWARM, key=key)  # with a key it accepts only signed messages
    proc = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "run", "--scenario", "tower",
         "--zenoh-config", str(cfg), "--log-level", "INFO", "--resend-s", "0.3", *key_args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert swarm.t.wait_for_peers(1, 20.0), "the ground station never connected"
        pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([8.0, 0.0]))}
        left = [i for i in range(n) if pos[i][1] > 1e-9]
        right = [i for i in range(n) if i not in left]
        k = 0

        def answered() -> bool:
            # keep stepping (a controller that has just connected may miss a step's reports)
            nonlocal k
            swarm.step(k, [left, right], pos, 0)
            k += 1
            return all(swarm.count(i, 1) >= 1 for i in range(n))

        try:
            wait_until(answered, 20.0, "epoch 1 from swarm-gs run")
        except AssertionError:
            proc.kill()
            _out, err = proc.communicate(timeout=10)
            raise AssertionError(f"no epoch 1 after {k} steps; swarm-gs run said:\n{err}") from None
        assert all(swarm.latest(i).members == tuple(left if i in left else right) for i in range(n))
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "controller stopping: epoch 1" in err
        if signed:
            assert swarm.bus.counters["rejected_auth"].get("unsigned", 0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        swarm.close()
