"""``swarm-gs record`` and ``swarm-gs replay`` (onto Zenoh) as processes against a live (fake)
swarm; the recording is read back, replayed, and what a subscriber receives is compared."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from collections import defaultdict

import numpy as np
import pytest

from onboard import wire
from onboard.recording import RECORDER_TOKEN, read_recording
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, endpoint
from tests.integration.gs_fake_swarm import FakeSwarm, SteppingSwarm, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PORT_SWARM = 17860
PORT_RECORDER = 17861
PORT_LISTENER = 17862
PORT_REPLAYER = 17863


def _cfg(tmp_path, name: str, listen: int, connect: int) -> str:
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps({
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{listen}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{connect}"]},
        "scouting": {"multicast": {"enabled": False}},
    }))
    return str(path)


def test_record_then_replay_onto_zenoh(tmp_path) -> None:
    sc = load_scenario("tower")
    n = sc.vehicles.count
    out = tmp_path / "traffic.mcap"
    swarm = FakeSwarm(sc, PORT_SWARM)
    base = sc.start_positions()
    stepper = SteppingSwarm(swarm, lambda k: ([list(range(n))],
                                              {i: p + np.array([0.1 * k, 0.0])
                                               for i, p in enumerate(base)}, 0), period_s=0.05)
    proc = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "record", "--scenario", "tower",
         "--out", str(out), "--zenoh-config", _cfg(tmp_path, "rec", PORT_RECORDER, PORT_SWARM)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # (a process that starts Python and Zenoh: 20 s were once not enough at a load of 28)
        assert swarm.t.wait_for_peers(1, 45.0), "the recorder never connected"
        # connected is not yet subscribed: the recorder declares its token after its
        # subscriptions, so once the swarm sees it every step published is recorded (in CI the
        # recording once began 9 of the 20 steps after the connection)
        assert swarm.bus.wait_alive({RECORDER_TOKEN}, 20.0), "the recorder never came up"
        k0 = stepper.k
        wait_until(lambda: stepper.k >= k0 + 20, 20.0, "twenty steps while recording")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
        assert proc.returncode == 0, stderr
        assert "recorded" in stdout
    finally:
        stepper.stop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        swarm.close()

    samples = list(read_recording(out))
    groups = {(s.key, wire.decode(s.payload).msg.step) for s in samples if s.key.endswith("/group")}
    assert len({k for k, _ in groups}) == n  # every vehicle's group channel
    assert sum(1 for s in samples if s.source == "liveliness") >= n
    steps_recorded = {step for _, step in groups}
    assert len(steps_recorded) >= 15

    # replay it onto Zenoh at 4x and receive it with a real SwarmBus
    lt = ZenohTransport.open(listen=[endpoint(PORT_LISTENER)])
    bus = SwarmBus(lt, sc.swarm_id, wire.GROUND_ID, subscribe_admm=False)
    got: dict[int, set[int]] = defaultdict(set)
    lock = threading.Lock()

    def on_group(m: wire.GroupReport) -> None:
        with lock:
            got[m.sender].add(m.step)

    bus.on(wire.GroupReport, on_group)
    bus.start()
    try:
        res = subprocess.run(
            [sys.executable, "-m", "groundstation.cli", "replay", str(out), "--scenario", "tower",
             "--speed", "4", "--zenoh-config",
             _cfg(tmp_path, "replay", PORT_REPLAYER, PORT_LISTENER)],
            capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert "replayed" in res.stdout
        last = max(steps_recorded)
        wait_until(lambda: all(last in got[i] for i in range(n)), 10.0, "the last recorded step")
        with lock:
            # everything after the first moments (while the sessions meet) arrives
            late = {s for s in steps_recorded if s >= min(steps_recorded) + 5}
            assert all(late <= got[i] for i in range(n))
    finally:
        bus.close()
        lt.close()
