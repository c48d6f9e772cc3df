"""The SQP's names and settings: which engine runs it, which Hessian it uses, when it stops.

Every spelling of an engine or Hessian name in the package comes from :class:`Engine` and
:class:`Hessian` (string enums: ``SQPSettings(hessian="exact")`` still works), and the C header's
codes for them are checked against these by ``tests/test_native_build.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum


class Engine(StrEnum):
    """Which implementation runs the SQP (and, later, the flight loop)."""

    AUTO = "auto"  # native when it is installed and serves the configuration, else Python
    NATIVE = "native"  # the C SQP of rtalloc/core/csrc, built at install
    PYTHON = "python"  # the readable reference (rtalloc/core/engine/python_sqp/)


class Hessian(StrEnum):
    """The QP subproblem's Hessian (see ``python_sqp.hessian``)."""

    EXACT = "exact"
    GAUSS_NEWTON = "gauss-newton"
    BFGS = "bfgs"


def engine_of(value: str) -> Engine:
    """``value`` as an :class:`Engine`; ValueError naming the choices otherwise."""
    try:
        return Engine(value)
    except ValueError:
        names = ", ".join(repr(e.value) for e in Engine)
        raise ValueError(f"engine must be one of {names}, got {value!r}") from None


#: The real-time profile's caps (SQPSettings.realtime): bounded work per sample.
REALTIME_MAX_ITERATIONS = 10
REALTIME_MAX_FUNCTION_EVALUATIONS = 30


@dataclass(frozen=True, slots=True)
class SQPSettings:
    """Stopping rules and method options of the SQP (defaults: Table I).

    Attributes
    ----------
    max_iterations : int
        SQP iterations per sample (Table I: 400).
    function_tolerance : float
        Relative objective change that counts as a stall (Table I: 1e-6).
    constraint_tolerance : float
        Largest bound violation accepted from a QP solution before projection (Table I: 1e-6).
    max_function_evaluations : int
        Evaluations of ``B`` per sample, line search included (Table I: 100).
    optimality_tolerance : float
        First-order optimality for "converged" (Table I: 1e-6).
    step_tolerance : float
        ``||zeta_{k+1} - zeta_k||_inf`` below which the iteration stops.
    stall_iterations : int
        Consecutive small objective changes for "function_tolerance".
    hessian : {"exact", "bfgs", "gauss-newton"}
        Hessian of the QP subproblem (see the module docstring); the default is chosen by
        measurement (bench/bench_allocators.py).
    tie_break : float
        Relative weight of the minimum-change tie-break.
    armijo : float
        Sufficient-decrease constant of the line search.
    backtrack : float
        Step reduction factor of the line search.
    interior_step : bool
        Solve the QP in closed form when its unconstrained minimiser ``-H^-1 g`` is strictly
        inside the step box (then no bound is active and that point is the QP solution); the back
        end is called only for steps that touch a bound. Off: every step goes to the back end
        (used to compare back ends on identical work).
    second_order : bool
        At a first-order point, check the exact Hessian for negative curvature and leave a
        saddle along it (see ``python_sqp.saddle``). Off: stop at any first-order point (what
        the generated C allocator does).
    active_set_guess : bool
        Before calling the back end, try the active set of the previous QP step (carried across
        iterations and samples) and the bounds binding at the current iterate: solve the QP
        exactly on that guess and keep it only if it satisfies the QP's KKT conditions, so the
        answer is the QP solution either way. In a saturated stretch the same bounds stay
        active from sample to sample and the back end is skipped. Off: as ``interior_step``.
    predicted_start : bool
        In a closed loop (``zeta_prev`` is this allocator's last answer), also evaluate the
        reference extrapolated one sample, ``2 zeta_prev - zeta_prev_before``, clipped to the
        box, and start there when its objective is lower (one more evaluation of ``B``). On a
        smooth reference one Newton step then usually converges. The problem, its tie-break
        centre and the fallback point stay those of ``zeta_prev``. Off: always start at
        ``zeta_prev``.
    """

    max_iterations: int = 400
    function_tolerance: float = 1e-6
    constraint_tolerance: float = 1e-6
    max_function_evaluations: int = 100
    optimality_tolerance: float = 1e-6
    step_tolerance: float = 1e-12
    stall_iterations: int = 3
    hessian: Hessian = Hessian.EXACT
    tie_break: float = 1e-8
    armijo: float = 1e-4
    backtrack: float = 0.5
    interior_step: bool = True
    active_set_guess: bool = True
    second_order: bool = True
    predicted_start: bool = True

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "hessian", Hessian(self.hessian))
        except ValueError:
            names = ", ".join(repr(h.value) for h in Hessian)
            raise ValueError(f"hessian must be one of {names}, got {self.hessian!r}") from None
        if self.max_iterations < 1 or self.max_function_evaluations < 2:
            raise ValueError("max_iterations >= 1 and max_function_evaluations >= 2 are required")
        if not (0.0 < self.backtrack < 1.0 and 0.0 < self.armijo < 0.5):
            raise ValueError("need 0 < backtrack < 1 and 0 < armijo < 0.5")
        if not (self.tie_break > 0.0 and math.isfinite(self.tie_break)):
            raise ValueError("tie_break must be finite and > 0 (it keeps the Hessian PD)")
        for name in (
            "function_tolerance",
            "constraint_tolerance",
            "optimality_tolerance",
            "step_tolerance",
        ):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")

    @classmethod
    def realtime(cls, **overrides: object) -> SQPSettings:
        """Bounded worst case for a hard loop: at most ``REALTIME_MAX_ITERATIONS``
        iterations and ``REALTIME_MAX_FUNCTION_EVALUATIONS`` evaluations of ``B`` per sample
        (each iteration costs one QP solve)."""
        base = cls(
            max_iterations=REALTIME_MAX_ITERATIONS,
            max_function_evaluations=REALTIME_MAX_FUNCTION_EVALUATIONS,
        )
        return replace(base, **overrides)  # type: ignore[arg-type]


#: The ``yaw_preference`` of the practical free-yaw profile (method ``sqp-yaw-return``, the
#: bridge's ``yaw_mode = "free"``): of 0.001, 0.01, 0.1, 1 and 10, the one with the least yaw
#: excursion whose median paired RMS error stays within 0.5 mm of the paper's free yaw, over 200
#: disturbed paper flights (+0.29 mm; mean yaw excursion 0.63 deg against 5.38 deg).
YAW_RETURN_WEIGHT = 0.01
