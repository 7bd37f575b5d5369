"""MAVLink 2 signing between the onboard adapter and the simulator, over real UDP on loopback.

A vehicle given a key signs what it sends and refuses unsigned or wrongly signed messages, as
a signing PX4 does; the onboard adapter with the same key flies it, and what an intruder sends
(unsigned, signed with another key, replayed) is refused, logged and counted. A vehicle without
a key still answers a stock client. Lockstep: simulated time advances only when the adapter
answers, so each check is on simulated time or a bounded wall-clock wait.

MAVLink base ports 15800-15890 (one block of 10 per test).
"""

from __future__ import annotations

import logging
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.errors import AutopilotError
from onboard.mavlink_adapter import Autopilot, default_url
from onboard.mavlink_signing import SigningKey, signing_timestamp
from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator
from tests.integration.simclient import VehicleClient

pytestmark = pytest.mark.integration

KEY = SigningKey(bytes(range(32)), "test key")
OTHER_KEY = SigningKey(bytes(range(1, 33)), "other key")
COMP_ONBOARD = 191


def _scenario(port: int, count: int = 1):
    return load_scenario("empty", count=count, overrides=(f"sim.base_port={port}",))


def _forger(key: SigningKey | None, *, src_system: int = 1, src_component: int = COMP_ONBOARD,
            link_id: int = 1, timestamp: int | None = None) -> mavlink.MAVLink:
    """A pymavlink encoder that signs with ``key`` (None: unsigned)."""
    os.environ["MAVLINK20"] = "1"
    mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    if key is not None:
        mav.signing.secret_key = key.secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp(time.time()) if timestamp is None else timestamp
    return mav


def _setpoint(mav: mavlink.MAVLink, vx: float, stamp_ms: int) -> bytes:
    msg = mav.set_position_target_local_ned_encode(stamp_ms, 1, 1, 1, 0x0DC7, 0, 0, 0, vx, 0, 0,
                                                   0, 0, 0, 0, 0)
    return msg.pack(mav)


def _fly(ap: Autopilot, vx: float, ticks: int, each=None) -> int:
    """Answer ``ticks`` positions with (vx, 0); ``each(stamp_ms)`` runs after every answer.
    Returns the last stamp."""
    stamp = -1
    for _ in range(ticks):
        pos = ap.next_position(5.0)
        assert pos is not None, f"no position (counters {ap.counters})"
        stamp = pos.time_boot_ms
        ap.send_velocity((vx, 0.0), time_boot_ms=stamp)
        if each is not None:
            each(stamp)
    return stamp


def test_signed_link_flies_and_refuses_unsigned_forged_and_replayed_setpoints(caplog):
    port = 15800
    ap = Autopilot(default_url(0, port), target_system=1, max_speed_mps=2.0, signing_key=KEY)
    sim = Simulator(_scenario(port), lockstep=True, base_port=port, mavlink_keys={0: KEY})
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    caplog.set_level(logging.WARNING, logger="sim_bridge.mavlink_endpoint")
    try:
        sim.start()
        ap.connect(5.0)
        ap.request_rates(50.0)
        ap.start_control(10.0)
        assert ap.status().in_control
        _fly(ap, 1.0, 20)  # 1 s simulated at 1 m/s north
        before = sim.vehicle_counters(0)
        assert before.get("setpoints", 0) >= 20
        assert before.get("signing_refused", 0) == 0
        assert ap.counters["refused_unsigned"] == 0 and ap.counters["refused_bad_signature"] == 0

        target = ("127.0.0.1", sim.endpoints[0].local_port)
        unsigned = _forger(None)
        forged = _forger(OTHER_KEY)
        # the right key and the onboard link's ids, but a timestamp below that stream's newest
        # (ancient: whatever the load, the genuine stream is ahead of it): a replay
        replayed = _forger(KEY, timestamp=1000)

        def intrude(stamp_ms: int) -> None:  # an opposite setpoint for the very tick answered
            for mav in (unsigned, forged, replayed):
                attacker.sendto(_setpoint(mav, -2.0, stamp_ms), target)

        _fly(ap, 1.0, 20, each=intrude)
        _fly(ap, 1.0, 5)  # the last intrusions are read by now
        after = sim.vehicle_counters(0)
        assert after["refused_unsigned"] == 20
        assert after["refused_bad_signature"] == 20
        assert after["refused_replayed"] == 20
        assert after["signing_refused"] == 60
        # none of them was taken (every one was refused): the vehicle took no setpoint but the
        # adapter's, and it still flies north
        assert before["setpoints"] < after["setpoints"] <= ap.setpoints_sent
        assert sim.endpoints[0].signing_refused == {"unsigned": 20, "bad_signature": 20, "replayed": 20}
        snap = sim.snapshot()[0]
        assert snap.vel_mps[0] > 0.9, snap
        assert ap.status().in_control
        text = caplog.text
        assert "signing: refused SET_POSITION_TARGET_LOCAL_NED" in text
        for reason in ("unsigned", "bad signature", "replayed"):
            assert f": {reason} (" in text, text
    finally:
        attacker.close()
        sim.stop()
        ap.close()


