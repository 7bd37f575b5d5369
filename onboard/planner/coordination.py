"""Coordination (Algorithm 1, step 3) in closed form, batched over the horizon.

For agent i with neighbours j (desired offsets d_j = p_i - p_j) the step solves, at every
horizon sample k independently,

    minimise  gamma_z sum_j |z_i - z_ij - d_j|^2
              + rho/2 |z_i - a_i|^2 + sum_j rho/2 |z_ij - a_j|^2
    subject to (z_i - z_ij) x d_j = 0        (2-D cross product, the paper's (13))

with a_i = x_i + lambda_i / rho and a_j = x_j + lambda_ij / rho (the augmented-Lagrangian
terms rewritten as squares). It is an equality-constrained QP whose KKT matrix depends only on
(d, rho, gamma_z), so it is inverted once per neighbour set and every solve is one matrix
product for all k at once.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


class Coordinator:
    """The closed-form coordination of one agent for a fixed neighbour set and offsets."""

    def __init__(self, offsets_m: Mapping[int, np.ndarray], rho: float, gamma_z: float) -> None:
        self.neighbours: tuple[int, ...] = tuple(sorted(int(j) for j in offsets_m))
        self.rho = float(rho)
        self.gamma = float(gamma_z)
        n = len(self.neighbours)
        d = np.array([np.asarray(offsets_m[j], dtype=float).reshape(2) for j in self.neighbours])
        d = d.reshape(n, 2)
        self.offsets = d
        nw = 2 * (n + 1)
        P = np.zeros((nw, nw))
        eye = np.eye(2)
        P[0:2, 0:2] = (self.rho + 2.0 * self.gamma * n) * eye
        e = np.zeros(nw)  # the part of -q that does not depend on a
        e[0:2] = 2.0 * self.gamma * d.sum(axis=0) if n else 0.0
        rows = []
        for b, dj in enumerate(d, start=1):
            sl = slice(2 * b, 2 * b + 2)
            P[0:2, sl] = -2.0 * self.gamma * eye
            P[sl, 0:2] = -2.0 * self.gamma * eye
            P[sl, sl] = (self.rho + 2.0 * self.gamma) * eye
            e[sl] = -2.0 * self.gamma * dj
            if np.hypot(dj[0], dj[1]) > 1e-9:
                c = np.zeros(nw)
                c[0:2] = (dj[1], -dj[0])
                c[sl] = (-dj[1], dj[0])
                rows.append(c)
        C = np.array(rows).reshape(len(rows), nw)
        K = np.block([[P, C.T], [C, np.zeros((len(rows), len(rows)))]])
        Kinv = np.linalg.inv(K)
        G = Kinv[:nw, :nw]
        self._G_rho = self.rho * G  # w = rho G a + G e
        self._w0 = G @ e
        self._buf: np.ndarray | None = None

    def solve(self, a_i: np.ndarray, a_js: Mapping[int, np.ndarray]
              ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """z_i (H, 2) and z_{i->j} (H, 2) per neighbour from the targets a (H, 2)."""
        H = a_i.shape[0]
        n = len(self.neighbours)
        A = np.empty((n + 1, H, 2))
        A[0] = a_i
        for b, j in enumerate(self.neighbours, start=1):
            A[b] = a_js[j]
        flat = A.transpose(0, 2, 1).reshape(2 * (n + 1), H)  # rows: (block, component)
        W = self._G_rho @ flat + self._w0[:, None]
        Z = W.reshape(n + 1, 2, H).transpose(0, 2, 1)
        return Z[0].copy(), {j: Z[b].copy() for b, j in enumerate(self.neighbours, start=1)}


def coordinate(x_i: np.ndarray, lam_i: np.ndarray, x_js: Mapping[int, np.ndarray],
               lam_ijs: Mapping[int, np.ndarray], offsets_m: Mapping[int, np.ndarray],
               rho: float, gamma_z: float) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """One-off closed-form coordination (builds the factorisation; prefer :class:`Coordinator`)."""
    co = Coordinator(offsets_m, rho, gamma_z)
    a_js = {j: x_js[j] + lam_ijs[j] / rho for j in co.neighbours}
    return co.solve(x_i + lam_i / rho, a_js)
