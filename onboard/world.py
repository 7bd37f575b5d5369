"""Obstacles of a scenario's world, shared by the planner, the simulator and the wire contract.

Coordinates are the local frame of the mission: x north, y east, in metres (local NED with the
altitude held). A rectangle is given by its centre, its size along its own axes and a rotation
about its centre (radians, from +x towards +y). A moving obstacle moves with constant velocity;
``center_m`` is its centre at ``t_ref_s`` (simulated or flight time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _vec2(value: object, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Obstacle:
    """A rectangular obstacle [m; local NED x north, y east]."""

    obstacle_id: int
    center_m: np.ndarray
    size_m: np.ndarray
    rotation_rad: float = 0.0
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    blocks_radio: bool = False
    name: str = ""
    t_ref_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _vec2(self.center_m, "center_m"))
        object.__setattr__(self, "size_m", _vec2(self.size_m, "size_m"))
        object.__setattr__(self, "velocity_mps", _vec2(self.velocity_mps, "velocity_mps"))
        if np.any(self.size_m <= 0.0):
            raise ValueError(f"size_m must be positive, got {self.size_m.tolist()}")
        if not np.isfinite(self.rotation_rad) or not np.isfinite(self.t_ref_s):
            raise ValueError("rotation_rad and t_ref_s must be finite")

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity_mps != 0.0))

    def center_at(self, t_s: float) -> np.ndarray:
        """Centre [m] at time ``t_s`` (same clock as ``t_ref_s``)."""
        return self.center_m + self.velocity_mps * (t_s - self.t_ref_s)

    def at(self, t_s: float) -> Obstacle:
        """The same obstacle with its reference moved to ``t_s``."""
        return Obstacle(
            obstacle_id=self.obstacle_id,
            center_m=self.center_at(t_s),
            size_m=self.size_m,
            rotation_rad=self.rotation_rad,
            velocity_mps=self.velocity_mps,
            blocks_radio=self.blocks_radio,
            name=self.name,
            t_ref_s=t_s,
        )

    def corners_at(self, t_s: float) -> np.ndarray:
        """The four corners (4, 2) [m] at time ``t_s``, counter-clockwise in (x, y)."""
        half = 0.5 * self.size_m
        local = np.array(
            [[-half[0], -half[1]], [half[0], -half[1]], [half[0], half[1]], [-half[0], half[1]]]
        )
        c, s = np.cos(self.rotation_rad), np.sin(self.rotation_rad)
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + self.center_at(t_s)
