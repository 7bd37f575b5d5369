"""The wire contract: every message that crosses Zenoh, its key expression and its codec.

This is the only module that defines message schemas. Everything else imports it.
Positions are [m; local NED x north, y east]; times are seconds of simulated or flight time.

(Minimal first version: message types and keys. The codec, size limits and validation are
added by the wire-contract work.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from onboard.world import Obstacle

SCHEMA_VERSION = 1
GROUND_ID = 65535  # sender id of the ground station
SIM_ID = 65534  # sender id of the simulator (world publisher)


# ---------------------------------------------------------------- messages


@dataclass(frozen=True)
class AgentState:
    """``agent/<i>/state``: i -> all, 10-20 Hz."""

    sender: int
    t_s: float
    pos_m: np.ndarray  # (2,)
    vel_mps: np.ndarray  # (2,)
    mode: str  # "init" | "flying" | "holding" | "arrived" | "no_autopilot" | "stopping"
    health: int = 0  # bit flags, see HEALTH_*
    step: int = -1  # control step this state belongs to (lockstep), -1 if none


HEALTH_OK = 0
HEALTH_NO_WORLD = 1
HEALTH_NO_NEIGHBOURS = 2
HEALTH_SOLVER_FALLBACK = 4
HEALTH_AUTOPILOT_LOST = 8


@dataclass(frozen=True)
class AdmmX:
    """``agent/<i>/admm/x``: i -> neighbours; planned positions x_i over the horizon (H, 2)."""

    sender: int
    t_s: float
    step: int
    iteration: int
    positions_m: np.ndarray  # (H, 2)


@dataclass(frozen=True)
class AdmmDual:
    """``agent/<i>/admm/dual/<j>``: i -> j; z_{i->j} and lambda_{i->j} over the horizon."""

    sender: int
    receiver: int
    t_s: float
    step: int
    iteration: int
    z_m: np.ndarray  # (H, 2)
    lam: np.ndarray  # (H, 2)


@dataclass(frozen=True)
class GroupReport:
    """``agent/<i>/group``: i -> all; homology class of its plan and its group view."""

    sender: int
    t_s: float
    step: int
    hclass: tuple[tuple[int, int], ...]  # sparse winding numbers: ((obstacle_id, winding), ...)
    visible: tuple[int, ...]  # agents it can hear
    members: tuple[int, ...]  # its view of its group (sorted, includes itself)
    group_id: int
    epoch: int  # assignment epoch it is flying
    h_scalar: tuple[float, float] = (float("nan"), float("nan"))  # paper's H (re, im), report only


@dataclass(frozen=True)
class Telemetry:
    """``agent/<i>/telemetry``: i -> ground."""

    sender: int
    t_s: float
    step: int
    mode: str
    pos_m: np.ndarray  # (2,)
    vel_mps: np.ndarray  # (2,)
    plan_m: np.ndarray  # (H, 2)
    neighbours: tuple[int, ...]
    group_id: int
    epoch: int
    prediction_ms: float
    coordination_ms: float
    waiting_ms: float
    update_ms: float
    primal_residual: float
    dual_residual: float
    fitness_deg: float
    solver_status: str
    slack: float
    arrived: bool
    counters: dict[str, int] = field(default_factory=dict)  # link-filter and decode counters


@dataclass(frozen=True)
class Assignment:
    """``gs/assign/<i>``: ground -> i; its group, destination and formation."""

    sender: int
    t_s: float
    receiver: int
    epoch: int
    group_id: int
    members: tuple[int, ...]
    destination_m: np.ndarray  # (2,) its own slot position at the destination
    group_center_m: np.ndarray  # (2,) the group's formation centre at the destination
    offsets_m: dict[int, np.ndarray]  # neighbour j -> desired (p_i - p_j) (2,) for every member j


@dataclass(frozen=True)
class WorldMsg:
    """``world/obstacles``: sim -> all; static and moving obstacles at time ``t_s``."""

    sender: int
    t_s: float
    bottom_left_m: np.ndarray  # (2,)
    top_right_m: np.ndarray  # (2,)
    obstacles: tuple[Obstacle, ...]


MESSAGE_TYPES = (AgentState, AdmmX, AdmmDual, GroupReport, Telemetry, Assignment, WorldMsg)


# ---------------------------------------------------------------- key expressions


def key_root(swarm_id: str) -> str:
    return f"swarm/{swarm_id}"


def key_state(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/state"


def key_admm_x(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/admm/x"


def key_admm_dual(swarm_id: str, i: int, j: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/admm/dual/{j}"


def key_group(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/group"


def key_telemetry(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/telemetry"


def key_assign(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/gs/assign/{i}"


def key_world(swarm_id: str) -> str:
    return f"swarm/{swarm_id}/world/obstacles"


def key_alive(swarm_id: str, i: int | str) -> str:
    return f"swarm/{swarm_id}/alive/{i}"
