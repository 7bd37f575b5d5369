"""Recording a live Zenoh exchange to MCAP and replaying it (in-process and onto Zenoh)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader

from onboard import wire
from onboard.auth import SwarmKey
from onboard.recording import (
    ALIVE_SCHEMA_NAME,
    WIRE_SCHEMA_NAME,
    Recorder,
    ReplayPublisher,
    ReplayTransport,
    read_recording,
)
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, mesh_endpoints

pytestmark = pytest.mark.integration

KEY = SwarmKey(b"recording-test-key-0123456789")
SWARM = "rec"


class Collector:
    """Collects every consumed message of a bus, in order, as comparable tuples."""

    def __init__(self, bus: SwarmBus) -> None:
        self.items: list[tuple] = []
        self._lock = threading.Lock()
        for t in (wire.AgentState, wire.AdmmX, wire.AdmmDuals, wire.WorldMsg):
            bus.on(t, self._add)

    def _add(self, msg: object) -> None:
        parts = msg.duals if isinstance(msg, wire.AdmmDuals) else (msg,)
        arrays = tuple(
            getattr(part, f).tobytes()
            for part in parts
            for f in ("pos_m", "positions_m", "z_m", "lam")
            if isinstance(getattr(part, f, None), np.ndarray)
        )
        item = (
            type(msg).__name__,
            msg.sender,
            getattr(msg, "step", -1),
            getattr(msg, "iteration", -1),
            arrays,
        )
        with self._lock:
            self.items.append(item)

    def per_sender(self) -> dict[tuple[str, int], list[tuple]]:
        out: dict[tuple[str, int], list[tuple]] = defaultdict(list)
        for it in self.items:
            out[(it[0], it[1])].append(it)
        return dict(out)


def _until(cond, timeout_s: float) -> bool:
    """Poll ``cond`` (the recorder has no wait of its own) until it holds or ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def open_mesh(base: int, role) -> ZenohTransport:
    listen, connect = mesh_endpoints(base, 2, role)
    return ZenohTransport.open(listen=listen, connect=connect)


def live_exchange(base: int, path) -> tuple[Collector, object]:
    """Agents 0 and 1 exchange states and ADMM rounds; the ground station listens; all recorded."""
    ta, tb, tg, tr = (
        open_mesh(base, 0),
        open_mesh(base, 1),
        open_mesh(base, "gs"),
        open_mesh(base, "recorder"),
    )
    recorder = Recorder(tr, SWARM, path)
    a, b = SwarmBus(ta, SWARM, 0, key=KEY), SwarmBus(tb, SWARM, 1, key=KEY)
    g = SwarmBus(tg, SWARM, wire.GROUND_ID, key=KEY)
    live = Collector(g)
    try:
        for bus in (a, b, g):
            bus.start()
        # everyone sees everyone (and the recorder) before the exchange starts
        for bus in (a, b, g):
            assert bus.wait_alive({0, 1, wire.GROUND_ID, "recorder"}, 10.0)
        for step in range(1, 6):
            for i, bus in ((0, a), (1, b)):
                bus.publish(
                    wire.AgentState(
                        i, 0.2 * step, np.array([step, i], float), np.zeros(2), "flying", step=step
                    )
                )
            for it in range(2):
                for i, bus in ((0, a), (1, b)):
                    bus.publish(
                        wire.AdmmX(
                            i, 0.2 * step, step, it, np.full((5, 2), 10 * step + it + i, float)
                        )
                    )
                assert not a.wait_admm_x(step, it, {1}, 2.0)[1]
                assert not b.wait_admm_x(step, it, {0}, 2.0)[1]
                for i, bus, sign in ((0, a, 1), (1, b, -1)):
                    dual = wire.AdmmDual(i, 1 - i, 0.2 * step, step, it,
                                         np.ones((5, 2)) * sign * step, np.zeros((5, 2)))
                    bus.publish(wire.AdmmDuals(i, 0.2 * step, step, it, (dual,)))
                assert not a.wait_admm_duals(step, it, {1}, 2.0)[1]
                assert not b.wait_admm_duals(step, it, {0}, 2.0)[1]
        # everything the agents sent reaches the ground station's and the recorder's sessions
        # (the duals bundles are broadcast: the ground station hears them too)
        sent = a.counters["sent"] + b.counters["sent"]
        assert g.wait_for(lambda: g.counters["received"] >= sent, 5.0)
        _until(lambda: recorder.counts().samples >= sent, 5.0)
        joined = recorder.counts().liveliness
        for bus in (a, b):
            bus.close()
        assert g.wait_gone({0, 1}, 3.0)
        # and the recorder has written both departures (its liveliness callback runs on its own
        # session's thread, which may come after the ground station's)
        assert _until(lambda: recorder.counts().liveliness >= joined + 2, 5.0)
    finally:
        for bus in (a, b, g):
            bus.close()
        counts = recorder.close()
        for t in (ta, tb, tg, tr):
            t.close()
    return live, counts


