"""Pure parts of the MAVLink adapter: mode naming, setpoint sanitising, URL and argument checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard.errors import ConfigError
from onboard.mavlink_adapter import (
    VELOCITY_ONLY_TYPE_MASK,
    Autopilot,
    ardupilot_mode_name,
    default_url,
    parse_url,
    px4_custom_mode,
    px4_mode_name,
    sanitize_velocity,
)

pytestmark = pytest.mark.unit


def test_px4_mode_encoding_matches_px4_layout():
    # main mode in bits 16-23, sub mode in bits 24-31
    assert px4_custom_mode(6) == 0x0006_0000
    assert px4_custom_mode(4, 3) == 0x0304_0000
    assert px4_mode_name(px4_custom_mode(6)) == "OFFBOARD"
    assert px4_mode_name(px4_custom_mode(4, 3)) == "AUTO.LOITER"
    assert px4_mode_name(px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(3)) == "POSCTL"
    assert px4_mode_name(px4_custom_mode(42, 7)) == "PX4(42.7)"


def test_ardupilot_copter_mode_names():
    assert ardupilot_mode_name(4) == "GUIDED"
    assert ardupilot_mode_name(17) == "BRAKE"
    assert ardupilot_mode_name(5) == "LOITER"
    assert ardupilot_mode_name(99) == "MODE(99)"


def test_velocity_only_mask_ignores_position_acceleration_and_yaw():
    ignored = {bit for bit in range(16) if VELOCITY_ONLY_TYPE_MASK >> bit & 1}
    assert ignored == {0, 1, 2, 6, 7, 8, 10, 11}


@pytest.mark.parametrize(
    "bad",
    [
        [math.nan, 1.0],
        [1.0, math.inf],
        [-math.inf, 0.0],
        [1.0, 2.0, 3.0],
        [],
        "fast",
        None,
        [[1.0], [2.0], [3.0]],
        object(),
    ],
)
def test_sanitize_turns_anything_malformed_into_zero(bad):
    out = sanitize_velocity(bad, 2.0)
    assert out.shape == (2,)
    assert np.array_equal(out, np.zeros(2))


def test_sanitize_clamps_the_norm_and_keeps_the_direction():
    out = sanitize_velocity([3.0, 4.0], 2.0)
    assert math.hypot(*out) == pytest.approx(2.0)
    assert out[1] / out[0] == pytest.approx(4.0 / 3.0)


def test_sanitize_leaves_an_allowed_velocity_alone():
    out = sanitize_velocity(np.array([0.3, -1.2]), 2.0)
    assert np.array_equal(out, [0.3, -1.2])


@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=3),
    st.floats(min_value=0.01, max_value=50.0),
)
def test_sanitize_output_is_always_finite_and_bounded(values, vmax):
    out = sanitize_velocity(values, vmax)
    assert out.shape == (2,)
    assert np.all(np.isfinite(out))
    assert math.hypot(*out) <= vmax * (1 + 1e-12)


def test_default_url_follows_px4_sitl_ports():
    assert default_url(0) == "udpin:0.0.0.0:14540"
    assert default_url(3) == "udpin:0.0.0.0:14543"
    assert default_url(2, base_port=16000) == "udpin:0.0.0.0:16002"
    with pytest.raises(ConfigError, match="vehicle id -1"):
        default_url(-1)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_speed_mps": 0.0}, "max_speed_mps"),
        ({"max_speed_mps": math.nan}, "max_speed_mps"),
        ({"max_speed_mps": 2.0, "heartbeat_timeout_s": -1.0}, "heartbeat_timeout_s"),
        ({"max_speed_mps": 2.0, "target_system": 0}, "target_system"),
        ({"max_speed_mps": 2.0, "target_system": 300}, "target_system"),
    ],
)
def test_bad_arguments_are_refused_before_any_socket_opens(kwargs, field):
    # validation precedes opening the connection, so this never binds the port
    with pytest.raises(ConfigError, match=field):
        Autopilot("udpin:127.0.0.1:1", **kwargs)


def test_empty_url_is_refused():
    with pytest.raises(ConfigError, match="mavlink url"):
        Autopilot("", max_speed_mps=1.0)


@pytest.mark.parametrize(
    ("url", "device", "baud"),
    [
        ("udpin:0.0.0.0:14540", "udpin:0.0.0.0:14540", 921600),
        ("udpout:192.168.1.5:14550", "udpout:192.168.1.5:14550", 921600),
        ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", 921600),
        ("serial:/dev/ttyAMA0:921600", "/dev/ttyAMA0", 921600),
        ("serial:/dev/ttyUSB0", "/dev/ttyUSB0", 921600),
        ("/dev/ttyACM0,57600", "/dev/ttyACM0", 57600),
        ("/dev/serial/by-id/usb-Hex_ProfiCNC_CubeOrange-if00:115200",
         "/dev/serial/by-id/usb-Hex_ProfiCNC_CubeOrange-if00", 115200),
    ],
)
def test_parse_url_accepts_network_and_serial_links(url, device, baud):
    assert parse_url(url) == (device, baud)


@pytest.mark.parametrize(
    "url",
    ["", "   ", "flight.tlog", "/tmp/run/vehicle0.tlog", "udpin:0.0.0.0", "udpin:0.0.0.0:99999",
     "udp:host:port", "http://example:80", "./px4.elf"],
)
def test_parse_url_refuses_anything_else_with_the_url_named(url):
    with pytest.raises(ConfigError, match="mavlink url"):
        parse_url(url)
