"""The referee: collisions, separations, obstacle clearance and control effort over a run.

Pure numpy over all vehicles [m; local NED x north, y east]. Collisions are recorded once when
a contact begins (two vehicles closer than the sum of their radii, or a vehicle's disc
overlapping an obstacle rectangle at its current position), with the simulated time and ids.
Distances to the obstacles are :func:`onboard.planner.geometry.distance_to_rects`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.planner import geometry
from onboard.world import Obstacle


@dataclass(frozen=True)
class Collision:
    """A contact that began at ``t_s``: ``kind`` "vehicle" (ids = two vehicle ids) or
    "obstacle" (ids = (vehicle id, obstacle id)); ``distance_m`` is the centre distance
    (vehicle) or the signed distance from the vehicle centre to the rectangle (obstacle)."""

    t_s: float
    kind: str
    ids: tuple[int, int]
    distance_m: float


@dataclass(frozen=True)
class RefereeReport:
    """Summary of a run so far.

    ``min_separation_m``: smallest centre-to-centre distance between two vehicles;
    ``min_obstacle_clearance_m``: smallest distance from a vehicle's disc to an obstacle
    (negative when overlapping); ``control_effort``: per vehicle, sum of |a|^2 dt [m^2/s^3].
    """

    collisions: tuple[Collision, ...]
    min_separation_m: float
    min_obstacle_clearance_m: float
    control_effort: tuple[float, ...]

    def to_dict(self) -> dict[str, object]:
        return {
            "collisions": [
                {"t_s": c.t_s, "kind": c.kind, "ids": list(c.ids), "distance_m": c.distance_m}
                for c in self.collisions
            ],
            "min_separation_m": _json_float(self.min_separation_m),
            "min_obstacle_clearance_m": _json_float(self.min_obstacle_clearance_m),
            "control_effort": list(self.control_effort),
        }


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class Referee:
    """Accumulates the referee's findings step by step."""

    def __init__(self, n: int, radius_m: float, obstacles: tuple[Obstacle, ...]) -> None:
        self.n = n
        self.radius_m = float(radius_m)
        self._obstacles = obstacles
        self._rects = geometry.RectArrays.of(obstacles)
        self._ids = [o.obstacle_id for o in obstacles]
        self._iu = np.triu_indices(n, k=1)
        self.collisions: list[Collision] = []
        self._active: set[tuple[str, int, int]] = set()
        self.min_separation_m = math.inf
        self.min_obstacle_clearance_m = math.inf
        self.control_effort = np.zeros(n)

    def update(self, t_s: float, pos_m: np.ndarray, acc_mps2: np.ndarray, dt_s: float,
               present: np.ndarray | None = None) -> None:
        """Account for one step ending at ``t_s``; ``present`` masks the vehicles to judge."""
        self.control_effort += np.sum(acc_mps2 * acc_mps2, axis=1) * dt_s
        mask = np.ones(self.n, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        now: set[tuple[str, int, int]] = set()
        if self.n > 1:
            diff = pos_m[:, None, :] - pos_m[None, :, :]
            dist = np.hypot(diff[..., 0], diff[..., 1])[self._iu]
            pair_ok = mask[self._iu[0]] & mask[self._iu[1]]
            if np.any(pair_ok):
                self.min_separation_m = min(self.min_separation_m, float(np.min(dist[pair_ok])))
                hits = np.nonzero(pair_ok & (dist < 2.0 * self.radius_m))[0]
                for k in hits:
                    a, b = int(self._iu[0][k]), int(self._iu[1][k])
                    key = ("vehicle", a, b)
                    now.add(key)
                    if key not in self._active:
                        self.collisions.append(Collision(t_s, "vehicle", (a, b), float(dist[k])))
        if self._ids and np.any(mask):
            sd = geometry.distance_to_rects(pos_m, self._rects, t_s)
            clearance = sd[mask] - self.radius_m
            self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m, float(np.min(clearance)))
            vi, oj = np.nonzero((sd < self.radius_m) & mask[:, None])
            for i, j in zip(vi.tolist(), oj.tolist(), strict=True):
                key = ("obstacle", i, self._ids[j])
                now.add(key)
                if key not in self._active:
                    self.collisions.append(Collision(t_s, "obstacle", (i, self._ids[j]), float(sd[i, j])))
        self._active = now

    def report(self) -> RefereeReport:
        return RefereeReport(
            collisions=tuple(self.collisions),
            min_separation_m=self.min_separation_m,
            min_obstacle_clearance_m=self.min_obstacle_clearance_m,
            control_effort=tuple(float(e) for e in self.control_effort),
        )
