"""The emulated autopilot's state machine (arming, flight modes, offboard/guided setpoints).

Pure Python, no MAVLink: the MAVLink endpoint translates messages into calls on
:class:`AutopilotModel` and reports its state back. Times are seconds on the *autopilot clock*
given by the caller: a monotonic clock that runs with wall time while a lockstep simulation is
frozen at t = 0 and with simulated time afterwards, so that timeouts behave in both phases.

Two flavours:

- PX4: custom modes in PX4's main/sub encoding (``custom_mode = main << 16 | sub << 24``).
  OFFBOARD (main 6) can only be entered while setpoints stream (one within the offboard
  timeout); when they stop for longer than the timeout the vehicle brakes and holds in
  AUTO.LOITER.
- ArduPilot copter: GUIDED (4) takes velocity setpoints, each lasting 3 s after which the
  vehicle stops and stays in GUIDED; LOITER (5), BRAKE (17), LAND (9), STABILIZE (0).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

# MAV_RESULT values
RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
RESULT_FAILED = 4

# MAV_LANDED_STATE values
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4


class Flavour(str, enum.Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


# PX4: name -> (main mode, sub mode)
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.LAND": (4, 6),
    "OFFBOARD": (6, 0),
}
_PX4_BY_CODE = {code: name for name, code in PX4_MODES.items()}

# ArduPilot copter: name -> custom mode number
ARDUPILOT_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "GUIDED": 4,
    "LOITER": 5,
    "LAND": 9,
    "BRAKE": 17,
}
_AP_BY_CODE = {code: name for name, code in ARDUPILOT_MODES.items()}

TAKEOFF_DURATION_S = 1.5  # a takeoff from the air (altitude already held): a short, fixed phase
LANDING_DURATION_S = 2.0  # after which the vehicle is on the ground and disarms
# from the ground (sim.start_on_ground): PX4's AUTO.TAKEOFF climbs at MPC_TKO_SPEED (1.5 m/s by
# default) to the altitude of MAV_CMD_NAV_TAKEOFF (MIS_TAKEOFF_ALT, 2.5 m, without one) and
# then loiters; an armed vehicle left idle on the ground disarms after COM_DISARM_PRFLT (10 s)
TAKEOFF_CLIMB_MPS = 1.5
DEFAULT_TAKEOFF_ALT_M = 2.5
PREFLIGHT_DISARM_S = 10.0
ARDUPILOT_VELOCITY_TIMEOUT_S = 3.0


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's 32-bit custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def px4_decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class Intent:
    """What the vehicle's controller does now: track ``vel_sp_mps`` or brake-and-hold."""

    active: bool  # armed and flying (the physics moves it)
    hold: bool  # brake, then hold position
    vel_sp_mps: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class CommandResult:
    result: int
    text: str = ""  # reason for a refusal (sent as STATUSTEXT), empty when accepted


