"""The companion computer's MAVLink link to its autopilot (PX4 or ArduPilot).

This module is the only place of the onboard side that touches pymavlink. Everything it hands
out is a plain frozen dataclass or a numpy array; no pymavlink object leaves it.

What it does, in the order a flight uses it:

1. :meth:`Autopilot.connect` listens on a UDP port (PX4 SITL convention: vehicle ``I`` on
   ``14540 + I``), waits for the autopilot's HEARTBEAT and tells PX4 from ArduPilot by its
   ``autopilot`` field.
2. :meth:`Autopilot.request_rates` asks for LOCAL_POSITION_NED (and EXTENDED_SYS_STATE) with
   MAV_CMD_SET_MESSAGE_INTERVAL; an ArduPilot that refuses it gets REQUEST_DATA_STREAM.
3. :meth:`Autopilot.start_control` streams zero-velocity setpoints, switches to OFFBOARD (PX4)
   or GUIDED (ArduPilot) and arms, each step confirmed by COMMAND_ACK and then by HEARTBEAT.
4. The control loop calls :meth:`Autopilot.next_position` and answers every position with
   :meth:`Autopilot.send_velocity` stamped with that position's ``time_boot_ms``. That is what
   a lockstep simulator waits for; a real autopilot ignores the stamp and simply sees a setpoint
   stream at the position rate (50 Hz requested, well above PX4's 2 Hz offboard minimum).
5. :meth:`Autopilot.hold` hands control back (PX4 AUTO.LOITER, ArduPilot BRAKE then LOITER).

Coordinates: local NED, x north, y east [m]; altitude is the autopilot's business (vz = 0).
Given a ``mission_origin``, positions are shifted from the autopilot's own frame (about its EKF
origin, learnt from GPS_GLOBAL_ORIGIN or HOME_POSITION) into the mission frame, and
:meth:`Autopilot.start_control` first learns that origin or refuses (:mod:`onboard.geo`).
Given a ``signing_key``, the link is MAVLink 2 signed both ways (:mod:`onboard.mavlink_signing`).

On a real vehicle (the simulator needs none of this):

- Take off first: ``start_control(..., takeoff_alt_m=H)``. Armed on the ground with vz = 0 the
  vehicle would stay there, and both autopilots disarm an idle armed vehicle after a while
  (PX4 COM_DISARM_PRFLT, ArduPilot DISARM_DELAY, about 10 s by default).
- PX4: a MAVLink instance in Onboard mode on the companion's port (MAV_n_CONFIG, MAV_n_MODE,
  MAV_n_RATE); COM_OF_LOSS_T (how long without setpoints before the offboard failsafe) and
  COM_OBL_RC_ACT (what it does then); without an RC transmitter COM_RC_IN_MODE = 4 and/or
  COM_RCL_EXCEPT bit 2 (value 4: no RC-loss failsafe in offboard); NAV_DLL_ACT for the ground
  link; a valid local position estimate (GPS, flow, mocap) or OFFBOARD is refused.
- ArduPilot copter: an EKF origin (GPS fix, or SET_GPS_GLOBAL_ORIGIN indoors) or GUIDED is
  refused; ARMING_CHECK passes; SERIALn_PROTOCOL = 2 (MAVLink 2) on the companion's port.
  A velocity command lasts 3 s, so the stream here (one per position, 50 Hz) is ample. Its
  GCS failsafe listens to SYSID_MYGCS (255), not to this companion's heartbeat.
- vz = 0 commands zero climb rate, not a fixed altitude: the autopilot's altitude estimate may
  drift slowly over a long flight.

Threading: an :class:`Autopilot` is used from one thread. Input is read only inside its calls
(``next_position``, ``status``, ``lost``, ...), which drain whatever is pending on the socket, so
a caller that stops calling stops noticing anything.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from onboard.errors import AutopilotError, ConfigError
from onboard.geo import FrameShift, GeoPoint, geo_from_ned
from onboard.mavlink_signing import (
    SignatureVerifier,
    SigningKey,
    is_signed,
    packet_message_id,
    signing_timestamp,
)

log = logging.getLogger(__name__)

DIALECT = "ardupilotmega"  # a superset of common: decodes PX4 and ArduPilot alike
DEFAULT_BASE_PORT = 14540

Flavour = Literal["px4", "ardupilot", "unknown"]

# SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position (bits 0-2), acceleration (6-8), yaw
# (10) and yaw rate (11); use vx, vy, vz.
VELOCITY_ONLY_TYPE_MASK = 0x0DC7

# streams both autopilots send by default and this link never reads: silenced on it by
# Autopilot.request_rates (SET_MESSAGE_INTERVAL -1), so that they cost neither the autopilot's
# link nor the companion's CPU; GLOBAL_POSITION_INT (home's altitude only) is slowed down
QUIET_STREAMS = (
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
)
GLOBAL_POSITION_HZ = 1.0
QUIET_RETRY_S = 5.0  # a stream still arriving this long after it was asked to stop: ask again
QUIET_ASKS = 3

# PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31.
PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "SIMPLE",
    10: "TERMINATION",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_AUTO_LOITER = 3
_PX4_MODE_CODES: dict[str, tuple[int, int]] = {
    name: (main, 0) for main, name in PX4_MAIN_MODES.items() if main != PX4_MAIN_AUTO
}
_PX4_MODE_CODES.update({f"AUTO.{name}": (PX4_MAIN_AUTO, sub) for sub, name in PX4_AUTO_SUB_MODES.items()})

# ArduCopter custom_mode numbers.
COPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
}
COPTER_GUIDED = 4
_COPTER_MODE_CODES = {name: number for number, name in COPTER_MODES.items()}
COPTER_LOITER = 5
COPTER_BRAKE = 17

_ACK_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
_ACK_ACCEPTED = 0
_ACK_TEMPORARILY_REJECTED = 1
_ACK_DENIED = 2
_ACK_IN_PROGRESS = 5

_UINT32_MAX = 2**32 - 1
_COMMAND_RETRY_S = 1.0  # resend an unanswered COMMAND_LONG after this long
_SETPOINT_STREAM_HZ = 20.0  # minimum setpoint rate while waiting inside this module
_MAX_PENDING_POSITIONS = 64
ORIGIN_TIMEOUT_S = 5.0  # start_control with a mission origin: how long to ask for the vehicle's
# origin (the heartbeat timeout instead if longer)


def default_url(vehicle_id: int, base_port: int = DEFAULT_BASE_PORT) -> str:
    """The listening URL of vehicle ``vehicle_id`` by the PX4 SITL convention (14540 + id)."""
    if vehicle_id < 0:
        raise ConfigError(f"vehicle id {vehicle_id}: expected an id >= 0")
    return f"udpin:0.0.0.0:{base_port + vehicle_id}"


# ---------------------------------------------------------------- value types


# a pause of the setpoint stream longer than this is counted and logged: the simulator's offboard
# failsafe takes over after 0.5 s by default, PX4's COM_OF_LOSS_T after 1 s
SETPOINT_GAP_WARN_S = 0.3
GAP_LOG_PERIOD_S = 10.0  # long pauses are logged at most once per this wall time, with a count


@dataclass(frozen=True)
class LocalPosition:
    """One LOCAL_POSITION_NED sample.

    ``pos_m`` [m; local NED, (north, east)], ``vel_mps`` [m/s; (north, east)], ``z_m`` [m; down
    positive], ``time_boot_ms`` the autopilot's stamp (simulated time in lockstep) and ``time_s``
    the same in seconds. Arrays are read-only.

    With a mission origin (:class:`Autopilot` ``mission_origin``) and the vehicle's origin known,
    ``pos_m`` is in the mission frame (``in_mission_frame``) and ``local_pos_m`` is what the
    autopilot reported; otherwise the two are the same. ``z_m`` is always the autopilot's.
    """

    time_boot_ms: int
    time_s: float
    pos_m: np.ndarray
    vel_mps: np.ndarray
    z_m: float
    local_pos_m: np.ndarray | None = None
    in_mission_frame: bool = False


@dataclass(frozen=True)
class AutopilotInfo:
    """Who answered: flavour ("px4" | "ardupilot" | "unknown"), MAVLink ids and the raw
    MAV_AUTOPILOT / MAV_TYPE numbers of its HEARTBEAT."""

    flavour: Flavour
    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int


@dataclass(frozen=True)
class VehicleStatus:
    """The autopilot's state as of its last HEARTBEAT.

    ``mode_name`` is e.g. "OFFBOARD", "AUTO.LOITER", "GUIDED", "" before any heartbeat;
    ``in_control`` is True when armed in OFFBOARD (PX4) or GUIDED (ArduPilot), i.e. when our
    setpoints fly the vehicle. ``heartbeat_age_s`` is wall-clock seconds since the last
    heartbeat (inf if none). ``landed_state`` is MAV_LANDED_STATE from EXTENDED_SYS_STATE
    (0 = undefined / not reported).
    """

    armed: bool
    mode_name: str
    in_control: bool
    heartbeat_age_s: float
    landed_state: int
    system_status: int = 0
    last_statustext: str = ""


def px4_mode_name(custom_mode: int) -> str:
    """Name of a PX4 custom_mode, e.g. ``6 << 16`` -> "OFFBOARD", ``4 << 16 | 3 << 24`` ->
    "AUTO.LOITER"; unknown numbers give "PX4(main.sub)"."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"PX4({main}.{sub})"
    if main == PX4_MAIN_AUTO:
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
    return name


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode word for a main / sub mode pair."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def ardupilot_mode_name(custom_mode: int) -> str:
    """Name of an ArduCopter custom_mode (4 -> "GUIDED"); unknown numbers give "MODE(n)"."""
    return COPTER_MODES.get(custom_mode, f"MODE({custom_mode})")


