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

from onboard.errors import AutopilotError, ConfigError

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

log = logging.getLogger(__name__)

DIALECT = "ardupilotmega"  # a superset of common: decodes PX4 and ArduPilot alike
DEFAULT_BASE_PORT = 14540

Flavour = Literal["px4", "ardupilot", "unknown"]

# SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position (bits 0-2), acceleration (6-8), yaw
# (10) and yaw rate (11); use vx, vy, vz.
VELOCITY_ONLY_TYPE_MASK = 0x0DC7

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
_ACK_IN_PROGRESS = 5

_UINT32_MAX = 2**32 - 1
_COMMAND_RETRY_S = 1.0  # resend an unanswered COMMAND_LONG after this long
_SETPOINT_STREAM_HZ = 20.0  # minimum setpoint rate while waiting inside this module
_MAX_PENDING_POSITIONS = 64


def default_url(vehicle_id: int, base_port: int = DEFAULT_BASE_PORT) -> str:
    """The listening URL of vehicle ``vehicle_id`` by the PX4 SITL convention (14540 + id)."""
    if vehicle_id < 0:
        raise ConfigError(f"vehicle id {vehicle_id}: expected an id >= 0")
    return f"udpin:0.0.0.0:{base_port + vehicle_id}"


# ---------------------------------------------------------------- value types


@dataclass(frozen=True)
class LocalPosition:
    """One LOCAL_POSITION_NED sample.

    ``pos_m`` [m; local NED, (north, east)], ``vel_mps`` [m/s; (north, east)], ``z_m`` [m; down
    positive], ``time_boot_ms`` the autopilot's stamp (simulated time in lockstep) and ``time_s``
    the same in seconds. Arrays are read-only.
    """

    time_boot_ms: int
    time_s: float
    pos_m: np.ndarray
    vel_mps: np.ndarray
    z_m: float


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


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# ---------------------------------------------------------------- the adapter


