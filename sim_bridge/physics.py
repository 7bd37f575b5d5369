"""Point-mass vehicle physics, vectorised over all vehicles of a simulation.

Every vehicle is a 2-D point mass [m; local NED, x north, y east] whose autopilot tracks a
velocity setpoint with a first-order response (time constant ``velocity_tau_s``) under an
acceleration limit. The altitude is held and not simulated. An optional zero-mean Gaussian
acceleration disturbance is drawn by the caller from a seeded generator and passed in, so that
every function here stays pure and deterministic.

Arrays are shaped ``(n, 2)`` for n vehicles; masks are ``(n,)`` booleans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PhysicsParams:
    """Parameters of the point-mass model and its position-hold controller."""

    velocity_tau_s: float = 0.2  # first-order velocity tracking time constant [s]
    max_accel_mps2: float = 2.0  # acceleration limit of the tracking response [m/s^2]
    max_speed_mps: float = 2.0  # commanded speeds are clipped to this [m/s]
    disturbance_std_mps2: float = 0.0  # std of the additive acceleration disturbance [m/s^2]
    hold_gain_per_s: float = 1.0  # position-hold proportional gain [1/s]
    hold_max_speed_mps: float = 1.0  # speed limit of the position-hold correction [m/s]
    hold_capture_speed_mps: float = 0.05  # braking ends (hold point captured) below this speed

    def __post_init__(self) -> None:
        for name in ("velocity_tau_s", "max_accel_mps2", "max_speed_mps", "hold_max_speed_mps"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"PhysicsParams.{name} = {value!r}: expected a number > 0")
        for name in ("disturbance_std_mps2", "hold_gain_per_s", "hold_capture_speed_mps"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PhysicsParams.{name} = {value!r}: expected a number >= 0")


def clip_norm(vec: np.ndarray, limit: float | np.ndarray) -> np.ndarray:
    """Scale each row of ``vec`` (n, 2) down to Euclidean norm ``limit`` where it exceeds it."""
    norm = np.linalg.norm(vec, axis=-1, keepdims=True)
    lim = np.asarray(limit, dtype=float)
    if lim.ndim == 1:
        lim = lim[:, None]
    scale = np.where(norm > lim, lim / np.maximum(norm, 1e-300), 1.0)
    return vec * scale


def hold_command(
    pos_m: np.ndarray,
    vel_mps: np.ndarray,
    hold_mask: np.ndarray,
    hold_pos_m: np.ndarray,
    params: PhysicsParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity command [m/s] (n, 2) of the brake-then-hold behaviour, and the updated hold points.

    A vehicle in ``hold_mask`` whose hold point is NaN is braking (command zero); once its speed
    falls below ``hold_capture_speed_mps`` its current position becomes its hold point, towards
    which it is then steered proportionally. Rows outside ``hold_mask`` get a zero command and
    their hold point cleared to NaN.
    """
    hold_pos = np.array(hold_pos_m, dtype=float, copy=True)
    hold_pos[~hold_mask] = np.nan
    braking = hold_mask & np.isnan(hold_pos[:, 0])
    speed = np.linalg.norm(vel_mps, axis=1)
    capture = braking & (speed < params.hold_capture_speed_mps)
    hold_pos[capture] = pos_m[capture]
    holding = hold_mask & ~np.isnan(hold_pos[:, 0])
    cmd = np.zeros_like(pos_m, dtype=float)
    if np.any(holding):
        err = np.where(holding[:, None], hold_pos - pos_m, 0.0)
        cmd = clip_norm(params.hold_gain_per_s * err, params.hold_max_speed_mps)
    return cmd, hold_pos


def step(
    pos_m: np.ndarray,
    vel_mps: np.ndarray,
    vel_cmd_mps: np.ndarray,
    dt_s: float,
    params: PhysicsParams,
    active: np.ndarray | None = None,
    disturbance_mps2: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance every vehicle by ``dt_s`` [s]; return (pos_m, vel_mps, acc_mps2), each (n, 2).

    The tracking acceleration ``(v_cmd - v) / tau`` (commanded speed clipped to
    ``max_speed_mps``) is limited in norm to ``max_accel_mps2``; the disturbance is added on
    top. Inactive vehicles (disarmed, on the ground) do not move and report zero velocity and
    acceleration. Integration is semi-implicit (trapezoidal position update).
    """
    if dt_s <= 0 or not np.isfinite(dt_s):
        raise ValueError(f"dt_s = {dt_s!r}: expected a finite step > 0 s")
    n = pos_m.shape[0]
    cmd = clip_norm(np.asarray(vel_cmd_mps, dtype=float), params.max_speed_mps)
    gain = 1.0 / max(params.velocity_tau_s, dt_s)  # never overshoot within one step
    acc = clip_norm(gain * (cmd - vel_mps), params.max_accel_mps2)
    if disturbance_mps2 is not None:
        acc = acc + disturbance_mps2
    vel_new = vel_mps + acc * dt_s
    pos_new = pos_m + 0.5 * (vel_mps + vel_new) * dt_s
    if active is not None:
        mask = np.asarray(active, dtype=bool).reshape(n, 1)
        pos_new = np.where(mask, pos_new, pos_m)
        vel_new = np.where(mask, vel_new, 0.0)
        acc = np.where(mask, acc, 0.0)
    return pos_new, vel_new, acc


def disturbance(rng: np.random.Generator, n: int, params: PhysicsParams) -> np.ndarray | None:
    """Draw one step's disturbance (n, 2) [m/s^2]; always consumes the generator for determinism."""
    sample = rng.standard_normal((n, 2))
    if params.disturbance_std_mps2 == 0.0:
        return None
    return params.disturbance_std_mps2 * sample


def start_offsets(rng: np.random.Generator, n: int, radius_m: float) -> np.ndarray:
    """Offsets (n, 2) [m] of the vehicles' start positions from their nominal slots: uniform in
    a disc of ``radius_m`` (radius sqrt(u) * radius_m, angle uniform)."""
    radius = radius_m * np.sqrt(rng.random(n))
    angle = 2.0 * np.pi * rng.random(n)
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
