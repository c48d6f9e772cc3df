"""The step acceptance (eq 17): Armijo backtracking along the QP step.

``zeta_{k+1} = zeta_k + alpha d_k`` with the largest ``alpha = backtrack^i`` for which ``f``
falls by at least ``armijo * alpha * slope``. The box is convex, so every trial point is in it.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtalloc.core.engine.python_sqp.objective import Objective
from rtalloc.core.sqp_settings import SQPSettings

#: Relative size of f's rounding (a few units in the last place) for the line search.
ROUNDING = 8.0 * 2.220446049250313e-16


@dataclass(slots=True)
class Trial:
    """Outcome of a line search: the accepted point (None: none), its evaluation and the
    evaluations of ``B`` so far."""

    z: list[float] | None
    f: float
    sj: tuple[float, ...]
    grad: list[float]
    nfev: int


def rounding_allowance(exact_pd: bool, slope: float, f: float) -> float:
    """The increase of ``f`` accepted as rounding: with the exact curvature PD and a predicted
    decrease below f's rounding (near the optimum at a large residual the last Newton step is
    invisible in f), ``ROUNDING * |f|``; else 0."""
    return ROUNDING * abs(f) if exact_pd and -slope < ROUNDING * abs(f) else 0.0


def line_search(
    objective: Objective,
    settings: SQPSettings,
    tau: tuple[float, float, float],
    z: list[float],
    z0: list[float],
    d: list[float],
    f: float,
    slope: float,
    lo: list[float],
    hi: list[float],
    nfev: int,
    allowance: float = 0.0,
) -> Trial:
    """Armijo backtracking along ``d`` from ``z`` (``f`` and ``slope = grad' d`` there) within
    ``settings.max_function_evaluations``. ``allowance``: an increase of f this small is
    accepted (:func:`rounding_allowance`). ``Trial.z`` is None when no point was accepted
    within the evaluation limit."""
    evaluate = objective.evaluate
    armijo, backtrack = settings.armijo, settings.backtrack
    max_nfev = settings.max_function_evaluations
    z_0, z_1, z_2, z_3 = z
    d_0, d_1, d_2, d_3 = d
    lo_0, lo_1, lo_2, lo_3 = lo
    hi_0, hi_1, hi_2, hi_3 = hi
    alpha = 1.0
    while nfev < max_nfev:
        # Clipped: a guard against rounding past a bound.
        a0 = z_0 + alpha * d_0
        a1 = z_1 + alpha * d_1
        a2 = z_2 + alpha * d_2
        a3 = z_3 + alpha * d_3
        zt = [
            lo_0 if a0 < lo_0 else (hi_0 if a0 > hi_0 else a0),
            lo_1 if a1 < lo_1 else (hi_1 if a1 > hi_1 else a1),
            lo_2 if a2 < lo_2 else (hi_2 if a2 > hi_2 else a2),
            lo_3 if a3 < lo_3 else (hi_3 if a3 > hi_3 else a3),
        ]
        f_t, sj_t, grad_t = evaluate(tau, zt, z0)
        nfev += 1
        if f_t <= f + armijo * alpha * slope + allowance and (slope < 0.0 or f_t < f):
            return Trial(zt, f_t, sj_t, grad_t, nfev)
        alpha *= backtrack
    return Trial(None, f, (), [], nfev)
