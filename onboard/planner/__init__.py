"""The planner core: the paper's distributed MPC as pure numpy/CasADi code (no I/O, clocks or
threads).

Modules: :mod:`dynamics` (double integrator), :mod:`geometry` (rectangles, hyperplanes),
:mod:`prediction` (Algorithm 1 step 1, ``qp`` and ``ipopt`` backends), :mod:`coordination`
(step 3 in closed form), :mod:`admm` (one agent's state machine), :mod:`hsignature` (class
keys and the scalar H), :mod:`grouping` (group views with hysteresis), :mod:`metrics`,
:mod:`harness` (M agents in-process), :mod:`central` (centralised IPOPT reference) and
:mod:`bench` (``swarm-bench planner``).

Grouping in a control loop (what :class:`onboard.core.AgentCore` does in its phases)::

    axis = goal_center - start_center                       # the mission axis, common to all
    key_obs = hsignature.key_obstacles(obstacles)           # radio-blocking ones
    key = hsignature.agent_class_key(plan.positions_m, goal_center, key_obs, axis_m=axis, t_s=t)
    # publish key as GroupReport.hclass; with the reports heard back:
    rel = hsignature.ClassRelation(goal_center, key_obs, axis_m=axis, t_s=t)
    view = tracker.update(key, {j: (r.hclass, set(r.visible)) for j, r in reports.items()},
                          heard, positions={self_id: p, **positions_of_heard}, same=rel.same)

The key is the winding numbers of the agent's own loop (its position -> plan -> goal centre
-> back), listing only obstacles the plan has reached; the pairwise relation corrects for the
different start points, so no formation centre is needed (see :mod:`hsignature`).
"""

from onboard.planner.grouping import GroupTracker, GroupView
from onboard.planner.hsignature import ClassRelation, agent_class_key, class_key
from onboard.planner.types import PredictionResult, SolveStatus


def __getattr__(name: str):
    # AdmmAgent loads CasADi (heavy): only on use, so that the link filter, the simulator's
    # referee and the allocator can import the light modules (geometry) without it
    if name == "AdmmAgent":
        from onboard.planner.admm import AdmmAgent

        return AdmmAgent
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "AdmmAgent",
    "ClassRelation",
    "GroupTracker",
    "GroupView",
    "PredictionResult",
    "SolveStatus",
    "agent_class_key",
    "class_key",
]
