"""The metrics of a run, one definition each (docs/ARCHITECTURE.md, "Metrics")."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def fitness_term_deg(pos_m: np.ndarray, neighbour_pos: Mapping[int, np.ndarray],
                     offsets_m: Mapping[int, np.ndarray]) -> float:
    """One agent's share of the paper's fitness [deg]: for each neighbour j (``neighbour_pos``)
    the angle between (p_j - p_i) and the desired direction of j seen from i, which is -dx_ij
    with dx_ij = desired p_i - p_j (``offsets_m[j]``). Neighbours without an offset or at
    (or with an offset of) zero distance contribute nothing. This is what each vehicle reports
    in its telemetry every control update."""
    total = 0.0
    for j, pj in neighbour_pos.items():
        dx = offsets_m.get(j)
        if dx is None:
            continue
        a = pj - pos_m
        b = -dx
        na, nb = float(np.hypot(*a)), float(np.hypot(*b))
        if na < 1e-9 or nb < 1e-9:
            continue
        c = float(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))
        total += math.degrees(math.acos(c))
    return total


def fitness_deg(positions_m: Mapping[int, np.ndarray], neighbours: Mapping[int, Sequence[int]],
                offsets_m: Mapping[tuple[int, int], np.ndarray]) -> float:
    """The paper's fitness of one control update [deg] (lower is better): the sum over agents
    i of :func:`fitness_term_deg` with i's neighbours j and offsets ``offsets_m[(i, j)]``."""
    total = 0.0
    for i, nbrs in neighbours.items():
        pi = np.asarray(positions_m[i], dtype=float)
        near = {j: np.asarray(positions_m[j], dtype=float) for j in nbrs if j in positions_m}
        offs = {j: np.asarray(offsets_m[(i, j)], dtype=float) for j in near if (i, j) in offsets_m}
        total += fitness_term_deg(pi, near, offs)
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
