"""The onboard MAVLink adapter against the real simulator, over MAVLink 2 on loopback UDP.

Each test owns its own UDP base port in 16000-16990 (vehicle i on base + i), so tests never
share sockets. Lockstep runs are deterministic: simulated time advances only when the adapter
answers a tick, so every check below is on simulated time or on bounded wall-clock waits.
"""

from __future__ import annotations

import itertools
import logging
import math
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from onboard.errors import AutopilotError, ConfigError
from onboard.mavlink_adapter import Autopilot, LocalPosition, default_url
from onboard.scenario import load_scenario
from sim_bridge.simulator import Simulator

pytestmark = pytest.mark.integration

_PORTS = itertools.count(16000, 10)  # one block of 10 ports per test
MAX_SPEED_MPS = 2.0


def _take_control(ap) -> None:
    """Connect, ask for the 50 Hz streams and take control (10 s, 0.3 s of setpoints first)."""
    ap.connect(5.0)
    ap.request_rates(50.0)
    ap.start_control(timeout_s=10.0, prestream_s=0.3)


def _scenario(flavour: str, port: int, count: int = 1):
    return load_scenario(
        "empty", count=count, overrides=(f"sim.autopilot={flavour}", f"sim.base_port={port}")
    )


class Rig:
    """A running simulator and one adapter per vehicle, closed at the end of the test."""

    def __init__(self, flavour: str, *, lockstep: bool = True, count: int = 1,
                 heartbeat_timeout_s: float = 3.0, tlog_dir=None) -> None:
        self.port = next(_PORTS)
        self.scenario = _scenario(flavour, self.port, count)
        self.aps = [
            Autopilot(
                default_url(i, self.port),
                target_system=i + 1,
                max_speed_mps=MAX_SPEED_MPS,
                heartbeat_timeout_s=heartbeat_timeout_s,
                tlog_path=None if tlog_dir is None else tlog_dir / f"vehicle{i}.tlog",
            )
            for i in range(count)
        ]
        self.sim = Simulator(self.scenario, lockstep=lockstep, base_port=self.port)
        self.sim.start()
        self.running = True

    @property
    def ap(self) -> Autopilot:
        return self.aps[0]

    def stop_sim(self) -> None:
        if self.running:
            self.running = False
            self.sim.stop()

    def close(self) -> None:
        self.stop_sim()
        for ap in self.aps:
            ap.close()


