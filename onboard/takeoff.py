"""Vehicles that start on the ground: the operator's ``takeoff``, the autopilot's own takeoff,
offboard control, and a mission start that every vehicle makes at the same control step.

A vehicle whose autopilot reports it on the ground (EXTENDED_SYS_STATE ``landed_state``
MAV_LANDED_STATE_ON_GROUND) does not take control at start-up. Its driver
(:meth:`onboard.agent.OnboardAgent.ground_start`) answers every position with a zero velocity
setpoint (never anything that would move it) and, once per control step, publishes its state
(mode ``ground``, ``takeoff`` or ``ready``) and collects the other vehicles' states of that
step, as a control update does. From the control step of an accepted ``takeoff`` command on,
:class:`TakeoffSequence` says what to ask of the autopilot at each position:

- PX4: arm (MAV_CMD_COMPONENT_ARM_DISARM), MAV_CMD_NAV_TAKEOFF to the mission altitude
  (``vehicles.altitude_m`` above home) until AUTO.TAKEOFF shows, wait until the takeoff ends
  (AUTO.LOITER) at 90 % of that altitude or more, then OFFBOARD until armed in it;
- ArduPilot copter: GUIDED, arm, MAV_CMD_NAV_TAKEOFF until it climbs, wait for 90 % of the
  altitude (in GUIDED the vehicle is then in control).

Each request is repeated every ``retry_s`` of the autopilot's clock until the autopilot shows
its effect, and the whole sequence is bounded (``timeout_s``): past it the sequence fails with a
message naming the phase, the mode and the altitude, and the vehicle does not take part. The
sequence decides from the autopilot's time and reports only, never from the wall clock: in
lockstep each request answers one tick and the simulator handles it at that tick, so a run
repeats exactly.

The mission starts at the step after the first step at which this vehicle is ready and every
other live vehicle's state of that step says ``ready`` (or ``flying``), or ``ground``: a vehicle
the takeoff was not addressed to stays where it is, and its states carry
``HEALTH_NOT_IN_CONTROL``, so the others fly without it and avoid it. Every vehicle decides from
the same states of the same step, so in lockstep all start at the same step.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from onboard import wire
from onboard.protocols import AutopilotLink

log = logging.getLogger(__name__)

LANDED_ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND
REACHED_FRACTION = 0.9  # the takeoff altitude counts as reached from this share of it
RETRY_S = 1.0  # a request not yet shown by the autopilot is sent again after this [s]
# the whole sequence, from the command to control: arming, the climb, the mode change
TIMEOUT_BASE_S = 30.0
TIMEOUT_PER_M_S = 2.0  # plus this per metre of altitude (a climb at 0.5 m/s)

# the state modes of a vehicle before its mission starts
MODE_GROUND = "ground"
MODE_TAKEOFF = "takeoff"
MODE_READY = "ready"
_STARTED = frozenset({MODE_READY, "flying", "holding", "arrived"})


@runtime_checkable
class GroundLink(AutopilotLink, Protocol):
    """An autopilot link that can tell a vehicle on the ground and command its takeoff one
    request at a time (:class:`onboard.mavlink_adapter.Autopilot`)."""

    @property
    def flavour(self) -> str: ...  # "px4" | "ardupilot"

    def status(self): ...  # VehicleStatus: armed, mode_name, in_control, landed_state

    def request_arm(self) -> None: ...

    def request_mode(self, mode_name: str) -> None: ...

    def request_takeoff(self, alt_m: float) -> None: ...

    def take_refusal(self) -> str | None: ...


class Phase(str, enum.Enum):
    GROUND = "ground"  # waiting for the takeoff command
    GUIDED = "guided"  # ArduPilot: into GUIDED
    ARMING = "arming"
    TAKEOFF = "takeoff"  # MAV_CMD_NAV_TAKEOFF until the autopilot takes it
    CLIMBING = "climbing"  # until the takeoff altitude is reached
    CONTROL = "control"  # PX4: into OFFBOARD
    READY = "ready"  # in control at the mission altitude
    FAILED = "failed"


@dataclass(frozen=True)
class LinkView:
    """What the autopilot reports at one position: armed, its mode's name, armed in the
    companion's mode, altitude above home [m]."""

    armed: bool
    mode: str
    in_control: bool
    alt_m: float


@dataclass(frozen=True)
class Request:
    """One request to the autopilot: ``kind`` "arm", "mode" (``mode`` named) or "takeoff"."""

    kind: str
    mode: str = ""
    alt_m: float = math.nan


