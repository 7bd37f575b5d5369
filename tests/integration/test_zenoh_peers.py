"""Real Zenoh peers in separate processes: ADMM rounds (2 and 12 peers), liveliness on SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from onboard import wire
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, endpoint, mesh_endpoints

pytestmark = pytest.mark.integration

WORKER = Path(__file__).with_name("zenoh_worker.py")
KEY_HEX = "00112233445566778899aabbccddeeff0011223344556677"


def spawn(mode: str, i: int, n: int, base: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            str(WORKER),
            mode,
            "--id",
            str(i),
            "--n",
            str(n),
            "--base-port",
            str(base),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def run_swarm(n: int, base: int, steps: int, iterations: int, timeout_s: float) -> list[dict]:
    procs = [
        spawn(
            "admm",
            i,
            n,
            base,
            "--steps",
            str(steps),
            "--iterations",
            str(iterations),
            "--key-hex",
            KEY_HEX,
        )
        for i in range(n)
    ]
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout_s)
            assert p.returncode == 0, f"worker failed: {err[-2000:]}"
            results.append(json.loads(out.strip().splitlines()[0]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return results


def check(results: list[dict], n: int, steps: int, iterations: int) -> None:
    assert sorted(r["id"] for r in results) == list(range(n))
    for r in results:
        assert "error" not in r, r
        assert r["rounds"] == steps * iterations
        assert r["missed_x"] == 0 and r["missed_dual"] == 0, r
        assert r["wrong"] == 0, r
        c = r["counters"]
        assert not any(k.startswith(("malformed", "rejected_auth")) for k in c), c


def test_two_peers_exchange_admm_rounds() -> None:
    results = run_swarm(2, 17400, steps=10, iterations=3, timeout_s=60)
    check(results, 2, 10, 3)


def test_twelve_peers_exchange_admm_rounds() -> None:
    results = run_swarm(12, 17420, steps=4, iterations=2, timeout_s=120)
    check(results, 12, 4, 2)


def test_sigkilled_peer_is_noticed_within_one_second() -> None:
    base = 17440
    listen, connect = mesh_endpoints(base, 1, "monitor", include_services=False)
    transport = ZenohTransport.open(listen=listen, connect=connect, lease_ms=1000)
    bus = SwarmBus(transport, "itest", wire.GROUND_ID, subscribe_admm=False)
    bus.start()
    proc = spawn("idle", 0, 1, base)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        assert bus.wait_alive({0}, 10.0), "peer's liveliness token never seen"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
        assert bus.wait_gone({0}, 3.0), "killed peer still alive after 3 s"
        noticed_s = time.monotonic() - t0
        assert noticed_s < 1.0, f"killed peer noticed after {noticed_s:.2f} s"
        assert 0 not in bus.alive()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        bus.close()
        transport.close()


def test_frozen_peer_is_noticed_after_one_lease() -> None:
    """SIGSTOP keeps the socket open: only the 1 s lease (keep-alives missing) reveals it."""
    base = 17444
    listen, connect = mesh_endpoints(base, 1, "monitor", include_services=False)
    transport = ZenohTransport.open(listen=listen, connect=connect, lease_ms=1000)
    bus = SwarmBus(transport, "itest", 7, subscribe_admm=False)
    bus.start()
    proc = spawn("idle", 0, 1, base)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        assert bus.wait_alive({0}, 10.0)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGSTOP)
        # keep sending ADMM duals to it: its socket fills, yet publish must never stall
        worst_s, step, gone = 0.0, 0, False
        big = np.zeros((wire.MAX_HORIZON, 2))
        while not gone and time.monotonic() - t0 < 5.0:
            p0 = time.perf_counter()
            for _ in range(20):
                entry = wire.AdmmDual(7, 0, 0.0, step, 0, big, big)
                bus.publish(wire.AdmmDuals(7, 0.0, step, 0, (entry,)))
                step += 1
            worst_s = max(worst_s, (time.perf_counter() - p0) / 20)
            gone = bus.wait_gone({0}, 0.002)
        assert gone, "frozen peer still alive after 5 s"
        noticed_s = time.monotonic() - t0
        assert 0.5 < noticed_s < 2.5, f"frozen peer noticed after {noticed_s:.2f} s"
        assert worst_s < 0.1, f"publish stalled {worst_s:.3f} s per message"
    finally:
        proc.kill()
        proc.wait()
        bus.close()
        transport.close()


def test_in_process_buses_first_message_and_explicit_endpoints() -> None:
    """Explicit endpoints (no scouting): the first ping is echoed once the link is up."""
    a = ZenohTransport.open(listen=[endpoint(17450)], connect=[])
    b = ZenohTransport.open(listen=[endpoint(17451)], connect=[endpoint(17450)])
    bus_a, bus_b = SwarmBus(a, "itest", 0), SwarmBus(b, "itest", 1)
    bus_a.start()
    bus_b.start()
    try:
        assert bus_a.wait_alive({0, 1}, 5.0) and bus_b.wait_alive({0, 1}, 5.0)
        deadline = time.monotonic() + 5.0
        echoed = False
        while time.monotonic() < deadline and not echoed:
            bus_a.publish(wire.AgentState(0, 0.0, np.zeros(2), np.zeros(2), "init", step=0))
            got, _ = bus_b.wait_states(0, {0}, 0.05)
            if got:
                bus_b.publish(wire.AgentState(1, 0.0, np.ones(2), np.zeros(2), "init", step=0))
                echoed = not bus_a.wait_states(0, {1}, 0.5)[1]
        assert echoed
        # one duals bundle for all: b (a vehicle) decodes and keeps only the entry addressed
        # to it, and none is for 3
        bus_a.publish(wire.AdmmDuals(0, 0.0, 1, 0, (
            wire.AdmmDual(0, 5, 0.0, 1, 0, np.zeros((2, 2)), np.zeros((2, 2))),
            wire.AdmmDual(0, 1, 0.0, 1, 0, np.ones((2, 2)), np.ones((2, 2))),
        )))
        got, missed = bus_b.wait_admm_duals(1, 0, {0}, 2.0)
        assert not missed and set(got) == {0} and [d.receiver for d in got[0].duals] == [1]
        mine = got[0].for_receiver(1)
        assert mine is not None and mine.sender == 0 and np.array_equal(mine.z_m, np.ones((2, 2)))
        assert got[0].for_receiver(3) is None
        assert bus_b.counters["consumed"] == bus_b.counters["received"]
    finally:
        for x in (bus_a, bus_b):
            x.close()
        a.close()
        b.close()


def test_standard_zenoh_config_file(tmp_path) -> None:
    cfg_a = tmp_path / "a.json5"
    cfg_a.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: false } },\n'
        '  listen: { endpoints: ["tcp/127.0.0.1:17452"] },\n'
        "  transport: { link: { tx: { lease: 1000 } } } }\n"
    )
    cfg_b = tmp_path / "b.json5"
    cfg_b.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: false } },\n'
        '  connect: { endpoints: ["tcp/127.0.0.1:17452"] } }\n'
    )
    a = ZenohTransport.open(config_file=str(cfg_a))
    b = ZenohTransport.open(config_file=str(cfg_b))
    bus_a, bus_b = SwarmBus(a, "itest", 0), SwarmBus(b, "itest", 1)
    try:
        bus_a.start()
        bus_b.start()
        assert bus_a.wait_alive({1}, 5.0) and bus_b.wait_alive({0}, 5.0)
        assert a.wait_for_peers(1, 5.0)
    finally:
        bus_a.close()
        bus_b.close()
        a.close()
        b.close()


def test_bad_zenoh_config_is_a_config_error(tmp_path) -> None:
    from onboard.errors import ConfigError

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match=r"bad\.json5"):
        ZenohTransport.open(config_file=str(bad))
    with pytest.raises(ConfigError, match="mesh role"):
        mesh_endpoints(17400, 3, "nobody")
    assert mesh_endpoints(7447, 2, "gs") == (
        ("tcp/127.0.0.1:7547",),
        ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7548"),
    )
