"""``swarm-gs replay FILE --verify`` on recordings: a fresh one made here from a live controller
over Zenoh, any launcher recording kept in ``tests/data/``, and deliberately altered copies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from groundstation.cli import main
from groundstation.replay import recorded_assignments, verify_recording
from onboard import wire
from onboard.recording import SOURCE_LIVELINESS, Recorder, read_recording
from onboard.scenario import load_scenario
from onboard.transport.zenoh_transport import ZenohTransport, endpoint
from tests.integration.gs_fake_swarm import FakeSwarm, GroundStation, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PORT_SWARM = 17820
PORT_GS = 17821
PORT_REC = 17822
PORT_GS2 = 17823
DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A live run: vehicles split, apply, merge, apply; controller and recorder on Zenoh."""
    sc = load_scenario("tower")
    n = sc.vehicles.count
    path = tmp_path_factory.mktemp("rec") / "traffic.mcap"
    swarm = FakeSwarm(sc, PORT_SWARM)
    rec_t = ZenohTransport.open(listen=[endpoint(PORT_REC)], connect=[endpoint(PORT_SWARM)])
    recorder = Recorder(rec_t, sc.swarm_id, path)
    gs = GroundStation(sc, PORT_GS, PORT_SWARM, resend_s=0.3)
    try:
        assert gs.bus.wait_alive(set(range(n)), 10.0)
        assert rec_t.wait_for_peers(1, 10.0) and gs.t.wait_for_peers(1, 10.0)
        swarm.wait_ground()
        wait_until(lambda: recorder.counts().liveliness >= n, what="recorder sees the swarm")
        rng = np.random.default_rng(5)
        base = sc.start_positions()
        whole = [list(range(n))]
        k = 0

        def step(partition, shift_x, epochs):
            nonlocal k
            pos = {i: p + np.array([shift_x, 0.0]) + rng.normal(0, 0.05, 2)
                   for i, p in enumerate(base)}
            swarm.step(k, partition, pos, epochs)
            k += 1
            return pos

        step(whole, 0.0, 0)
        pos = step(whole, 4.0, 0)
        left = [i for i in range(n) if pos[i][1] > 0]
        right = [i for i in range(n) if pos[i][1] <= 0]
        step([left, right], 8.0, 0)
        wait_until(lambda: all(swarm.count(i, 1) for i in range(n)), what="epoch 1")
        step([left, right], 10.0, {i: int(i % 2 == 0) for i in range(n)})  # half applied
        wait_until(lambda: all(swarm.count(i, 1) >= 2 for i in range(1, n, 2)), what="re-send")
        step([left, right], 12.0, 1)
        step(whole, 20.0, 1)
        wait_until(lambda: all(swarm.count(i, 2) for i in range(n)), what="epoch 2")
        step(whole, 22.0, 2)
        wait_until(lambda: not gs.ctl.core.pending, what="acks")
        # every (vehicle, epoch) recorded before the station goes (a last re-send may be lost
        # when its session closes; the first copy is what counts)
        sent = {(a.receiver, a.epoch) for a in gs.ctl.published}
        wait_until(lambda: recorder.counts().per_kind.get("assign", 0) >= len(sent),
                   what="recorder has the first station's assignments")
        # the ground station restarts: the new one rebuilds epoch 2 and answers the next split
        changes = recorder.counts().liveliness
        gs.close()
        swarm.wait_ground(alive=False)
        gs = GroundStation(sc, PORT_GS2, PORT_SWARM, resend_s=0.3)
        assert gs.bus.wait_alive(set(range(n)), 10.0) and gs.t.wait_for_peers(1, 10.0)
        swarm.wait_ground()
        # (its token went and came back before it hears anything, as in the recording's order)
        wait_until(lambda: recorder.counts().liveliness >= changes + 2, what="restart recorded")
        step(whole, 24.0, 2)
        wait_until(lambda: gs.ctl.core.stats.steps_complete >= 1, what="rebuild")
        step([left, right], 26.0, 2)
        wait_until(lambda: all(swarm.count(i, 3) for i in range(n)), what="epoch 3")
        step([left, right], 28.0, 3)
        wait_until(lambda: not gs.ctl.core.pending, what="acks of epoch 3")
        sent |= {(a.receiver, a.epoch) for a in gs.ctl.published}
        wait_until(lambda: recorder.counts().per_kind.get("assign", 0) >= len(sent),
                   what="recorder has every assignment")
    finally:
        gs.close()
        recorder.close()
        rec_t.close()
        swarm.close()
    return path


