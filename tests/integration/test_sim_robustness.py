"""Refusal paths: wrong setpoint masks and frames, garbage bytes, floods, foreign targets.

Base ports: 15400-15490.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator
from tests.integration.simclient import (
    MASK_VELOCITY,
    VehicleClient,
    arm_offboard,
    drive_lockstep,
    wait_started,
)

pytestmark = pytest.mark.integration

PX4_LOITER = (4 << 16) | (3 << 24)


def test_wrong_type_mask_and_frame_are_refused_with_statustext():
    sc = load_scenario("empty", count=1)
    sim = Simulator(sc, lockstep=False, base_port=15400)
    sim.start()
    c = VehicleClient(15400, 1)
    try:
        assert c.wait_type("HEARTBEAT", 3.0) is not None
        assert c.arm() == 0
        c.setpoint(0.0, 0.0)
        assert c.command(176, 1, 6, 0) == 0
        x0 = sim.snapshot()[0].pos_m.copy()
        # position + velocity mask, and a velocity in the body frame: neither may be applied
        for _ in range(10):
            c.setpoint(2.0, 0.0, mask=0x0DC0)
            c.setpoint(0.0, 2.0, mask=MASK_VELOCITY, frame=8)
            c.setpoint(float("nan"), 0.0)
            text = c.wait_type("STATUSTEXT", 0.1, lambda m: "refused" in m.text)
            if text is not None:
                break
        assert text is not None and "mask" in text.text
        # the refused setpoints do not keep offboard alive: it falls back to hold, unmoved
        assert c.wait_type("HEARTBEAT", 3.0, lambda m: m.custom_mode == PX4_LOITER) is not None
        snap = sim.snapshot()[0]
        assert np.linalg.norm(snap.pos_m - x0) < 0.01
        counters = sim.counters
        assert counters["setpoints_refused"] >= 3
        assert counters.get("statustext_suppressed", 0) >= 1  # rate-limited, not one per refusal
    finally:
        c.close()
        sim.stop()


def _garbage(rng: np.random.Generator) -> list[bytes]:
    """Random bytes, truncated and corrupted MAVLink, unknown ids, oversized datagrams."""
    m = mav.MAVLink(None, srcSystem=200, srcComponent=1)
    good = m.heartbeat_encode(6, 8, 0, 0, 4).pack(m)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    # a well-formed MAVLink 2 frame with an unknown message id (CRC is unknowable -> unknown)
    unknown = bytes([0xFD, 4, 0, 0, 0, 200, 1]) + struct.pack("<I", 0xABCDEF)[:3] + b"abcd" + b"\x00\x00"
    out = [bytes(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8)) for _ in range(20)]
    out += [good[:7], bytes(bad_crc), unknown, b"\xfd" * 5000, b"\xfe\xff" + good]
    return out


def test_garbage_in_lockstep_is_counted_and_costs_no_tick():
    rng = np.random.default_rng(42)
    sc = load_scenario("empty", count=3, overrides=("sim.lockstep_timeout_s=2.0",))
    sim = Simulator(sc, lockstep=True, base_port=15410)
    sim.start()
    clients = [VehicleClient(15410 + i, i + 1) for i in range(3)]
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop = threading.Event()
    target = ("127.0.0.1", sim.endpoints[1].local_port)
    payloads = _garbage(rng)

    sent_all = threading.Event()

    def spray() -> None:  # about 500 datagrams a second, paced by a bounded wait
        k = 0
        while not stop.wait(0.002):
            with contextlib.suppress(OSError):
                attacker.sendto(payloads[k % len(payloads)], target)
            k += 1
            if k >= len(payloads):
                sent_all.set()

    thread = threading.Thread(target=spray, daemon=True)
    try:
        arm_offboard(clients)
        assert wait_started(sim, clients)
        thread.start()
        # every kind of garbage is on its way before the ticks run (a fast machine drives the
        # 3 s below in less wall time than one pass of the list takes)
        assert sent_all.wait(10.0)
        drive_lockstep(clients, lambda i, t: (1.0, 0.0), until_ms=3000, timeout_s=30.0)
        stop.set()
        thread.join(2.0)
        # every vehicle, the sprayed one included, answered every tick in time
        assert sim.late_counts == (0, 0, 0)
        sprayed = sim.vehicle_counters(1)
        assert sprayed["malformed"] > 20
        assert sprayed.get("oversized", 0) >= 1
        # the one valid heartbeat hidden in the garbage did not take the link from its client
        assert sprayed.get("peer_switches", 0) == 0
        assert sim.vehicle_counters(0).get("malformed", 0) == 0
        snap = sim.snapshot()
        assert all(s.mode == "OFFBOARD" for s in snap)
        assert all(2.6 < s.pos_m[0] - p[0] < 3.0 for s, p in zip(snap, sc.start_positions(), strict=True))
    finally:
        stop.set()
        attacker.close()
        for c in clients:
            c.close()
        sim.stop()


_FLOOD = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end = time.monotonic() + float(sys.argv[2])
port = int(sys.argv[1])
junk = bytes(range(256)) * 2
while time.monotonic() < end:
    for _ in range(200):
        try:
            s.sendto(junk[: (_ % 300) + 1], ("127.0.0.1", port))
        except OSError:
            pass
"""


