"""The metrics of DESIGN.md ("Metrics"), one definition each."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def fitness_deg(positions_m: Mapping[int, np.ndarray], neighbours: Mapping[int, Sequence[int]],
                offsets_m: Mapping[tuple[int, int], np.ndarray]) -> float:
    """The paper's fitness of one control update [deg] (lower is better).

    For every agent i and each neighbour j: the angle between (p_j - p_i) and the desired
    direction of j seen from i, which is -dx_ij with dx_ij = desired p_i - p_j
    (``offsets_m[(i, j)]``). Summed over agents and neighbours. Pairs without an offset or
    with coincident points contribute nothing.
    """
    total = 0.0
    for i, nbrs in neighbours.items():
        pi = np.asarray(positions_m[i], dtype=float)
        for j in nbrs:
            d = offsets_m.get((i, j))
            if d is None or j not in positions_m:
                continue
            actual = np.asarray(positions_m[j], dtype=float) - pi
            want = -np.asarray(d, dtype=float)
            na, nw = float(np.hypot(*actual)), float(np.hypot(*want))
            if na < 1e-12 or nw < 1e-12:
                continue
            c = float(np.dot(actual, want)) / (na * nw)
            total += math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return total


def neighbour_set(positions_m: Mapping[int, np.ndarray], heard: Mapping[int, set[int]],
                  group_of: Mapping[int, int], k: int = 4) -> dict[int, tuple[int, ...]]:
    """Symmetric neighbour sets: each agent's (up to) k nearest agents of its own group that it
    hears and that hear it, then made symmetric (j in N_i iff i in N_j) by union.

    Ties in distance break by id, so the result is deterministic.
    """
    ids = sorted(positions_m)
    chosen: dict[int, set[int]] = {i: set() for i in ids}
    for i in ids:
        pi = np.asarray(positions_m[i], dtype=float)
        cand = []
        for j in ids:
            if j == i or group_of.get(j) != group_of.get(i):
                continue
            if j not in heard.get(i, set()) or i not in heard.get(j, set()):
                continue
            cand.append((float(np.linalg.norm(np.asarray(positions_m[j]) - pi)), j))
        cand.sort()
        chosen[i].update(j for _, j in cand[:k])
    for i in ids:
        for j in list(chosen[i]):
            chosen[j].add(i)
    return {i: tuple(sorted(chosen[i])) for i in ids}


def control_effort(acc_mps2, dt_s: float) -> float:
    """sum |a|^2 dt over a run [m^2/s^3]; ``acc_mps2`` is (T, 2)."""
    a = np.asarray(acc_mps2, dtype=float).reshape(-1, 2)
    return float(np.sum(a * a) * dt_s)


def min_pairwise_distance(positions_m: np.ndarray) -> float:
    """Smallest distance between any two rows of (M, 2) [m] (inf for fewer than two)."""
    p = np.asarray(positions_m, dtype=float)
    if p.shape[0] < 2:
        return float("inf")
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
