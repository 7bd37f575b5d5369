"""Foxglove live and recorded: ``swarm-gs foxglove`` beside a lockstep ``tower`` mission, read by
a client of the Foxglove WebSocket protocol, and the run's ``foxglove.mcap`` read with the
``mcap`` library; ``swarm-gs export-foxglove`` on the launcher recording kept in tests/data."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader

from groundstation.cli import main
from onboard import wire
from onboard.auth import SwarmKey, write_key_file
from onboard.recording import SOURCE_DATA, read_recording
from tests.foxglove_decode import SUBPROTOCOLS, FoxgloveClient, decode

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

MAV_BASE = 15740
ZENOH_BASE = 17700  # agents 17700.., gs 17800, sim 17801, recorder 17802, foxglove 17804
WS_PORT = 17890
N = 6  # the tower scenario's vehicles
DATA = Path(__file__).resolve().parents[1] / "data" / "gs_tower_lockstep"
TELEMETRY = {f"/vehicle/{i}/telemetry" for i in range(N)}


@dataclass
class Flight:
    out: Path
    key: SwarmKey
    rc: int
    channels: dict[int, dict]
    subprotocol: str | None
    received: list[tuple[str, int, dict]]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    """A lockstep tower mission with ``swarm-gs foxglove`` beside it and a client subscribed to
    the scene, the events and a vehicle's telemetry from before the start to the end."""
    tmp = tmp_path_factory.mktemp("foxglove")
    key_file = write_key_file(tmp / "swarm.key")
    out = tmp / "run"
    fox = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "foxglove", "--scenario", "tower",
         "--zenoh-base-port", str(ZENOH_BASE), "--port", str(WS_PORT), "--key", str(key_file),
         "--log-level", "WARNING"], stdin=subprocess.DEVNULL)
    launch = None
    client = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{WS_PORT}", timeout_s=30.0)
        assert client.wait_channels({"/scene", "/events", *TELEMETRY}, 20.0), client.channels
        for topic in ("/scene", "/events", "/vehicle/0/telemetry"):
            client.subscribe(topic)
        launch = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", "tower", "--lockstep",
             "--out", str(out), "--quiet", "--log-level", "WARNING", "--key", str(key_file),
             "--base-port", str(MAV_BASE), "--zenoh-base-port", str(ZENOH_BASE)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        received = []
        deadline = time.monotonic() + 200.0
        while launch.poll() is None and time.monotonic() < deadline:
            got = client.next_message(0.5)
            if got is not None:
                received.append(got)
        rc = launch.wait(10.0)
        while (got := client.next_message(1.0)) is not None:  # what was still in flight
            received.append(got)
        return Flight(out=out, key=SwarmKey.from_file(key_file), rc=rc,
                      channels=dict(client.channels), subprotocol=client.subprotocol,
                      received=received)
    finally:
        if client is not None:
            client.close()
        if launch is not None:
            _stop(launch)
        _stop(fox)


