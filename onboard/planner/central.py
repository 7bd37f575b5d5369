"""Centralised reference: all agents' joint problem solved at once with IPOPT.

The problem the distributed ADMM solves at consensus (x_i = z_i, x_j = z_{i->j}):

    minimise  sum_i [ eta sum_k (k+1)^2 |u_ik|^2 + goal terms_i + slack terms_i ]
            + sum_i sum_{j in N_i} gamma_z sum_{k=1..N} |p_ik - p_jk - dx_ij|^2
    subject to each agent's dynamics, bounds, avoidance rows and separation rows (the same
    linearisation its own prediction uses), and (p_ik - p_jk) x dx_ij = 0 for every
    neighbour pair and k = 1..N.

It is built from :class:`AdmmAgent` objects after ``begin_step`` (goals, neighbours, obstacles
and linearisation taken from them), for tests and the benchmark's ``admm_central_gap``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from onboard.planner.admm import AdmmAgent
from onboard.planner.prediction import _OCT, _OCT_SCALE


@dataclass(frozen=True)
class CentralResult:
    success: bool
    cost: float
    inputs_mps2: dict[int, np.ndarray]  # (N, 2) per agent
    positions_m: dict[int, np.ndarray]  # (N+1, 2) per agent


def _rows(agent: AdmmAgent):
    """The agent's fixed avoidance and separation rows at its current linearisation."""
    prob = agent._problem()
    normals, offsets, active = agent.predictor.avoidance_planes(prob, agent._lin0)
    return prob, normals, offsets, active


def joint_cost(agents: Sequence[AdmmAgent], inputs: Mapping[int, np.ndarray]) -> float:
    """The joint objective at the given inputs (slacks set to what the rows need)."""
    total = 0.0
    pos = {}
    for ag in agents:
        prob, normals, offsets, active = _rows(ag)
        pr = ag.predictor
        u = np.asarray(inputs[ag.agent_id], dtype=float)
        p, _ = pr.plan_from_inputs(ag.pos, ag.vel, u)
        pos[ag.agent_id] = p
        s_obs = np.zeros(pr.N)
        for o in range(pr.O):
            if active[o]:
                ex = np.einsum("ki,ki->k", normals[o], p[1:]) - (offsets[o] - prob.clearance_m)
                s_obs = np.maximum(s_obs, ex)
        n_, r_, a_ = prob.sep_normals, prob.sep_rhs, prob.sep_active
        margin = prob.margins(pr.S)
        s_sep = np.zeros((pr.S, pr.N))  # one slack per separation row
        s_age = np.zeros((pr.S, pr.N))  # and its age-margin part, given up first
        for j in range(pr.S):
            if a_[j]:
                need = np.maximum(0.0, r_[j] - np.einsum("ki,ki->k", n_[j], p[1:]))
                s_age[j] = np.minimum(need, margin[j])
                s_sep[j] = need - s_age[j]
        q = p[1:] - ag.reference_m
        total += float(np.sum(pr.r_in * np.sum(u * u, axis=1)))
        total += float(np.sum(ag._goal_W * np.sum(q * q, axis=1)))
        total += pr.obstacle_slack_weight * float(np.sum(s_obs ** 2 + s_obs))
        total += pr.slack_weight * float(np.sum(s_sep ** 2 + s_sep))
        total += pr.stale_slack_weight * float(np.sum(s_age ** 2 + s_age))
    gamma = agents[0].cfg.gamma_z
    for ag in agents:
        for j, d in ag._offsets.items():
            if j in pos:
                e = pos[ag.agent_id][1:] - pos[j][1:] - d[None, :]
                total += gamma * float(np.sum(e * e))
    return total


def formation_violation(agents: Sequence[AdmmAgent], positions: Mapping[int, np.ndarray]) -> float:
    """Largest |(p_i - p_j) x dx_ij| / |dx_ij| [m] over neighbour pairs and k = 1..N."""
    worst = 0.0
    for ag in agents:
        for j, d in ag._offsets.items():
            if j not in positions:
                continue
            v = positions[ag.agent_id][1:] - positions[j][1:]
            cr = v[:, 0] * d[1] - v[:, 1] * d[0]
            worst = max(worst, float(np.max(np.abs(cr))) / max(float(np.hypot(*d)), 1e-12))
    return worst


