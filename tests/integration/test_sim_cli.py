"""``swarm-sim run``: argument and scenario errors, run folder, and the world on Zenoh.

MAVLink base ports 15500-15590; Zenoh TCP ports 17690-17791 (agent 0 at 17690, the
simulator's listener at 17791, the ground-station slot 17790 stays unused).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from pymavlink import mavutil

from onboard import wire
from onboard.transport.zenoh_transport import ZenohTransport, endpoint
from sim_bridge.cli import main

pytestmark = pytest.mark.integration


def test_unknown_scenario_lists_builtins_and_exits_2(capsys):
    assert main(["run", "--scenario", "nope", "--no-zenoh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    for name in ("empty", "corridor", "tower", "paper"):
        assert name in err[0]


def test_invalid_scenario_file_names_the_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[vehicles]\ncount = 3\nmax_speed_mps = "fast"\n')
    assert main(["run", "--scenario", str(bad), "--no-zenoh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vehicles.max_speed_mps" in err[0] and str(bad) in err[0]
    assert main(["run", "--scenario", "empty", "--set", "sim.tick_s=7", "--no-zenoh"]) == 2
    assert "sim.tick_s" in capsys.readouterr().err
    assert main(["run", "--scenario", "empty", "--speed", "-1", "--no-zenoh"]) == 2
    assert "--speed" in capsys.readouterr().err


def test_run_writes_tlogs_and_ground_truth(tmp_path):
    out = tmp_path / "run"
    rc = main(["run", "--scenario", "corridor", "-n", "4", "--no-zenoh", "--duration", "1.0",
               "--speed", "4", "--out", str(out), "--base-port", "15500"])
    assert rc == 0
    for i in range(4):
        log = mavutil.mavlink_connection(str(out / f"vehicle{i}.tlog"))
        types = set()
        while (msg := log.recv_match()) is not None:
            types.add(msg.get_type())
            if msg.get_type() == "HEARTBEAT":
                assert msg.get_srcSystem() == i + 1
        assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SYS_STATUS"} <= types
    rows = (out / "ground_truth.csv").read_text().splitlines()
    assert rows[0] == "t,id,x,y,vx,vy,ax,ay,armed,mode"
    assert len(rows) > 1 + 4 * 15  # about 20 ticks of 4 vehicles
    assert (out / "collisions.json").exists()


def test_run_publishes_the_world_on_zenoh():
    got: list = []
    seen = threading.Event()

    def on_world(key: str, payload: bytes) -> None:
        try:
            got.append(wire.decode(payload))
            seen.set()
        except Exception as e:  # a decode failure fails the test below
            got.append(e)
            seen.set()

    sub = ZenohTransport.open(listen=[endpoint(17690)])
    try:
        sub.subscribe(wire.key_world("tower"), on_world)
        result: dict = {}

        def run() -> None:
            result["rc"] = main(["run", "--scenario", "tower", "-n", "1", "--duration", "1.5",
                                 "--zenoh-base-port", "17690", "--base-port", "15510"])

        thread = threading.Thread(target=run)
        thread.start()
        assert seen.wait(10.0), "no world message within 10 s"
        thread.join(20.0)
        assert result.get("rc") == 0
    finally:
        sub.close()
    decoded = got[0]
    assert not isinstance(decoded, Exception), decoded
    msg = decoded.msg
    assert isinstance(msg, wire.WorldMsg) and msg.sender == wire.SIM_ID
    assert len(msg.obstacles) == 1 and msg.obstacles[0].blocks_radio
    assert np.allclose(msg.obstacles[0].center_m, [14.0, 0.0])


def test_run_lockstep_starts_after_the_start_timeout(tmp_path):
    out = tmp_path / "ls"
    rc = main(["run", "--scenario", "empty", "-n", "2", "--lockstep", "--no-zenoh",
               "--set", "sim.start_timeout_s=0.2", "--duration", "0.5", "--speed", "2",
               "--out", str(out), "--base-port", "15520"])
    assert rc == 0
    rows = (out / "ground_truth.csv").read_text().splitlines()[1:]
    times = sorted({float(r.split(",")[0]) for r in rows})
    assert times[0] == 0.0 and times[-1] >= 0.45  # ticks of 0.05 s from t = 0
    assert all(r.split(",")[8] == "0" for r in rows)  # nobody armed