def test_live_server_advertises_the_swarm_topics_with_their_schemas(flight):
    assert flight.subprotocol in SUBPROTOCOLS
    by_topic = {c["topic"]: c for c in flight.channels.values()}
    assert by_topic["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert by_topic["/scene"]["encoding"] == "protobuf"
    assert by_topic["/events"]["schemaName"] == "foxglove.Log"
    for topic in TELEMETRY:
        ch = by_topic[topic]
        assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema")
        schema = json.loads(ch["schema"])
        assert {"speed_mps", "update_ms", "primal_residual", "dual_residual", "fitness_deg",
                "group_id", "epoch"} <= set(schema["properties"])


def test_live_scenes_show_every_vehicle_the_tower_and_the_split(flight):
    assert flight.rc == 0, "the mission failed"
    scenes = [m for topic, _, m in flight.received if topic == "/scene"]
    assert len(scenes) > 50
    full = []
    for s in scenes:
        ids = {e["id"] for e in s["entities"]}
        fresh = {e["id"] for e in s["entities"] if e["id"].startswith("vehicle/")
                 and e["spheres"][0]["color"]["a"] == 1.0}
        if fresh == {f"vehicle/{i}" for i in range(N)}:
            assert {"obstacle/0", "radio_links", "targets"} <= ids
            full.append(s)
    assert len(full) > 0.8 * len(scenes)
    tower = next(e for e in full[0]["entities"] if e["id"] == "obstacle/0")
    assert tower["cubes"][0]["pose"]["position"]["x"] == pytest.approx(14.0)
    events = [m["message"] for topic, _, m in flight.received if topic == "/events"]
    assert any(e.startswith("split") for e in events), events
    assert any(e.startswith("merge") for e in events), events
    assert any(e.startswith("epoch 1 assigned") for e in events), events
    tel = [m for topic, _, m in flight.received if topic == "/vehicle/0/telemetry"]
    assert len(tel) >= len(full) and all(m["vehicle"] == 0 for m in tel)
    assert max(m["speed_mps"] for m in tel) > 0.5


def _telemetry_steps(path: Path, key: SwarmKey | None) -> set[int]:
    steps = set()
    for s in read_recording(path):
        if s.source == SOURCE_DATA and s.key.endswith("/telemetry"):
            steps.add(wire.decode(s.payload, key=key).msg.step)
    return steps


def _read_foxglove(path: Path) -> tuple[dict[str, tuple[str, str]], dict[str, list]]:
    """topic -> (schema name, schema encoding); topic -> [(log time, decoded)]."""
    schemas: dict[str, tuple[str, str]] = {}
    messages: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            schemas[channel.topic] = (schema.name, schema.encoding)
            messages.setdefault(channel.topic, []).append(
                (message.log_time, decode(schema.name, schema.encoding, schema.data,
                                          message.data)))
    return schemas, messages


def _check_export(path: Path, steps: set[int], summary: dict) -> None:
    schemas, messages = _read_foxglove(path)
    assert schemas["/scene"] == ("foxglove.SceneUpdate", "protobuf")
    assert schemas["/events"] == ("foxglove.Log", "protobuf")
    for topic in TELEMETRY:
        assert schemas[topic] == ("swarm.VehicleTelemetry", "jsonschema")
    scenes = messages["/scene"]
    assert len(scenes) == len(steps)  # one scene per control step
    times = [t for t, _ in scenes]
    assert times == sorted(times) and len(set(times)) == len(times)
    for _, s in scenes:
        assert {f"vehicle/{i}" for i in range(N)} <= {e["id"] for e in s["entities"]}
    texts = [m["message"] for _, m in messages["/events"]]
    assert sum(t.startswith("split") for t in texts) == summary["splits"]
    assert sum(t.startswith("merge") for t in texts) == summary["merges"]


def test_the_run_folder_has_foxglove_mcap_with_one_scene_per_step(flight):
    summary = json.loads((flight.out / "summary.json").read_text())
    steps = _telemetry_steps(flight.out / "traffic.mcap", flight.key)
    _check_export(flight.out / "foxglove.mcap", steps, summary)


def test_export_foxglove_of_a_kept_recording(tmp_path, capsys):
    out = tmp_path / "foxglove.mcap"
    assert main(["export-foxglove", str(DATA / "traffic.mcap"), str(out)]) == 0
    steps = _telemetry_steps(DATA / "traffic.mcap", None)
    assert f"{len(steps)} scenes" in capsys.readouterr().out
    _check_export(out, steps, json.loads((DATA / "summary.json").read_text()))


def test_export_foxglove_refuses_a_missing_recording(tmp_path, capsys):
    missing = tmp_path / "none.mcap"
    assert main(["export-foxglove", str(missing), str(tmp_path / "out.mcap"),
                 "--scenario", "tower"]) == 2
    assert capsys.readouterr().err.startswith(f"swarm-gs export-foxglove: {missing}: ")
    assert not (tmp_path / "out.mcap").exists()


def test_export_foxglove_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    bad = tmp_path / "traffic.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert main(["export-foxglove", str(bad), str(tmp_path / "out.mcap"),
                 "--scenario", "tower"]) == 2
    assert f"{bad}: not a readable MCAP recording" in capsys.readouterr().err
    assert not (tmp_path / "out.mcap").exists()
