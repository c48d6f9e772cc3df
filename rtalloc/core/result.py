"""Result type shared by all allocators."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray


class AllocationStatus(StrEnum):
    """Why an allocation ended. Compares equal to its string value (``"converged"``...)."""

    #: First-order optimality below its tolerance (SQP), or the exact closed form.
    CONVERGED = "converged"
    #: Closed form: the exact angles were clipped to the per-sample box.
    SATURATED = "saturated"
    #: SQP: objective changed less than the function tolerance; optimality not yet reached.
    FUNCTION_TOLERANCE = "function_tolerance"
    #: SQP: step shorter than the step tolerance; optimality not yet reached.
    STEP_TOLERANCE = "step_tolerance"
    MAX_ITERATIONS = "max_iterations"
    MAX_FUNCTION_EVALUATIONS = "max_function_evaluations"
    #: SQP stopped at its deadline with an iterate better than the start point.
    DEADLINE = "deadline"
    #: A QP subproblem failed; the best iterate so far is returned.
    QP_FAILED = "qp_failed"
    #: Safety fallback (deadline with no improvement): the previous reference projected onto
    #: the current box.
    FALLBACK = "fallback"
    #: Non-finite input in a running loop (``on_invalid="hold"``): a safe reference is returned.
    INVALID_INPUT = "invalid_input"


#: Statuses whose ``zeta`` is a safety fallback rather than an optimiser output.
FALLBACK_STATUSES = frozenset({AllocationStatus.FALLBACK, AllocationStatus.INVALID_INPUT})


@dataclass(slots=True)
class AllocationResult:
    """Outcome of one allocation ``tau -> zeta``.

    Attributes
    ----------
    zeta : ndarray, shape (4,)
        ``[phi_r, theta_r, psi_r, U1]`` in rad, rad, rad, N. Always finite and inside the
        per-sample box (eqs 7-8).
    status : AllocationStatus
        Why the allocation ended.
    iterations : int
        SQP iterations (0 for the closed form).
    qp_iterations : int
        Sum of the QP solver's iterations over all SQP iterations.
    function_evaluations : int
        Evaluations of ``B(zeta)`` (eq 10), line search included.
    residual : float
        ``||tau - B(zeta)||`` [m/s^2], the square root of twice the cost of eq 4.
    optimality : float
        First-order optimality: ``||zeta - P(zeta - grad f)||_inf``, with ``P`` the projection
        onto the per-sample box and ``f`` the objective actually minimised (tie-break included).
        It is zero exactly at a KKT point of the box-constrained problem.
    solve_time : float
        Wall time of the call [s].
    box_relaxed : bool
        True when ``zeta_prev`` lay more than one rate step outside the magnitude bounds, so the
        rate limit was relaxed for that sample (see :func:`rtalloc.core.bounds.per_sample_box`).
    """

    zeta: NDArray[np.float64]
    status: AllocationStatus
    iterations: int
    qp_iterations: int
    function_evaluations: int
    residual: float
    optimality: float
    solve_time: float
    box_relaxed: bool = False

    @property
    def is_fallback(self) -> bool:
        """True when ``zeta`` is a safety fallback, not an optimiser output."""
        return self.status in FALLBACK_STATUSES
