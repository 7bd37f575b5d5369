"""The 2-D double integrator of every agent, discretised exactly (zero-order-hold input).

State (p [m], v [m/s]), input a [m/s^2], step ``ts_s`` [s]:

    p(k+1) = p(k) + ts v(k) + ts^2 / 2 a(k)
    v(k+1) = v(k) + ts a(k)

(The paper writes the Euler form p(k+1) = p(k) + ts v(k); the exact form is what a vehicle
tracking piecewise-constant accelerations does, so the plan and the flight agree.)
"""

from __future__ import annotations

import numpy as np


def step(pos_m, vel_mps, acc_mps2, *, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of the double integrator; arrays of shape (..., 2)."""
    pos = np.asarray(pos_m, dtype=float)
    vel = np.asarray(vel_mps, dtype=float)
    acc = np.asarray(acc_mps2, dtype=float)
    return pos + ts_s * vel + 0.5 * ts_s * ts_s * acc, vel + ts_s * acc


def step_casadi(pos, vel, acc, *, ts_s: float):
    """The CasADi twin of :func:`step` (symbolic or numeric CasADi types)."""
    return pos + ts_s * vel + 0.5 * ts_s * ts_s * acc, vel + ts_s * acc


def rollout(pos0_m, vel0_mps, acc_mps2, *, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (N+1, 2) from the initial state and inputs (N, 2)."""
    acc = np.asarray(acc_mps2, dtype=float).reshape(-1, 2)
    n = acc.shape[0]
    pos = np.empty((n + 1, 2))
    vel = np.empty((n + 1, 2))
    pos[0] = np.asarray(pos0_m, dtype=float)
    vel[0] = np.asarray(vel0_mps, dtype=float)
    for k in range(n):
        pos[k + 1], vel[k + 1] = step(pos[k], vel[k], acc[k], ts_s=ts_s)
    return pos, vel


def condensed_matrices(horizon: int, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis maps from the inputs (N,) to positions and velocities at k = 1..N.

    p_k = p0 + k ts v0 + (Bp @ u)[k-1] and v_k = v0 + (Bv @ u)[k-1], for each axis separately.
    Returns (Bp, Bv), both (N, N) lower triangular.
    """
    k = np.arange(1, horizon + 1)[:, None]
    ell = np.arange(horizon)[None, :]
    mask = ell < k
    bp = np.where(mask, ts_s * ts_s * (k - ell - 0.5), 0.0)
    bv = np.where(mask, ts_s, 0.0)
    return bp, bv


def brake_inputs(vel0_mps, horizon: int, *, ts_s: float, max_accel_mps2: float) -> np.ndarray:
    """Inputs (N, 2) that brake along the velocity at <= max_accel_mps2 and then hold still."""
    vel = np.asarray(vel0_mps, dtype=float).copy()
    out = np.zeros((horizon, 2))
    for k in range(horizon):
        speed = float(np.hypot(vel[0], vel[1]))
        if speed < 1e-12:
            break
        dec = min(max_accel_mps2, speed / ts_s)
        out[k] = -vel / speed * dec
        vel = vel + ts_s * out[k]
    return out
