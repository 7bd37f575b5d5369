"""The planner core: the paper's distributed MPC as pure numpy/CasADi code (no I/O, clocks or
threads).

Modules: :mod:`dynamics` (double integrator), :mod:`geometry` (rectangles, hyperplanes),
:mod:`prediction` (Algorithm 1 step 1, ``qp`` and ``ipopt`` backends), :mod:`coordination`
(step 3 in closed form), :mod:`admm` (one agent's state machine), :mod:`hsignature` (class
keys and the scalar H), :mod:`grouping` (group views with hysteresis), :mod:`metrics`,
:mod:`harness` (M agents in-process), :mod:`central` (centralised IPOPT reference) and
:mod:`bench` (``swarm-bench planner``).
"""

from onboard.planner.admm import AdmmAgent
from onboard.planner.grouping import GroupTracker, GroupView
from onboard.planner.hsignature import ClassRelation, agent_class_key, class_key
from onboard.planner.types import PredictionResult, SolveStatus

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