def solve_central(agents: Sequence[AdmmAgent], *, tol: float = 1e-9,
                  max_iter: int = 500) -> CentralResult:
    """Solve the joint problem with IPOPT (warm-started from the agents' current plans)."""
    opti = ca.Opti()
    N = agents[0].N
    ts = agents[0].ts
    gamma = agents[0].cfg.gamma_z
    U, P = {}, {}
    obj = 0
    for ag in agents:
        i = ag.agent_id
        pr = ag.predictor
        prob, normals, offsets, active = _rows(ag)
        u = opti.variable(N, 2)
        s_obs = opti.variable(N)
        opti.subject_to(s_obs >= 0)
        Bp, Bv = ca.DM(pr.Bp), ca.DM(pr.Bv)
        kts = ca.DM(ts * np.arange(1, N + 1))
        px = ag.pos[0] + kts * ag.vel[0] + ca.mtimes(Bp, u[:, 0])
        py = ag.pos[1] + kts * ag.vel[1] + ca.mtimes(Bp, u[:, 1])
        vx = ag.vel[0] + ca.mtimes(Bv, u[:, 0])
        vy = ag.vel[1] + ca.mtimes(Bv, u[:, 1])
        ah, vh = pr.amax * _OCT_SCALE, pr.vmax * _OCT_SCALE
        for d in range(4):
            opti.subject_to(opti.bounded(-ah, _OCT[d, 0] * u[:, 0] + _OCT[d, 1] * u[:, 1], ah))
            opti.subject_to(opti.bounded(-vh, _OCT[d, 0] * vx + _OCT[d, 1] * vy, vh))
        for o in range(pr.O):
            if active[o]:
                opti.subject_to(ca.DM(normals[o, :, 0]) * px + ca.DM(normals[o, :, 1]) * py
                                - s_obs <= ca.DM(offsets[o] - prob.clearance_m))
        for j in range(pr.S):
            if prob.sep_active[j]:
                n = prob.sep_normals[j]
                s_sep = opti.variable(N)  # this row's own slack
                s_age = opti.variable(N)  # and its age-margin part
                opti.subject_to(s_sep >= 0)
                opti.subject_to(opti.bounded(0.0, s_age, float(prob.margins(pr.S)[j])))
                opti.subject_to(ca.DM(n[:, 0]) * px + ca.DM(n[:, 1]) * py + s_sep + s_age
                                >= ca.DM(prob.sep_rhs[j]))
                obj += pr.slack_weight * ca.sum1(s_sep ** 2 + s_sep)
                obj += pr.stale_slack_weight * ca.sum1(s_age ** 2 + s_age)
        ref = ag.reference_m
        W = ca.DM(ag._goal_W)
        obj += ca.sum1(ca.DM(pr.r_in) * (u[:, 0] ** 2 + u[:, 1] ** 2))
        obj += ca.sum1(W * ((px - ref[:, 0]) ** 2 + (py - ref[:, 1]) ** 2))
        obj += pr.obstacle_slack_weight * ca.sum1(s_obs ** 2 + s_obs)
        U[i], P[i] = u, (px, py)
        opti.set_initial(u, ag.plan.inputs_mps2)
    done = set()
    for ag in agents:
        i = ag.agent_id
        for j, d in ag._offsets.items():
            if j not in P:
                continue
            ex = P[i][0] - P[j][0] - d[0]
            ey = P[i][1] - P[j][1] - d[1]
            obj += gamma * ca.sum1(ex ** 2 + ey ** 2)
            pair = (min(i, j), max(i, j))
            if pair not in done and np.hypot(*d) > 1e-9:
                done.add(pair)
                opti.subject_to((P[i][0] - P[j][0]) * d[1] - (P[i][1] - P[j][1]) * d[0] == 0)
    opti.minimize(obj)
    opti.solver("ipopt", {"print_time": False, "ipopt.sb": "yes"},
                {"print_level": 0, "tol": tol, "max_iter": max_iter})
    try:
        sol = opti.solve()
        ok = True
    except RuntimeError:
        sol = opti.debug
        ok = False
    inputs = {i: np.asarray(sol.value(U[i])).reshape(N, 2) for i in U}
    positions = {}
    for ag in agents:
        positions[ag.agent_id], _ = ag.predictor.plan_from_inputs(ag.pos, ag.vel,
                                                                  inputs[ag.agent_id])
    return CentralResult(success=ok, cost=joint_cost(agents, inputs), inputs_mps2=inputs,
                         positions_m=positions)