def sanitize_velocity(vel_mps: Any, max_speed_mps: float) -> np.ndarray:
    """A safe 2-D velocity [m/s; (north, east)] from anything.

    Not a finite 2-vector -> zero; otherwise its norm is clamped to ``max_speed_mps`` keeping the
    direction. Never raises.
    """
    try:
        v = np.asarray(vel_mps, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return np.zeros(2)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        return np.zeros(2)
    speed = float(math.hypot(v[0], v[1]))
    if speed > max_speed_mps:
        v = v * (max_speed_mps / speed)
    return v


_NETWORK_PREFIXES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
DEFAULT_SERIAL_BAUD = 921600


def parse_url(url: str) -> tuple[str, int]:
    """Split a MAVLink URL into (pymavlink device, baud rate).

    Accepted: ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT``, ``udp:HOST:PORT``,
    ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``serial:DEVICE[:BAUD]`` and a bare ``/dev/...``
    path with an optional ``,BAUD`` or ``:BAUD``. Anything else (log files, programs, ...) is a
    ConfigError naming the URL.
    """
    if not isinstance(url, str) or not url.strip():
        raise ConfigError(f"mavlink url {url!r}: expected a connection string like udpin:0.0.0.0:14540")
    url = url.strip()
    if url.startswith(_NETWORK_PREFIXES):
        rest = url.split(":", 1)[1]
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"mavlink url {url!r}: expected HOST:PORT with a port in [1, 65535] after the scheme")
        return url, DEFAULT_SERIAL_BAUD
    if url.startswith("serial:"):
        path = url[len("serial:"):]
    elif url.startswith("/dev/") or url.upper().startswith("COM"):
        path = url
    else:
        raise ConfigError(
            f"mavlink url {url!r}: expected udpin:/udpout:/udp:/tcp:/tcpin:HOST:PORT, "
            "serial:DEVICE[:BAUD] or a /dev/ path"
        )
    baud = DEFAULT_SERIAL_BAUD
    for sep in (",", ":"):
        head, found, tail = path.rpartition(sep)
        if found and tail.isdigit():
            path, baud = head, int(tail)
            break
    if not path or baud <= 0:
        raise ConfigError(f"mavlink url {url!r}: expected a serial device and a baud rate > 0")
    return path, baud


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# ---------------------------------------------------------------- the adapter


