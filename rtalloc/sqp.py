"""Hand-written SQP for the allocation problem (eqs 4-17), with box-QP steps.

Per control sample the allocator solves

    min_zeta  f(zeta) = 1/2 ||tau - B(zeta)||^2 + 1/2 sum_j w_j (zeta_j - zeta0_j)^2
    s.t.      lo <= zeta <= hi                                   (eqs 4-8)

where ``[lo, hi]`` is the per-sample box of eqs 7-8 (:func:`rtalloc.bounds.per_sample_box`),
``zeta0`` is the start point (``zeta_prev`` projected onto the box) and the small weights ``w`` are
the tie-break. All constraints are bounds, so the constraint gradients in eq 14 are unit vectors
and every SQP iterate ``zeta_k`` (eq 17) stays feasible. Iteration ``k`` solves the QP (eq 15)

    min_d  1/2 d' H_k d + g_k' d     s.t.   lo - zeta_k <= d <= hi - zeta_k

with ``g_k = grad f(zeta_k) = -J' s + w o (zeta_k - zeta0)``, ``s = tau - B(zeta_k)`` (eq 6) and
``J = dB/dzeta``, then backtracks along ``d`` (Armijo) for ``zeta_{k+1} = zeta_k + alpha d``
(eq 17).

Hessians (``SQPSettings.hessian``):

``"gauss-newton"``
    ``J'J + W``. Cheap and PD, but only linearly convergent when saturation leaves a large
    residual.
``"bfgs"``
    The paper's update (eq 12), started from the Gauss-Newton matrix at the sample's first
    iterate. Bounds are linear, so the multiplier terms of eq 13 cancel and ``q_k`` is the change
    of ``grad f``; the positive-definiteness safeguard is Powell's damping of ``q_k``.
``"exact"``
    ``J'J - sum_i s_i d2B_i/dzeta2 + W``; where it is not PD (large residual), it is repaired as in
    projected Newton methods (see ``SQPAllocator._make_positive_definite``).

Tie-break: with free yaw, eq 10 has 3 equations for 4 unknowns, so minimisers form a curve and
``J'J`` is singular. The weights ``w = tie_break * [g^2, g^2, g^2, 1/m^2]`` (the hover diagonal of
``J'J``, i.e. ``tie_break`` is relative) select the minimiser closest to the start point, the
smoothest reference, and keep every Hessian PD. At the default ``tie_break = 1e-8`` the primary
residual moves by ~1e-8 m/s^2 (tested against an independent solver to 1e-6).

Stopping rules (defaults = Table I): first-order optimality ``||zeta - P(zeta - g)||_inf`` below
``optimality_tolerance`` ("converged"); at most ``max_iterations`` iterations and
``max_function_evaluations`` evaluations of ``B``; a step shorter than ``step_tolerance``
("step_tolerance"); a stall, where in ``stall_iterations`` consecutive iterations the objective
changed by less than ``function_tolerance * max(1, f)`` and the optimality measure did not halve
("function_tolerance": Table I's function tolerance; requiring no progress in optimality too keeps
it from stopping a slow but converging iteration when ``f`` is large). Iterates are feasible by
construction, so ``constraint_tolerance`` is the largest bound violation accepted from a QP
solution before it is projected back onto the box. An optional deadline stops with the best
iterate ("deadline") or, if nothing beat the start point, the start point ("fallback").
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.allocation_model import curvature_into, evaluate_into
from rtalloc.allocator_base import AllocatorBase, InvalidInputPolicy, box_optimality
from rtalloc.bounds import AllocationBounds
from rtalloc.params import QuadParams
from rtalloc.qp import BoxQPSolver, make_box_qp_solver
from rtalloc.result import AllocationResult, AllocationStatus

log = logging.getLogger(__name__)

HessianKind = Literal["gauss-newton", "bfgs", "exact"]
_HESSIANS = ("gauss-newton", "bfgs", "exact")


@dataclass(frozen=True, slots=True)
class SQPSettings:
    """Stopping rules and method options of :class:`SQPAllocator` (defaults: Table I).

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
    """

    max_iterations: int = 400
    function_tolerance: float = 1e-6
    constraint_tolerance: float = 1e-6
    max_function_evaluations: int = 100
    optimality_tolerance: float = 1e-6
    step_tolerance: float = 1e-12
    stall_iterations: int = 3
    hessian: HessianKind = "exact"
    tie_break: float = 1e-8
    armijo: float = 1e-4
    backtrack: float = 0.5
    interior_step: bool = True

    def __post_init__(self) -> None:
        if self.hessian not in _HESSIANS:
            raise ValueError(f"hessian must be one of {_HESSIANS}, got {self.hessian!r}")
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
        """Bounded worst case for a hard loop: at most 10 iterations and 30 evaluations of ``B``
        per sample (each iteration costs one QP solve)."""
        base = cls(max_iterations=10, max_function_evaluations=30)
        return replace(base, **overrides)  # type: ignore[arg-type]


def _is_positive_definite(H: NDArray[np.float64]) -> bool:
    try:
        np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return False
    return True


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
    ) -> None:
        if bounds is None:
            raise ValueError("SQPAllocator needs AllocationBounds (use AllocationBounds.paper())")
        super().__init__(params, bounds, yaw, on_invalid)
        self.settings = settings or SQPSettings()
        self.qp: BoxQPSolver = make_box_qp_solver(qp) if isinstance(qp, str) else qp
        self.clock = clock
        g2 = params.g * params.g
        self._w = self.settings.tie_break * np.array([g2, g2, g2, 1.0 / params.mass**2])
        # Preallocated work arrays (hot path: no per-iteration allocation beyond numpy scalars).
        self._z = np.empty(4)
        self._z0 = np.empty(4)
        self._zt = np.empty(4)
        self._d = np.empty(4)
        self._dl = np.empty(4)
        self._du = np.empty(4)
        self._s = np.empty(3)
        self._grad = np.empty(4)
        self._grad_t = np.empty(4)
        self._Bt = np.empty(3)
        self._Jt = np.empty((3, 4))
        self._H = np.empty((4, 4))
        self._C = np.empty((4, 4))
        self._Hbfgs = np.empty((4, 4))

    @property
    def name(self) -> str:
        """Short method name used in outputs, e.g. ``sqp-osqp-exact``."""
        backend = self.qp.name.replace("qpsolvers:", "")
        return f"sqp-{backend}-{self.settings.hessian}"

    # -- objective ------------------------------------------------------------------------------
    def _objective(
        self,
        tau: NDArray[np.float64],
        z: NDArray[np.float64],
        B: NDArray[np.float64],
        J: NDArray[np.float64],
        grad: NDArray[np.float64],
    ) -> float:
        """f(z); fills B(z), J(z) and grad f(z)."""
        evaluate_into(z, self._mass, self._g, B, J)
        s = self._s
        np.subtract(tau, B, out=s)
        dz = z - self._z0
        wdz = self._w * dz
        np.dot(s, J, out=grad)
        np.subtract(wdz, grad, out=grad)
        return 0.5 * (float(s @ s) + float(wdz @ dz))

    def _hessian(self, J: NDArray[np.float64], z: NDArray[np.float64]) -> NDArray[np.float64]:
        H = self._H
        kind = self.settings.hessian
        if kind == "bfgs":
            H[:] = self._Hbfgs
            return H
        np.dot(J.T, J, out=H)
        H[np.diag_indices(4)] += self._w
        if kind == "exact":
            curvature_into(z, self._s, self._mass, self._C)
            H -= self._C
            if not _is_positive_definite(H):
                self._make_positive_definite(H, z)
        return H

    def _make_positive_definite(self, H: NDArray[np.float64], z: NDArray[np.float64]) -> None:
        """Projected-Newton repair of an indefinite exact Hessian (large residual).

        Components at a bound whose gradient pushes outwards stay there in the QP whatever their
        curvature, so they are decoupled (Gauss-Newton diagonal only) and the exact curvature is
        kept for the free components, where it gives the fast local convergence. If the free
        block is still indefinite, its eigenvalues are replaced by their absolute values
        (floored at the smallest tie-break weight).
        """
        g, lo, hi = self._grad, self._lo, self._hi
        binding = ((z <= lo) & (g > 0.0)) | ((z >= hi) & (g < 0.0))
        if binding.any():
            gn_diag = np.einsum("ij,ij->j", self._J, self._J) + self._w
            H[binding, :] = 0.0
            H[:, binding] = 0.0
            H[binding, binding] = gn_diag[binding]
            if _is_positive_definite(H):
                return
        free = ~binding
        block = H[np.ix_(free, free)]
        eigval, eigvec = np.linalg.eigh(block)
        eigval = np.maximum(np.abs(eigval), self._w.min())
        H[np.ix_(free, free)] = (eigvec * eigval) @ eigvec.T

    def _bfgs_update(self, step: NDArray[np.float64], dgrad: NDArray[np.float64]) -> None:
        """Eq 12 with Powell's damping, which keeps ``H`` PD when ``q'l`` is not positive."""
        H = self._Hbfgs
        Hl = H @ step
        lHl = float(step @ Hl)
        if lHl <= 1e-300:
            return
        ql = float(dgrad @ step)
        q = dgrad
        if ql < 0.2 * lHl:
            theta = 0.8 * lHl / (lHl - ql)
            q = theta * dgrad + (1.0 - theta) * Hl
            ql = float(q @ step)
        H += np.outer(q, q) / ql - np.outer(Hl, Hl) / lHl

    # -- main entry -----------------------------------------------------------------------------
    def allocate(
        self,
        tau: ArrayLike,
        zeta_prev: ArrayLike,
        deadline: float | None = None,
        budget: float | None = None,
    ) -> AllocationResult:
        """Allocate ``zeta = [phi, theta, psi, U1]`` for the desired acceleration ``tau``.

        Parameters
        ----------
        tau : array_like, shape (3,)
            Desired world acceleration [m/s^2], z up (eq 9).
        zeta_prev : array_like, shape (4,)
            Previous sample's reference: start point and centre of the rate box (eq 8).
        deadline : float, optional
            Absolute time on ``self.clock`` by which to return.
        budget : float, optional
            Seconds from now; combined with ``deadline`` the earlier one wins.

        Returns
        -------
        AllocationResult
            ``zeta`` is always finite and inside the per-sample box.
        """
        clock = self.clock
        t0 = clock()
        if budget is not None:
            budget_deadline = t0 + max(float(budget), 0.0)
            deadline = budget_deadline if deadline is None else min(deadline, budget_deadline)
        tau_arr, prev, valid = self._check_inputs(tau, zeta_prev)
        if prev is None:
            raise ValueError("zeta_prev is required")
        if not valid:
            zeta, relaxed = self.safe_zeta(prev)
            log.warning("non-finite allocator input; holding the previous reference")
            return AllocationResult(
                zeta, AllocationStatus.INVALID_INPUT, 0, 0, 0, math.inf, math.inf,
                clock() - t0, relaxed,
            )
        cfg = self.settings
        relaxed = self._box(prev)
        lo, hi = self._lo, self._hi
        z, z0, zt, d = self._z, self._z0, self._zt, self._d
        np.clip(prev, lo, hi, out=z0)
        z[:] = z0
        B, J, grad = self._B, self._J, self._grad
        f = self._objective(tau_arr, z, B, J, grad)
        f_start = f
        nfev = 1
        qp_iters = 0
        qp_failures = 0
        interior_steps = 0
        stalls = 0
        last_step = math.inf
        if cfg.hessian == "bfgs":
            np.dot(J.T, J, out=self._Hbfgs)
            self._Hbfgs[np.diag_indices(4)] += self._w
        status = AllocationStatus.MAX_ITERATIONS
        iteration = 0
        optimality = box_optimality(z, grad, lo, hi)
        while True:
            if optimality <= cfg.optimality_tolerance:
                status = AllocationStatus.CONVERGED
                break
            if last_step <= cfg.step_tolerance:
                status = AllocationStatus.STEP_TOLERANCE
                break
            if stalls >= cfg.stall_iterations:
                status = AllocationStatus.FUNCTION_TOLERANCE
                break
            if iteration >= cfg.max_iterations:
                status = AllocationStatus.MAX_ITERATIONS
                break
            if nfev >= cfg.max_function_evaluations:
                status = AllocationStatus.MAX_FUNCTION_EVALUATIONS
                break
            time_left = None
            if deadline is not None:
                time_left = deadline - clock()
                if time_left <= 0.0:
                    status = AllocationStatus.DEADLINE
                    break
            iteration += 1
            # QP subproblem (eq 15) on the step's box.
            H = self._hessian(J, z)
            np.subtract(lo, z, out=self._dl)
            np.subtract(hi, z, out=self._du)
            usable = False
            if cfg.interior_step:
                # If the Newton step -H^-1 g lies strictly inside the step box, it is the QP's
                # exact solution (no bound active) and the back end is not needed.
                newton = np.linalg.solve(H, grad)
                np.negative(newton, out=d)
                usable = bool(np.all(d > self._dl) and np.all(d < self._du))
                interior_steps += usable
            if not usable:
                sol = self.qp.solve(H, grad, self._dl, self._du, time_left)
                qp_iters += sol.iterations
                usable = sol.status.usable and bool(
                    np.all(sol.x >= self._dl - cfg.constraint_tolerance)
                    and np.all(sol.x <= self._du + cfg.constraint_tolerance)
                )
                if usable:
                    np.clip(sol.x, self._dl, self._du, out=d)
            if usable:
                slope = float(grad @ d)
            if not usable or slope >= 0.0:
                # Never trust a failed or non-descent QP step: take the projected gradient
                # step, scaled by the largest curvature, which is a descent direction.
                qp_failures += 0 if usable else 1
                scale = 1.0 / max(float(np.abs(H).max()), 1e-12)
                np.clip(z - scale * grad, lo, hi, out=d)
                d -= z
                slope = float(grad @ d)
                if slope >= 0.0:
                    status = AllocationStatus.STEP_TOLERANCE
                    break
            # Armijo backtracking (eq 17).
            alpha = 1.0
            accepted = False
            while nfev < cfg.max_function_evaluations:
                np.multiply(d, alpha, out=zt)
                zt += z
                np.clip(zt, lo, hi, out=zt)
                f_t = self._objective(tau_arr, zt, self._Bt, self._Jt, self._grad_t)
                nfev += 1
                if f_t <= f + cfg.armijo * alpha * slope:
                    accepted = True
                    break
                alpha *= cfg.backtrack
            if not accepted:
                status = AllocationStatus.MAX_FUNCTION_EVALUATIONS
                break
            last_step = alpha * float(np.abs(d).max())
            if cfg.hessian == "bfgs":
                self._bfgs_update(zt - z, self._grad_t - grad)
            f_prev, opt_prev = f, optimality
            f = f_t
            z[:] = zt
            B[:] = self._Bt
            J[:] = self._Jt
            grad[:] = self._grad_t
            np.subtract(tau_arr, B, out=self._s)
            optimality = box_optimality(z, grad, lo, hi)
            # A stall: neither the objective nor the optimality measure is still improving.
            small_change = abs(f_prev - f) <= cfg.function_tolerance * max(1.0, f_prev)
            stalls = stalls + 1 if small_change and optimality > 0.5 * opt_prev else 0
        if status is AllocationStatus.DEADLINE and not f < f_start:
            status = AllocationStatus.FALLBACK
        elif qp_failures and status is not AllocationStatus.CONVERGED:
            status = AllocationStatus.QP_FAILED
        residual = float(np.sqrt(self._s @ self._s))
        return AllocationResult(
            z.copy(), status, iteration, qp_iters, nfev, residual, optimality,
            clock() - t0, relaxed,
        )