def _write_samples(samples, path: Path) -> None:
    """Write recorded samples to a new MCAP file (one channel per key)."""
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        schema = w.register_schema("swarm-wire-v1", "jsonschema", b"{}")
        channels: dict[str, int] = {}
        for s in samples:
            if s.key not in channels:
                enc = "json" if s.source == SOURCE_LIVELINESS else "msgpack"
                channels[s.key] = w.register_channel(s.key, enc, schema, {"source": s.source})
            w.add_message(channels[s.key], log_time=s.log_time_ns, data=s.payload,
                          publish_time=s.log_time_ns)
        w.finish()


def _altered(src: Path, dst: Path, change) -> None:
    """Copy ``src`` changing the recorded assignments with ``change(a) -> a or None``."""
    out = []
    for s in read_recording(src):
        if "/gs/assign/" in s.key and s.source != SOURCE_LIVELINESS:
            dec = wire.decode(s.payload)
            new = change(dec.msg)
            if new is None:
                continue
            s = type(s)(s.t_s, s.key, wire.encode(new, seq=dec.seq), s.log_time_ns, s.source)
        out.append(s)
    _write_samples(out, dst)


def test_recording_holds_both_epochs(recording) -> None:
    got = recorded_assignments(read_recording(recording))
    assert {a.epoch for a in got} == {1, 2, 3}
    assert {a.receiver for a in got if a.epoch == 2} == set(range(6))
    assert {a.receiver for a in got if a.epoch == 3} == set(range(6))


def test_replay_verify_passes_on_the_recording(recording, capsys) -> None:
    assert main(["replay", str(recording), "--verify", "--scenario", "tower"]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "18 assignments" in out


def test_replay_verify_fails_on_an_altered_destination(recording, tmp_path, capsys) -> None:
    bad = tmp_path / "altered.mcap"

    def shift(a: wire.Assignment):
        if a.epoch == 2 and a.receiver == 3:
            return wire.Assignment(**{**a.__dict__, "destination_m": a.destination_m + np.array([0.0, 1e-3])})
        return a

    _altered(recording, bad, shift)
    assert main(["replay", str(bad), "--verify", "--scenario", "tower"]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH" in out and "epoch 2 vehicle 3" in out and "destination" in out


def test_replay_verify_fails_on_altered_members_or_missing_assignment(recording, tmp_path) -> None:
    sc = load_scenario("tower")
    bad = tmp_path / "members.mcap"
    _altered(recording, bad, lambda a: wire.Assignment(**{**a.__dict__, "members": (0, 1)})
             if a.epoch == 1 and a.receiver == 0 else a)
    res = verify_recording(bad, sc)
    assert not res.ok and "epoch 1 vehicle 0: members/group" in res.first_difference
    gone = tmp_path / "gone.mcap"
    _altered(recording, gone, lambda a: None if a.epoch == 1 and a.receiver == 5 else a)
    res = verify_recording(gone, sc)
    assert not res.ok and "epoch 1 vehicle 5" in res.first_difference
    assert "recording has no such assignment" in res.first_difference


def _launcher_recordings() -> list[Path]:
    return sorted(DATA.glob("**/traffic*.mcap")) if DATA.exists() else []


@pytest.mark.parametrize("path", _launcher_recordings() or [None], ids=lambda p: p.name if p else "none")
def test_replay_verify_on_kept_recordings(path, capsys) -> None:
    """Recordings kept in tests/data (made by the launcher); the scenario comes from the
    summary.json beside one, else from its swarm id."""
    if path is None:
        pytest.skip("no launcher recording in tests/data yet")
    assert recorded_assignments(read_recording(path)), f"{path}: no assignments recorded"
    assert main(["replay", str(path), "--verify"]) == 0, capsys.readouterr().out


def test_replay_verify_infers_the_scenario_from_the_swarm_id(recording, capsys) -> None:
    assert main(["replay", str(recording), "--verify"]) == 0  # swarm "tower" -> scenario tower
    assert "OK" in capsys.readouterr().out


def test_replay_verify_refuses_a_missing_file(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path / "nope.mcap"), "--verify"]) == 2
    assert "no such recording" in capsys.readouterr().err
