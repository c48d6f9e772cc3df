"""The SQP iteration of the Python engine (eqs 11-17), built from the steps of this package."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from rtalloc.core.bounds import per_sample_box_values
from rtalloc.core.engine.base import SQPEngine, SQPProblem
from rtalloc.core.engine.python_sqp.box import binding_sides, clip4, largest_change
from rtalloc.core.engine.python_sqp.hessian import HESSIAN_STRATEGIES
from rtalloc.core.engine.python_sqp.line_search import line_search, rounding_allowance
from rtalloc.core.engine.python_sqp.objective import Objective
from rtalloc.core.engine.python_sqp.qp_subproblem import QPSubproblem
from rtalloc.core.engine.python_sqp.saddle import saddle_escape
from rtalloc.core.engine.python_sqp.state import SampleRun
from rtalloc.core.engine.python_sqp.stopping import (
    box_optimality,
    final_status,
    is_stall,
    stop_reason,
)
from rtalloc.core.inputs import as_vector, is_acceleration
from rtalloc.core.qp import BoxQPSolver
from rtalloc.core.result import AllocationResult, AllocationStatus
from rtalloc.core.sqp_settings import Engine, SQPSettings
from rtalloc.core.valley import valley_point

#: Relative difference below which ``zeta_prev`` counts as the allocator's last answer for the
#: predicted start: rounding (another engine's answer to the same problem differs in the last
#: bits), not a different reference.
SAME_REFERENCE = 1e-9
#: Iterations after which a free-yaw iteration that has not converged tries the valley point
#: (:mod:`rtalloc.core.valley`): a sample needing this many is usually crawling along it.
VALLEY_ITERATION = 8


class PythonSQPEngine(SQPEngine):
    """The SQP in Python, driving a box-QP back end (OSQP by default, or any of
    :mod:`rtalloc.core.qp`).

    The iteration (:meth:`allocate`) is the loop of eqs 11-17 over the package's steps: the
    objective (:mod:`~rtalloc.core.engine.python_sqp.objective`), the Hessian choice
    (:mod:`~rtalloc.core.engine.python_sqp.hessian`), the QP subproblem
    (:mod:`~rtalloc.core.engine.python_sqp.qp_subproblem`), the step acceptance
    (:mod:`~rtalloc.core.engine.python_sqp.line_search`), the saddle check
    (:mod:`~rtalloc.core.engine.python_sqp.saddle`) and the stopping tests
    (:mod:`~rtalloc.core.engine.python_sqp.stopping`).
    """

    kind = Engine.PYTHON

    def __init__(
        self,
        problem: SQPProblem,
        settings: SQPSettings,
        qp: BoxQPSolver,
        clock: Callable[[], float],
        yaw_target: float,
    ) -> None:
        self.problem = problem
        self.settings = settings
        self.qp = qp
        self.clock = clock
        self.yaw = problem.yaw
        self._lower = list(problem.lower)
        self._upper = list(problem.upper)
        self._rate = list(problem.rate)
        fixed_yaw = problem.yaw is not None
        self.objective = Objective(problem, yaw_target)
        self.hessian = HESSIAN_STRATEGIES[settings.hessian](self.objective, fixed_yaw)
        self.subproblem = QPSubproblem(qp, settings, fixed_yaw)
        # The last call's (zeta_prev, answer), for the closed-loop predicted start.
        self._last: tuple[list[float], list[float]] | None = None

    def set_yaw_target(self, yaw_target: float) -> None:
        self.objective.yaw_target = yaw_target

    def reset(self) -> None:
        self.subproblem.reset()
        self._last = None

    def allocate(
        self, tau: ArrayLike, zeta_prev: ArrayLike, deadline: float | None, t0: float
    ) -> AllocationResult | None:
        t1, t2, t3 = as_vector(tau, 3, "tau").tolist()
        prev: list[float] = as_vector(zeta_prev, 4, "zeta_prev").tolist()
        # Comparisons on a list are cheaper than numpy reductions for 3-4 entries; NaN fails
        # every comparison, so is_acceleration also rejects it.
        if not (is_acceleration((t1, t2, t3)) and all(map(math.isfinite, prev))):
            self._last = None
            return None
        lo, hi, relaxed = per_sample_box_values(self._lower, self._upper, self._rate, prev)
        if self.yaw is not None:
            lo[2] = hi[2] = self.yaw
        z0 = [a if p < a else (b if p > b else p) for p, a, b in zip(prev, lo, hi, strict=True)]
        start = self._predicted_start(prev, lo, hi)
        status, run = self._iterate((t1, t2, t3), z0, lo, hi, deadline, start)
        self._last = (prev, run.z[:])
        return AllocationResult(
            np.array(run.z),
            status,
            run.iterations,
            run.qp_iterations,
            run.nfev,
            run.residual,
            run.optimality,
            self.clock() - t0,
            relaxed,
        )

    def _predicted_start(
        self, prev: list[float], lo: list[float], hi: list[float]
    ) -> list[float] | None:
        """Closed-loop warm start: when ``zeta_prev`` is this allocator's last answer (to
        :data:`SAME_REFERENCE`, so that engines whose answers differ in the last bits decide
        alike), the reference extrapolated one sample (``2 zeta_prev - the last call's
        zeta_prev``) clipped to the box; None otherwise. On a smooth reference the optimum moves
        by about the same step each sample, so this start is a step closer and one Newton step
        usually converges."""
        last = self._last
        if last is None or not self.settings.predicted_start:
            return None
        before, answer = last
        for j in range(4):
            a = answer[j]
            if not abs(prev[j] - a) <= SAME_REFERENCE * (1.0 + abs(a)):
                return None
        return clip4(
            [
                2.0 * prev[0] - before[0],
                2.0 * prev[1] - before[1],
                2.0 * prev[2] - before[2],
                2.0 * prev[3] - before[3],
            ],
            lo,
            hi,
        )

    def _iterate(
        self,
        tau: tuple[float, float, float],
        z0: list[float],
        lo: list[float],
        hi: list[float],
        deadline: float | None,
        start: list[float] | None = None,
    ) -> tuple[AllocationStatus, SampleRun]:
        """The SQP iteration (eqs 11-17) from the feasible start ``z0``, or from ``start`` (in
        the box) when that has the lower ``f``: ``(status, run)``. ``z0`` stays the centre of
        the tie-break and the point a deadline falls back to.

        Each pass: stop if first-order optimal (after the saddle check) or a stopping rule
        holds; else the Hessian strategy's matrix, the QP subproblem's step, the Armijo line
        search and the stall bookkeeping."""
        cfg = self.settings
        objective, hessian = self.objective, self.hessian
        z = z0[:]
        f, sj, grad = objective.evaluate(tau, z, z0)
        f_start = f
        run = SampleRun(z, math.inf, nfev=1)
        if start is not None and start != z0:
            f_p, sj_p, grad_p = objective.evaluate(tau, start, z0)
            run.nfev += 1
            if f_p < f:
                z, f, sj, grad = start, f_p, sj_p, grad_p
        stalls = 0
        last_step = math.inf
        hessian.start(sj)
        exact_pd = valley_tried = False
        optimality = box_optimality(z, grad, lo, hi)
        while True:
            run.z, run.sj, run.optimality = z, sj, optimality
            escape: list[float] | None = None
            if optimality <= cfg.optimality_tolerance:
                # A first-order point: converged unless it is a saddle (skipped when the exact
                # Hessian was PD one step ago), which is left along negative curvature.
                if cfg.second_order and not exact_pd:
                    escape = saddle_escape(objective, z, sj, grad, lo, hi)
                if escape is None or run.iterations >= cfg.max_iterations:
                    return AllocationStatus.CONVERGED, run
            stop, time_left = stop_reason(cfg, self.clock, last_step, stalls, run, deadline)
            if stop is AllocationStatus.FUNCTION_TOLERANCE and hessian.restart(sj):
                stalls = 0  # restarted: the remaining rules still apply
                stop, time_left = stop_reason(cfg, self.clock, last_step, stalls, run, deadline)
            if stop is not None:
                return final_status(stop, run, f < f_start), run
            if run.iterations == VALLEY_ITERATION and not valley_tried:
                valley_tried = True
                jump = self._valley_jump(tau, z0, lo, hi, f, run)
                if jump is not None:
                    zt, f, sj, grad = jump
                    last_step = largest_change(z, zt)
                    z, stalls = zt, 0
                    optimality = box_optimality(z, grad, lo, hi)
                    continue
            run.iterations += 1
            binding = binding_sides(z, grad, lo, hi)
            H, L, exact_pd = hessian.matrix(z, sj, binding)
            step = self.subproblem.step(escape, H, L, grad, z, binding, lo, hi, time_left, run)
            if step is None:  # no descent direction in the box
                return final_status(AllocationStatus.STEP_TOLERANCE, run, True), run
            d, slope = step
            allowance = rounding_allowance(exact_pd, slope, f)
            trial = line_search(
                objective, cfg, tau, z, z0, d, f, slope, lo, hi, run.nfev, allowance
            )
            run.nfev = trial.nfev
            if trial.z is None:
                # No decrease along a negative-curvature direction: a local minimum after all.
                if escape is not None and run.nfev < cfg.max_function_evaluations:
                    return AllocationStatus.CONVERGED, run
                return final_status(AllocationStatus.MAX_FUNCTION_EVALUATIONS, run, True), run
            zt, grad_t = trial.z, trial.grad
            last_step = largest_change(z, zt)
            hessian.update(z, zt, grad, grad_t)
            f_prev, opt_prev = f, optimality
            f, z, sj, grad = trial.f, zt, trial.sj, grad_t
            optimality = box_optimality(z, grad, lo, hi)
            stalls = stalls + 1 if is_stall(cfg, f_prev, f, opt_prev, optimality) else 0

    def _valley_jump(
        self,
        tau: tuple[float, float, float],
        z0: list[float],
        lo: list[float],
        hi: list[float],
        f: float,
        run: SampleRun,
    ) -> tuple[list[float], float, tuple[float, ...], list[float]] | None:
        """The valley point (free yaw, :mod:`rtalloc.core.valley`) evaluated, if it lowers
        ``f``: ``(z, f, sj, grad)``."""
        if self.yaw is not None:
            return None
        objective = self.objective
        z = valley_point(
            tau,
            z0,
            lo,
            hi,
            objective.w,
            objective.yaw_weight,
            objective.yaw_target,
            objective.mass,
            objective.g,
        )
        if z is None:
            return None
        z = clip4(z, lo, hi)  # guards against rounding past a bound
        f_v, sj, grad = objective.evaluate(tau, z, z0)
        run.nfev += 1
        return (z, f_v, sj, grad) if f_v < f else None
