"""swarm-bench receive: a recorded flight's inbound messages of one vehicle, fed through its
bus in process (the samples here are made up, a recording's worth of three vehicles)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError
from onboard.recording import SOURCE_LIVELINESS, RecordedSample
from onboard.scenario import load_scenario
from onboard.transport import receive_bench

pytestmark = pytest.mark.unit

SC = load_scenario("empty", count=3)
KEY = SwarmKey(b"receive-bench-test-key-0123456789", origin="test")
H = SC.planner.horizon + 1


def _flight(steps: int = 5) -> list[RecordedSample]:
    """Vehicles 0-2 of ``SC`` at their start positions for ``steps`` control updates."""
    out: list[RecordedSample] = []
    seq = {0: 0, 1: 0, 2: 0}
    start = SC.start_positions()

    def put(msg: object, sender: int, key_bytes: SwarmKey | None = KEY) -> None:
        seq[sender] += 1
        t = len(out) * 1e-3
        out.append(RecordedSample(t, wire.key_for(SC.swarm_id, msg),
                                  wire.encode(msg, seq=seq[sender], key=key_bytes),
                                  int(t * 1e9)))

    for i in range(3):
        key = wire.key_alive(SC.swarm_id, i)
        out.append(RecordedSample(0.0, key, json.dumps({"alive": True}).encode(), 0,
                                  SOURCE_LIVELINESS))
    for k in range(steps):
        t_s = k * SC.planner.ts_s
        for i in range(3):  # with the group report of the update before
            report = (wire.GroupReport(i, t_s - SC.planner.ts_s, k - 1, (), (0, 1, 2), (0, 1, 2),
                                       0, 0) if k > 0 else None)
            put(wire.AgentState(i, t_s, start[i], np.zeros(2), "flying", step=k, report=report),
                i)
        for i in range(3):
            plan = np.repeat(start[i][None, :], H, axis=0)
            put(wire.AdmmX(i, t_s, k, 0, plan, proposed_neighbours=()), i)
        # vehicle 1's later x goes to vehicle 2 alone: not vehicle 0's to receive
        put(wire.AdmmX(1, t_s, k, 1, np.repeat(start[1][None, :], H, axis=0),
                       recipients=(2,)), 1)
        duals = tuple(wire.AdmmDual(2, j, t_s, k, 0, np.zeros((H, 2)), np.zeros((H, 2)))
                      for j in (0, 1))
        put(wire.AdmmDuals(2, t_s, k, 0, duals, recipients=(0, 1)), 2)
        for i in range(3):  # the reports alone, for the ground tools: no vehicle takes them
            put(wire.GroupReport(i, t_s, k, (), (0, 1, 2), (0, 1, 2), 0, 0), i)
        put(wire.Telemetry(0, t_s, k, "flying", start[0], np.zeros(2),
                           np.repeat(start[0][None, :], H, axis=0), (), 0, 0, 1.0, 1.0, 0.0,
                           2.0, 0.0, 0.0, 0.0, "converged", 0.0, False), 0)
    put(wire.AgentState(1, 9.0, start[1], np.zeros(2), "flying", step=steps), 1, key_bytes=None)
    return out


def test_the_inbound_messages_of_one_vehicle_are_timed_and_counted() -> None:
    r = receive_bench.bench_receive(_flight(), SC, 0, key=KEY, repeat=2)
    # per update: two states (carrying the group reports), two first x, one duals bundle (not
    # the reports sent alone to the ground tools); and the unsigned state at the end (refused:
    # its sender is not authenticated)
    assert r.updates == 5 and r.messages == 5 * 5 + 1
    assert len(r.passes_s) == 2 and all(t > 0 for t in r.passes_s)
    assert set(r.by_kind) == {"state", "admm_x", "admm_duals"}
    assert r.by_kind["admm_x"]["messages"] == 10 and r.by_kind["state"]["messages"] == 11
    assert r.counters["received"] == r.messages
    assert r.counters["rejected_auth.unsigned"] == 1
    assert r.counters["consumed"] == 5 * 5
    assert r.best_us <= r.median_us
    rec = r.record()
    assert rec["messages_per_update"] == pytest.approx(26 / 5)
    assert "state" in receive_bench.render(r)


def test_cold_caches_change_the_timing_not_the_dispatch() -> None:
    warm = receive_bench.bench_receive(_flight(), SC, 0, key=KEY, repeat=1)
    cold = receive_bench.bench_receive(_flight(), SC, 0, key=KEY, repeat=1, evict_mb=1.0)
    assert cold.counters == warm.counters and cold.messages == warm.messages
    for bad in (-1.0, float("nan"), 2048.0):
        with pytest.raises(ConfigError, match="--evict-mb"):
            receive_bench.bench_receive(_flight(), SC, 0, key=KEY, evict_mb=bad)


def test_a_recording_without_messages_to_the_vehicle_is_refused() -> None:
    with pytest.raises(ConfigError, match="no message to vehicle 0"):
        receive_bench.bench_receive(_flight()[:3], SC, 0, key=KEY)
    with pytest.raises(ConfigError, match="--repeat 0"):
        receive_bench.bench_receive(_flight(), SC, 0, key=KEY, repeat=0)


def test_the_command_line_refuses_a_recording_that_names_no_scenario(tmp_path, capsys) -> None:
    bad = tmp_path / "traffic.mcap"
    bad.write_bytes(b"not an mcap file")
    assert receive_bench.main([str(bad)]) == 2
    assert "traffic.mcap" in capsys.readouterr().err
