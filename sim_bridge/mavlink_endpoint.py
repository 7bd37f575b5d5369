"""One simulated vehicle's MAVLink 2 endpoint on UDP, behaving like a PX4 SITL instance.

All of the simulator's MAVLink lives in this module. Vehicle ``i`` (system id ``i + 1``,
component 1) owns a UDP socket bound to an ephemeral local port and sends to
``127.0.0.1:(base_port + i)`` until a peer writes to it; from then on it answers whoever wrote
last (as PX4 SITL does), so a client listening with ``udpin:0.0.0.0:(base_port + i)`` sees it.

While its peer keeps talking, valid messages from other addresses are still handled but are not
answered to (counted ``rx_other_peer``); after ``PEER_SILENCE_S`` of silence the next writer
becomes the peer (``peer_switches``).

Raw datagrams are parsed with pymavlink's generated dialect (``common`` for PX4,
``ardupilotmega`` for the ArduPilot flavour) and turned at once into calls on the
:class:`~sim_bridge.autopilot.AutopilotModel`. Malformed bytes, unknown messages, messages for
another system and floods are counted and dropped; nothing here raises into the caller's loop.

With ``EndpointConfig.signing_key`` the vehicle signs everything it sends and refuses what is
not correctly signed with that key, as a signing PX4 / ArduPilot does (only their short list of
radio messages passes unsigned): a refused message is not handled, does not make its sender the
peer, is counted ``refused_<reason>`` and logged (rate-limited). Positions: LOCAL_POSITION_NED
is about the vehicle's own origin (``origin_ned_m`` in the world frame; GPS_GLOBAL_ORIGIN and
HOME_POSITION tell it), GLOBAL_POSITION_INT about the world's anchor (``world_*``); see
:mod:`sim_bridge.frames`.

Telemetry is driven by the caller: :meth:`VehicleEndpoint.send_due` sends whatever is due on the
schedule clock (simulated time while the clock runs, wall time while a lockstep simulation is
frozen), :meth:`VehicleEndpoint.send_position` sends one LOCAL_POSITION_NED (lockstep ticks).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import ardupilotmega as _apm
from pymavlink.dialects.v20 import common as _common

from onboard.geo import GeoPoint, geo_from_ned
from onboard.mavlink_signing import (
    ARDUPILOT_UNSIGNED_OK,
    PX4_UNSIGNED_OK,
    SignatureVerifier,
    SigningKey,
    packet_message_id,
    signing_timestamp,
)
from sim_bridge.autopilot import (
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_UNSUPPORTED,
    AutopilotModel,
    CommandResult,
    Flavour,
)

log = logging.getLogger(__name__)

VELOCITY_TYPE_MASKS = (0x0DC7, 0x09C7)  # velocity only (yaw ignored), velocity with yaw
MAX_DATAGRAM_BYTES = 2048
READ_BUDGET_PER_CALL = 64  # datagrams read per socket per loop round (fairness under floods)
EARTH_RADIUS_M = 6_378_137.0
GRAVITY_MPS2 = 9.80665
MAX_SETPOINT_SPEED_MPS = 100.0
PEER_SILENCE_S = 1.0  # another address becomes the peer only after the current one is this quiet  # plausibility bound; faster setpoints are refused

# message ids of the streams
MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_SYSTEM_TIME = 2
MSG_GPS_RAW_INT = 24
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_FRAME_LOCAL_NED = 1
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

# SYS_STATUS sensor bits: gyro, accel, mag, baro, gps, angular rate / attitude / xy position
# control, motor outputs, AHRS, battery
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x4000 | 0x8000 | 0x200000 | 0x2000000

_DEFAULT_RATES_HZ = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_SYSTEM_TIME: 1.0,
    MSG_GPS_RAW_INT: 2.0,
    MSG_ATTITUDE: 10.0,
    MSG_GLOBAL_POSITION_INT: 5.0,
    MSG_HOME_POSITION: 0.5,
    MSG_EXTENDED_SYS_STATE: 2.0,
    MSG_GPS_GLOBAL_ORIGIN: 0.1,  # as PX4 streams it; a client asks with MAV_CMD_REQUEST_MESSAGE
}
# what a vehicle without a position fix (EndpointConfig.report_origin False) does not send
_GLOBAL_MESSAGES = (MSG_GPS_RAW_INT, MSG_GLOBAL_POSITION_INT, MSG_HOME_POSITION, MSG_GPS_GLOBAL_ORIGIN)
SIGNING_WARN_INTERVAL_S = 5.0  # a refused-signature warning per reason at most this often


@dataclass(frozen=True)
class EndpointConfig:
    """Static configuration of one vehicle's endpoint."""

    vehicle_id: int  # index from 0; the MAVLink system id is vehicle_id + 1
    flavour: Flavour = Flavour.PX4
    remote_port: int = 14540  # where it sends until a peer writes to it
    remote_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"  # its socket's address ("0.0.0.0" to reach other hosts)
    offboard_timeout_s: float = 0.5
    position_rate_hz: float = 50.0
    altitude_m: float = 5.0  # held altitude above home [m]
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    max_datagrams_per_s: int = 2000  # beyond this a second's datagrams are dropped unparsed
    gcs_port: int = 0  # optional extra telemetry stream to 127.0.0.1:gcs_port (0: off)
    # MAVLink 2 signing: sign everything sent, refuse unsigned / wrongly signed messages as a
    # signing PX4 / ArduPilot does (None: no signing, any client is answered)
    signing_key: SigningKey | None = None
    # frames: home_* above is the vehicle's own origin (GPS_GLOBAL_ORIGIN, HOME_POSITION) and
    # origin_ned_m where it lies in the world (mission) frame of the ground truth, which is
    # anchored at world_*; LOCAL_POSITION_NED is the truth minus origin_ned_m
    origin_ned_m: tuple[float, float] = (0.0, 0.0)
    world_lat_deg: float = 47.397742
    world_lon_deg: float = 8.545594
    world_alt_m: float = 488.0
    report_origin: bool = True  # False: no position fix (no GPS, origin, home or global position)
    on_ground: bool = False  # starts on the ground, disarmed, at altitude 0 (sim.start_on_ground)

    @property
    def system_id(self) -> int:
        return self.vehicle_id + 1