def test_recording_replays_into_in_process_consumer(tmp_path) -> None:
    path = tmp_path / "traffic.mcap"
    live, counts = live_exchange(17480, path)
    assert counts.samples >= 5 * 2 * 2 * 2 + 10
    assert counts.liveliness >= 4  # both agents (and the gs) joined; the agents left
    assert counts.dropped == 0

    # readable by the mcap library: one channel per key, our schemas, msgpack/json encodings
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert wire.key_admm_duals(SWARM, 0) in topics and wire.key_state(SWARM, 1) in topics
    schemas = {s.id: s for s in summary.schemas.values()}
    for c in topics.values():
        name = schemas[c.schema_id].name
        assert (c.message_encoding, name) in {
            ("msgpack", WIRE_SCHEMA_NAME),
            ("json", ALIVE_SCHEMA_NAME),
        }

    samples = list(read_recording(path))
    assert [s.log_time_ns for s in samples] == sorted(s.log_time_ns for s in samples)
    assert samples[0].t_s == 0.0

    # the replay consumer: a ground-station bus on the recording
    replay = ReplayTransport(path)
    g2 = SwarmBus(replay, SWARM, wire.GROUND_ID, key=KEY)
    replayed = Collector(g2)
    g2.start()
    replay.run()
    assert replay.remaining == 0
    # same decoded messages per sender and type, in the same order, as the live consumer saw
    assert replayed.per_sender() == live.per_sender()
    assert sorted(replayed.items) == sorted(live.items)
    assert not g2.drops("malformed") and not g2.drops("rejected_auth")
    # liveliness replays too: both agents joined and left
    assert g2.alive() == set()

    # replay is deterministic: a second replay yields the identical sequence
    replay2 = ReplayTransport(path)
    g3 = SwarmBus(replay2, SWARM, wire.GROUND_ID, key=KEY)
    again = Collector(g3)
    g3.start()
    replay2.run()
    assert again.items == replayed.items


def test_replay_publisher_onto_zenoh(tmp_path) -> None:
    path = tmp_path / "t.mcap"
    live, _ = live_exchange(17500, path)
    base = 17520
    # BLOCK, not DROP, under congestion (as swarm-gs replay opens it): the burst of a 20x replay
    # on a loaded machine must not lose what the test then counts
    pub_t = ZenohTransport.open(listen=mesh_endpoints(base, 0, "extra0")[0], connect=[],
                                lossless=True)
    sub_t = ZenohTransport.open(
        listen=mesh_endpoints(base, 0, "monitor")[0], connect=mesh_endpoints(base, 0, "extra0")[0]
    )
    consumer = SwarmBus(sub_t, SWARM, wire.GROUND_ID, key=KEY)
    got = Collector(consumer)
    consumer.start()
    try:
        probe = SwarmBus(pub_t, SWARM, 999, key=KEY)
        probe.start()
        assert consumer.wait_alive({999}, 10.0)  # the link is up before replay starts
        probe.close()
        assert consumer.wait_gone({999}, 5.0)
        t0 = time.monotonic()
        n = ReplayPublisher(path, pub_t, speed=20.0).run()
        assert n > 0
        expected = sum(len(v) for v in live.per_sender().values())
        assert consumer.wait_for(lambda: len(got.items) >= expected, 10.0)
        assert got.per_sender() == live.per_sender()
        duration = max(s.t_s for s in read_recording(path))
        assert time.monotonic() - t0 >= duration / 20.0 * 0.9
    finally:
        consumer.close()
        pub_t.close()
        sub_t.close()


def test_recorder_cli_stops_on_sigterm(tmp_path) -> None:
    base = 17540
    out = tmp_path / "cli.mcap"
    argv = [
        sys.executable,
        "-m",
        "onboard.recording",
        "--swarm-id",
        SWARM,
        "--out",
        str(out),
        "--zenoh-base-port",
        str(base),
        "--n-agents",
        "1",
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    listen, connect = mesh_endpoints(base, 1, 0)
    t = ZenohTransport.open(listen=listen, connect=connect)
    bus = SwarmBus(t, SWARM, 0)
    try:
        bus.start()
        assert bus.wait_alive({"recorder"}, 10.0), "recorder token not seen"
        for k in range(5):
            bus.publish(wire.AgentState(0, 0.0, np.zeros(2), np.zeros(2), "init", step=k))
        bus.close()  # the recorder also logs our token going away
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "recorder done" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        bus.close()
        t.close()
    samples = list(read_recording(out))
    steps = [wire.decode(s.payload).msg.step for s in samples if s.key == wire.key_state(SWARM, 0)]
    assert steps == [0, 1, 2, 3, 4]
    assert [s.alive for s in samples if s.key == wire.key_alive(SWARM, 0)][-1] is False
