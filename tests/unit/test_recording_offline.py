"""Recorder and replay without a network: a ReplayTransport as the live side."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from onboard import wire
from onboard.errors import ConfigError
from onboard.recording import (
    SOURCE_DECODED,
    SOURCE_LIVELINESS,
    Recorder,
    ReplayTransport,
    read_recording,
)
from onboard.transport.bus import SwarmBus

pytestmark = pytest.mark.unit


def test_recorder_json_mirror_and_replay_skip_it(tmp_path) -> None:
    live = ReplayTransport(samples=[])
    path = tmp_path / "r.mcap"
    rec = Recorder(live, "s", path, json_mirror=True)
    bus = SwarmBus(live, "s", 2)
    bus.start()
    bus.publish(wire.AgentState(2, 0.5, np.array([1.0, 2.0]), np.zeros(2), "flying", step=3))
    bus.publish(wire.AdmmX(2, 0.5, 3, 0, np.ones((4, 2))))
    live.publish(wire.key_state("s", 9), b"not msgpack")  # recorded raw, not mirrored
    bus.close()
    counts = rec.close()
    assert counts.samples == 3
    assert counts.liveliness >= 2  # the bus's own token, and the recorder's, came and went
    assert counts.per_kind == {"state": 2, "admm_x": 1, "alive": counts.liveliness}

    samples = list(read_recording(path))
    assert all(s.source != SOURCE_DECODED for s in samples)
    assert [s.key for s in samples if s.source != SOURCE_LIVELINESS] == [
        wire.key_state("s", 2),
        wire.key_admm_x("s", 2),
        wire.key_state("s", 9),
    ]
    mirrored = [s for s in read_recording(path, include_decoded=True) if s.source == SOURCE_DECODED]
    assert [s.key for s in mirrored] == [
        "decoded/" + wire.key_state("s", 2),
        "decoded/" + wire.key_admm_x("s", 2),
    ]
    doc = json.loads(mirrored[0].payload)
    assert doc["pos_m"] == [1.0, 2.0] and doc["step"] == 3 and doc["mode"] == "flying"
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {s.name for s in summary.schemas.values()} >= {"AgentState", "AdmmX", "swarm-wire-v1"}

    # the raw bytes replay, and the bad sample is counted as malformed by the consumer
    replay = ReplayTransport(path)
    g = SwarmBus(replay, "s", wire.GROUND_ID)
    g.start()
    replay.run()
    assert g.latest_states()[2].step == 3
    assert g.drops("malformed") == {"msgpack": 1}
    assert 2 not in g.alive()


def test_replay_transport_step_and_until(tmp_path) -> None:
    live = ReplayTransport(samples=[])
    path = tmp_path / "r.mcap"
    rec = Recorder(live, "s", path)
    for k in range(5):
        live.publish(
            wire.key_state("s", 1),
            wire.encode(wire.AgentState(1, k, np.zeros(2), np.zeros(2), "x", step=k), seq=k),
        )
    rec.close()
    replay = ReplayTransport(path)
    seen: list[int] = []
    replay.subscribe("swarm/s/agent/*/state", lambda key, p: seen.append(wire.decode(p).msg.step))
    n_alive = sum(1 for s in replay.samples if s.source == SOURCE_LIVELINESS)
    assert replay.run(until_s=-1.0) == 0
    while replay.step():
        pass
    assert seen == [0, 1, 2, 3, 4]
    assert replay.remaining == 0 and len(replay.samples) == 5 + n_alive


def test_unreadable_recording_is_a_config_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot open"):
        list(read_recording(tmp_path / "missing.mcap"))
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"definitely not mcap")
    with pytest.raises(ConfigError, match=r"bad\.mcap"):
        list(read_recording(bad))


def test_unfinished_recording_is_recovered_up_to_the_damage(tmp_path, caplog) -> None:
    live = ReplayTransport(samples=[])
    path = tmp_path / "full.mcap"
    rec = Recorder(live, "s", path)
    rng = np.random.default_rng(5)
    for k in range(6000):
        msg = wire.AgentState(1, float(k), rng.normal(size=2), np.zeros(2), "x", step=k)
        live.publish(wire.key_state("s", 1), wire.encode(msg, seq=k))
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"  # as if the recorder had been killed: no summary, torn chunk
    cut.write_bytes(data[: len(data) * 2 // 3])
    with caplog.at_level("WARNING", logger="onboard.recording"):
        steps = [
            wire.decode(s.payload).msg.step
            for s in read_recording(cut)
            if s.source != SOURCE_LIVELINESS
        ]
    assert 0 < len(steps) < 6000
    assert steps == list(range(len(steps)))  # an intact prefix, in order
    assert any("samples recovered" in r.getMessage() for r in caplog.records)