@dataclass(frozen=True)
class Clock:
    """The times a vehicle sees at one instant.

    ``sim_s`` is simulated time (frozen at 0 before a lockstep start); ``ap_s`` the autopilot
    clock (wall time while frozen, then continuing with simulated time); ``sched_s`` the clock
    telemetry rates run on; ``wall_s`` the monotonic wall clock.
    """

    sim_s: float
    ap_s: float
    sched_s: float
    wall_s: float

    @property
    def time_boot_ms(self) -> int:
        return round(self.sim_s * 1000.0)


@dataclass(frozen=True)
class Kinematics:
    """Ground truth of one vehicle [m, m/s, m/s^2; local NED x north, y east]."""

    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    ax_mps2: float
    ay_mps2: float


@dataclass(frozen=True)
class SetpointEvent:
    """A well-formed velocity setpoint received (``time_boot_ms`` as stamped by the sender)."""

    time_boot_ms: int
    applied: bool  # False if the current mode ignores setpoints (ArduPilot outside GUIDED)
    vel_mps: tuple[float, float] = (0.0, 0.0)  # [m/s; NED x, y]


class VehicleEndpoint:
    """The MAVLink face of one simulated vehicle (one UDP socket)."""

    def __init__(self, cfg: EndpointConfig, tlog_path: Path | None = None, epoch_unix_s: float | None = None) -> None:
        self.cfg = cfg
        self.autopilot = AutopilotModel(cfg.flavour, cfg.offboard_timeout_s,
                                        altitude_m=cfg.altitude_m, on_ground=cfg.on_ground)
        dialect: Any = _common if cfg.flavour is Flavour.PX4 else _apm
        self._dialect = dialect
        self._tx = dialect.MAVLink(None, srcSystem=cfg.system_id, srcComponent=1)
        self._rx = dialect.MAVLink(None, srcSystem=cfg.system_id, srcComponent=1)
        self._rx.robust_parsing = True
        self._verifier: SignatureVerifier | None = None
        self._signing_warned: dict[str, float] = {}
        if cfg.signing_key is not None:
            self._setup_signing(cfg.signing_key)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((cfg.bind_host, 0))
        self.sock.setblocking(False)
        self._remote: tuple[str, int] = (cfg.remote_host, cfg.remote_port)
        self._have_peer = False  # until a peer writes, send to the configured remote
        self._peer_seen_wall = -math.inf
        self._gcs: tuple[str, int] | None = ("127.0.0.1", cfg.gcs_port) if cfg.gcs_port else None
        self.counters: Counter[str] = Counter()
        self._tlog: BinaryIO | None = open(tlog_path, "wb") if tlog_path is not None else None  # noqa: SIM115
        self._epoch_unix_s = time.time() if epoch_unix_s is None else epoch_unix_s
        self._intervals_s: dict[int, float] = {m: 1.0 / hz for m, hz in _DEFAULT_RATES_HZ.items()}
        self._intervals_s[MSG_LOCAL_POSITION_NED] = 1.0 / cfg.position_rate_hz
        if not cfg.report_origin:  # no position fix: nothing global, no origin, no home
            for m in _GLOBAL_MESSAGES:
                del self._intervals_s[m]
        self._next_due: dict[int, float] = {m: 0.0 for m in self._intervals_s}
        self._last_heartbeat_wall = -math.inf
        self._statustext_last: dict[str, float] = {}
        self._flood_window_s = -math.inf
        self._flood_count = {True: 0, False: 0}
        self._last_mode = (self.autopilot.armed, self.autopilot.mode)
        self._kin = Kinematics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._clock = Clock(0.0, 0.0, 0.0, time.monotonic())

    # ------------------------------------------------------------ plumbing

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        try:
            self.sock.close()
        finally:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def flush(self) -> None:
        if self._tlog is not None:
            self._tlog.flush()

    def _log_packet(self, buf: bytes | bytearray) -> None:
        if self._tlog is not None:
            stamp = int(time.time() * 1e6)
            self._tlog.write(stamp.to_bytes(8, "big") + bytes(buf))

    def _send(self, msg: Any) -> None:
        try:
            buf = msg.pack(self._tx)
        except Exception as e:  # a value out of its field's range: a bug here, never fatal
            self.counters["tx_pack_errors"] += 1
            log.warning("vehicle %d: cannot pack %s: %s", self.cfg.vehicle_id, msg.get_type(), e)
            return
        self._tx.seq = (self._tx.seq + 1) % 256
        try:
            self.sock.sendto(buf, self._remote)
            if self._gcs is not None:
                self.sock.sendto(buf, self._gcs)
        except OSError:
            self.counters["tx_errors"] += 1
            return
        self.counters["tx"] += 1
        self._log_packet(buf)

    def statustext(self, text: str, severity: int = MAV_SEVERITY_WARNING, key: str | None = None,
                   min_interval_s: float = 1.0) -> None:
        """Send a STATUSTEXT, at most once per ``min_interval_s`` wall seconds per ``key``."""
        k = key or text
        now = time.monotonic()
        if now - self._statustext_last.get(k, -math.inf) < min_interval_s:
            self.counters["statustext_suppressed"] += 1
            return
        self._statustext_last[k] = now
        self._send(self._tx.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    # ------------------------------------------------------------ receiving

    def receive(self, clock: Clock, kin: Kinematics) -> list[SetpointEvent]:
        """Read pending datagrams (bounded per call) and handle them; return setpoint events."""
        self._clock, self._kin = clock, kin
        events: list[SetpointEvent] = []
        for _ in range(READ_BUDGET_PER_CALL):
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.counters["rx_errors"] += 1
                break
            self.counters["rx_datagrams"] += 1
            if clock.wall_s - self._flood_window_s >= 1.0:
                self._flood_window_s = clock.wall_s
                self._flood_count = {True: 0, False: 0}
            # separate budgets: a flood from elsewhere cannot starve the peer's own traffic
            from_peer = self._have_peer and (addr[0], int(addr[1])) == self._remote
            self._flood_count[from_peer] += 1
            if self._flood_count[from_peer] > self.cfg.max_datagrams_per_s:
                self.counters["flood_dropped"] += 1
                continue
            if len(data) > MAX_DATAGRAM_BYTES:
                self.counters["oversized"] += 1
                continue
            self._handle_datagram(data, addr, events)
        self._report_mode_change()
        return events

    def _handle_datagram(self, data: bytes, addr: tuple[str, int], events: list[SetpointEvent]) -> None:
        rx = self._rx
        rx.buf = bytearray()  # every datagram is parsed on its own
        rx.buf_index = 0
        rx.expected_length = _common.HEADER_LEN_V1 + 2
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # robust parsing should not raise; never let it escape
            self.counters["malformed"] += 1
            return
        if rx.buf_len() > 0:
            self.counters["malformed"] += 1  # a truncated packet at the end
        if self._verifier is not None:  # never sign below what the peer has signed
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, self._verifier.newest_timestamp + 1)
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if self._verifier is not None and "signature" in str(getattr(msg, "reason", "")):
                    self._on_refused_signature(bytes(msg.get_msgbuf()), addr)
                else:
                    self.counters["malformed"] += 1
                continue
            if mtype.startswith("UNKNOWN"):
                self.counters["unknown"] += 1
                continue
            self._adopt_peer((addr[0], int(addr[1])))
            self.counters["rx"] += 1
            self._log_packet(msg.get_msgbuf())
            try:
                self._dispatch(msg, events)
            except Exception as e:  # a handler bug must not take the vehicle down
                self.counters["handler_errors"] += 1
                log.exception("vehicle %d: error handling %s: %s", self.cfg.vehicle_id, mtype, e)

    # ------------------------------------------------------------ signing

    def _setup_signing(self, key: SigningKey) -> None:
        """Sign what is sent (link id 0) and refuse what is not signed with ``key``, except the
        few messages the flavour takes unsigned (radio status and the like)."""
        self._tx.signing.secret_key = key.secret
        self._tx.signing.sign_outgoing = True
        self._tx.signing.link_id = 0
        self._tx.signing.timestamp = signing_timestamp(time.time())
        self._rx.signing.secret_key = key.secret
        unsigned_ok = PX4_UNSIGNED_OK if self.cfg.flavour is Flavour.PX4 else ARDUPILOT_UNSIGNED_OK
        self._rx.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in unsigned_ok
        # the C library's order (signature, then timestamp) instead of pymavlink's check
        self._verifier = SignatureVerifier(key)
        self._rx.check_signature = self._verifier.check
        log.info("vehicle %d: MAVLink signing required (key %s)", self.cfg.vehicle_id, key.fingerprint())

    def _on_refused_signature(self, packet: bytes, addr: tuple[str, int]) -> None:
        """Count and (rate-limited) log a message refused for its signature; it is not handled,
        not logged to the tlog and does not make its sender the peer."""
        assert self._verifier is not None
        reason = self._verifier.reason_for(packet)
        self.counters[f"refused_{reason}"] += 1
        self.counters["signing_refused"] += 1
        now = time.monotonic()
        if now - self._signing_warned.get(reason, -math.inf) >= SIGNING_WARN_INTERVAL_S:
            self._signing_warned[reason] = now
            msg_id = packet_message_id(packet)
            cls = self._dialect.mavlink_map.get(msg_id) if msg_id is not None else None
            name = getattr(cls, "msgname", f"message {msg_id}")
            log.warning("vehicle %d: signing: refused %s from %s:%d: %s (%d refused so far for this reason)",
                        self.cfg.vehicle_id, name, addr[0], int(addr[1]), reason.replace("_", " "),
                        self.counters[f"refused_{reason}"])

    @property
    def signing_refused(self) -> dict[str, int]:
        """Messages refused for their signature, by reason (unsigned, bad_signature, replayed,
        old_stream)."""
        return {k[len("refused_"):]: v for k, v in self.counters.items() if k.startswith("refused_")}

    def _adopt_peer(self, addr: tuple[str, int]) -> None:
        """Answer whoever writes, but keep a live peer: switch only after it fell silent."""
        now = self._clock.wall_s
        if addr == self._remote:
            self._peer_seen_wall = now
            self._have_peer = True
            return
        if not self._have_peer or now - self._peer_seen_wall >= PEER_SILENCE_S:
            if self._have_peer:
                self.counters["peer_switches"] += 1
                log.info("vehicle %d: peer %s:%d silent, now answering %s:%d", self.cfg.vehicle_id,
                         *self._remote, *addr)
            self._remote = addr
            self._peer_seen_wall = now
            self._have_peer = True
        else:
            self.counters["rx_other_peer"] += 1

    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.cfg.system_id):
            self.counters["wrong_target"] += 1
            return False
        if target_component is not None and target_component not in (0, 1):
            self.counters["wrong_target"] += 1
            return False
        return True

    def _dispatch(self, msg: Any, events: list[SetpointEvent]) -> None:
        mtype = msg.get_type()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system, msg.target_component):
                ev = self._on_setpoint(msg)
                if ev is not None:
                    events.append(ev)
        elif mtype == "COMMAND_LONG":
            if self._for_me(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
                self._on_command(msg, msg.command, params)
        elif mtype == "COMMAND_INT":
            if self._for_me(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
                self._on_command(msg, msg.command, params)
        elif mtype == "SET_MODE":
            if self._for_me(msg.target_system):
                self._on_set_mode(msg)
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(self._tx.timesync_encode(time.monotonic_ns(), msg.ts1))
        elif mtype == "HEARTBEAT":
            self.counters["rx_heartbeat"] += 1
        else:
            self.counters["ignored"] += 1

    # ------------------------------------------------------------ handlers

    def _on_setpoint(self, msg: Any) -> SetpointEvent | None:
        if msg.coordinate_frame != MAV_FRAME_LOCAL_NED or msg.type_mask not in VELOCITY_TYPE_MASKS:
            self.counters["setpoints_refused"] += 1
            self.statustext(
                f"Setpoint refused: frame {msg.coordinate_frame} mask 0x{msg.type_mask:04X}",
                key="setpoint_refused",
            )
            return None
        vx, vy = float(msg.vx), float(msg.vy)
        if not (math.isfinite(vx) and math.isfinite(vy)) or math.hypot(vx, vy) > MAX_SETPOINT_SPEED_MPS:
            self.counters["setpoints_refused"] += 1
            self.statustext("Setpoint refused: velocity not finite or implausible", key="setpoint_value")
            return None
        applied = self.autopilot.setpoint((vx, vy), self._clock.ap_s)
        self.counters["setpoints"] += 1
        if not applied:
            self.counters["setpoints_ignored_mode"] += 1
        return SetpointEvent(int(msg.time_boot_ms), applied, (vx, vy))

    def _ack(self, msg: Any, command: int, result: int) -> None:
        hdr = msg.get_header()
        self._send(self._tx.command_ack_encode(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent))
        self.counters[f"ack_{result}"] += 1

    def _answer(self, msg: Any, command: int, res: CommandResult) -> None:
        self._ack(msg, command, res.result)
        if res.text:
            self.statustext(res.text, key=f"cmd{command}")

    def _on_command(self, msg: Any, command: int, p: tuple[float, ...]) -> None:
        self.counters["commands"] += 1
        ap, t = self.autopilot, self._clock.ap_s
        if command == CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                self._answer(msg, command, CommandResult(RESULT_DENIED, "Arm: param1 must be 0 or 1"))
                return
            self._answer(msg, command, ap.arm(p[0] == 1.0, t))
        elif command == CMD_DO_SET_MODE:
            base_mode = int(p[0]) if math.isfinite(p[0]) else 0
            if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._answer(msg, command, CommandResult(RESULT_UNSUPPORTED, "Set mode: custom modes only"))
                return
            if not all(math.isfinite(v) for v in p[1:3]):
                self._answer(msg, command, CommandResult(RESULT_DENIED, "Set mode: bad parameters"))
                return
            if self.cfg.flavour is Flavour.PX4:
                self._answer(msg, command, ap.set_mode_px4(int(p[1]), int(p[2]), t))
            else:
                self._answer(msg, command, ap.set_mode_ardupilot(int(p[1]), t))
        elif command == CMD_NAV_TAKEOFF:
            # param7: PX4 an AMSL altitude (NaN: its default), ArduPilot above home
            target = p[6] - self.cfg.home_alt_m if self.cfg.flavour is Flavour.PX4 else p[6]
            self._answer(msg, command, ap.takeoff(t, target if math.isfinite(target) else None))
        elif command == CMD_NAV_LAND:
            self._answer(msg, command, ap.land(t))
        elif command in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES, CMD_GET_HOME_POSITION):
            if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                msg_id = MSG_AUTOPILOT_VERSION
            elif command == CMD_GET_HOME_POSITION:
                msg_id = MSG_HOME_POSITION
            else:
                msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            builder = self._builders().get(msg_id)
            if builder is None:
                self._ack(msg, command, RESULT_UNSUPPORTED)
                return
            self._ack(msg, command, RESULT_ACCEPTED)
            self._send(builder())
        elif command == CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            interval_us = p[1]
            if msg_id not in self._intervals_s or not math.isfinite(interval_us):
                self._ack(msg, command, RESULT_UNSUPPORTED)
                return
            if interval_us == -1:
                self._intervals_s[msg_id] = math.inf
            elif interval_us == 0:
                default_hz = (self.cfg.position_rate_hz if msg_id == MSG_LOCAL_POSITION_NED
                              else _DEFAULT_RATES_HZ[msg_id])
                self._intervals_s[msg_id] = 1.0 / default_hz
            elif interval_us > 0:
                self._intervals_s[msg_id] = max(interval_us * 1e-6, 1.0 / 250.0)
            else:
                self._ack(msg, command, RESULT_DENIED)
                return
            self._next_due[msg_id] = 0.0
            self._ack(msg, command, RESULT_ACCEPTED)
        else:
            self.counters["commands_unsupported"] += 1
            self._ack(msg, command, RESULT_UNSUPPORTED)

    def _on_set_mode(self, msg: Any) -> None:
        res = self.autopilot.set_mode(int(msg.custom_mode), self._clock.ap_s)
        # PX4 answers SET_MODE like DO_SET_MODE; ArduPilot acks with the message id
        command = CMD_DO_SET_MODE if self.cfg.flavour is Flavour.PX4 else 11
        self._answer(msg, command, res)

    # ------------------------------------------------------------ state changes

    def update(self, clock: Clock) -> None:
        """Apply the autopilot's timeouts and report any mode change."""
        self._clock = clock
        for note in self.autopilot.update(clock.ap_s):
            self.statustext(note, MAV_SEVERITY_INFO, key=note, min_interval_s=0.0)
        self._report_mode_change()

    def _report_mode_change(self) -> None:
        now = (self.autopilot.armed, self.autopilot.mode)
        if now != self._last_mode:
            log.info("vehicle %d: %s %s -> %s %s", self.cfg.vehicle_id,
                     "armed" if self._last_mode[0] else "disarmed", self._last_mode[1],
                     "armed" if now[0] else "disarmed", now[1])
            self._last_mode = now
            self._send(self._heartbeat())  # report the change at once, as autopilots do
            self._last_heartbeat_wall = self._clock.wall_s

    # ------------------------------------------------------------ telemetry

    def reset_schedule(self) -> None:
        """Restart all telemetry schedules (when the schedule clock changes)."""
        for m in self._next_due:
            self._next_due[m] = 0.0

    def send_due(self, clock: Clock, kin: Kinematics, *, include_position: bool = True) -> None:
        """Send every stream whose time has come on ``clock.sched_s``.

        A heartbeat is also sent whenever a wall second has passed without one, so that a
        client's link watchdog is satisfied while a lockstep simulation waits.
        """
        self._clock, self._kin = clock, kin
        builders = self._builders()
        for msg_id, interval in self._intervals_s.items():
            if msg_id == MSG_LOCAL_POSITION_NED and not include_position:
                continue
            if not math.isfinite(interval) or clock.sched_s < self._next_due[msg_id]:
                continue
            due = self._next_due[msg_id] + interval
            self._next_due[msg_id] = due if due > clock.sched_s else clock.sched_s + interval
            self._send(builders[msg_id]())
            if msg_id == MSG_HEARTBEAT:
                self._last_heartbeat_wall = clock.wall_s
        if clock.wall_s - self._last_heartbeat_wall >= 1.0:
            self._send(self._heartbeat())
            self._last_heartbeat_wall = clock.wall_s

    def next_due_s(self, include_position: bool = True) -> float:
        """The earliest schedule time at which a stream is due."""
        due = [t for m, t in self._next_due.items()
               if math.isfinite(self._intervals_s[m]) and (include_position or m != MSG_LOCAL_POSITION_NED)]
        return min(due) if due else math.inf

    def send_position(self, clock: Clock, kin: Kinematics) -> None:
        """Send one LOCAL_POSITION_NED stamped with ``clock``'s simulated time."""
        self._clock, self._kin = clock, kin
        self._send(self._local_position())

    def _builders(self) -> dict[int, Any]:
        out = {
            MSG_HEARTBEAT: self._heartbeat,
            MSG_SYS_STATUS: self._sys_status,
            MSG_SYSTEM_TIME: self._system_time,
            MSG_GPS_RAW_INT: self._gps_raw_int,
            MSG_ATTITUDE: self._attitude,
            MSG_LOCAL_POSITION_NED: self._local_position,
            MSG_GLOBAL_POSITION_INT: self._global_position,
            MSG_HOME_POSITION: self._home_position,
            MSG_EXTENDED_SYS_STATE: self._extended_sys_state,
            MSG_AUTOPILOT_VERSION: self._autopilot_version,
            MSG_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
        }
        if not self.cfg.report_origin:
            for m in _GLOBAL_MESSAGES:
                del out[m]
        return out

    def _heartbeat(self) -> Any:
        ap = self.autopilot
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.external_control or ap.mode.startswith("AUTO"):
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = MAV_AUTOPILOT_PX4 if self.cfg.flavour is Flavour.PX4 else MAV_AUTOPILOT_ARDUPILOTMEGA
        state = MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY
        return self._tx.heartbeat_encode(MAV_TYPE_QUADROTOR, autopilot, base, ap.custom_mode, state, 3)

    def _local_position(self) -> Any:
        k = self._kin
        # about the vehicle's own origin (sim.local_frame = "per_vehicle": its spawn point)
        north0_m, east0_m = self.cfg.origin_ned_m
        return self._tx.local_position_ned_encode(
            self._clock.time_boot_ms, k.x_m - north0_m, k.y_m - east0_m, -self.autopilot.alt_m,
            k.vx_mps, k.vy_mps, 0.0
        )

    def _attitude(self) -> Any:
        k = self._kin
        # a multicopter tilts into its acceleration: pitch nose-down to accelerate north
        roll = math.atan2(k.ay_mps2, GRAVITY_MPS2)
        pitch = -math.atan2(k.ax_mps2, GRAVITY_MPS2)
        return self._tx.attitude_encode(self._clock.time_boot_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)

    def _extended_sys_state(self) -> Any:
        return self._tx.extended_sys_state_encode(0, self.autopilot.landed_state)

    def _sys_status(self) -> Any:
        drop = min(10000, self.counters["malformed"])
        return self._tx.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 200, 16200, 500, 100, 0, drop, 0, 0, 0, 0)

    def _latlon(self) -> tuple[int, int]:
        # the ground truth is in the world (mission) frame, anchored at world_*
        world = GeoPoint(self.cfg.world_lat_deg, self.cfg.world_lon_deg, self.cfg.world_alt_m)
        lat, lon, _ = geo_from_ned(world, self._kin.x_m, self._kin.y_m).to_mavlink()
        return lat, lon

    def _gps_global_origin(self) -> Any:
        return self._tx.gps_global_origin_encode(
            round(self.cfg.home_lat_deg * 1e7), round(self.cfg.home_lon_deg * 1e7),
            round(self.cfg.home_alt_m * 1000), round(self._clock.sim_s * 1e6),
        )

    def _gps_raw_int(self) -> Any:
        lat, lon = self._latlon()
        k = self._kin
        speed_cms = min(65534, round(100 * math.hypot(k.vx_mps, k.vy_mps)))
        cog = round(math.degrees(math.atan2(k.vy_mps, k.vx_mps)) * 100) % 36000 if speed_cms else 65535
        alt_mm = round((self.cfg.home_alt_m + self.autopilot.alt_m) * 1000)
        return self._tx.gps_raw_int_encode(round(self._clock.sim_s * 1e6), 3, lat, lon, alt_mm, 80, 120,
                                           speed_cms, cog, 14)

    def _global_position(self) -> Any:
        lat, lon = self._latlon()
        k = self._kin
        alt_mm = round((self.cfg.home_alt_m + self.autopilot.alt_m) * 1000)
        vx = max(-32767, min(32767, round(100 * k.vx_mps)))
        vy = max(-32767, min(32767, round(100 * k.vy_mps)))
        return self._tx.global_position_int_encode(self._clock.time_boot_ms, lat, lon, alt_mm,
                                                   round(self.autopilot.alt_m * 1000), vx, vy, 0, 0)

    def _home_position(self) -> Any:
        return self._tx.home_position_encode(
            round(self.cfg.home_lat_deg * 1e7), round(self.cfg.home_lon_deg * 1e7),
            round(self.cfg.home_alt_m * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            round(self._clock.sim_s * 1e6),
        )

    def _system_time(self) -> Any:
        unix_us = round((self._epoch_unix_s + self._clock.sim_s) * 1e6)
        return self._tx.system_time_encode(unix_us, self._clock.time_boot_ms)

    def _autopilot_version(self) -> Any:
        # MAV_PROTOCOL_CAPABILITY: MAVLINK2 | SET_POSITION_TARGET_LOCAL_NED | COMMAND_INT
        caps = 0x2000 | 0x80 | 0x8
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as 1.15.0 release
        uid = 0x5157_0000_0000 + self.cfg.system_id
        return self._tx.autopilot_version_encode(caps, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, uid)