class Autopilot:
    """MAVLink 2 client of one autopilot.

    ``url`` is a MAVLink URL (see :func:`parse_url`: ``udpin:0.0.0.0:14540`` listens for PX4
    SITL instance 0; ``udpout:``, ``tcp:`` and ``serial:/dev/ttyAMA0:921600`` work too). ``target_system`` pins the
    autopilot's system id (else the first autopilot heartbeat decides). ``max_speed_mps`` bounds
    every setpoint. ``heartbeat_timeout_s`` is how long without a HEARTBEAT makes the link
    :attr:`lost`. ``tlog_path`` writes every message sent and received as a ``.tlog``.
    ``clock`` is the wall clock [s] behind every timeout (injectable for tests).

    ``signing_key``: sign every message sent (MAVLink 2 signing, link id ``signing_link_id``)
    and accept only correctly signed ones (see :mod:`onboard.mavlink_signing`); refused ones are
    counted ``refused_<reason>`` (unsigned, bad_signature, replayed, old_stream) and logged.

    ``mission_origin``: put positions into the mission frame about this point. The vehicle's
    own origin comes from GPS_GLOBAL_ORIGIN (or HOME_POSITION with home's local position); every
    :class:`LocalPosition` then carries mission-frame coordinates (``local_pos_m`` keeps the
    autopilot's), and :meth:`start_control` refuses to take control while the origin is unknown.
    Velocity setpoints need no conversion (the frames' axes are parallel, :mod:`onboard.geo`).
    """

    def __init__(
        self,
        url: str,
        *,
        target_system: int | None = None,
        max_speed_mps: float,
        heartbeat_timeout_s: float = 3.0,
        tlog_path: str | os.PathLike[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        signing_key: SigningKey | None = None,
        signing_link_id: int = 1,
        mission_origin: GeoPoint | None = None,
        setpoint_gap_warn_s: float | None = SETPOINT_GAP_WARN_S,
    ) -> None:
        parse_url(url)  # refuse a bad URL before anything else
        if not (_is_real(max_speed_mps) and math.isfinite(max_speed_mps) and max_speed_mps > 0):
            raise ConfigError(f"max_speed_mps {max_speed_mps!r}: expected a finite speed > 0 m/s")
        if not (_is_real(heartbeat_timeout_s) and math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0):
            raise ConfigError(f"heartbeat_timeout_s {heartbeat_timeout_s!r}: expected a timeout > 0 s")
        if target_system is not None and not 1 <= int(target_system) <= 255:
            raise ConfigError(f"target_system {target_system!r}: expected a MAVLink system id in [1, 255]")
        self.url = url
        self.max_speed_mps = float(max_speed_mps)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._clock = clock
        # a pause of the setpoint stream longer than this is counted and logged (None: never;
        # in lockstep the wall time between setpoints means nothing to the autopilot)
        self.setpoint_gap_warn_s = setpoint_gap_warn_s
        self._gap_logged_at: float | None = None  # the last pause logged (at most one per period)
        self._gaps_unreported = 0
        self._target_system: int | None = None if target_system is None else int(target_system)
        self._target_component = 1
        self._info: AutopilotInfo | None = None

        device, baud = parse_url(url)
        # pymavlink chooses the wire protocol of a connection's dialect from this variable when
        # the connection sets its dialect: MAVLink 2, as PX4 and ArduPilot speak it
        os.environ["MAVLINK20"] = "1"
        try:
            self._conn = mavutil.mavlink_connection(
                device,
                baud=baud,
                dialect=DIALECT,
                source_system=self._target_system or 1,
                source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                autoreconnect=True,
            )
        except (OSError, ValueError, ImportError) as e:
            raise AutopilotError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self._conn.robust_parsing = True
        self._conn.mav.robust_parsing = True
        self._verifier: SignatureVerifier | None = None
        self._signing_warned: dict[str, float] = {}
        if signing_key is not None:
            if not 0 <= int(signing_link_id) <= 255:
                raise ConfigError(f"signing_link_id {signing_link_id!r}: expected a link id in [0, 255]")
            self._conn.setup_signing(signing_key.secret, sign_outgoing=True, allow_unsigned_callback=None,
                                     initial_timestamp=signing_timestamp(time.time()),
                                     link_id=int(signing_link_id))
            # pymavlink's own check records a stream's timestamp before it compares the signature
            # (a forged packet could then block the genuine ones); this one checks it first
            self._verifier = SignatureVerifier(signing_key)
            self._conn.mav.check_signature = self._verifier.check
            log.info("MAVLink signing on (key %s, link id %d): unsigned messages are refused",
                     signing_key.fingerprint(), signing_link_id)
        self._mission_origin = mission_origin
        self._frame: FrameShift | None = None
        self._origin_source = ""

        self._tlog = None
        if tlog_path is not None:
            try:
                self._tlog = open(tlog_path, "wb")  # noqa: SIM115 - closed in close()
            except OSError as e:
                self._conn.close()
                raise AutopilotError(f"cannot open telemetry log {os.fspath(tlog_path)!r}: {e}") from e
            self._conn.mav.set_send_callback(self._log_sent)

        # state from the autopilot
        self._last_hb_wall: float | None = None
        self._opened_wall = self._clock()
        self._base_mode = 0
        self._custom_mode = 0
        self._system_status = 0
        self._landed_state = 0
        self._last_statustext = ""
        self._statustexts: list[str] = []
        self._texts_since = 0
        self._home_amsl_m: float | None = None
        self._lost_reported = False
        self._hb_count = 0
        self._acks: dict[int, int] = {}  # command -> last result
        self._pending: list[LocalPosition] = []
        self._last_position: LocalPosition | None = None
        self._last_time_boot_ms = 0
        self._interval_cmds: dict[int, float] = {}  # message id -> hz asked with SET_MESSAGE_INTERVAL
        self._quiet = False  # request_rates(quiet=True): streams not read are turned off
        # message id -> (asks, wall time of the last) to stop or slow a stream on this link
        self._quieted: dict[int, tuple[int, float]] = {}
        self._fallback_streams_sent = False

        # our side
        self._last_companion_hb_wall: float | None = None
        self._last_setpoint_wall: float | None = None
        self._closed = False
        self.counters: dict[str, int] = {
            "received": 0,
            "positions": 0,
            "positions_skipped": 0,
            "heartbeats": 0,
            "malformed": 0,
            "ignored": 0,
            "foreign": 0,
            "before_connect": 0,
            "setpoints_sent": 0,
            "setpoints_sanitized": 0,
            # the setpoint stream's pauses (wall time between two setpoints): the longest, and
            # how many were longer than SETPOINT_GAP_WARN_S (an offboard failsafe's territory)
            "setpoint_gap_max_ms": 0,
            "setpoint_gaps_long": 0,
            "commands_sent": 0,
            "send_errors": 0,
            "control_retries": 0,  # take-control attempts repeated (the mode was lost meanwhile)
            # signing (with a key): messages refused, by reason; without a key: signed ones seen
            "refused_unsigned": 0,
            "refused_bad_signature": 0,
            "refused_replayed": 0,
            "refused_old_stream": 0,
            "signed_unchecked": 0,
            "origin_updates": 0,  # the vehicle's origin learnt or changed (mission_origin)
        }

    # ------------------------------------------------------------ properties

    @property
    def info(self) -> AutopilotInfo | None:
        """What :meth:`connect` found, None before."""
        return self._info

    @property
    def flavour(self) -> Flavour:
        return self._info.flavour if self._info else "unknown"

    @property
    def setpoints_sent(self) -> int:
        return self.counters["setpoints_sent"]

    @property
    def last_position(self) -> LocalPosition | None:
        """The newest position received, answered or not."""
        return self._last_position

    @property
    def in_control(self) -> bool:
        """Armed in OFFBOARD (PX4) or GUIDED (ArduPilot) by the latest HEARTBEAT (drains
        pending input first)."""
        self._pump(0.0)
        return self._armed() and self._in_control()

    @property
    def lost(self) -> bool:
        """True when no HEARTBEAT came for ``heartbeat_timeout_s`` wall seconds (or never).

        Drains pending input first. A change is logged once (warning when lost, info when back).
        """
        self._pump(0.0)
        return self._update_lost()

    # ------------------------------------------------------------ connection

    def connect(self, timeout_s: float) -> AutopilotInfo:
        """Wait for the autopilot's HEARTBEAT and identify it.

        Heartbeats of ground stations, companions, gimbals, cameras (MAV_AUTOPILOT_INVALID) are
        skipped. Raises AutopilotError if none arrives within ``timeout_s`` wall seconds.
        """
        deadline = self._clock() + timeout_s
        while self._info is None:
            remaining = deadline - self._clock()
            if remaining <= 0:
                who = f"system {self._target_system}" if self._target_system else "any autopilot"
                raise AutopilotError(
                    f"no autopilot HEARTBEAT from {who} on {self.url} within {timeout_s:g} s"
                    + self._signing_hint()
                )
            self._pump(min(remaining, 0.1))
        log.info(
            "connected to %s autopilot system %d component %d (MAV_TYPE %d) on %s",
            self._info.flavour, self._info.system_id, self._info.component_id,
            self._info.vehicle_type, self.url,
        )
        self.send_heartbeat_if_due()
        return self._info

    def request_rates(self, position_hz: float = 50.0, *, quiet: bool = True) -> None:
        """Ask for LOCAL_POSITION_NED at ``position_hz`` and EXTENDED_SYS_STATE at 2 Hz.

        ``quiet``: from now on, the first message of a stream this link does not read
        (:data:`QUIET_STREAMS`: ATTITUDE, GPS_RAW_INT, SYS_STATUS) turns that stream off
        (interval -1), and the first GLOBAL_POSITION_INT, read only for home's altitude, slows it
        to :data:`GLOBAL_POSITION_HZ`. Only streams that do arrive are asked about, so an
        autopilot is never asked to change one it does not send. Every message that arrives
        wakes the control thread and is parsed in Python; on this simulator the three are about
        a quarter of what the autopilot sends, and a PX4 in Onboard mode streams more. The
        intervals apply to this link only.

        MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval [us]); the ACK is handled
        as it arrives: an ArduPilot that refuses gets REQUEST_DATA_STREAM (POSITION and
        EXTENDED_STATUS) instead. Does not block.
        """
        self._require_connected("request_rates")
        if not (math.isfinite(position_hz) and 0 < position_hz <= 1000):
            raise ConfigError(f"position_hz {position_hz!r}: expected a rate in (0, 1000] Hz")
        for msg_id, hz in (
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, position_hz),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
        ):
            self._interval_cmds[msg_id] = hz
            self._send_command(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz
            )
        self._quiet = quiet
        log.info("requested LOCAL_POSITION_NED at %.0f Hz%s", position_hz,
                 "; streams this link does not read are turned off as they arrive" if quiet else "")

    # ------------------------------------------------------------ taking control

    def start_control(
        self,
        timeout_s: float,
        *,
        prestream_s: float = 1.0,
        takeoff_alt_m: float | None = None,
    ) -> None:
        """Take control: the vehicle ends armed in OFFBOARD (PX4) or GUIDED (ArduPilot).

        Every wait in here answers each LOCAL_POSITION_NED with a zero-velocity setpoint stamped
        with its time_boot_ms and keeps a >= 20 Hz setpoint stream on a timer, so a lockstep
        simulator frozen at t = 0 and a real autopilot's offboard watchdog are both served.

        PX4, ``takeoff_alt_m`` None (vehicle already flying, or the simulator):
            stream setpoints for ``prestream_s`` (PX4 accepts OFFBOARD only while they stream;
            recent versions want > 1 s of them), MAV_CMD_DO_SET_MODE(1, 6, 0) until the HEARTBEAT
            shows OFFBOARD, MAV_CMD_COMPONENT_ARM_DISARM(1) until it shows armed.
        PX4 with ``takeoff_alt_m`` (vehicle on the ground):
            stream, arm in the current mode, MAV_CMD_NAV_TAKEOFF (param7 = home AMSL altitude +
            ``takeoff_alt_m`` when GLOBAL_POSITION_INT tells home's altitude, else NaN = the
            autopilot's MIS_TAKEOFF_ALT) until AUTO.TAKEOFF shows and then ends, then OFFBOARD.
        ArduPilot:
            MAV_CMD_DO_SET_MODE(1, 4) until GUIDED, arm; with ``takeoff_alt_m`` also
            MAV_CMD_NAV_TAKEOFF(param7 = ``takeoff_alt_m`` relative) and wait until the altitude
            is 90 % reached (a velocity setpoint would cut ArduCopter's takeoff climb short).

        Raises AutopilotError naming the step on a refusal (COMMAND_ACK not accepted, with the
        autopilot's STATUSTEXT) or when ``timeout_s`` wall seconds pass.
        """
        info = self._require_connected("start_control")
        if takeoff_alt_m is not None and not (math.isfinite(takeoff_alt_m) and takeoff_alt_m > 0):
            raise ConfigError(f"takeoff_alt_m {takeoff_alt_m!r}: expected an altitude > 0 m or None")
        deadline = self._clock() + timeout_s
        self._require_origin(deadline)  # before any mode change: no origin, no control
        if info.flavour == "px4":
            self._wait(prestream_s, lambda: False)
            if takeoff_alt_m is not None:
                self._arm(deadline)
                self._takeoff_px4(takeoff_alt_m, deadline)
            self._control_and_arm("OFFBOARD", deadline)
        elif info.flavour == "ardupilot":
            self._wait(min(prestream_s, 0.2), lambda: False)
            self._control_and_arm("GUIDED", deadline)
            if takeoff_alt_m is not None:
                self._takeoff_ardupilot(takeoff_alt_m, deadline)
        else:
            raise AutopilotError(
                f"start_control: autopilot type MAV_AUTOPILOT {info.autopilot} is neither PX4 nor "
                "ArduPilot; refusing to guess its modes"
            )
        log.info("in control: armed in %s", self._mode_name())

    def set_mode(self, mode_name: str, timeout_s: float = 3.0) -> None:
        """Switch to a named flight mode ("OFFBOARD", "AUTO.LOITER", "AUTO.LAND", "GUIDED",
        "BRAKE", "LAND", ...) and wait for the HEARTBEAT to show it.

        ConfigError for a name the flavour does not have; AutopilotError on refusal / timeout.
        """
        self._require_connected("set_mode")
        self._set_mode_until(mode_name, self._clock() + timeout_s)

    def land(self, timeout_s: float = 3.0) -> bool:
        """Best effort landing (PX4 AUTO.LAND, ArduPilot LAND); True if confirmed. Never raises."""
        if self._info is None or self._closed:
            return False
        try:
            self.set_mode("AUTO.LAND" if self.flavour == "px4" else "LAND", timeout_s)
        except (AutopilotError, ConfigError) as e:
            log.warning("%s", e)
            return False
        return True

    # ------------------------------------------------------------ one command, no waiting

    def request_arm(self) -> None:
        """Send MAV_CMD_COMPONENT_ARM_DISARM(1) once and return; :meth:`status` shows the
        result. For a caller that drives a sequence from the position stream itself (a lockstep
        simulator must see each command at the tick it answers, not at a wall-clock moment)."""
        self._require_connected("request_arm")
        self._send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def request_mode(self, mode_name: str) -> None:
        """Send the DO_SET_MODE of ``mode_name`` (as :meth:`set_mode`) once; does not wait."""
        self._require_connected("request_mode")
        params, _done = self._mode_command(mode_name)
        self._send_command(mavlink.MAV_CMD_DO_SET_MODE, *params)

    def request_takeoff(self, alt_m: float) -> None:
        """Send MAV_CMD_NAV_TAKEOFF to ``alt_m`` above home once, as :meth:`start_control`'s
        takeoff does (PX4: param7 AMSL from home's altitude, NaN when unknown; ArduPilot:
        relative); does not wait."""
        self._require_connected("request_takeoff")
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ConfigError(f"takeoff altitude {alt_m!r}: expected an altitude > 0 m")
        if self.flavour == "px4":
            target = math.nan if self._home_amsl_m is None else self._home_amsl_m + alt_m
            params = (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, target)
        else:
            params = (0.0, 0.0, 0.0, math.nan, 0.0, 0.0, float(alt_m))
        self._send_command(mavlink.MAV_CMD_NAV_TAKEOFF, *params)

    def take_refusal(self) -> str | None:
        """The newest refusal (a COMMAND_ACK neither accepted nor in progress) of an arm, mode
        or takeoff request since the last call, with the autopilot's newest STATUSTEXT; None if
        there was none."""
        for command, what in ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, "arm"),
                              (mavlink.MAV_CMD_DO_SET_MODE, "mode change"),
                              (mavlink.MAV_CMD_NAV_TAKEOFF, "take off")):
            result = self._acks.pop(command, None)
            if result is not None and result not in (_ACK_ACCEPTED, _ACK_IN_PROGRESS):
                said = self._statustexts[-1] if self._statustexts else ""
                return (f"{what} refused (COMMAND_ACK {_ACK_NAMES.get(result, result)}"
                        + (f"; it said {said!r}" if said else "") + ")")
        return None

    # ------------------------------------------------------------ start_control steps

    def _mode_command(self, mode_name: str) -> tuple[tuple[float, ...], Callable[[], bool]]:
        one = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.flavour == "px4":
            code = _PX4_MODE_CODES.get(mode_name)
            if code is None:
                raise ConfigError(
                    f"PX4 mode {mode_name!r}: expected one of {', '.join(sorted(_PX4_MODE_CODES))}"
                )
            main, sub = code
            return (one, float(main), float(sub)), lambda: self._mode_is_px4(main, sub)
        if self.flavour == "ardupilot":
            number = _COPTER_MODE_CODES.get(mode_name)
            if number is None:
                raise ConfigError(
                    f"ArduPilot mode {mode_name!r}: expected one of {', '.join(sorted(_COPTER_MODE_CODES))}"
                )
            return (one, float(number)), lambda: self._custom_mode == number
        raise AutopilotError(f"set_mode: unknown autopilot flavour, cannot name mode {mode_name!r}")

    def _set_mode_until(self, mode_name: str, deadline: float, *,
                        retry_denied: bool = False) -> None:
        params, done = self._mode_command(mode_name)
        self._command_until(f"switch to {mode_name}", mavlink.MAV_CMD_DO_SET_MODE, params, done,
                            deadline, retry_denied=retry_denied)

    def _control_and_arm(self, mode_name: str, deadline: float) -> None:
        """Switch to ``mode_name`` and arm, both holding at the end. Should the autopilot leave
        the mode meanwhile (an offboard watchdog fires when this process is starved of CPU and
        its setpoint stream stalls for a moment: seen on a heavily loaded machine), ask again
        until ``deadline`` instead of waiting for it to come back by itself. A switch the
        autopilot denies is asked for again until ``deadline`` too: PX4 denies OFFBOARD while
        the setpoint stream has paused (the same starved moment, before the switch), and the
        stream goes on meanwhile."""
        while True:
            self._set_mode_until(mode_name, deadline, retry_denied=True)
            self._arm(deadline)
            if self._in_control():
                return
            if self._clock() >= deadline:
                texts = self._fresh_texts()
                raise AutopilotError(f"arm: the autopilot left {mode_name} ({self._mode_name()} "
                                     f"at the deadline{'; it said ' + repr(texts) if texts else ''})"
                                     f" on {self.url}")
            self.counters["control_retries"] += 1
            log.warning("the autopilot left %s while arming (now %s; it said %r); asking again",
                        mode_name, self._mode_name(), self._fresh_texts())

    def _arm(self, deadline: float) -> None:
        """Arm, in whatever mode (:meth:`_control_and_arm` checks the mode afterwards)."""
        self._command_until("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), self._armed,
                            deadline)

    def _takeoff_px4(self, alt_m: float, deadline: float) -> None:
        target_amsl = math.nan
        if self._home_amsl_m is not None:
            target_amsl = self._home_amsl_m + alt_m
        else:
            log.warning("home altitude unknown (no GLOBAL_POSITION_INT): PX4 takes off to MIS_TAKEOFF_ALT")
        self._command_until(
            "take off",
            mavlink.MAV_CMD_NAV_TAKEOFF,
            (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, target_amsl),
            lambda: self._mode_is_px4(*_PX4_MODE_CODES["AUTO.TAKEOFF"]),
            deadline,
        )
        if not self._wait(max(deadline - self._clock(), 0.0),
                          lambda: not self._mode_is_px4(*_PX4_MODE_CODES["AUTO.TAKEOFF"])):
            raise AutopilotError(f"take off: still in AUTO.TAKEOFF at the deadline on {self.url}")
        log.info("takeoff done, now %s", self._mode_name())

    def _takeoff_ardupilot(self, alt_m: float, deadline: float) -> None:
        self._command_until(
            "take off",
            mavlink.MAV_CMD_NAV_TAKEOFF,
            (0.0, 0.0, 0.0, math.nan, 0.0, 0.0, float(alt_m)),
            lambda: False,
            deadline,
            accept_on_ack=True,
        )

        def high_enough() -> bool:
            p = self._last_position
            return p is not None and p.z_m <= -0.9 * alt_m

        if not self._wait(max(deadline - self._clock(), 0.0), high_enough):
            z = "unknown" if self._last_position is None else f"{-self._last_position.z_m:.1f} m"
            raise AutopilotError(f"take off: altitude {z} short of {alt_m:g} m at the deadline on {self.url}")
        log.info("takeoff done at %.1f m", -self._last_position.z_m if self._last_position else math.nan)

    def hold(self, timeout_s: float = 1.5) -> bool:
        """Hand control back to the autopilot to hold position; best effort, never raises.

        PX4: AUTO.LOITER (DO_SET_MODE 1, 4, 3). ArduPilot: BRAKE, or LOITER if BRAKE is refused.
        Zero-velocity setpoints keep answering positions meanwhile. Returns True when the
        HEARTBEAT confirmed the new mode within ``timeout_s``.
        """
        if self._info is None or self._closed:
            return False
        deadline = self._clock() + timeout_s
        names = ["AUTO.LOITER"] if self._info.flavour == "px4" else ["BRAKE", "LOITER"]
        for k, name in enumerate(names):
            # a fallback mode keeps at least half of the time
            share = deadline if k == len(names) - 1 else self._clock() + (deadline - self._clock()) / 2
            try:
                self._set_mode_until(name, share)
            except (AutopilotError, ConfigError) as e:
                log.warning("hold: %s", e)
                continue
            log.info("holding: %s", self._mode_name())
            return True
        return False

    # ------------------------------------------------------------ the loop

    def next_position(self, timeout_s: float) -> LocalPosition | None:
        """The newest unanswered LOCAL_POSITION_NED, waiting up to ``timeout_s`` for one.

        Older unanswered ones are dropped (counted ``positions_skipped``): in lockstep there is
        only ever one, in real time the newest is what matters. Other messages are processed on
        the way. None on timeout.
        """
        if self._closed:
            return None
        deadline = self._clock() + timeout_s
        while True:
            self._pump(0.0)
            if self._pending:
                pos = self._pending[-1]
                self.counters["positions_skipped"] += len(self._pending) - 1
                self._pending.clear()
                return pos
            self.send_heartbeat_if_due()
            remaining = deadline - self._clock()
            if remaining <= 0:
                self._update_lost()
                return None
            self._pump(min(remaining, 0.1), stop_on_position=True)

    def send_velocity(self, vel_mps: Any, *, time_boot_ms: int) -> np.ndarray:
        """Send a horizontal velocity setpoint [m/s; (north, east), local NED], vz = 0.

        SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, velocity-only type mask, stamped
        ``time_boot_ms`` (lockstep: the stamp of the position it answers; clipped to uint32).
        A non-finite or mis-shaped value becomes zero and the norm is clamped to
        ``max_speed_mps``. Returns the velocity actually sent. Never raises.
        """
        v = sanitize_velocity(vel_mps, self.max_speed_mps)
        try:
            raw = np.asarray(vel_mps, dtype=float).reshape(-1)
            changed = raw.shape != (2,) or not np.array_equal(raw, v)
        except (TypeError, ValueError):
            changed = True
        if changed:
            self.counters["setpoints_sanitized"] += 1
        try:
            stamp = int(time_boot_ms)
        except (TypeError, ValueError, OverflowError):
            stamp = self._last_time_boot_ms
        stamp = min(max(stamp, 0), _UINT32_MAX)
        self._send_setpoint(v, stamp)
        return v

    def status(self) -> VehicleStatus:
        """The vehicle's state (drains pending input first)."""
        self._pump(0.0)
        age = math.inf if self._last_hb_wall is None else self._clock() - self._last_hb_wall
        return VehicleStatus(
            armed=self._armed(),
            mode_name=self._mode_name(),
            in_control=self._armed() and self._in_control(),
            heartbeat_age_s=age,
            landed_state=self._landed_state,
            system_status=self._system_status,
            last_statustext=self._last_statustext,
        )

    def send_heartbeat_if_due(self) -> None:
        """Send the companion's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at 1 Hz. Never raises."""
        now = self._clock()
        if self._last_companion_hb_wall is not None and now - self._last_companion_hb_wall < 1.0:
            return
        self._last_companion_hb_wall = now
        try:
            self._conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        except (OSError, ValueError, struct.error) as e:
            self.counters["send_errors"] += 1
            log.debug("heartbeat send failed: %s", e)

    def close(self) -> None:
        """Close the socket and the telemetry log. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.close()
        except OSError as e:  # pragma: no cover - close of a UDP socket hardly fails
            log.debug("closing %s: %s", self.url, e)
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def __enter__(self) -> Autopilot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ internals: sending

    def _send_setpoint(self, v: np.ndarray, stamp: int) -> None:
        try:
            self._conn.mav.set_position_target_local_ned_send(
                stamp,
                self._target_system or 0,
                self._target_component,
                mavlink.MAV_FRAME_LOCAL_NED,
                VELOCITY_ONLY_TYPE_MASK,
                0.0, 0.0, 0.0,
                float(v[0]), float(v[1]), 0.0,
                0.0, 0.0, 0.0,
                0.0, 0.0,
            )
        except (OSError, ValueError, struct.error) as e:
            self.counters["send_errors"] += 1
            log.debug("setpoint send failed: %s", e)
            return
        self.counters["setpoints_sent"] += 1
        now = self._clock()
        if self._last_setpoint_wall is not None:
            gap_s = now - self._last_setpoint_wall
            gap_ms = round(gap_s * 1e3)
            if gap_ms > self.counters["setpoint_gap_max_ms"]:
                self.counters["setpoint_gap_max_ms"] = gap_ms
            warn_s = self.setpoint_gap_warn_s
            if warn_s is not None and gap_s > warn_s:
                self.counters["setpoint_gaps_long"] += 1
                self._gaps_unreported += 1
                if self._gap_logged_at is None or now - self._gap_logged_at >= GAP_LOG_PERIOD_S:
                    more = self._gaps_unreported - 1
                    log.warning("the setpoint stream paused for %d ms (over %.1f s: an offboard "
                                "failsafe may take over)%s", gap_ms, warn_s,
                                f"; {more} more such pauses since the last report" if more else "")
                    self._gap_logged_at, self._gaps_unreported = now, 0
        self._last_setpoint_wall = now

    def _send_command(self, command: int, *params: float, confirmation: int = 0) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        try:
            self._conn.mav.command_long_send(
                self._target_system or 0, self._target_component, command, confirmation, *p
            )
        except (OSError, ValueError, struct.error) as e:
            self.counters["send_errors"] += 1
            log.debug("command %d send failed: %s", command, e)
            return
        self.counters["commands_sent"] += 1

    def _log_sent(self, msg: Any) -> None:
        self._write_tlog(msg)

    def _write_tlog(self, msg: Any) -> None:
        if self._tlog is None:
            return
        try:
            usec = int(time.time() * 1e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())
        except (OSError, ValueError) as e:
            log.warning("telemetry log write failed, logging stopped: %s", e)
            self._tlog = None

    # ------------------------------------------------------------ internals: waiting

    def _wait(self, duration_s: float, done: Callable[[], bool]) -> bool:
        """Pump input for up to ``duration_s``, answering positions with zero setpoints and
        keeping the setpoint stream alive; True as soon as ``done()``."""
        deadline = self._clock() + duration_s
        while True:
            self._answer_pending_with_zero()
            if done():
                return True
            now = self._clock()
            if now >= deadline:
                return False
            if self._last_setpoint_wall is None or now - self._last_setpoint_wall >= 1.0 / _SETPOINT_STREAM_HZ:
                self._send_setpoint(np.zeros(2), self._last_time_boot_ms)
            self.send_heartbeat_if_due()
            self._pump(min(deadline - now, 0.5 / _SETPOINT_STREAM_HZ), stop_on_position=True)

    def _answer_pending_with_zero(self) -> None:
        if self._pending:
            stamp = self._pending[-1].time_boot_ms
            self.counters["positions_skipped"] += len(self._pending) - 1
            self._pending.clear()
            self._send_setpoint(np.zeros(2), stamp)

    def _command_until(
        self,
        what: str,
        command: int,
        params: tuple[float, ...],
        done: Callable[[], bool],
        deadline: float,
        *,
        accept_on_ack: bool = False,
        retry_denied: bool = False,
    ) -> None:
        """Send ``command`` (resent every second with a rising confirmation) until ``done()``
        holds on a HEARTBEAT received after the first send (or, with ``accept_on_ack``, until
        it is ACCEPTED). Raises AutopilotError on a refusing COMMAND_ACK or at ``deadline``;
        with ``retry_denied`` a DENIED one is counted (``control_retries``), logged and the
        command sent again at the next resend, until ``deadline`` (then the refusal is raised)."""
        self._acks.pop(command, None)
        hb_at_send = self._hb_count
        self._texts_since = len(self._statustexts)
        confirmation = 0
        last_sent = -math.inf
        last_result: int | None = None
        while True:
            now = self._clock()
            if now - last_sent >= _COMMAND_RETRY_S:
                self._send_command(command, *params, confirmation=min(confirmation, 255))
                confirmation += 1
                last_sent = now
            result = self._acks.pop(command, None)
            if result is not None:
                last_result = result
                if retry_denied and result == _ACK_DENIED:
                    self.counters["control_retries"] += 1
                    log.warning("%s denied (it said %r); asking again", what, self._fresh_texts())
                elif result not in (_ACK_ACCEPTED, _ACK_IN_PROGRESS, _ACK_TEMPORARILY_REJECTED):
                    raise AutopilotError(self._refusal(what, result))
                if accept_on_ack and result == _ACK_ACCEPTED:
                    return
            if self._hb_count > hb_at_send and done():
                return
            if self._update_lost() and self._last_hb_wall is not None:
                raise AutopilotError(
                    f"{what}: autopilot heartbeat lost for {self.heartbeat_timeout_s:g} s on {self.url}"
                )
            remaining = deadline - self._clock()
            if remaining <= 0:
                if last_result in (_ACK_TEMPORARILY_REJECTED, _ACK_DENIED):
                    raise AutopilotError(self._refusal(what, last_result))
                ack = "no COMMAND_ACK" if last_result is None else f"ACK {_ACK_NAMES.get(last_result, last_result)}"
                raise AutopilotError(
                    f"{what}: timed out ({ack}; autopilot reports {self._mode_name() or 'no mode'}, "
                    f"{'armed' if self._armed() else 'disarmed'}"
                    + (f"; it said {self._fresh_texts()!r}" if self._fresh_texts() else "")
                    + ")" + self._signing_hint()
                )
            # return at once on an ACK or a confirming heartbeat: in lockstep every moment spent
            # here is simulated time answered with zero velocity
            self._wait(
                min(remaining, 0.2, max(last_sent + _COMMAND_RETRY_S - self._clock(), 0.0)),
                lambda: command in self._acks or (self._hb_count > hb_at_send and done()),
            )

    def _refusal(self, what: str, result: int) -> str:
        # the reason usually comes as STATUSTEXT just before or just after the ACK
        if not self._fresh_texts():
            self._wait(0.3, lambda: bool(self._fresh_texts()))
        text = f"{what}: refused by the autopilot (COMMAND_ACK {_ACK_NAMES.get(result, str(result))}"
        reason = self._fresh_texts()
        if reason:
            text += f"; it said {reason!r}"
        return text + f") on {self.url}"

    def _fresh_texts(self) -> str:
        return "; ".join(self._statustexts[self._texts_since:][-3:])

    # ------------------------------------------------------------ internals: receiving

    def _pump(self, timeout_s: float, *, stop_on_position: bool = False) -> None:
        """Process every message pending now, then wait up to ``timeout_s`` for more (returning
        early after a position when ``stop_on_position``)."""
        if self._closed:
            return
        deadline = self._clock() + max(timeout_s, 0.0)
        while True:
            got_position = False
            while True:
                try:
                    msgs = self._read()
                except Exception as e:  # a broken datagram must never reach the control loop
                    self.counters["malformed"] += 1
                    log.debug("MAVLink receive error: %s", e)
                    break
                if msgs is None:
                    break
                for msg in msgs:
                    got_position |= self._handle(msg)
            if stop_on_position and got_position:
                return
            remaining = deadline - self._clock()
            if remaining <= 0:
                return
            try:
                self._conn.select(remaining)
            except (OSError, ValueError):
                return

    def _read(self) -> list[Any] | None:
        """The messages of the next datagram (UDP) or the next message (streams); None when
        nothing is pending. On UDP every datagram is parsed on its own, so a truncated or
        corrupt one cannot swallow the valid message that follows it."""
        conn = self._conn
        if not isinstance(conn, mavutil.mavudp):
            m = conn.recv_msg()
            return None if m is None else [m]
        data = conn.recv()
        if not data:
            return None
        mav = conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        msgs: list[Any] = []
        m = mav.parse_char(data)
        while m is not None:
            msgs.append(m)
            m = mav.parse_char(b"")
        if mav.buf_len() > 0:
            self.counters["malformed"] += 1  # a truncated packet at the end of the datagram
        if self._verifier is not None:  # never sign below what the other side has signed
            mav.signing.timestamp = max(mav.signing.timestamp, self._verifier.newest_timestamp + 1)
        return msgs

    def _handle(self, msg: Any) -> bool:
        """Digest one pymavlink message; True if it queued a position."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if self._verifier is not None and "signature" in str(getattr(msg, "reason", "")):
                self._on_refused_signature(bytes(msg.get_msgbuf()))
            else:
                self.counters["malformed"] += 1
            return False
        self.counters["received"] += 1
        if self._verifier is None and is_signed(msg.get_msgbuf()):
            self.counters["signed_unchecked"] += 1  # the autopilot signs; we hold no key
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            return self._on_heartbeat(msg, src_sys, src_comp)
        if self._info is None:
            self.counters["before_connect"] += 1
            return False
        if src_sys != self._target_system:
            self.counters["foreign"] += 1
            return False
        if src_comp != self._target_component:
            self.counters["foreign"] += 1
            return False
        self._write_tlog(msg)
        if mtype == "LOCAL_POSITION_NED":
            return self._on_position(msg)
        if mtype == "COMMAND_ACK":
            self._on_ack(msg)
        elif mtype == "STATUSTEXT":
            text = str(getattr(msg, "text", "")).rstrip("\x00").strip()
            if text:
                self._last_statustext = text
                self._statustexts.append(text)
                if len(self._statustexts) > 200:
                    drop = len(self._statustexts) - 100
                    del self._statustexts[:drop]
                    self._texts_since = max(0, self._texts_since - drop)
                level = logging.WARNING if int(msg.severity) <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
                log.log(level, "autopilot says: %s", text)
        elif mtype == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif mtype == "GLOBAL_POSITION_INT":
            if msg.alt != 0 or msg.relative_alt != 0:
                self._home_amsl_m = (int(msg.alt) - int(msg.relative_alt)) / 1000.0
            self._quiet_down(msg.get_msgId(), 1e6 / GLOBAL_POSITION_HZ)
        elif mtype == "SYSTEM_TIME":
            self._last_time_boot_ms = int(msg.time_boot_ms)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self._on_origin(int(msg.latitude), int(msg.longitude), int(msg.altitude), (0.0, 0.0, 0.0),
                            "GPS_GLOBAL_ORIGIN")
        elif mtype == "HOME_POSITION":
            # home's own local position tells where the local origin is from home
            self._on_origin(int(msg.latitude), int(msg.longitude), int(msg.altitude),
                            (float(msg.x), float(msg.y), float(msg.z)), "HOME_POSITION")
        else:
            self.counters["ignored"] += 1
            msg_id = msg.get_msgId()
            if msg_id in QUIET_STREAMS:
                self._quiet_down(msg_id, -1.0)
        return False

    def _quiet_down(self, msg_id: int, interval_us: float) -> None:
        """With ``quiet`` on: SET_MESSAGE_INTERVAL to ``interval_us`` (-1: off) for a stream
        that arrives and is not (or seldom) read; asked again if it still arrives
        QUIET_RETRY_S later (the command or its effect lost), at most QUIET_ASKS times (a
        slowed stream, which goes on arriving, once)."""
        if not self._quiet:
            return
        asks, last = self._quieted.get(msg_id, (0, -math.inf))
        now = self._clock()
        if asks >= (QUIET_ASKS if interval_us < 0 else 1) or now - last < QUIET_RETRY_S:
            return
        self._quieted[msg_id] = (asks + 1, now)
        self._send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    def _on_heartbeat(self, msg: Any, src_sys: int, src_comp: int) -> bool:
        if self._info is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in (
                mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL
            ):
                self.counters["foreign"] += 1
                return False
            if self._target_system is not None and src_sys != self._target_system:
                self.counters["foreign"] += 1
                return False
            if msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                flavour: Flavour = "px4"
            elif msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                flavour = "ardupilot"
            else:
                flavour = "unknown"
            self._target_system = src_sys
            self._target_component = src_comp
            self._conn.mav.srcSystem = src_sys  # a companion shares its autopilot's system id
            self._conn.target_system = src_sys
            self._conn.target_component = src_comp
            self._info = AutopilotInfo(
                flavour=flavour,
                system_id=src_sys,
                component_id=src_comp,
                autopilot=int(msg.autopilot),
                vehicle_type=int(msg.type),
            )
        elif src_sys != self._target_system or src_comp != self._target_component:
            self.counters["foreign"] += 1
            return False
        self._write_tlog(msg)
        self.counters["heartbeats"] += 1
        self._hb_count += 1
        self._last_hb_wall = self._clock()
        old = (self._base_mode, self._custom_mode)
        self._base_mode = int(msg.base_mode)
        self._custom_mode = int(msg.custom_mode)
        self._system_status = int(msg.system_status)
        if old != (self._base_mode, self._custom_mode):
            log.info("autopilot now %s, %s", self._mode_name(), "armed" if self._armed() else "disarmed")
        self._update_lost()
        return False

    def _on_position(self, msg: Any) -> bool:
        x, y, z = float(msg.x), float(msg.y), float(msg.z)
        vx, vy = float(msg.vx), float(msg.vy)
        if not all(math.isfinite(a) for a in (x, y, z, vx, vy)):
            self.counters["malformed"] += 1
            return False
        stamp = int(msg.time_boot_ms)
        if stamp + 1000 < self._last_time_boot_ms:
            log.warning("autopilot time went back from %d ms to %d ms (reboot?)", self._last_time_boot_ms, stamp)
        self._last_time_boot_ms = stamp
        local = _readonly(np.array([x, y]))
        frame = self._frame if self._mission_origin is not None else None
        pos = LocalPosition(
            time_boot_ms=stamp,
            time_s=stamp / 1000.0,
            pos_m=local if frame is None else _readonly(frame.to_mission_m(local)),
            vel_mps=_readonly(np.array([vx, vy])),
            z_m=z,  # altitude stays the autopilot's business (its own frame)
            local_pos_m=local,
            in_mission_frame=frame is not None,
        )
        self._last_position = pos
        self.counters["positions"] += 1
        self._pending.append(pos)
        if len(self._pending) > _MAX_PENDING_POSITIONS:
            self.counters["positions_skipped"] += len(self._pending) - 1
            del self._pending[:-1]
        return True

    def _on_origin(self, lat_e7: int, lon_e7: int, alt_mm: int, home_local_m: tuple[float, float, float],
                   source: str) -> None:
        """The vehicle's local origin from GPS_GLOBAL_ORIGIN (``home_local_m`` zero) or from
        HOME_POSITION (home's geodetic position and its local position ``home_local_m``)."""
        if self._mission_origin is None:
            self.counters["ignored"] += 1
            return
        if lat_e7 == 0 and lon_e7 == 0:
            return  # what autopilots send while they have no origin yet
        if source != "GPS_GLOBAL_ORIGIN" and self._origin_source == "GPS_GLOBAL_ORIGIN":
            return  # the origin itself beats one worked out from home
        try:
            point = GeoPoint.from_mavlink(lat_e7, lon_e7, alt_mm)
            if any(home_local_m):
                if not all(math.isfinite(v) for v in home_local_m):
                    raise ConfigError(f"{source}: non-finite local position {home_local_m}")
                point = geo_from_ned(point, -home_local_m[0], -home_local_m[1], -home_local_m[2])
        except ConfigError as e:
            self.counters["malformed"] += 1
            log.warning("ignoring the vehicle origin in %s: %s", source, e)
            return
        if self._frame is not None and self._frame.vehicle_origin == point:
            return
        old, old_source = self._frame, self._origin_source
        self._frame = FrameShift.between(self._mission_origin, point)
        self._origin_source = source
        self.counters["origin_updates"] += 1
        n, e, d = self._frame.origin_in_mission_m
        if old is None or old_source != source:
            log.info("vehicle origin %.7f, %.7f, %.2f m AMSL (%s): %.3f m north, %.3f m east, %.3f m "
                     "down of the mission origin", point.lat_deg, point.lon_deg, point.alt_m, source, n, e, d)
        else:
            jump = float(np.hypot(*(np.array([n, e]) - np.array(old.origin_in_mission_m[:2]))))
            log.warning("vehicle origin changed (%s, EKF origin reset?): positions jump by %.3f m in the "
                        "mission frame; now %.3f m north, %.3f m east of the mission origin",
                        source, jump, n, e)

    @property
    def frame(self) -> FrameShift | None:
        """The vehicle's frame against the mission frame, once its origin is known (else None,
        also without a mission origin)."""
        return self._frame

    def learn_origin(self, timeout_s: float = ORIGIN_TIMEOUT_S) -> FrameShift:
        """The vehicle's frame against the mission frame, asking the autopilot for its origin if
        it is not known yet (what :meth:`start_control` does first). AutopilotError saying why
        when it cannot be learnt within ``timeout_s`` (at most the longer of ORIGIN_TIMEOUT_S and
        the heartbeat timeout); ConfigError without a mission origin."""
        self._require_connected("learn_origin")
        if self._mission_origin is None:
            raise ConfigError("learn_origin: this Autopilot has no mission_origin to put positions against")
        self._require_origin(self._clock() + timeout_s)
        assert self._frame is not None
        return self._frame

    def _require_origin(self, deadline: float) -> None:
        """Learn the vehicle's origin (asking for GPS_GLOBAL_ORIGIN and HOME_POSITION with
        MAV_CMD_REQUEST_MESSAGE, once a second) before ``deadline``, at most ORIGIN_TIMEOUT_S
        (or the heartbeat timeout if longer);
        AutopilotError naming why not otherwise. Positions keep being answered with zero
        setpoints meanwhile."""
        if self._frame is not None or self._mission_origin is None:
            return
        t0 = self._clock()
        # a lockstep simulator starved of CPU (a long heartbeat timeout) may answer late
        limit = min(deadline, t0 + max(ORIGIN_TIMEOUT_S, self.heartbeat_timeout_s))
        while self._frame is None:
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
                self._send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))
            remaining = limit - self._clock()
            if remaining <= 0:
                break
            self._wait(min(remaining, _COMMAND_RETRY_S), lambda: self._frame is not None)
        if self._frame is None:
            o = self._mission_origin
            raise AutopilotError(
                "refusing to take control: the vehicle's origin is unknown (no GPS_GLOBAL_ORIGIN and no "
                f"HOME_POSITION within {self._clock() - t0:.1f} s of asking), so its LOCAL_POSITION_NED cannot "
                f"be put into the mission frame about {o.lat_deg:.7f}, {o.lon_deg:.7f}; does the autopilot "
                f"have a position fix and an EKF origin (ArduPilot indoors: SET_GPS_GLOBAL_ORIGIN)? on {self.url}"
            )

    def _on_refused_signature(self, packet: bytes) -> None:
        assert self._verifier is not None
        reason = self._verifier.reason_for(packet)
        self.counters[f"refused_{reason}"] = self.counters.get(f"refused_{reason}", 0) + 1
        now = self._clock()
        if now - self._signing_warned.get(reason, -math.inf) >= 5.0:
            self._signing_warned[reason] = now
            msg_id = packet_message_id(packet)
            log.warning("signing: refused MAVLink message id %s: %s (%d refused so far for this reason); "
                        "does the autopilot sign with the same key?",
                        msg_id, reason.replace("_", " "), self.counters[f"refused_{reason}"])

    def _signing_hint(self) -> str:
        """Why nothing may be answering: signing refusals on either side."""
        refused = {k[len("refused_"):]: v for k, v in self.counters.items() if k.startswith("refused_") and v}
        if refused:
            return ("; refused for signing: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in refused.items())
                    + " (the same --mavlink-key on both ends?)")
        if self._verifier is None and self.counters["signed_unchecked"]:
            return "; the autopilot signs its messages: it may refuse ours unless given its --mavlink-key"
        return ""

    def _on_ack(self, msg: Any) -> None:
        tgt_sys = int(getattr(msg, "target_system", 0) or 0)
        tgt_comp = int(getattr(msg, "target_component", 0) or 0)
        if (tgt_sys and tgt_sys != self._conn.mav.srcSystem) or (
            tgt_comp and tgt_comp != mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
        ):
            self.counters["foreign"] += 1
            return
        command, result = int(msg.command), int(msg.result)
        self._acks[command] = result
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if result != _ACK_ACCEPTED:
                log.warning("SET_MESSAGE_INTERVAL refused (%s)", _ACK_NAMES.get(result, result))
                self._request_streams_fallback()
        elif result not in (_ACK_ACCEPTED, _ACK_IN_PROGRESS):
            log.warning("command %d refused: %s", command, _ACK_NAMES.get(result, result))

    def _request_streams_fallback(self) -> None:
        """Older ArduPilot: REQUEST_DATA_STREAM for POSITION and EXTENDED_STATUS."""
        if self._fallback_streams_sent or self.flavour != "ardupilot" or not self._interval_cmds:
            return
        self._fallback_streams_sent = True
        hz = max(1, round(max(self._interval_cmds.values())))
        for stream in (mavlink.MAV_DATA_STREAM_POSITION, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS):
            try:
                self._conn.mav.request_data_stream_send(
                    self._target_system or 0, self._target_component, stream, hz, 1
                )
            except (OSError, ValueError, struct.error):
                self.counters["send_errors"] += 1
        log.info("requested data streams at %d Hz instead", hz)

    # ------------------------------------------------------------ internals: state

    def _require_connected(self, what: str) -> AutopilotInfo:
        if self._closed:
            raise AutopilotError(f"{what}: the MAVLink connection {self.url} is closed")
        if self._info is None:
            raise AutopilotError(f"{what}: not connected; call connect() first")
        return self._info

    def _armed(self) -> bool:
        return bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _mode_is_px4(self, main: int, sub: int | None = None) -> bool:
        if (self._custom_mode >> 16) & 0xFF != main:
            return False
        return sub is None or (self._custom_mode >> 24) & 0xFF == sub

    def _in_control(self) -> bool:
        if self.flavour == "px4":
            return self._mode_is_px4(PX4_MAIN_OFFBOARD)
        if self.flavour == "ardupilot":
            return self._custom_mode == COPTER_GUIDED
        return False

    def _mode_name(self) -> str:
        if self._last_hb_wall is None:
            return ""
        if self.flavour == "px4":
            return px4_mode_name(self._custom_mode)
        if self.flavour == "ardupilot":
            return ardupilot_mode_name(self._custom_mode)
        return f"MODE({self._custom_mode})"

    def _update_lost(self) -> bool:
        now = self._clock()
        ref = self._last_hb_wall if self._last_hb_wall is not None else self._opened_wall
        lost = self._last_hb_wall is None or now - ref > self.heartbeat_timeout_s
        if self._last_hb_wall is None:
            # never heard: only report it once the timeout has passed since opening
            report = now - ref > self.heartbeat_timeout_s
        else:
            report = lost
        if report and not self._lost_reported:
            self._lost_reported = True
            log.warning(
                "autopilot heartbeat lost: none for %.1f s on %s", now - ref, self.url
            )
        elif not lost and self._lost_reported:
            self._lost_reported = False
            log.info("autopilot heartbeat back on %s", self.url)
        return lost