@pytest.fixture
def rig() -> Iterator[callable]:
    made: list[Rig] = []

    def make(flavour: str, **kw) -> Rig:
        r = Rig(flavour, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def fly(ap: Autopilot, vel_mps, sim_s: float, wall_timeout_s: float = 20.0) -> list[LocalPosition]:
    """Answer every position with ``vel_mps`` until ``sim_s`` simulated seconds have passed."""
    seen: list[LocalPosition] = []
    deadline = time.monotonic() + wall_timeout_s
    t0: float | None = None
    while time.monotonic() < deadline:
        pos = ap.next_position(1.0)
        if pos is None:
            continue
        seen.append(pos)
        ap.send_velocity(vel_mps, time_boot_ms=pos.time_boot_ms)
        if t0 is None:
            t0 = pos.time_s
        elif pos.time_s - t0 >= sim_s:
            return seen
    raise AssertionError(f"only {len(seen)} positions in {wall_timeout_s} s of wall time")


# ---------------------------------------------------------------- connect


@pytest.mark.parametrize(("flavour", "autopilot"), [("px4", 12), ("ardupilot", 3)])
def test_connect_tells_px4_from_ardupilot(rig, flavour, autopilot):
    r = rig(flavour)
    info = r.ap.connect(timeout_s=5.0)
    assert info.flavour == flavour
    assert info.autopilot == autopilot
    assert info.system_id == 1
    assert info.component_id == 1
    st = r.ap.status()
    assert not st.armed
    assert not st.in_control
    assert st.heartbeat_age_s < 2.0
    assert st.mode_name == ("POSCTL" if flavour == "px4" else "STABILIZE")
    assert not r.ap.lost


def test_connect_times_out_with_a_clear_error_when_nobody_answers():
    port = next(_PORTS)
    with Autopilot(default_url(0, port), max_speed_mps=1.0) as ap:
        t0 = time.monotonic()
        with pytest.raises(AutopilotError, match=r"no autopilot HEARTBEAT .* within 0.5 s"):
            ap.connect(timeout_s=0.5)
        assert time.monotonic() - t0 < 2.0
        assert ap.lost


def test_connect_waits_for_the_pinned_system_id(rig):
    r = rig("px4")
    r.ap.close()
    with Autopilot(default_url(0, r.port), target_system=7, max_speed_mps=1.0) as ap, \
            pytest.raises(AutopilotError, match="system 7"):
        ap.connect(timeout_s=1.5)
    assert ap.counters["foreign"] >= 1


# ---------------------------------------------------------------- control


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_start_control_then_a_velocity_moves_the_vehicle(rig, flavour):
    r = rig(flavour)
    ap = r.ap
    _take_control(ap)
    st = ap.status()
    assert st.armed and st.in_control
    assert st.mode_name == ("OFFBOARD" if flavour == "px4" else "GUIDED")
    # taking control costs at most a tick or two of simulated time
    first = ap.next_position(2.0)
    assert first is not None and first.time_boot_ms <= 100
    ap.send_velocity([0.0, 0.0], time_boot_ms=first.time_boot_ms)

    track = fly(ap, [1.0, -0.5], sim_s=3.0)
    start, end = track[0], track[-1]
    moved = end.pos_m - start.pos_m
    # first-order velocity tracking with tau = 0.2 s: ~2.8 s of 3 s at full speed
    assert moved[0] == pytest.approx(1.0 * 3.0, abs=0.6)
    assert moved[1] == pytest.approx(-0.5 * 3.0, abs=0.3)
    np.testing.assert_allclose(end.vel_mps, [1.0, -0.5], atol=0.05)
    # lockstep: one position a tick, each answered, simulated time in 50 ms steps
    stamps = [p.time_boot_ms for p in track]
    assert np.all(np.diff(stamps) == 50)
    assert ap.setpoints_sent >= len(track)
    # the simulator's ground truth agrees and it never had to wait for a late answer
    truth = r.sim.snapshot()[0]
    np.testing.assert_allclose(truth.vel_mps, [1.0, -0.5], atol=0.05)
    assert r.sim.late_counts == (0,)
    # the companion's own heartbeat reaches the autopilot
    assert r.sim.vehicle_counters(0).get("rx_heartbeat", 0) >= 1


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_start_control_asks_again_when_the_autopilot_leaves_the_mode_while_arming(rig, flavour):
    """On a heavily loaded machine the companion's setpoint stream can stall long enough for the
    offboard watchdog to fire between the mode switch and arming; taking control then asks for
    the mode again instead of waiting for it to come back by itself."""
    r = rig(flavour)
    model = r.sim.endpoints[0].autopilot
    arm, lost = model.arm, []

    def arm_then_lose_the_mode(on, t_s):
        result = arm(on, t_s)
        if on and not lost:
            lost.append(model.mode)
            model._set_mode("AUTO.LOITER" if flavour == "px4" else "LOITER", t_s)
        return result

    model.arm = arm_then_lose_the_mode
    ap = r.ap
    _take_control(ap)
    st = ap.status()
    assert lost == [("OFFBOARD" if flavour == "px4" else "GUIDED")]
    assert st.armed and st.in_control
    assert ap.counters["control_retries"] == 1


def test_start_control_asks_again_when_offboard_is_denied_for_want_of_setpoints(rig):
    """PX4 denies OFFBOARD while the companion's setpoint stream has paused (a starved process on
    a loaded machine, before the switch): taking control asks again, with the stream going on,
    instead of giving up on the first refusal."""
    r = rig("px4")
    model = r.sim.endpoints[0].autopilot
    set_mode, denied = model.set_mode_px4, []

    def deny_offboard_once(main, sub, t_s):
        if (main, sub) == (6, 0) and not denied:
            denied.append(t_s)
            model._setpoint_t_s = None  # as if the stream had stopped
        return set_mode(main, sub, t_s)

    model.set_mode_px4 = deny_offboard_once
    ap = r.ap
    _take_control(ap)
    st = ap.status()
    assert len(denied) == 1
    assert st.armed and st.in_control and st.mode_name == "OFFBOARD"
    assert ap.counters["control_retries"] == 1


def test_start_control_gives_up_on_a_denied_offboard_at_its_deadline(rig):
    """A switch the autopilot keeps denying ends at the deadline, with the refusal named."""
    r = rig("px4")
    model = r.sim.endpoints[0].autopilot
    set_mode = model.set_mode_px4

    def never_offboard(main, sub, t_s):
        if (main, sub) == (6, 0):
            model._setpoint_t_s = None
        return set_mode(main, sub, t_s)

    model.set_mode_px4 = never_offboard
    ap = r.ap
    ap.connect(5.0)
    ap.request_rates(50.0)
    with pytest.raises(AutopilotError, match=r"DENIED.*no setpoints"):
        ap.start_control(timeout_s=2.5, prestream_s=0.3)
    assert ap.counters["control_retries"] >= 2
    assert not ap.status().in_control


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_setpoints_are_sanitised_before_they_leave(rig, flavour):
    r = rig(flavour)
    ap = r.ap
    _take_control(ap)

    pos = ap.next_position(2.0)
    sent = ap.send_velocity([math.nan, 1.0], time_boot_ms=pos.time_boot_ms)
    assert np.array_equal(sent, [0.0, 0.0])
    for bad in ([math.inf, 0.0], "north", [1.0, 2.0, 3.0], None):
        assert np.array_equal(ap.send_velocity(bad, time_boot_ms=pos.time_boot_ms), [0.0, 0.0])
    assert ap.counters["setpoints_sanitized"] == 5

    # far too fast: clamped to max_speed, direction kept; the vehicle never exceeds it
    track = fly(ap, [30.0, 40.0], sim_s=3.0)
    speeds = [float(np.hypot(*p.vel_mps)) for p in track]
    assert max(speeds) <= MAX_SPEED_MPS + 1e-3
    assert speeds[-1] == pytest.approx(MAX_SPEED_MPS, abs=0.05)
    v = track[-1].vel_mps
    assert v[1] / v[0] == pytest.approx(40.0 / 30.0, rel=0.02)
    # nothing non-finite or implausible ever reached the autopilot
    assert r.sim.vehicle_counters(0).get("setpoints_refused", 0) == 0


def test_lockstep_start_is_served_while_time_is_frozen(rig):
    """Two vehicles, each driven by its own thread as by its own process: the first is in
    control and answers the frozen t = 0 positions while the second is still starting; the
    simulation starts only when both are in control."""
    r = rig("px4", count=2)
    a, b = r.aps
    for ap in r.aps:
        ap.connect(5.0)
        ap.request_rates(50.0)
    a_ready = threading.Event()
    stop = threading.Event()
    a_stamps: list[int] = []
    a_error: list[BaseException] = []

    def drive_a() -> None:
        try:
            a.start_control(timeout_s=10.0, prestream_s=0.3)
            a_ready.set()
            while not stop.is_set():
                pos = a.next_position(0.5)
                if pos is not None:
                    a_stamps.append(pos.time_boot_ms)
                    a.send_velocity([0.5, 0.0], time_boot_ms=pos.time_boot_ms)
        except BaseException as e:  # reported by the main thread
            a_error.append(e)
            a_ready.set()

    th = threading.Thread(target=drive_a, daemon=True)
    th.start()
    try:
        assert a_ready.wait(15.0) and not a_error
        # a in control, b not yet: time frozen, a keeps answering stamp-0 positions
        assert r.sim.wait_until(lambda: len(a_stamps) >= 10, timeout_s=5.0)
        assert not r.sim.started
        assert set(a_stamps) == {0}
        b.start_control(timeout_s=10.0, prestream_s=0.3)
        assert r.sim.wait_until(lambda: r.sim.started, timeout_s=5.0)
        track = fly(b, [0.0, 0.5], sim_s=1.0)
    finally:
        stop.set()
        th.join(5.0)
    assert not a_error
    assert track[-1].time_boot_ms >= 1000
    assert max(a_stamps) >= 1000
    assert r.sim.late_counts == (0, 0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_start_control_with_takeoff(rig, flavour):
    r = rig(flavour)
    ap = r.ap
    ap.connect(5.0)
    ap.request_rates(50.0)
    ap.start_control(timeout_s=15.0, prestream_s=0.3, takeoff_alt_m=r.scenario.vehicles.altitude_m)
    st = ap.status()
    assert st.armed and st.in_control
    track = fly(ap, [0.0, 1.0], sim_s=2.0)
    assert track[-1].pos_m[1] - track[0].pos_m[1] > 1.2


@pytest.mark.parametrize(("flavour", "mode"), [("px4", "AUTO.LOITER"), ("ardupilot", "BRAKE")])
def test_hold_hands_control_back(rig, flavour, mode):
    r = rig(flavour)
    ap = r.ap
    _take_control(ap)
    fly(ap, [1.0, 0.0], sim_s=1.0)
    assert ap.hold() is True
    st = ap.status()
    assert st.mode_name == mode
    assert not st.in_control
    assert r.sim.snapshot()[0].mode == mode


# ---------------------------------------------------------------- refusals and loss


def test_refused_mode_change_raises_with_the_autopilots_reason(rig):
    r = rig("px4")
    r.ap.connect(5.0)
    with pytest.raises(AutopilotError, match=r"switch to ALTCTL: refused by the autopilot "
                                              r"\(COMMAND_ACK UNSUPPORTED; it said 'Mode 2\.0 not supported'\)"):
        r.ap.set_mode("ALTCTL", timeout_s=3.0)


def test_start_control_refused_arming_raises_with_the_step_and_reason(rig):
    r = rig("px4")
    ap = r.ap
    ap.connect(5.0)
    ap.set_mode("AUTO.LAND")  # a landing vehicle refuses to arm
    t0 = time.monotonic()
    with pytest.raises(AutopilotError, match=r"^arm: refused by the autopilot \(COMMAND_ACK DENIED; "
                                              r"it said 'Arming denied: landing'\)"):
        ap.start_control(timeout_s=10.0, prestream_s=0.3, takeoff_alt_m=5.0)
    assert time.monotonic() - t0 < 3.0  # a refusal is final: no waiting for the timeout
    assert not ap.status().armed


def test_start_control_times_out_with_a_clear_error_when_the_autopilot_goes_silent(rig):
    r = rig("px4")
    ap = r.ap
    ap.connect(5.0)
    r.stop_sim()
    t0 = time.monotonic()
    with pytest.raises(AutopilotError, match=r"^switch to OFFBOARD: timed out \(no COMMAND_ACK; "
                                              r"autopilot reports POSCTL, disarmed\)"):
        ap.start_control(timeout_s=1.0, prestream_s=0.2)
    assert time.monotonic() - t0 < 2.0


def test_refused_command_on_ardupilot_raises_with_the_reason(rig):
    r = rig("ardupilot")
    r.ap.connect(5.0)
    with pytest.raises(AutopilotError, match=r"switch to ACRO: refused by the autopilot "
                                              r"\(COMMAND_ACK UNSUPPORTED; it said 'Mode 1 not supported'\)"):
        r.ap.set_mode("ACRO", timeout_s=3.0)
    assert not r.ap.status().armed


def test_unknown_mode_name_is_a_config_error(rig):
    r = rig("ardupilot")
    r.ap.connect(5.0)
    with pytest.raises(ConfigError, match="ArduPilot mode 'OFFBOARD'"):
        r.ap.set_mode("OFFBOARD")


def test_heartbeat_loss_is_noticed_within_the_timeout(rig, caplog):
    r = rig("px4", heartbeat_timeout_s=1.0)
    ap = r.ap
    _take_control(ap)
    fly(ap, [0.5, 0.0], sim_s=0.5)
    assert not ap.lost
    r.stop_sim()
    t_stop = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="onboard.mavlink_adapter"):
        while not ap.lost:
            ap.next_position(0.1)  # the sim is gone: nothing arrives, the watchdog runs
            assert time.monotonic() - t_stop < 2.5, "loss not noticed within the timeout"
        took = time.monotonic() - t_stop
        assert ap.lost  # stays lost, logged once
    assert took <= 1.0 + 0.3
    assert ap.status().heartbeat_age_s > 1.0
    assert sum("heartbeat lost" in rec.message for rec in caplog.records) == 1


def test_malformed_and_foreign_messages_are_counted_and_ignored(rig):
    r = rig("px4")
    ap = r.ap
    ap.connect(5.0)
    # well-formed MAVLink from the autopilot's own ids but with a NaN position, and a position
    # from a system that is not ours: neither may reach the caller
    spoof = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stranger = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    nan_pos = spoof.local_position_ned_encode(123_456, math.nan, 0.0, -5.0, 0.0, 0.0, 0.0).pack(spoof)
    other_pos = stranger.local_position_ned_encode(654_321, 1.0, 2.0, -5.0, 0.0, 0.0, 0.0).pack(stranger)
    junk = [b"\xfd\x09garbage", b"\x00" * 40, b"\xfe\x05\x00\x01\x01\x00abc", bytes(range(256))]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for data in [*junk, nan_pos, other_pos]:
            s.sendto(data, ("127.0.0.1", r.port))
    seen: list[int] = []
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not (
        ap.counters["malformed"] >= 2 and ap.counters["foreign"] >= 1
    ):
        pos = ap.next_position(0.1)
        if pos is not None:
            seen.append(pos.time_boot_ms)
    assert ap.counters["malformed"] >= 2  # the junk and the NaN position
    assert ap.counters["foreign"] >= 1
    assert 123_456 not in seen and 654_321 not in seen
    assert not ap.lost
    pos = ap.next_position(2.0)  # the link still works
    assert pos is not None and np.all(np.isfinite(pos.pos_m))


def test_real_time_mode_streams_positions_and_takes_setpoints(rig):
    r = rig("ardupilot", lockstep=False)
    ap = r.ap
    _take_control(ap)
    track = fly(ap, [1.5, 0.0], sim_s=1.5)
    assert track[-1].pos_m[0] - track[0].pos_m[0] > 1.2
    # a lower position rate is honoured (SET_MESSAGE_INTERVAL), and 10 Hz answers keep control
    ap.request_rates(10.0)
    fly(ap, [0.0, 0.0], sim_s=0.3)  # let the new interval take effect
    track = fly(ap, [1.0, 0.0], sim_s=2.0)
    assert 14 <= len(track) <= 28
    assert ap.status().in_control


def test_telemetry_log_is_readable_by_pymavlink(rig, tmp_path):
    r = rig("px4", tlog_dir=tmp_path)
    ap = r.ap
    _take_control(ap)
    fly(ap, [1.0, 0.0], sim_s=0.5)
    ap.close()
    log = mavutil.mavlink_connection(str(tmp_path / "vehicle0.tlog"), dialect="ardupilotmega")
    types: dict[str, int] = {}
    while (m := log.recv_msg()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    log.close()
    assert types.get("HEARTBEAT", 0) >= 2
    assert types.get("LOCAL_POSITION_NED", 0) >= 10
    assert types.get("SET_POSITION_TARGET_LOCAL_NED", 0) >= 10
    assert types.get("COMMAND_LONG", 0) >= 2
    assert types.get("COMMAND_ACK", 0) >= 2


def test_request_rates_silences_the_streams_the_link_does_not_read(rig, caplog):
    """ATTITUDE, GPS_RAW_INT and SYS_STATUS (10 + 2 + 1 Hz from the simulator, never read) are
    turned off on this link as they arrive, and no refusal comes back; quiet=False leaves them
    on."""
    caplog.set_level(logging.WARNING, logger="onboard.mavlink_adapter")
    ignored = {}
    for quiet in (True, False):
        r = rig("px4")
        ap = r.ap
        ap.connect(5.0)
        ap.request_rates(50.0, quiet=quiet)
        ap.start_control(timeout_s=10.0, prestream_s=0.3)
        fly(ap, [0.0, 0.0], sim_s=0.5)  # the new intervals take effect
        before = ap.counters["ignored"]
        fly(ap, [0.5, 0.0], sim_s=3.0)
        ignored[quiet] = ap.counters["ignored"] - before
        assert ap.status().in_control
        r.close()
    # left: HOME_POSITION and GPS_GLOBAL_ORIGIN (0.5 and 0.1 Hz), unread without a mission origin
    assert ignored[True] <= 3
    assert ignored[False] >= 30
    assert "refused" not in caplog.text
