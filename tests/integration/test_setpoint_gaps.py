"""The autopilot link counts the pauses of its setpoint stream (the time between two setpoints
it sent) and logs the long ones: an offboard failsafe takes over after such a pause."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from onboard.mavlink_adapter import SETPOINT_GAP_WARN_S, Autopilot

pytestmark = pytest.mark.integration


def test_setpoint_stream_pauses_are_counted_and_the_long_ones_logged(caplog) -> None:
    now = [100.0]
    # MAVLink over UDP to the discard port of loopback: the datagrams go nowhere
    ap = Autopilot("udpout:127.0.0.1:9", max_speed_mps=2.0, clock=lambda: now[0])
    try:
        with caplog.at_level(logging.WARNING, logger="onboard.mavlink_adapter"):
            for step_s in (0.02, 0.02, 0.12, 0.02, SETPOINT_GAP_WARN_S + 0.15, 0.02):
                ap.send_velocity(np.array([0.5, 0.0]), time_boot_ms=int(now[0] * 1e3))
                now[0] += step_s
            ap.send_velocity(np.zeros(2), time_boot_ms=int(now[0] * 1e3))
    finally:
        ap.close()
    assert ap.counters["setpoints_sent"] == 7
    long_ms = round((SETPOINT_GAP_WARN_S + 0.15) * 1e3)
    assert ap.counters["setpoint_gap_max_ms"] == long_ms
    assert ap.counters["setpoint_gaps_long"] == 1
    assert [r.getMessage() for r in caplog.records if "paused" in r.getMessage()] == [
        f"the setpoint stream paused for {long_ms} ms (over {SETPOINT_GAP_WARN_S:.1f} s: an "
        "offboard failsafe may take over)"]


def test_in_lockstep_a_pause_is_counted_but_not_called_long(caplog) -> None:
    now = [0.0]
    ap = Autopilot("udpout:127.0.0.1:9", max_speed_mps=2.0, clock=lambda: now[0],
                   setpoint_gap_warn_s=None)
    try:
        with caplog.at_level(logging.WARNING, logger="onboard.mavlink_adapter"):
            for _ in range(3):
                ap.send_velocity(np.zeros(2), time_boot_ms=0)
                now[0] += 5.0  # the simulator waited for a slow vehicle: time stood still
    finally:
        ap.close()
    assert ap.counters["setpoint_gap_max_ms"] == 5000
    assert ap.counters["setpoint_gaps_long"] == 0
    assert not [r for r in caplog.records if "paused" in r.getMessage()]


def test_a_starved_stream_is_reported_once_per_period_with_a_count(caplog) -> None:
    now = [0.0]
    ap = Autopilot("udpout:127.0.0.1:9", max_speed_mps=2.0, clock=lambda: now[0])
    try:
        with caplog.at_level(logging.WARNING, logger="onboard.mavlink_adapter"):
            for _ in range(30):  # a pause of 0.5 s every 0.5 s for 15 s
                ap.send_velocity(np.zeros(2), time_boot_ms=0)
                now[0] += 0.5
    finally:
        ap.close()
    assert ap.counters["setpoint_gaps_long"] == 29
    logged = [r.getMessage() for r in caplog.records if "paused" in r.getMessage()]
    assert len(logged) == 2  # at 0.5 s, and 10 s later with the count of those in between
    assert logged[1].endswith("; 19 more such pauses since the last report")