def test_a_wrong_key_gets_no_autopilot_and_is_told_why():
    port = 15810
    sim = Simulator(_scenario(port), lockstep=True, base_port=port, mavlink_keys={0: KEY})
    with Autopilot(default_url(0, port), target_system=1, max_speed_mps=2.0, signing_key=OTHER_KEY) as ap:
        sim.start()
        try:
            with pytest.raises(AutopilotError, match=r"refused for signing: \d+ bad signature"):
                ap.connect(2.0)
            assert ap.counters["refused_bad_signature"] >= 1
            assert ap.info is None
            # and the vehicle refuses what the adapter sends in turn
            ap.send_heartbeat_if_due()
            assert sim.wait_until(lambda: sim.vehicle_counters(0).get("refused_bad_signature", 0) >= 1, 3.0)
        finally:
            sim.stop()


def test_without_a_key_the_adapter_hears_a_signing_vehicle_but_is_not_obeyed():
    port = 15820
    sim = Simulator(_scenario(port), lockstep=True, base_port=port, mavlink_keys={0: KEY})
    with Autopilot(default_url(0, port), target_system=1, max_speed_mps=2.0) as ap:
        sim.start()
        try:
            ap.connect(5.0)  # signed heartbeats are read without a key (pymavlink checks nothing)
            assert ap.counters["signed_unchecked"] >= 1
            with pytest.raises(AutopilotError, match="the autopilot signs its messages"):
                ap.start_control(3.0)
            assert not sim.snapshot()[0].armed
            assert sim.vehicle_counters(0)["refused_unsigned"] >= 1
        finally:
            sim.stop()


def test_a_vehicle_without_a_key_answers_a_stock_client_beside_a_signing_one():
    port = 15830
    sim = Simulator(_scenario(port, count=2), lockstep=False, base_port=port, mavlink_keys={0: KEY})
    signed_side = VehicleClient(port, 1)
    open_side = VehicleClient(port + 1, 2)
    try:
        sim.start()
        hb0 = signed_side.wait_type("HEARTBEAT", 5.0)
        hb1 = open_side.wait_type("HEARTBEAT", 5.0)
        assert hb0 is not None and hb1 is not None
        assert hb0.get_msgbuf()[2] & 1  # vehicle 0 signs its messages
        assert not hb1.get_msgbuf()[2] & 1  # vehicle 1 does not
        assert open_side.arm() == 0  # ACCEPTED: the keyless vehicle obeys a stock client
        assert signed_side.arm() is None  # no answer: refused unsigned
        assert sim.vehicle_counters(0)["refused_unsigned"] >= 1
        assert sim.vehicle_counters(1).get("signing_refused", 0) == 0
    finally:
        signed_side.close()
        open_side.close()
        sim.stop()
