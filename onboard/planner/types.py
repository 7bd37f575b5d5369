"""Result types of the planner.

Time indexing of every plan: row ``k`` of an (H, 2) array is the planned value at
``t_s + k * ts_s`` where ``t_s`` is the time of the control step that produced it; row 0 is the
measured state at ``t_s``. H = N + 1 for positions and velocities, N for inputs
(input ``k`` acts on [t_s + k ts_s, t_s + (k + 1) ts_s)).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: largest constraint violation [m, m/s, m/s^2] a solution may have to count as a usable plan
VIOLATION_TOL = 1e-3


class SolveStatus(enum.Enum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    INFEASIBLE = "infeasible"
    ERROR = "error"


@dataclass(frozen=True)
class PredictionResult:
    """One prediction (Algorithm 1, step 1) of one agent.

    ``positions_m``/``velocities_mps`` are (N+1, 2) [m; local NED], [m/s]; ``inputs_mps2`` is
    (N, 2) [m/s^2]. ``slack_max`` [m] is the largest relaxation of an avoidance row that the
    solution needed (0 when every obstacle and vehicle separation holds exactly).
    ``violation`` is the largest violation of the hard rows (dynamics are exact by
    construction; speed and acceleration bounds) as checked by us on the returned solution.
    ``fallback`` is True when the plan is not the solver's answer but the time-shifted
    previous plan or a brake-and-hold plan.
    """

    status: SolveStatus
    cost: float
    iterations: int
    solve_time_s: float
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    inputs_mps2: np.ndarray
    slack_max: float = 0.0
    violation: float = 0.0
    fallback: bool = False

    @property
    def ok(self) -> bool:
        """True iff this is a finite solver answer whose residuals are small.

        Judged by the residuals we check ourselves, not by the status alone: PIQP may report
        "max iterations" on a converged solution.
        """
        if self.fallback or self.status in (SolveStatus.ERROR, SolveStatus.INFEASIBLE):
            return False
        finite = (
            np.isfinite(self.cost)
            and np.all(np.isfinite(self.positions_m))
            and np.all(np.isfinite(self.velocities_mps))
            and np.all(np.isfinite(self.inputs_mps2))
        )
        return bool(finite and self.violation <= VIOLATION_TOL)

    @property
    def horizon(self) -> int:
        return int(self.inputs_mps2.shape[0])
