"""What the onboard driver (:class:`onboard.agent.OnboardAgent`) is given: a bus and an autopilot.

:class:`AgentBus` is satisfied by :class:`onboard.transport.bus.SwarmBus` and by test fakes;
:class:`AutopilotLink` by :class:`onboard.mavlink_adapter.Autopilot`. Every wait is bounded by
its ``timeout_s`` and returns ``(got, missed)``: the messages of the peers that came and the
peers that did not.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from onboard import wire


@runtime_checkable
class AgentBus(Protocol):
    """The swarm's messages as one vehicle sees them."""

    def start(self) -> None: ...

    def publish(self, msg: object, *, between: bool = False) -> None:
        """Send ``msg``; ``between``: an AgentState between control updates (ground tools)."""
        ...

    def set_own_position(self, pos_m: np.ndarray) -> None:
        """Where this vehicle is now [m] (for the radio emulation; a no-op without one)."""
        ...

    def alive(self) -> set[int]:
        """Vehicle ids whose process is alive (liveliness)."""
        ...

    def alive_all(self) -> set[int | str]:
        """Every live token: vehicles, the ground station, the simulator, services."""
        ...

    def latest_world(self) -> wire.WorldMsg | None: ...

    def latest_assignment(self) -> wire.Assignment | None: ...

    @property
    def counters(self) -> Mapping[str, int]:
        """Message counters (sent, received, drops per reason) for the telemetry."""
        ...

    def resend_if_stalled(self) -> int:
        """Lockstep: send this control update's own messages again if nothing was sent for a
        while (a no-op elsewhere); how many were sent."""
        ...

    def wait_states(self, step: int, peers: Iterable[int], timeout_s: float
                    ) -> tuple[dict[int, wire.AgentState], set[int]]: ...

    def wait_admm_x(self, step: int, iteration: int, peers: Iterable[int], timeout_s: float
                    ) -> tuple[dict[int, wire.AdmmX], set[int]]: ...

    def wait_admm_duals(self, step: int, iteration: int, peers: Iterable[int], timeout_s: float
                        ) -> tuple[dict[int, wire.AdmmDuals], set[int]]: ...


class AutopilotIdentity(Protocol):
    """Who answered a connect: its kind ("px4", "ardupilot", ...) and MAVLink system id."""

    @property
    def flavour(self) -> str: ...

    @property
    def system_id(self) -> int: ...


class PositionSample(Protocol):
    """One position of the vehicle: ``time_boot_ms`` (and ``time_s``) of the autopilot's clock,
    ``pos_m`` and ``vel_mps`` (2,) [m; m/s, local NED north/east]."""

    @property
    def time_boot_ms(self) -> int: ...

    @property
    def time_s(self) -> float: ...

    @property
    def pos_m(self) -> np.ndarray: ...

    @property
    def vel_mps(self) -> np.ndarray: ...


@runtime_checkable
class AutopilotLink(Protocol):
    """The vehicle's autopilot: positions in, velocity setpoints out."""

    @property
    def lost(self) -> bool:
        """True while no heartbeat of the autopilot comes."""
        ...

    def connect(self, timeout_s: float) -> AutopilotIdentity: ...

    def request_rates(self, position_hz: float = 50.0, *, quiet: bool = True) -> None: ...

    def start_control(self, timeout_s: float) -> None: ...

    @property
    def in_control(self) -> bool:
        """Armed in the mode the companion flies in (OFFBOARD, GUIDED)."""
        ...

    def next_position(self, timeout_s: float) -> PositionSample | None: ...

    def send_velocity(self, vel_mps: np.ndarray, *, time_boot_ms: int) -> object: ...

    def send_heartbeat_if_due(self) -> None: ...

    def hold(self) -> bool: ...

    def land(self) -> bool:
        """The autopilot's own land mode (PX4 AUTO.LAND, ArduPilot LAND); True if confirmed."""
        ...

    @property
    def counters(self) -> Mapping[str, int]:
        """The link's counters: messages, setpoints, and the setpoint stream's pauses
        (``setpoint_gap_max_ms``, ``setpoint_gaps_long``)."""
        ...