class Autopilot:
    """MAVLink 2 client of one autopilot.

    ``url`` is a pymavlink connection string (``udpin:0.0.0.0:14540`` listens for PX4 SITL
    instance 0; ``udpout:``, ``tcp:`` and serial devices work too). ``target_system`` pins the
    autopilot's system id (else the first autopilot heartbeat decides). ``max_speed_mps`` bounds
    every setpoint. ``heartbeat_timeout_s`` is how long without a HEARTBEAT makes the link
    :attr:`lost`. ``tlog_path`` writes every message sent and received as a ``.tlog``.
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
    ) -> None:
        if not isinstance(url, str) or not url:
            raise ConfigError(f"mavlink url {url!r}: expected a connection string like udpin:0.0.0.0:14540")
        if not (isinstance(max_speed_mps, (int, float)) and math.isfinite(max_speed_mps) and max_speed_mps > 0):
            raise ConfigError(f"max_speed_mps {max_speed_mps!r}: expected a finite speed > 0 m/s")
        if not (math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0):
            raise ConfigError(f"heartbeat_timeout_s {heartbeat_timeout_s!r}: expected a timeout > 0 s")
        if target_system is not None and not 1 <= int(target_system) <= 255:
            raise ConfigError(f"target_system {target_system!r}: expected a MAVLink system id in [1, 255]")
        self.url = url
        self.max_speed_mps = float(max_speed_mps)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._clock = clock
        self._target_system: int | None = None if target_system is None else int(target_system)
        self._target_component = 1
        self._info: AutopilotInfo | None = None

        try:
            self._conn = mavutil.mavlink_connection(
                url,
                dialect=DIALECT,
                source_system=self._target_system or 1,
                source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                autoreconnect=True,
            )
        except (OSError, ValueError) as e:
            raise AutopilotError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self._conn.robust_parsing = True
        self._conn.mav.robust_parsing = True

        self._tlog = None
        if tlog_path is not None:
            try:
                self._tlog = open(tlog_path, "wb")  # noqa: SIM115 - closed in close()
            except OSError as e:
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
        self._lost_reported = False
        self._hb_count = 0
        self._acks: dict[int, int] = {}  # command -> last result
        self._pending: list[LocalPosition] = []
        self._last_position: LocalPosition | None = None
        self._last_time_boot_ms = 0
        self._interval_cmds: dict[int, float] = {}  # message id -> hz asked with SET_MESSAGE_INTERVAL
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
            "setpoints_sent": 0,
            "setpoints_sanitized": 0,
            "commands_sent": 0,
            "send_errors": 0,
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
                )
            self._pump(min(remaining, 0.1))
        log.info(
            "connected to %s autopilot system %d component %d (MAV_TYPE %d) on %s",
            self._info.flavour, self._info.system_id, self._info.component_id,
            self._info.vehicle_type, self.url,
        )
        self.send_heartbeat_if_due()
        return self._info

    def request_rates(self, position_hz: float = 50.0) -> None:
        """Ask for LOCAL_POSITION_NED at ``position_hz`` and EXTENDED_SYS_STATE at 2 Hz.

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
        log.info("requested LOCAL_POSITION_NED at %.0f Hz", position_hz)

    # ------------------------------------------------------------ taking control

    def start_control(self, timeout_s: float, *, prestream_s: float = 1.0) -> None:
        """Take control: the vehicle ends armed in OFFBOARD (PX4) or GUIDED (ArduPilot).

        Sequence (every wait also answers each LOCAL_POSITION_NED with a zero-velocity setpoint
        stamped with its time_boot_ms, and keeps a >= 20 Hz setpoint stream on a timer):

        - PX4: stream setpoints for ``prestream_s`` (PX4 wants the stream before it accepts
          OFFBOARD; recent versions want > 1 s), MAV_CMD_DO_SET_MODE(1, 6, 0) until the
          HEARTBEAT shows OFFBOARD, then MAV_CMD_COMPONENT_ARM_DISARM(1) until it shows armed.
        - ArduPilot: MAV_CMD_DO_SET_MODE(1, 4) until GUIDED, then arm the same way.

        No takeoff is commanded: a simulated point mass already flies at altitude. A real
        vehicle on the ground needs one (see the module's report / ``docs``). Raises
        AutopilotError naming the step on a refusal (COMMAND_ACK not accepted, with the last
        STATUSTEXT) or when ``timeout_s`` wall seconds pass.
        """
        info = self._require_connected("start_control")
        deadline = self._clock() + timeout_s
        if info.flavour == "px4":
            self._wait(prestream_s, lambda: False)
            self._command_until(
                "switch to OFFBOARD",
                mavlink.MAV_CMD_DO_SET_MODE,
                (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_OFFBOARD), 0.0),
                lambda: self._mode_is_px4(PX4_MAIN_OFFBOARD),
                deadline,
            )
        elif info.flavour == "ardupilot":
            self._wait(min(prestream_s, 0.2), lambda: False)
            self._command_until(
                "switch to GUIDED",
                mavlink.MAV_CMD_DO_SET_MODE,
                (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_GUIDED)),
                lambda: self._custom_mode == COPTER_GUIDED,
                deadline,
            )
        else:
            raise AutopilotError(
                f"start_control: autopilot type MAV_AUTOPILOT {info.autopilot} is neither PX4 nor "
                "ArduPilot; refusing to guess its modes"
            )
        self._command_until(
            "arm",
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            (1.0,),
            lambda: self._armed() and self._in_control(),
            deadline,
        )
        log.info("in control: armed in %s", self._mode_name())

    def hold(self, timeout_s: float = 1.5) -> bool:
        """Hand control back to the autopilot to hold position; best effort, never raises.

        PX4: AUTO.LOITER (DO_SET_MODE 1, 4, 3). ArduPilot: BRAKE, or LOITER if BRAKE is refused.
        Zero-velocity setpoints keep answering positions meanwhile. Returns True when the
        HEARTBEAT confirmed the new mode within ``timeout_s``.
        """
        if self._info is None or self._closed:
            return False
        deadline = self._clock() + timeout_s
        attempts: list[tuple[str, tuple[float, ...], Callable[[], bool]]]
        if self._info.flavour == "px4":
            attempts = [(
                "hold (AUTO.LOITER)",
                (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LOITER)),
                lambda: self._mode_is_px4(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
            )]
        elif self._info.flavour == "ardupilot":
            one = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            attempts = [
                ("hold (BRAKE)", (one, float(COPTER_BRAKE)), lambda: self._custom_mode == COPTER_BRAKE),
                ("hold (LOITER)", (one, float(COPTER_LOITER)), lambda: self._custom_mode == COPTER_LOITER),
            ]
        else:
            return False
        for what, params, done in attempts:
            try:
                self._command_until(what, mavlink.MAV_CMD_DO_SET_MODE, params, done, deadline)
            except AutopilotError as e:
                log.warning("%s", e)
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
        self._last_setpoint_wall = self._clock()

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
    ) -> None:
        """Send ``command`` (resent every second with a rising confirmation) until ``done()``
        holds on a HEARTBEAT received after the first send. Raises AutopilotError on a refusing
        COMMAND_ACK or at ``deadline``."""
        self._acks.pop(command, None)
        hb_at_send = self._hb_count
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
                if result not in (_ACK_ACCEPTED, _ACK_IN_PROGRESS, _ACK_TEMPORARILY_REJECTED):
                    raise AutopilotError(self._refusal(what, result))
            if self._hb_count > hb_at_send and done():
                return
            if self._update_lost() and self._last_hb_wall is not None:
                raise AutopilotError(
                    f"{what}: autopilot heartbeat lost for {self.heartbeat_timeout_s:g} s on {self.url}"
                )
            remaining = deadline - self._clock()
            if remaining <= 0:
                if last_result == _ACK_TEMPORARILY_REJECTED:
                    raise AutopilotError(self._refusal(what, last_result))
                ack = "no COMMAND_ACK" if last_result is None else f"ACK {_ACK_NAMES.get(last_result, last_result)}"
                raise AutopilotError(
                    f"{what}: timed out ({ack}; autopilot reports {self._mode_name() or 'no mode'}, "
                    f"{'armed' if self._armed() else 'disarmed'}"
                    + (f"; last message: {self._last_statustext!r}" if self._last_statustext else "")
                    + ")"
                )
            self._wait(min(remaining, 0.2), lambda: False)

    def _refusal(self, what: str, result: int) -> str:
        text = f"{what}: refused by the autopilot (COMMAND_ACK {_ACK_NAMES.get(result, str(result))}"
        if self._last_statustext:
            text += f"; it said {self._last_statustext!r}"
        return text + ")"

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
                    msg = self._conn.recv_msg()
                except Exception as e:  # a broken datagram must never reach the control loop
                    self.counters["malformed"] += 1
                    log.debug("MAVLink parse error: %s", e)
                    continue
                if msg is None:
                    break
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

    def _handle(self, msg: Any) -> bool:
        """Digest one pymavlink message; True if it queued a position."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["malformed"] += 1
            return False
        self.counters["received"] += 1
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            return self._on_heartbeat(msg, src_sys, src_comp)
        if self._info is None or src_sys != self._target_system:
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
                level = logging.WARNING if int(msg.severity) <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
                log.log(level, "autopilot says: %s", text)
        elif mtype == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif mtype == "SYSTEM_TIME":
            self._last_time_boot_ms = int(msg.time_boot_ms)
        else:
            self.counters["ignored"] += 1
        return False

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
        pos = LocalPosition(
            time_boot_ms=stamp,
            time_s=stamp / 1000.0,
            pos_m=_readonly(np.array([x, y])),
            vel_mps=_readonly(np.array([vx, vy])),
            z_m=z,
        )
        self._last_position = pos
        self.counters["positions"] += 1
        self._pending.append(pos)
        if len(self._pending) > _MAX_PENDING_POSITIONS:
            self.counters["positions_skipped"] += len(self._pending) - 1
            del self._pending[:-1]
        return True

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
