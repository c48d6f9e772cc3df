"""The stopping tests (Table I) and the deadline.

First-order optimality ``||zeta - P(zeta - g)||_inf`` below ``optimality_tolerance``
("converged", :func:`box_optimality`); a step shorter than ``step_tolerance``; a stall
(:func:`is_stall`); at most ``max_iterations`` iterations and ``max_function_evaluations``
evaluations of ``B``; an optional deadline (:func:`stop_reason`). How an early stop is reported
is :func:`final_status`.
"""

from __future__ import annotations

from collections.abc import Callable

from rtalloc.core.engine.python_sqp.state import SampleRun
from rtalloc.core.result import AllocationStatus
from rtalloc.core.sqp_settings import SQPSettings


def box_optimality(z: list[float], grad: list[float], lo: list[float], hi: list[float]) -> float:
    """``||z - clip(z - grad, lo, hi)||_inf`` on plain floats (see ``box_optimality``).

    Written with comparisons rather than ``min``/``max`` calls: it runs once per iteration and
    the builtin calls cost more than the arithmetic."""
    worst = 0.0
    for j in range(4):
        v = z[j] - grad[j]
        a, b = lo[j], hi[j]
        gap = z[j] - (a if v < a else (b if v > b else v))
        if gap < 0.0:
            gap = -gap
        if gap > worst:
            worst = gap
    return worst


def is_stall(
    settings: SQPSettings, f_prev: float, f: float, optimality_prev: float, optimality: float
) -> bool:
    """One stalled iteration: the objective changed by less than ``function_tolerance *
    max(1, f)`` (Table I's function tolerance) and the optimality measure fell by less than 1 %
    (requiring no progress in optimality too keeps the rule from stopping a slow but converging
    iteration when ``f`` is large). ``stall_iterations`` in a row stop the iteration."""
    small_change = abs(f_prev - f) <= settings.function_tolerance * max(1.0, f_prev)
    return small_change and optimality > 0.99 * optimality_prev


def stop_reason(
    settings: SQPSettings,
    clock: Callable[[], float],
    last_step: float,
    stalls: int,
    run: SampleRun,
    deadline: float | None,
) -> tuple[AllocationStatus | None, float | None]:
    """Table I's stopping rules and the deadline, checked before each iteration, in this
    order (the clock is read last, once): ``(status or None, time left or None)``."""
    if last_step <= settings.step_tolerance:
        return AllocationStatus.STEP_TOLERANCE, None
    if stalls >= settings.stall_iterations:
        return AllocationStatus.FUNCTION_TOLERANCE, None
    if run.iterations >= settings.max_iterations:
        return AllocationStatus.MAX_ITERATIONS, None
    if run.nfev >= settings.max_function_evaluations:
        return AllocationStatus.MAX_FUNCTION_EVALUATIONS, None
    if deadline is None:
        return None, None
    time_left = deadline - clock()
    return (AllocationStatus.DEADLINE if time_left <= 0.0 else None), time_left


def final_status(stop: AllocationStatus, run: SampleRun, improved: bool) -> AllocationStatus:
    """A deadline that beat nothing is a fallback (the start point is returned); any other
    early stop after a failed QP solve is reported as ``qp_failed``."""
    if stop is AllocationStatus.DEADLINE and not improved:
        return AllocationStatus.FALLBACK
    if run.qp_failures:
        return AllocationStatus.QP_FAILED
    return stop