class AutopilotModel:
    """Arming and mode logic of one emulated autopilot."""

    def __init__(self, flavour: Flavour | str, offboard_timeout_s: float = 0.5, *,
                 altitude_m: float = 5.0, on_ground: bool = False) -> None:
        """``altitude_m``: the altitude [m above home] a vehicle starting in the air holds;
        ``on_ground``: it starts on the ground instead (altitude 0, landed, disarmed)."""
        self.flavour = Flavour(flavour)
        self.offboard_timeout_s = float(offboard_timeout_s)
        self.alt_m = 0.0 if on_ground else float(altitude_m)  # above home [m]
        self._takeoff_target_m = self.alt_m
        self._mode_alt_m = self.alt_m  # the altitude when the current mode began
        self._idle_since_s: float | None = None  # armed and idle on the ground since
        self.armed = False
        self.mode = "POSCTL" if self.flavour is Flavour.PX4 else "STABILIZE"
        self._mode_since_s = 0.0
        self._setpoint: tuple[float, float] = (0.0, 0.0)
        self._setpoint_t_s: float | None = None  # autopilot clock time of the last setpoint
        self._ap_velocity_t_s: float | None = None  # ArduPilot: time the velocity was commanded

    # ------------------------------------------------------------ views

    @property
    def custom_mode(self) -> int:
        if self.flavour is Flavour.PX4:
            return px4_custom_mode(*PX4_MODES[self.mode])
        return ARDUPILOT_MODES[self.mode]

    @property
    def external_control(self) -> bool:
        """In the mode that follows companion setpoints (PX4 OFFBOARD / ArduPilot GUIDED)."""
        return self.mode in ("OFFBOARD", "GUIDED")

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE. A vehicle that starts in the air (the simulator's usual fiction of
        a held altitude) is in the air even before it is armed; one at altitude 0 is on the
        ground, disarmed or armed but idle."""
        if self.on_ground:
            return LANDED_ON_GROUND
        if self.armed and self.mode == "AUTO.TAKEOFF":
            return LANDED_TAKEOFF
        if self.armed and self.mode in ("AUTO.LAND", "LAND"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def on_ground(self) -> bool:
        """At altitude 0 and not climbing: the vehicle does not move (armed or not)."""
        return self.alt_m <= 0.0 and self.mode != "AUTO.TAKEOFF"

    def setpoint_fresh(self, t_s: float) -> bool:
        return self._setpoint_t_s is not None and t_s - self._setpoint_t_s <= self.offboard_timeout_s

    # ------------------------------------------------------------ commands

    def arm(self, arm: bool, t_s: float) -> CommandResult:
        if arm and not self.armed:
            if self.mode in ("AUTO.LAND", "LAND"):
                return CommandResult(RESULT_DENIED, "Arming denied: landing")
            self.armed = True
        elif not arm and self.armed:
            self.armed = False
            if self.mode in ("AUTO.TAKEOFF", "AUTO.LAND"):
                self._set_mode("AUTO.LOITER", t_s)
            elif self.mode == "LAND":
                self._set_mode("LOITER", t_s)
        return CommandResult(RESULT_ACCEPTED)

    def set_mode_px4(self, main: int, sub: int, t_s: float) -> CommandResult:
        if self.flavour is not Flavour.PX4:
            return CommandResult(RESULT_UNSUPPORTED, "Mode change: not a PX4 vehicle")
        if main == 4 and sub == 0:
            sub = 3  # AUTO without sub mode: loiter
        name = _PX4_BY_CODE.get((main, sub))
        if name is None or name in ("MANUAL", "ALTCTL"):
            return CommandResult(RESULT_UNSUPPORTED, f"Mode {main}.{sub} not supported")
        if name == "OFFBOARD" and not self.setpoint_fresh(t_s):
            return CommandResult(RESULT_DENIED, "Switching to Offboard rejected: no setpoints")
        if name == "AUTO.TAKEOFF":
            return self.takeoff(t_s)
        if name == "AUTO.LAND":
            return self.land(t_s)
        self._set_mode(name, t_s)
        return CommandResult(RESULT_ACCEPTED)

    def set_mode_ardupilot(self, custom_mode: int, t_s: float) -> CommandResult:
        if self.flavour is not Flavour.ARDUPILOT:
            return CommandResult(RESULT_UNSUPPORTED, "Mode change: not an ArduPilot vehicle")
        name = _AP_BY_CODE.get(custom_mode)
        if name is None:
            return CommandResult(RESULT_UNSUPPORTED, f"Mode {custom_mode} not supported")
        if name == "LAND":
            return self.land(t_s)
        self._set_mode(name, t_s)
        if name == "GUIDED":
            self._ap_velocity_t_s = None  # entering GUIDED: hold until commanded
        return CommandResult(RESULT_ACCEPTED)

    def set_mode(self, custom_mode: int, t_s: float) -> CommandResult:
        """A mode change by custom_mode in the vehicle's own encoding."""
        if self.flavour is Flavour.PX4:
            return self.set_mode_px4(*px4_decode_custom_mode(custom_mode), t_s)
        return self.set_mode_ardupilot(custom_mode, t_s)

    def takeoff(self, t_s: float, target_alt_m: float | None = None) -> CommandResult:
        """``target_alt_m`` [m above home]: MAV_CMD_NAV_TAKEOFF's altitude (None or NaN: the
        default takeoff altitude)."""
        if not self.armed:
            return CommandResult(RESULT_DENIED, "Takeoff denied: not armed")
        if self.flavour is Flavour.PX4:
            if self.mode != "AUTO.TAKEOFF":
                target = DEFAULT_TAKEOFF_ALT_M
                if target_alt_m is not None and np.isfinite(target_alt_m):
                    # as PX4's navigator: a request below home + MIS_TAKEOFF_ALT (a param7 of 0,
                    # as stock clients send) is raised to that minimum, not refused
                    target = max(float(target_alt_m), DEFAULT_TAKEOFF_ALT_M)
                if target > 500.0:
                    return CommandResult(RESULT_DENIED, f"Takeoff denied: altitude {target:.1f} m")
                self._takeoff_target_m = max(target, self.alt_m)
            self._set_mode("AUTO.TAKEOFF", t_s)
        elif self.mode != "GUIDED":
            return CommandResult(RESULT_DENIED, "Takeoff denied: not in GUIDED")
        return CommandResult(RESULT_ACCEPTED)

    def land(self, t_s: float) -> CommandResult:
        self._set_mode("AUTO.LAND" if self.flavour is Flavour.PX4 else "LAND", t_s)
        return CommandResult(RESULT_ACCEPTED)

    def setpoint(self, vel_mps: tuple[float, float], t_s: float) -> bool:
        """A velocity setpoint [m/s; NED x, y]. Returns False if the current mode ignores it."""
        if self.flavour is Flavour.ARDUPILOT and self.mode != "GUIDED":
            return False
        self._setpoint = (float(vel_mps[0]), float(vel_mps[1]))
        self._setpoint_t_s = t_s
        if self.flavour is Flavour.ARDUPILOT:
            self._ap_velocity_t_s = t_s
        return True

    # ------------------------------------------------------------ time

    def update(self, t_s: float) -> list[str]:
        """Apply timeouts; return human-readable notes of mode changes (for STATUSTEXT)."""
        notes: list[str] = []
        if self.mode == "OFFBOARD" and not self.setpoint_fresh(t_s):
            self._set_mode("AUTO.LOITER", t_s)
            notes.append("Offboard lost: setpoints stopped, holding position")
        elif self.mode == "AUTO.TAKEOFF" and self._mode_alt_m < self._takeoff_target_m:
            # from below the takeoff altitude: climb at the takeoff speed, then loiter
            climbed = TAKEOFF_CLIMB_MPS * max(0.0, t_s - self._mode_since_s)
            self.alt_m = min(self._takeoff_target_m, self._mode_alt_m + climbed)
            if self.alt_m >= self._takeoff_target_m:
                self._set_mode("AUTO.LOITER", t_s)
                notes.append("Takeoff complete")
        elif self.mode == "AUTO.TAKEOFF" and t_s - self._mode_since_s >= TAKEOFF_DURATION_S:
            self._set_mode("AUTO.LOITER", t_s)
            notes.append("Takeoff complete")
        elif self.mode in ("AUTO.LAND", "LAND") and self.armed:
            # a descent from where the land mode began that ends on the ground, disarmed
            share = min(1.0, max(0.0, t_s - self._mode_since_s) / LANDING_DURATION_S)
            self.alt_m = self._mode_alt_m * (1.0 - share)
            if t_s - self._mode_since_s >= LANDING_DURATION_S:
                self.alt_m = 0.0
                self.armed = False
                notes.append("Landed, disarmed")
        if self.armed and self.on_ground:
            if self._idle_since_s is None:
                self._idle_since_s = t_s
            elif t_s - self._idle_since_s >= PREFLIGHT_DISARM_S:
                self.armed = False
                notes.append("Disarmed: no takeoff")
        else:
            self._idle_since_s = None
        return notes

    def intent(self, t_s: float) -> Intent:
        """The controller's behaviour at autopilot time ``t_s``."""
        if not self.armed or self.on_ground:  # on the ground it does not move, armed or not
            return Intent(active=False, hold=True)
        if self.mode == "OFFBOARD" and self.setpoint_fresh(t_s):
            return Intent(active=True, hold=False, vel_sp_mps=self._setpoint)
        if (
            self.mode == "GUIDED"
            and self._ap_velocity_t_s is not None
            and t_s - self._ap_velocity_t_s < ARDUPILOT_VELOCITY_TIMEOUT_S
        ):
            return Intent(active=True, hold=False, vel_sp_mps=self._setpoint)
        return Intent(active=True, hold=True)

    def _set_mode(self, name: str, t_s: float) -> None:
        if name != self.mode:
            self.mode = name
            self._mode_since_s = t_s
            self._mode_alt_m = self.alt_m


def finite_pair(vx: float, vy: float) -> bool:
    return bool(np.isfinite(vx) and np.isfinite(vy))
