"""The SQP allocator (eqs 4-17): one facade over two engines.

:class:`SQPAllocator` checks the setup, builds the problem (:class:`SQPProblem`), chooses an
engine (:class:`Engine`) and delegates every call to it: the Python reference
(:mod:`rtalloc.core.engine.python_sqp`, whose docstring states the method) or the same iteration
in C (:mod:`rtalloc.core.native.engine`). Invalid input is handled here, alike for both.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

from numpy.typing import ArrayLike

from rtalloc.core.allocator_base import AllocatorBase, InvalidInputPolicy
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.engine.base import SQPEngine, SQPProblem
from rtalloc.core.engine.python_sqp import PythonSQPEngine
from rtalloc.core.native.engine import NativeSQPEngine, NativeUnavailableError
from rtalloc.core.params import QuadParams
from rtalloc.core.qp import BoxQPSolver, make_box_qp_solver
from rtalloc.core.result import AllocationResult, AllocationStatus
from rtalloc.core.sqp_settings import Engine, Hessian, SQPSettings, engine_of

__all__ = ["Engine", "Hessian", "SQPAllocator", "SQPSettings"]

log = logging.getLogger(__name__)
_warned_fallback = False


def _warn_python_fallback(exc: Exception) -> None:
    """One warning per process when ``engine="auto"`` cannot use the native engine."""
    global _warned_fallback
    if not _warned_fallback:
        _warned_fallback = True
        log.warning("native SQP engine unavailable, using the Python engine: %s", exc)


class SQPAllocator(AllocatorBase):
    """Reference attitude and thrust by SQP with OSQP (or another back end) subproblems.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters.
    bounds : AllocationBounds
        Magnitude and per-sample rate bounds (Table II: :meth:`AllocationBounds.paper`).
    yaw : float, optional
        Fixed yaw ``psi*`` [rad] (scenario 1). ``None`` (default): yaw free inside its bounds
        (scenario 2).
    settings : SQPSettings, optional
        Stopping rules and Hessian (defaults: Table I).
    qp : str or BoxQPSolver
        ``"osqp"`` (persistent warm-started workspace, default), ``"qpsolvers:<name>"``
        (``daqp``, ``quadprog``, ``proxqp``, ...) or a back end object.
    on_invalid : {"raise", "hold"}
        Non-finite input: ``ValueError``, or the safe output flagged ``"invalid_input"``.
    clock : callable, optional
        Time source for ``solve_time`` and deadlines (``time.perf_counter``); injectable for tests.
    engine : {"auto", "native", "python"}
        ``"native"``: the same SQP in C, built at install (the QP step is OSQP's generated
        workspace with the same settings); ``"python"``: the readable reference; ``"auto"``
        (default): native when it is installed and serves this configuration (the OSQP back
        end, the exact or Gauss-Newton Hessian, the default clock), else Python, with one
        warning when it is not installed. :attr:`engine` says which one runs.
    yaw_preference : float
        Relative weight ``w_psi / g^2`` of ``1/2 w_psi (psi - yaw_target)^2``: a free yaw the
        command does not need drifts back to ``yaw_target`` instead of staying wherever the
        last saturation left it. 0 (default): the paper's problem.
    yaw_target : float
        Desired heading [rad] of the yaw preference (settable between calls).
    rate_smoothing : float
        Relative weight, like ``tie_break``, of ``1/2 sum_j w_j (zeta_j - zeta0_j)^2`` on top of
        the tie-break: it trades residual for smaller per-sample steps. 0 (default): none.
    """

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds,
        yaw: float | None = None,
        settings: SQPSettings | None = None,
        qp: str | BoxQPSolver = "osqp",
        on_invalid: InvalidInputPolicy = "raise",
        clock: Callable[[], float] = time.perf_counter,
        engine: Engine | str = Engine.AUTO,
        yaw_preference: float = 0.0,
        yaw_target: float = 0.0,
        rate_smoothing: float = 0.0,
    ) -> None:
        if bounds is None:
            raise ValueError("SQPAllocator needs AllocationBounds (use AllocationBounds.paper())")
        super().__init__(params, bounds, yaw, on_invalid)
        if not math.isfinite(yaw_target):
            raise ValueError(f"yaw_target must be finite, got {yaw_target!r}")
        self.settings = settings or SQPSettings()
        self.qp: BoxQPSolver = make_box_qp_solver(qp) if isinstance(qp, str) else qp
        self.clock = clock
        self.problem = SQPProblem.build(
            params, bounds, self.yaw, self.settings, yaw_preference, rate_smoothing
        )
        self.yaw_preference = yaw_preference
        self.rate_smoothing = rate_smoothing
        self._yaw_target = float(yaw_target)
        #: The engine that runs (its ``kind`` is :attr:`engine`).
        self.implementation: SQPEngine = self._make_engine(engine_of(engine), qp)
        #: The engine that runs: "native" or "python".
        self.engine: str = self.implementation.kind.value

    def _make_engine(self, engine: Engine, qp: str | BoxQPSolver) -> SQPEngine:
        """The native engine when ``engine`` asks for it and it can serve this setup."""
        if engine is not Engine.PYTHON:
            unsupported = []
            if qp != "osqp":  # a back-end object or another solver: the Python engine drives it
                unsupported.append(f"the QP back end {getattr(qp, 'name', qp)!r}")
            if self.settings.hessian is Hessian.BFGS:
                unsupported.append("the BFGS Hessian")
            if self.clock is not time.perf_counter:
                unsupported.append("an injected clock")
            if unsupported and engine is Engine.NATIVE:
                raise ValueError(f"the native engine does not support {', '.join(unsupported)}")
            if not unsupported:
                try:
                    return NativeSQPEngine(self.problem, self.settings, self._yaw_target)
                except Exception as exc:  # auto falls back on any failure to load or set up
                    if engine is Engine.NATIVE:
                        raise NativeUnavailableError(
                            f"engine='native' is not available: {exc}"
                        ) from exc
                    _warn_python_fallback(exc)
        return PythonSQPEngine(self.problem, self.settings, self.qp, self.clock, self._yaw_target)

    @property
    def yaw_target(self) -> float:
        """Desired heading [rad] of the yaw preference."""
        return self._yaw_target

    @yaw_target.setter
    def yaw_target(self, value: float) -> None:
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"yaw_target must be finite, got {value!r}")
        self._yaw_target = value
        self.implementation.set_yaw_target(value)

    def reset(self) -> None:
        """Forget the warm starts (the remembered active set, the QP's iterate)."""
        self.implementation.reset()

    @property
    def name(self) -> str:
        """Short method name used in outputs, e.g. ``sqp-osqp-exact``."""
        backend = self.qp.name.replace("qpsolvers:", "")
        return f"sqp-{backend}-{self.settings.hessian.value}"

    def allocate(
        self,
        tau: ArrayLike,
        zeta_prev: ArrayLike | None = None,
        *,
        deadline: float | None = None,
        budget: float | None = None,
    ) -> AllocationResult:
        """``zeta = [phi, theta, psi, U1]`` for the desired world acceleration ``tau`` [m/s^2,
        z up] from ``zeta_prev`` (start point and centre of the rate box, eq 8); ``deadline``
        is absolute on ``clock``, ``budget`` seconds from now (the earlier one wins).
        ``zeta`` is always finite and inside the per-sample box."""
        t0 = self.clock()
        if budget is not None:
            budget_deadline = t0 + max(float(budget), 0.0)
            deadline = budget_deadline if deadline is None else min(deadline, budget_deadline)
        if zeta_prev is None:
            raise ValueError("the SQP needs zeta_prev (start point and centre of the rate box)")
        result = self.implementation.allocate(tau, zeta_prev, deadline, t0)
        if result is None:
            return self._hold(tau, zeta_prev, t0)
        return result

    def _hold(self, tau: ArrayLike, zeta_prev: ArrayLike, t0: float) -> AllocationResult:
        """Invalid input: the ValueError (``on_invalid="raise"``) or the safe output, flagged."""
        _, prev, _ = self._check_inputs(tau, zeta_prev)  # raises under "raise"
        log.warning("non-finite allocator input; holding the previous reference")
        zeta, relaxed = self.safe_zeta(prev)
        status = AllocationStatus.INVALID_INPUT
        return AllocationResult(
            zeta, status, 0, 0, 0, math.inf, math.inf, self.clock() - t0, relaxed
        )
