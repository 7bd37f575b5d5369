"""Stock MAVLink clients against the simulator: MAVSDK-Python and MAVProxy (headless).

Both are optional (the ``tools`` extra); each test skips when its package is missing.
MAVLink base ports 15610-15630; MAVSDK's gRPC server on 50072.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator

pytestmark = pytest.mark.integration


def test_mavsdk_arms_starts_offboard_and_flies_a_velocity():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        mavsdk = pytest.importorskip("mavsdk")
        from mavsdk.offboard import VelocityNedYaw

    # a longer offboard timeout: this test is about the client, and a starved client process on
    # a loaded machine must not trip the failsafe (tested elsewhere)
    sc = load_scenario("empty", count=2, overrides=("sim.offboard_timeout_s=2.0",))
    sim = Simulator(sc, lockstep=False, base_port=15610)
    sim.start()

    async def first(gen, cond=lambda x: True):
        async for item in gen:
            if cond(item):
                return item

    async def fly() -> tuple[float, str]:
        drone = mavsdk.System(port=50072)
        await drone.connect(system_address="udpin://0.0.0.0:15611")  # vehicle 1, system id 2
        await asyncio.wait_for(first(drone.core.connection_state(), lambda s: s.is_connected), 20)
        await drone.action.arm()
        await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await drone.offboard.start()
        x0 = float(sim.snapshot()[1].pos_m[0])
        await drone.offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        t_end = sim.time_s + 3.0
        while sim.time_s < t_end:  # follow the simulated clock, bounded by the wait below
            await asyncio.sleep(0.05)
        moved = float(sim.snapshot()[1].pos_m[0]) - x0
        mode = str(await asyncio.wait_for(first(drone.telemetry.flight_mode()), 5))
        await drone.offboard.stop()
        await drone.action.disarm()
        return moved, mode

    try:
        moved, mode = asyncio.run(asyncio.wait_for(fly(), 60))
        assert 2.4 < moved < 3.3, (moved, mode, sim.vehicle_counters(1))
        assert mode == "OFFBOARD"
        assert sim.counters.get("setpoints_refused", 0) == 0  # MAVSDK's type mask is accepted
        assert not sim.snapshot()[1].armed
    finally:
        sim.stop()


def test_mavproxy_attaches_headless_and_sees_the_vehicle(tmp_path):
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    sc = load_scenario("empty", count=1)
    sim = Simulator(sc, lockstep=False, base_port=15620)
    sim.start()
    out = tmp_path / "mavproxy.out"
    with out.open("w") as fh:
        proc = subprocess.Popen(
            [sys.executable, str(mavproxy), "--master=udpin:127.0.0.1:15620", "--daemon",
             f"--logfile={tmp_path / 'mavproxy.tlog'}"],
            cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 30.0
        text = ""
        while time.monotonic() < deadline:
            text = out.read_text(errors="replace")
            if "Detected vehicle 1:1" in text and "POSCTL" in text:
                break
            try:
                proc.wait(timeout=0.25)
                break  # it exited: fail below with its output
            except subprocess.TimeoutExpired:
                pass
        assert "Detected vehicle 1:1" in text, text[-2000:]
        assert "POSCTL" in text
        # it talks back: its heartbeats and requests reach the vehicle
        assert sim.wait_until(lambda: sim.vehicle_counters(0).get("rx", 0) >= 1, 10.0)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        sim.stop()