class TakeoffSequence:
    """One vehicle's way from the ground to control at ``alt_m`` (see the module docstring).
    Sans-IO: :meth:`step` is handed the autopilot's time and view at each position and returns
    the request to send then (or None)."""

    def __init__(self, flavour: str, alt_m: float, *, retry_s: float = RETRY_S,
                 timeout_s: float | None = None) -> None:
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"takeoff altitude {alt_m!r}: expected an altitude > 0 m")
        self.flavour = flavour
        self.alt_m = float(alt_m)
        self.retry_s = float(retry_s)
        self.timeout_s = (TIMEOUT_BASE_S + TIMEOUT_PER_M_S * alt_m if timeout_s is None
                          else float(timeout_s))
        self.phase = Phase.GROUND
        self.error: str | None = None
        self.started_s: float | None = None
        self.ready_s: float | None = None
        self._sent: tuple[Phase, float] | None = None  # the phase and time of the last request

    @property
    def state_mode(self) -> str:
        """The mode the vehicle's state says: ``ground``, ``takeoff`` or ``ready``."""
        if self.phase is Phase.READY:
            return MODE_READY
        return MODE_GROUND if self.phase in (Phase.GROUND, Phase.FAILED) else MODE_TAKEOFF

    def start(self, t_s: float) -> None:
        """The takeoff command is due (autopilot time ``t_s``)."""
        if self.phase is Phase.GROUND:
            self.started_s = float(t_s)
            self.phase = Phase.GUIDED if self.flavour == "ardupilot" else Phase.ARMING

    def step(self, t_s: float, view: LinkView) -> Request | None:
        """The request to send at autopilot time ``t_s``, given what the autopilot reports."""
        if self.phase in (Phase.GROUND, Phase.READY, Phase.FAILED) or self.started_s is None:
            return None
        if t_s - self.started_s > self.timeout_s:
            self.phase, self.error = Phase.FAILED, (
                f"takeoff not done within {self.timeout_s:g} s: still {self._doing()} "
                f"(autopilot {view.mode or 'no mode'}, {'armed' if view.armed else 'disarmed'}, "
                f"altitude {view.alt_m:.2f} m of {self.alt_m:g} m)")
            return None
        self._advance(t_s, view)
        return self._request(t_s)

    def _doing(self) -> str:
        return {Phase.GUIDED: "switching to GUIDED", Phase.ARMING: "arming",
                Phase.TAKEOFF: "waiting for the autopilot to take the takeoff",
                Phase.CLIMBING: "climbing", Phase.CONTROL: "switching to OFFBOARD"}.get(
                    self.phase, self.phase.value)

    def _advance(self, t_s: float, view: LinkView) -> None:
        """Move on through every phase whose condition already holds."""
        high = view.alt_m >= REACHED_FRACTION * self.alt_m
        px4 = self.flavour != "ardupilot"
        while True:
            before = self.phase
            if self.phase is Phase.GUIDED and view.mode == "GUIDED":
                self.phase = Phase.ARMING
            elif self.phase is Phase.ARMING and view.armed:
                self.phase = Phase.TAKEOFF
            elif self.phase is Phase.TAKEOFF:
                if not view.armed:  # disarmed meanwhile (an idle armed vehicle disarms itself)
                    self.phase = Phase.ARMING
                elif (view.mode == "AUTO.TAKEOFF" if px4 else view.alt_m > 0.1 * self.alt_m):
                    self.phase = Phase.CLIMBING
            elif self.phase is Phase.CLIMBING and high and (not px4 or view.mode != "AUTO.TAKEOFF"):
                self.phase = Phase.CONTROL if px4 else Phase.READY
            elif self.phase is Phase.CONTROL and view.in_control:
                self.phase = Phase.READY
            if self.phase is Phase.READY and self.ready_s is None:
                if view.in_control:
                    self.ready_s = float(t_s)
                else:
                    self.phase = Phase.CONTROL if px4 else Phase.GUIDED
            if self.phase is before:
                return

    def _request(self, t_s: float) -> Request | None:
        if self.phase is Phase.CLIMBING or self.phase is Phase.READY:
            return None
        if self._sent is not None and self._sent[0] is self.phase and t_s - self._sent[1] < self.retry_s:
            return None
        self._sent = (self.phase, float(t_s))
        if self.phase is Phase.GUIDED:
            return Request("mode", mode="GUIDED")
        if self.phase is Phase.ARMING:
            return Request("arm")
        if self.phase is Phase.TAKEOFF:
            return Request("takeoff", alt_m=self.alt_m)
        return Request("mode", mode="OFFBOARD")


def health_of(mode: str) -> int:
    """The health flags of a state before the mission: not yet flying its plans unless ready."""
    return wire.HEALTH_OK if mode == MODE_READY else wire.HEALTH_NOT_IN_CONTROL


def all_started(own_mode: str, states: Mapping[int, wire.AgentState], step: int) -> bool:
    """At ``step``: this vehicle ready, and every other vehicle's state of that step ready (or
    already flying) or on the ground (not taking off: the takeoff was not for it). A state of an
    older step stands for a vehicle whose news of this step did not come: not yet."""
    if own_mode != MODE_READY:
        return False
    for s in states.values():
        if s.step != step or (s.mode not in _STARTED and s.mode != MODE_GROUND):
            return False
    return True
