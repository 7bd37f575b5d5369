"""A forged ``arrived`` does not end a mission: ``tower`` in lockstep on an open swarm
(``--no-auth``) while a peer on the run's router sends, right after each real telemetry of the
first seconds, two copies that say arrived: one of the same step (same position, same time: a
forgery no position check could tell) and one of the next step, ahead of the vehicle's own. The
launcher keeps one telemetry per vehicle and step (the first; the others counted as duplicates)
and counts a vehicle's arrival only where the simulator's ground truth agrees, so the mission
flies to its real arrival, and summary.json counts the duplicates and the refuted claims."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time

import pytest

from onboard import wire
from onboard.errors import ConfigError, DecodeError
from onboard.scenario import load_scenario
from onboard.transport.zenoh_transport import open_transport, router_endpoint

pytestmark = [pytest.mark.sim, pytest.mark.timeout(900)]

MAV_BASE, ZENOH_BASE = 14000, 14200  # this file's ports
FORGE_UNTIL_S = 3.0  # simulated time: forge copies of the telemetry of updates before this
SEQ_AHEAD = 1000  # the forgery's sequence number: ahead of the sender's, inside the bus's window
TS_S = load_scenario("tower").planner.ts_s  # the control period [s]


class _Forger:
    """A client of the run's router that answers each real telemetry with an ``arrived`` copy."""

    def __init__(self, swarm_id: str) -> None:
        self.swarm_id = swarm_id
        self.sent = 0
        self.heard = 0
        self.stop = threading.Event()
        self.transport = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        deadline = time.monotonic() + 120.0
        while not self.stop.is_set() and time.monotonic() < deadline:
            try:  # the launcher starts the router: until then the session cannot open
                self.transport = open_transport(config_file=None, base_port=None, count=6,
                                                role="forger", router=router_endpoint(ZENOH_BASE))
                break
            except ConfigError:
                self.stop.wait(0.2)
        if self.transport is None:
            return
        self.transport.subscribe(f"{wire.key_root(self.swarm_id)}/agent/*/telemetry", self._on)

    def _on(self, key: str, payload: bytes) -> None:
        try:
            dec = wire.decode(payload)
        except DecodeError:
            return
        msg = dec.msg
        if not isinstance(msg, wire.Telemetry) or msg.arrived or msg.t_s >= FORGE_UNTIL_S:
            return
        self.heard += 1
        same = dataclasses.replace(msg, arrived=True)
        ahead = dataclasses.replace(msg, arrived=True, step=msg.step + 1, t_s=msg.t_s + TS_S)
        self.transport.publish(key, wire.encode(same, seq=dec.seq + SEQ_AHEAD))
        self.transport.publish(key, wire.encode(ahead, seq=dec.seq + SEQ_AHEAD + 1))
        self.sent += 2

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=30)
        if self.transport is not None:
            self.transport.close()


@pytest.fixture(scope="module")
def forged_flight(tmp_path_factory) -> tuple[dict, _Forger]:
    out = tmp_path_factory.mktemp("forged") / "run"
    forger = _Forger(load_scenario("tower").swarm_id)
    forger.thread.start()
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", "tower",
            "--lockstep", "--no-auth", "--out", str(out), "--quiet", "--log-level", "WARNING",
            "--base-port", str(MAV_BASE), "--zenoh-base-port", str(ZENOH_BASE), "--no-report"]
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=600,
                              stdin=subprocess.DEVNULL)
    finally:
        forger.close()
    try:
        summary = json.loads((out / "summary.json").read_text())
    except OSError:
        pytest.fail(f"no summary.json; launcher said:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return summary, forger


def test_a_forged_arrival_neither_ends_the_mission_nor_counts(forged_flight) -> None:
    s, forger = forged_flight
    assert forger.sent >= 6, f"the forger sent {forger.sent} copies (heard {forger.heard})"
    # the real arrival, well after the forgeries (tower arrives after about 20 s); taken from
    # the telemetry alone, the mission ended "arrived" at about 1 s
    assert s["time_to_destination_s"] > 10.0, s["time_to_destination_s"]
    assert s["success"], s["problems"]
    assert s["collisions"] == []
    assert sorted(s["arrived"]) == list(range(6))
    refuted = {int(i): c for i, c in s["arrival_claims_refuted"].items()}
    duplicates = {int(i): c for i, c in s["telemetry_duplicates"].items()}
    # the copies of a step came after the vehicle's own; the real telemetry of a step the
    # forger got ahead of came after the forgery: both are duplicates
    assert duplicates and sum(duplicates.values()) <= forger.sent
    # the copies ahead were judged (a claim of a step kept) and refuted by the ground truth
    assert refuted and sum(refuted.values()) <= forger.sent // 2