def test_flood_on_one_port_does_not_stall_the_others():
    sc = load_scenario("empty", count=3)
    sim = Simulator(sc, lockstep=False, base_port=15440)
    sim.start()
    clients = [VehicleClient(15440 + i, i + 1) for i in range(3)]
    try:
        for c in clients:
            assert c.wait_type("HEARTBEAT", 3.0) is not None
            assert c.command(512, 148) == 0  # each client is its vehicle's peer
        # the flood lasts long enough to cover a slow interpreter start and the 1 s measured
        proc = subprocess.Popen([sys.executable, "-c", _FLOOD, str(sim.endpoints[1].local_port), "8.0"])
        try:
            assert sim.wait_until(lambda: sim.vehicle_counters(1).get("flood_dropped", 0) > 0, 20.0)
            t_sim0, t_wall0 = sim.time_s, time.monotonic()
            for c in (clients[0], clients[2]):
                c.poll()
                c._queue.clear()
            counts = {0: 0, 2: 0}
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                for i in counts:
                    msg = clients[i].wait_type("LOCAL_POSITION_NED", 0.05)
                    counts[i] += msg is not None
                    if msg is not None:
                        counts[i] += sum(m.get_type() == "LOCAL_POSITION_NED" for m in clients[i]._queue)
                        clients[i]._queue.clear()
            # the clean vehicles keep their 50 Hz position stream and answer commands
            # (50 Hz nominal; the bound leaves room for a loaded 2-core machine and the flooder)
            assert counts[0] >= 20 and counts[2] >= 20, counts
            assert clients[0].arm() == 0 and clients[2].arm() == 0
            # and the simulated clock keeps up with the wall clock
            assert sim.time_s - t_sim0 >= 0.8 * (time.monotonic() - t_wall0)
        finally:
            proc.wait(timeout=30)
    finally:
        for c in clients:
            c.close()
        sim.stop()


def test_messages_for_another_system_are_ignored():
    sc = load_scenario("empty", count=2)
    sim = Simulator(sc, lockstep=False, base_port=15420)
    sim.start()
    c = VehicleClient(15420, 1)
    try:
        assert c.wait_type("HEARTBEAT", 3.0) is not None
        assert c.command(400, 1, target_system=2, timeout_s=0.5) is None
        c.conn.mav.set_position_target_local_ned_send(0, 2, 1, 1, MASK_VELOCITY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
        assert sim.wait_until(lambda: sim.vehicle_counters(0).get("wrong_target", 0) >= 2, 2.0)
        assert not any(s.armed for s in sim.snapshot())
        # the vehicle still works for its own system id
        assert c.arm() == 0
        assert math.isfinite(sim.snapshot()[0].pos_m[0])
    finally:
        c.close()
        sim.stop()


def test_flood_rate_limit_drops_unparsed_but_serves_the_peer():
    sc = load_scenario("empty", count=1)
    sim = Simulator(sc, lockstep=False, base_port=15430)
    sim.start()
    c = VehicleClient(15430, 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop = threading.Event()

    def flood(port: int) -> None:  # bursts of 100: about 10-20 k datagrams a second
        while not stop.wait(0.005):
            for _ in range(100):
                with contextlib.suppress(OSError):
                    s.sendto(b"\x00" * 64, ("127.0.0.1", port))

    thread = threading.Thread(target=flood, args=(sim.endpoints[0].local_port,), daemon=True)
    try:
        assert c.wait_type("HEARTBEAT", 3.0) is not None
        assert c.command(512, 148) == 0  # the client is the peer now
        thread.start()
        assert sim.wait_until(lambda: sim.vehicle_counters(0).get("flood_dropped", 0) > 0, 5.0)
        # answered during the flood (a client retries a lost command, as MAVSDK does)
        results = [c.arm() for _ in range(3)]
        assert 0 in results, results
        assert c.wait_type("HEARTBEAT", 2.0, lambda m: m.base_mode & 128) is not None
    finally:
        stop.set()
        if thread.is_alive():
            thread.join(2.0)
        s.close()
        c.close()
        sim.stop()
