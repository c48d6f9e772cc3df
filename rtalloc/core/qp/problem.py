"""The box-constrained QP of one SQP iteration and the interface of its back ends."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class QPStatus(Enum):
    """Outcome of a QP solve, common to all back ends."""

    SOLVED = "solved"
    #: Stopped early (iteration or time limit, or low accuracy): ``x`` is usable but approximate.
    INACCURATE = "inaccurate"
    #: No usable ``x`` (infeasible, non-convex, solver error, non-finite output).
    FAILED = "failed"

    @property
    def usable(self) -> bool:
        return self is not QPStatus.FAILED


@dataclass(slots=True)
class BoxQPSolution:
    """Solution of ``min 1/2 x'Px + q'x  s.t.  l <= x <= u``.

    Attributes
    ----------
    x : ndarray, shape (n,)
        Primal solution (meaningful only when ``status.usable``).
    y : ndarray, shape (n,)
        Multipliers of the box, OSQP's sign convention: ``y_i > 0`` at an active upper bound,
        ``y_i < 0`` at an active lower bound, so that ``P x + q + y = 0`` at the optimum.
    status : QPStatus
    iterations : int
        The back end's own iteration count (ADMM iterations for OSQP, active-set changes for
        DAQP, ...); 0 where the back end does not report one.
    detail : str
        The back end's own status text, for logs.
    """

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    status: QPStatus
    iterations: int
    detail: str = ""


class BoxQPSolver(Protocol):
    """A QP back end for a fixed dimension ``n``, reused for every SQP iteration."""

    name: str

    def solve(
        self,
        P: NDArray[np.float64],
        q: NDArray[np.float64],
        l: NDArray[np.float64],  # noqa: E741 - the QP literature's name
        u: NDArray[np.float64],
        time_limit: float | None = None,
    ) -> BoxQPSolution:
        """Solve with the dense symmetric positive definite ``P`` (n x n)."""
        ...

    def reset(self) -> None:
        """Forget any warm-start information."""
        ...
