"""The Python SQP engine: the hand-written SQP for the allocation problem (eqs 4-17).

The readable reference of the two engines (the native one, :mod:`rtalloc.core.native.engine`,
is the same iteration in C, step for step).

Per control sample the allocator solves

    min_zeta  f(zeta) = 1/2 ||tau - B(zeta)||^2 + 1/2 sum_j w_j (zeta_j - zeta0_j)^2
    s.t.      lo <= zeta <= hi                                   (eqs 4-8)

where ``[lo, hi]`` is the per-sample box of eqs 7-8 (:func:`rtalloc.core.bounds.per_sample_box`),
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
    of ``grad f``; the positive-definiteness safeguard is Powell's damping of ``q_k``. With free
    yaw the updates blur the tiny curvature of the flat direction and the iteration can stall;
    a stalled BFGS iteration restarts from Gauss-Newton (at most 3 times per sample).
``"exact"``
    ``J'J - sum_i s_i d2B_i/dzeta2 + W``; where it is not PD (large residual, or the flat
    direction of free yaw), components held at a bound are decoupled as in projected Newton
    methods, else the iteration falls back to Gauss-Newton
    (``PythonSQPEngine._make_positive_definite``).

Tie-break: with free yaw, eq 10 has 3 equations for 4 unknowns, so minimisers form a curve and
``J'J`` is singular. The weights ``w = tie_break * [g^2, g^2, g^2, 1/m^2]`` (the hover diagonal of
``J'J``, i.e. ``tie_break`` is relative) select the minimiser closest to the start point, the
smoothest reference, and keep every Hessian PD. At the default ``tie_break = 1e-8`` the primary
residual moves by ~1e-8 m/s^2 (tested against an independent solver to 1e-6).

Valley jump: that curve is curved, so straight steps along it leave it and are cut short by the
residual's curvature, and the iteration can crawl toward the tie-break's choice. With free yaw,
after 8 iterations without convergence the SQP computes the curve's point with the smallest
tie-break inside the box (:mod:`rtalloc.core.valley`, no evaluation of ``B``) and moves there if
that lowers ``f`` (one evaluation); Newton steps converge from it.

Stopping rules (defaults = Table I): first-order optimality ``||zeta - P(zeta - g)||_inf`` below
``optimality_tolerance`` ("converged"); at most ``max_iterations`` iterations and
``max_function_evaluations`` evaluations of ``B``; a step shorter than ``step_tolerance``
("step_tolerance"); a stall, where in ``stall_iterations`` consecutive iterations the objective
changed by less than ``function_tolerance * max(1, f)`` and the optimality measure fell by less
than 1 %
("function_tolerance": Table I's function tolerance; requiring no progress in optimality too keeps
it from stopping a slow but converging iteration when ``f`` is large). Iterates are feasible by
construction, so ``constraint_tolerance`` is the largest bound violation accepted from a QP
solution before it is projected back onto the box. An optional deadline stops with the best
iterate ("deadline") or, if nothing beat the start point, the start point ("fallback").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from rtalloc.core.allocation_model import curvature, residual_terms
from rtalloc.core.bounds import per_sample_box_values
from rtalloc.core.engine.base import SQPEngine, SQPProblem
from rtalloc.core.inputs import as_vector, is_acceleration
from rtalloc.core.qp import BoxQPSolver
from rtalloc.core.qp.active_set import active_set_iteration, solve_on_active_set4
from rtalloc.core.result import AllocationResult, AllocationStatus
from rtalloc.core.small_linalg import cholesky4, cholesky4_solve, solve_spd
from rtalloc.core.sqp_settings import Engine, SQPSettings
from rtalloc.core.valley import valley_point

#: Times a stalled BFGS iteration is restarted from the Gauss-Newton matrix per sample.
_MAX_BFGS_RESTARTS = 3
#: Relative size of f's rounding (a few units in the last place) for the line search.
_ROUNDING = 8.0 * 2.220446049250313e-16
#: KKT tolerance of the exact refinement of a back end's answer (OSQPSettings.refine_tolerance).
_REFINE_TOLERANCE = 1e-9
#: Passes of the active-set iteration tried before the QP back end.
_ACTIVE_SET_PASSES = 6
#: Slope along a saddle-escape direction treated as zero (rounding) when choosing its sign.
_FLAT_SLOPE = 1e-12
#: Relative difference below which ``zeta_prev`` counts as the allocator's last answer for the
#: predicted start: rounding (another engine's answer to the same problem differs in the last
#: bits), not a different reference.
_SAME_REFERENCE = 1e-9
#: Iterations after which a free-yaw iteration that has not converged tries the valley point
#: (:mod:`rtalloc.core.valley`): a sample needing this many is usually crawling along it.
_VALLEY_ITERATION = 8


class PythonSQPEngine(SQPEngine):
    """The SQP in Python, driving a box-QP back end (OSQP by default, or any of
    :mod:`rtalloc.core.qp`).

    The iteration works on plain floats (4 variables: numpy's per-call overhead would dominate);
    numpy arrays are used only to hand the QP to its back end.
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
        self._mass = problem.mass
        self._g = problem.g
        self._lower = list(problem.lower)
        self._upper = list(problem.upper)
        self._rate = list(problem.rate)
        # Objective weights on zeta - zeta0 (tie-break + smoothing), and the yaw preference.
        self._w = list(problem.weights)
        self._yaw_w = problem.yaw_weight
        self._yaw_target = yaw_target
        # The Hessians' diagonal weights: the yaw preference adds its curvature to psi's.
        self._wh = [self._w[0], self._w[1], self._w[2] + self._yaw_w, self._w[3]]
        # Arrays handed to the QP back end, allocated once.
        self._Hqp = np.empty((4, 4))
        self._Hqp_flat = self._Hqp.reshape(16)
        self._gqp = np.empty(4)
        self._dl = np.empty(4)
        self._du = np.empty(4)
        # Active set of the last QP step (-1 lower, +1 upper, 0 free), the next first guess.
        self._side: list[int] = [0, 0, 0, 0]
        # The last call's (zeta_prev, answer), for the closed-loop predicted start.
        self._last: tuple[list[float], list[float]] | None = None
        self._hessian_strategy = _HESSIAN_STRATEGIES[settings.hessian]()

    def set_yaw_target(self, yaw_target: float) -> None:
        self._yaw_target = yaw_target

    def reset(self) -> None:
        self._side = [0, 0, 0, 0]
        self._last = None
        reset = getattr(self.qp, "reset", None)
        if reset is not None:
            reset()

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

    # -- objective ------------------------------------------------------------------------------
    def _evaluate(
        self, tau: tuple[float, float, float], z: list[float], z0: list[float]
    ) -> tuple[float, tuple[float, ...], list[float]]:
        """``f(z)``, ``(s1, s2, s3, J row-major...)`` and ``grad f(z)``."""
        sj = residual_terms(tau[0], tau[1], tau[2], z[0], z[1], z[2], z[3], self._mass, self._g)
        s1, s2, s3 = sj[0], sj[1], sj[2]
        w = self._w
        d0, d1, d2, d3 = z[0] - z0[0], z[1] - z0[1], z[2] - z0[2], z[3] - z0[3]
        grad = [
            w[0] * d0 - (s1 * sj[3] + s2 * sj[7] + s3 * sj[11]),
            w[1] * d1 - (s1 * sj[4] + s2 * sj[8] + s3 * sj[12]),
            w[2] * d2 - (s1 * sj[5] + s2 * sj[9] + s3 * sj[13]),
            w[3] * d3 - (s1 * sj[6] + s2 * sj[10] + s3 * sj[14]),
        ]
        f = 0.5 * (
            s1 * s1
            + s2 * s2
            + s3 * s3
            + w[0] * d0 * d0
            + w[1] * d1 * d1
            + w[2] * d2 * d2
            + w[3] * d3 * d3
        )
        yw = self._yaw_w
        if yw:
            e = z[2] - self._yaw_target
            grad[2] += yw * e
            f += 0.5 * yw * e * e
        return f, sj, grad

    def _gauss_newton(self, sj: tuple[float, ...]) -> list[float]:
        """``J'J + W`` row-major (``sj`` as returned by :meth:`_evaluate`)."""
        _, _, _, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = sj
        w0, w1, w2, w3 = self._wh
        h01 = a0 * a1 + b0 * b1 + c0 * c1
        h02 = a0 * a2 + b0 * b2 + c0 * c2
        h03 = a0 * a3 + b0 * b3 + c0 * c3
        h12 = a1 * a2 + b1 * b2 + c1 * c2
        h13 = a1 * a3 + b1 * b3 + c1 * c3
        h23 = a2 * a3 + b2 * b3 + c2 * c3
        return [
            a0 * a0 + b0 * b0 + c0 * c0 + w0, h01, h02, h03,
            h01, a1 * a1 + b1 * b1 + c1 * c1 + w1, h12, h13,
            h02, h12, a2 * a2 + b2 * b2 + c2 * c2 + w2, h23,
            h03, h13, h23, a3 * a3 + b3 * b3 + c3 * c3 + w3,
        ]  # fmt: skip

    def _exact_hessian(self, z: list[float], sj: tuple[float, ...]) -> list[float]:
        """``J'J + W - sum_i s_i d2B_i/dzeta2`` row-major: the exact Hessian of ``f``.

        Unrolled (the Gauss-Newton part of :meth:`_gauss_newton` minus the curvature): this runs
        once per SQP iteration and a loop over the triangle costs twice as much here."""
        _, _, _, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = sj
        w0, w1, w2, w3 = self._wh
        k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = curvature(
            z[0], z[1], z[2], z[3], self._mass, sj[0], sj[1], sj[2]
        )
        h01 = a0 * a1 + b0 * b1 + c0 * c1 - k01
        h02 = a0 * a2 + b0 * b2 + c0 * c2 - k02
        h03 = a0 * a3 + b0 * b3 + c0 * c3 - k03
        h12 = a1 * a2 + b1 * b2 + c1 * c2 - k12
        h13 = a1 * a3 + b1 * b3 + c1 * c3 - k13
        h23 = a2 * a3 + b2 * b3 + c2 * c3 - k23
        return [
            a0 * a0 + b0 * b0 + c0 * c0 + w0 - k00, h01, h02, h03,
            h01, a1 * a1 + b1 * b1 + c1 * c1 + w1 - k11, h12, h13,
            h02, h12, a2 * a2 + b2 * b2 + c2 * c2 + w2 - k22, h23,
            h03, h13, h23, a3 * a3 + b3 * b3 + c3 * c3 + w3 - k33,
        ]  # fmt: skip

    def _exact_matrix(
        self, z: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        """The exact Hessian, repaired where it is not PD: ``(H, cholesky(H) or None,
        exact_is_pd)``; ``binding`` as :func:`_binding_sides` at ``z``."""
        H = self._exact_hessian(z, sj)
        if self.yaw is not None:
            # A fixed yaw's step is 0, so its Hessian row and column do not change the QP
            # solution; decoupling them (GN diagonal) keeps the reduced problem's curvature
            # and lets the interior Newton step apply.
            _decouple(H, 2, sj[5] * sj[5] + sj[9] * sj[9] + sj[13] * sj[13] + self._w[2])
        L = cholesky4(H)
        if L is not None:
            return H, L, True
        Hr, L, exact_kept = self._make_positive_definite(H, sj, binding)
        if exact_kept:
            # Decoupling only the bounds that hold gave a PD matrix: the exact curvature among
            # the other components is PD, so there is no saddle to look for at the next
            # first-order point either (the saddle check looks only at components strictly
            # inside the box).
            return Hr, L, True
        # No curvature below the second-order check's threshold (see _negative_curvature)
        # also counts as PD for skipping that check: free yaw's flat direction is often a
        # hair negative, which is not a saddle.
        shift = _curvature_threshold(H, range(4))
        Hs = H[:]
        Hs[0] += shift
        Hs[5] += shift
        Hs[10] += shift
        Hs[15] += shift
        return Hr, L, cholesky4(Hs) is not None

    def _gauss_newton_matrix(
        self, sj: tuple[float, ...]
    ) -> tuple[list[float], list[float] | None, bool]:
        H = self._gauss_newton(sj)
        if self.yaw is not None:
            _decouple(H, 2, H[10])
        return H, cholesky4(H), False

    def _guess_active_set(
        self,
        H: list[float],
        grad: list[float],
        dl: list[float],
        du: list[float],
        binding: list[int],
    ) -> list[float] | None:
        """The QP step from a guessed active set, if KKT-verified (see ``active_set_guess``);
        ``binding``: the bounds that hold at the iterate (:func:`_binding_sides`)."""
        if self.yaw is not None:
            binding = binding[:]
            binding[2] = -1  # the fixed yaw's step box is the point 0
        tol = self.settings.constraint_tolerance
        for side in (self._side, binding):
            if not (side[0] or side[1] or side[2] or side[3]):
                continue
            sol = solve_on_active_set4(H, grad, dl, du, side, tol)
            if sol is not None:
                self._side = side
                return _clip4(sol[0], dl, du)
            if side == binding:
                break
        # Neither guess: iterate the active set from the binding bounds (a few exact solves of
        # at most 4x4, each far cheaper than the back end) before calling the back end.
        rows = [H[0:4], H[4:8], H[8:12], H[12:16]]
        found = active_set_iteration(rows, grad, dl, du, binding, tol, _ACTIVE_SET_PASSES)
        if found is None:
            return None
        self._side = found[1]
        return found[0]

    def _make_positive_definite(
        self, H: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        """Repair an indefinite exact Hessian (large residual, or free yaw's flat direction):
        ``(H, cholesky(H) or None, exact curvature kept)``.

        Components at a bound whose gradient pushes outwards stay there in the QP whatever their
        curvature, so they are decoupled and keep only their Gauss-Newton diagonal (as in
        projected Newton methods); the free components keep their exact curvature, which is
        what gives fast local convergence with a large residual. If the free block is still
        indefinite, this iteration uses the Gauss-Newton matrix, which is always PD.

        The factor is None when a decoupled component rules out the interior Newton step: its
        Newton component is ``-g_j / H_jj``, which points out of the box at the bound it holds
        (a fixed yaw's component is not checked by that step, so it does not count).
        """
        if binding[0] or binding[1] or binding[2] or binding[3]:
            Hd = H[:]
            w = self._wh
            for j in range(4):
                if binding[j]:
                    # The Gauss-Newton diagonal entry (as in _gauss_newton).
                    a, b, c = sj[3 + j], sj[7 + j], sj[11 + j]
                    _decouple(Hd, j, a * a + b * b + c * c + w[j])
            Ld = cholesky4(Hd)
            if Ld is not None:
                interior_possible = not (
                    binding[0] or binding[1] or binding[3] or (binding[2] and self.yaw is None)
                )
                return Hd, (Ld if interior_possible else None), True
        gn = self._gauss_newton(sj)
        return gn, cholesky4(gn), False

    def _negative_curvature(
        self, z: list[float], sj: tuple[float, ...], lo: list[float], hi: list[float]
    ) -> list[float] | None:
        """Second-order check at a first-order point: a direction of negative curvature of the
        exact Hessian among the components strictly inside the box, or ``None``.

        A first-order point can be a saddle: from hover with free yaw and a pure x command,
        roll = yaw = 0 has zero gradient in both, but tilting and yawing together reduces the
        residual once pitch saturates. Only curvature below ``-1e-6 * (1 + max |H_ii|)`` counts,
        so free yaw's numerically flat direction is not mistaken for one.
        """
        free = [j for j in range(4) if lo[j] < z[j] < hi[j]]
        if len(free) < 2:
            return None
        H = self._exact_hessian(z, sj)
        shift = _curvature_threshold(H, free)
        block = [[H[4 * i + j] + (shift if i == j else 0.0) for j in free] for i in free]
        if solve_spd(block, [0.0] * len(free)) is not None:
            return None
        eigval, eigvec = np.linalg.eigh(np.array(block))
        if not eigval[0] < 0.0:
            return None
        direction = [0.0] * 4
        for k, j in enumerate(free):
            direction[j] = float(eigvec[k, 0])
        # An eigenvector's sign is arbitrary (it differs between LAPACK and the C engine's
        # Jacobi): fix it so that the largest component is positive.
        big = max(range(4), key=lambda j: abs(direction[j]))
        if direction[big] < 0.0:
            direction = [-v for v in direction]
        return direction

    @staticmethod
    def _bfgs_update(H: list[float], step: list[float], dgrad: list[float]) -> None:
        """Eq 12 in place, with Powell's damping keeping ``H`` PD when ``q'l`` is not positive."""
        Hl = [sum(H[4 * i + k] * step[k] for k in range(4)) for i in range(4)]
        lHl = sum(step[i] * Hl[i] for i in range(4))
        if not lHl > 1e-300:
            return
        q = dgrad
        ql = sum(q[i] * step[i] for i in range(4))
        if ql < 0.2 * lHl:
            theta = 0.8 * lHl / (lHl - ql)
            q = [theta * q[i] + (1.0 - theta) * Hl[i] for i in range(4)]
            ql = sum(q[i] * step[i] for i in range(4))
        for i in range(4):
            for j in range(4):
                H[4 * i + j] += q[i] * q[j] / ql - Hl[i] * Hl[j] / lHl

    def _predicted_start(
        self, prev: list[float], lo: list[float], hi: list[float]
    ) -> list[float] | None:
        """Closed-loop warm start: when ``zeta_prev`` is this allocator's last answer (to
        :data:`_SAME_REFERENCE`, so that engines whose answers differ in the last bits decide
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
            if not abs(prev[j] - a) <= _SAME_REFERENCE * (1.0 + abs(a)):
                return None
        return _clip4(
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
    ) -> tuple[AllocationStatus, _Run]:
        """The SQP iteration (eqs 11-17) from the feasible start ``z0``, or from ``start`` (in
        the box) when that has the lower ``f``: ``(status, run)``. ``z0`` stays the centre of
        the tie-break and the point a deadline falls back to.

        Each pass: stop if first-order optimal (after the saddle check) or a stopping rule
        holds; else the Hessian strategy's matrix, a step from the chain (:meth:`_find_step`),
        the Armijo line search and the stall bookkeeping."""
        cfg = self.settings
        z = z0[:]
        f, sj, grad = self._evaluate(tau, z, z0)
        f_start = f
        run = _Run(z, math.inf, nfev=1)
        if start is not None and start != z0:
            f_p, sj_p, grad_p = self._evaluate(tau, start, z0)
            run.nfev += 1
            if f_p < f:
                z, f, sj, grad = start, f_p, sj_p, grad_p
        stalls = 0
        last_step = math.inf
        hessian = self._hessian_strategy
        hessian.start(self, sj)
        exact_pd = valley_tried = False
        optimality = _box_optimality(z, grad, lo, hi)
        while True:
            run.z, run.sj, run.optimality = z, sj, optimality
            escape: list[float] | None = None
            if optimality <= cfg.optimality_tolerance:
                # A first-order point: converged unless it is a saddle (skipped when the exact
                # Hessian was PD one step ago), which is left along negative curvature.
                if cfg.second_order and not exact_pd:
                    escape = self._saddle_escape(z, sj, grad, lo, hi)
                if escape is None or run.iterations >= cfg.max_iterations:
                    return AllocationStatus.CONVERGED, run
            stop, time_left = self._stop_reason(last_step, stalls, run, deadline)
            if stop is AllocationStatus.FUNCTION_TOLERANCE and hessian.restart(self, sj):
                stalls = 0  # restarted: the remaining rules still apply
                stop, time_left = self._stop_reason(last_step, stalls, run, deadline)
            if stop is not None:
                return self._final_status(stop, run, f < f_start), run
            if run.iterations == _VALLEY_ITERATION and not valley_tried:
                valley_tried = True
                jump = self._valley_jump(tau, z0, lo, hi, f, run)
                if jump is not None:
                    zt, f, sj, grad = jump
                    last_step = _largest_change(z, zt)
                    z, stalls = zt, 0
                    optimality = _box_optimality(z, grad, lo, hi)
                    continue
            run.iterations += 1
            binding = _binding_sides(z, grad, lo, hi)
            H, L, exact_pd = hessian.matrix(self, z, sj, binding)
            step = self._find_step(escape, H, L, grad, z, binding, lo, hi, time_left, run)
            if step is None:  # no descent direction in the box
                return self._final_status(AllocationStatus.STEP_TOLERANCE, run, True), run
            d, slope = step
            # With the exact curvature PD, a decrease smaller than f's rounding is accepted: near
            # the optimum at a large residual the last Newton step is invisible in f.
            allowance = _ROUNDING * abs(f) if exact_pd and -slope < _ROUNDING * abs(f) else 0.0
            trial = self._line_search(tau, z, z0, d, f, slope, lo, hi, run.nfev, allowance)
            run.nfev = trial.nfev
            if trial.z is None:
                # No decrease along a negative-curvature direction: a local minimum after all.
                if escape is not None and run.nfev < cfg.max_function_evaluations:
                    return AllocationStatus.CONVERGED, run
                return self._final_status(AllocationStatus.MAX_FUNCTION_EVALUATIONS, run, True), run
            zt, grad_t = trial.z, trial.grad
            last_step = _largest_change(z, zt)
            hessian.update(z, zt, grad, grad_t)
            f_prev, opt_prev = f, optimality
            f, z, sj, grad = trial.f, zt, trial.sj, grad_t
            optimality = _box_optimality(z, grad, lo, hi)
            # A stall: neither the objective nor the optimality measure is still improving.
            small_change = abs(f_prev - f) <= cfg.function_tolerance * max(1.0, f_prev)
            stalls = stalls + 1 if small_change and optimality > 0.99 * opt_prev else 0

    def _valley_jump(
        self,
        tau: tuple[float, float, float],
        z0: list[float],
        lo: list[float],
        hi: list[float],
        f: float,
        run: _Run,
    ) -> tuple[list[float], float, tuple[float, ...], list[float]] | None:
        """The valley point (free yaw) evaluated, if it lowers ``f``: ``(z, f, sj, grad)``."""
        if self.yaw is not None:
            return None
        z = valley_point(
            tau, z0, lo, hi, self._w, self._yaw_w, self._yaw_target, self._mass, self._g
        )
        if z is None:
            return None
        z = _clip4(z, lo, hi)  # guards against rounding past a bound
        f_v, sj, grad = self._evaluate(tau, z, z0)
        run.nfev += 1
        return (z, f_v, sj, grad) if f_v < f else None

    @staticmethod
    def _final_status(stop: AllocationStatus, run: _Run, improved: bool) -> AllocationStatus:
        """A deadline that beat nothing is a fallback (the start point is returned); any other
        early stop after a failed QP solve is reported as ``qp_failed``."""
        if stop is AllocationStatus.DEADLINE and not improved:
            return AllocationStatus.FALLBACK
        if run.qp_failures:
            return AllocationStatus.QP_FAILED
        return stop

    # -- pieces of an iteration -------------------------------------------------------------------
    def _stop_reason(
        self, last_step: float, stalls: int, run: _Run, deadline: float | None
    ) -> tuple[AllocationStatus | None, float | None]:
        """Table I's stopping rules and the deadline, checked before each iteration, in this
        order (the clock is read last, once): ``(status or None, time left or None)``."""
        cfg = self.settings
        if last_step <= cfg.step_tolerance:
            return AllocationStatus.STEP_TOLERANCE, None
        if stalls >= cfg.stall_iterations:
            return AllocationStatus.FUNCTION_TOLERANCE, None
        if run.iterations >= cfg.max_iterations:
            return AllocationStatus.MAX_ITERATIONS, None
        if run.nfev >= cfg.max_function_evaluations:
            return AllocationStatus.MAX_FUNCTION_EVALUATIONS, None
        if deadline is None:
            return None, None
        time_left = deadline - self.clock()
        return (AllocationStatus.DEADLINE if time_left <= 0.0 else None), time_left

    def _find_step(
        self,
        escape: list[float] | None,
        H: list[float],
        L: list[float] | None,
        grad: list[float],
        z: list[float],
        binding: list[int],
        lo: list[float],
        hi: list[float],
        time_left: float | None,
        run: _Run,
    ) -> tuple[list[float], float] | None:
        """The step chain: the escape direction, else the first of the interior Newton step,
        the KKT-verified active-set guess and the QP back end (eq 15) that gives one; a failed
        or non-descent step becomes the projected-gradient step (:func:`_descent_step`).
        ``(step, slope)``, or None when there is no descent direction in the box."""
        cfg = self.settings
        z_0, z_1, z_2, z_3 = z
        dl = [lo[0] - z_0, lo[1] - z_1, lo[2] - z_2, lo[3] - z_3]
        du = [hi[0] - z_0, hi[1] - z_1, hi[2] - z_2, hi[3] - z_3]
        d = escape
        if d is None and cfg.interior_step and L is not None:
            d = self._interior_step(L, grad, dl, du)
        if d is None and cfg.active_set_guess:
            d = self._guess_active_set(H, grad, dl, du, binding)
        if d is None:
            d, its = self._qp_step(H, grad, dl, du, time_left)
            run.qp_iterations += its
            run.qp_failures += d is None
        d, slope = _descent_step(d, escape is not None, H, grad, dl, du)
        return None if d is None else (d, slope)

    def _saddle_escape(
        self,
        z: list[float],
        sj: tuple[float, ...],
        grad: list[float],
        lo: list[float],
        hi: list[float],
    ) -> list[float] | None:
        """At a saddle, the negative-curvature direction scaled to the box, in the sign that
        does not increase f to first order; None at a true first-order minimum."""
        escape = self._negative_curvature(z, sj, lo, hi)
        if escape is None:
            return None
        # Downhill to first order; at a symmetric saddle (slope 0 up to rounding) the fixed
        # orientation of the eigenvector decides, so both engines leave the same way.
        slope = sum(g * e for g, e in zip(grad, escape, strict=True))
        sign = -1.0 if slope > _FLAT_SLOPE else 1.0
        reach = min(
            (hi[j] - z[j]) / (sign * e) if sign * e > 0 else (lo[j] - z[j]) / (sign * e)
            for j, e in enumerate(escape)
            if e != 0.0
        )
        return [sign * e * min(reach, 1.0) for e in escape]

    def _interior_step(
        self, L: list[float], grad: list[float], dl: list[float], du: list[float]
    ) -> list[float] | None:
        """The Newton step ``-H^-1 g`` if it lies strictly inside the step box: then it is the
        QP's exact solution (no bound active) and the back end is not needed. A fixed yaw is
        decoupled in H; its zero gradient entry gives a zero step."""
        fixed_yaw = self.yaw is not None
        g2 = 0.0 if fixed_yaw else -grad[2]
        n0, n1, n2, n3 = cholesky4_solve(L, [-grad[0], -grad[1], g2, -grad[3]])
        if (
            dl[0] < n0 < du[0]
            and dl[1] < n1 < du[1]
            and (fixed_yaw or dl[2] < n2 < du[2])
            and dl[3] < n3 < du[3]
        ):
            return [n0, n1, n2, n3]
        return None

    def _qp_step(
        self,
        H: list[float],
        grad: list[float],
        dl: list[float],
        du: list[float],
        time_left: float | None,
    ) -> tuple[list[float] | None, int]:
        """The QP subproblem (eq 15) on the step's box through the back end: ``(step or None,
        back-end iterations)``."""
        self._Hqp_flat[:] = H
        self._gqp[:] = grad
        self._dl[:] = dl
        self._du[:] = du
        sol = self.qp.solve(self._Hqp, self._gqp, self._dl, self._du, time_left)
        x = sol.x.tolist() if sol.status.usable else None
        if x is not None:
            # An ADMM answer whose active set did not refine exactly: iterate the active set
            # from it, so that an inexact step cannot turn a flat valley into a crawl.
            y = sol.y.tolist()
            side = [
                -1 if x[j] - dl[j] < -y[j] else (1 if du[j] - x[j] < y[j] else 0) for j in range(4)
            ]
            rows = [H[0:4], H[4:8], H[8:12], H[12:16]]
            found = active_set_iteration(
                rows, grad, dl, du, side, _REFINE_TOLERANCE, _ACTIVE_SET_PASSES
            )
            if found is not None:
                x = found[0]
        tol = self.settings.constraint_tolerance
        if x is None or not all(dl[j] - tol <= x[j] <= du[j] + tol for j in range(4)):
            return None, sol.iterations
        d = [min(max(x[j], dl[j]), du[j]) for j in range(4)]
        self._side = [-1 if d[j] <= dl[j] else (1 if d[j] >= du[j] else 0) for j in range(4)]
        return d, sol.iterations

    def _line_search(
        self,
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
    ) -> _Trial:
        """Armijo backtracking along ``d`` (eq 17); trial points stay in the box because it is
        convex. ``allowance``: an increase of f this small is accepted (rounding). ``_Trial.z``
        is None when no point was accepted within the evaluation limit."""
        cfg = self.settings
        z_0, z_1, z_2, z_3 = z
        d_0, d_1, d_2, d_3 = d
        lo_0, lo_1, lo_2, lo_3 = lo
        hi_0, hi_1, hi_2, hi_3 = hi
        alpha = 1.0
        while nfev < cfg.max_function_evaluations:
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
            f_t, sj_t, grad_t = self._evaluate(tau, zt, z0)
            nfev += 1
            if f_t <= f + cfg.armijo * alpha * slope + allowance and (slope < 0.0 or f_t < f):
                return _Trial(zt, f_t, sj_t, grad_t, nfev)
            alpha *= cfg.backtrack
        return _Trial(None, f, (), [], nfev)


@dataclass(slots=True)
class _Run:
    """Where one sample's iteration stands: the current iterate, its residual terms ``sj``
    (see :meth:`PythonSQPEngine._evaluate`; empty: not evaluated) and the counters."""

    z: list[float]
    optimality: float
    sj: tuple[float, ...] = ()
    nfev: int = 0
    iterations: int = 0
    qp_iterations: int = 0
    qp_failures: int = 0

    @property
    def residual(self) -> float:
        """``||tau - B(zeta)||`` at the current iterate (inf when not evaluated)."""
        if not self.sj:
            return math.inf
        s1, s2, s3 = self.sj[0], self.sj[1], self.sj[2]
        return math.sqrt(s1 * s1 + s2 * s2 + s3 * s3)


@dataclass(slots=True)
class _Trial:
    """Outcome of a line search: the accepted point (None: none) and the evaluations so far."""

    z: list[float] | None
    f: float
    sj: tuple[float, ...]
    grad: list[float]
    nfev: int


def _descent_step(
    d: list[float] | None,
    escaping: bool,
    H: list[float],
    grad: list[float],
    dl: list[float],
    du: list[float],
) -> tuple[list[float] | None, float]:
    """The step to search along and its slope ``grad' d``: an escape step as it is (any
    decrease of f is accepted); a failed or non-descent QP step replaced by the gradient step
    scaled by the largest curvature and clipped to the step box, a descent direction wherever the
    gradient is not zero in the box. ``(None, slope)`` when even that does not descend."""
    slope = 0.0 if d is None else grad[0] * d[0] + grad[1] * d[1] + grad[2] * d[2] + grad[3] * d[3]
    if escaping:
        return d, min(slope, 0.0)
    if d is not None and slope < 0.0:
        return d, slope
    scale = 1.0 / max(max(abs(h) for h in H), 1e-12)
    d = [min(max(-scale * grad[j], dl[j]), du[j]) for j in range(4)]
    slope = sum(grad[j] * d[j] for j in range(4))
    return (d if slope < 0.0 else None), slope


class _Hessian:
    """A Hessian strategy: the QP matrix of an iteration, its Cholesky factor (None: no
    interior Newton step) and whether the exact Hessian was PD (``matrix``; ``binding`` as
    :func:`_binding_sides`), plus ``start`` (per sample), ``update`` (after a step) and
    ``restart`` (on a stall; True if it restarted)."""

    def start(self, alloc: PythonSQPEngine, sj: tuple[float, ...]) -> None:
        pass

    def matrix(
        self, alloc: PythonSQPEngine, z: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        raise NotImplementedError

    def update(
        self, z: list[float], z_new: list[float], grad: list[float], grad_new: list[float]
    ) -> None:
        pass

    def restart(self, alloc: PythonSQPEngine, sj: tuple[float, ...]) -> bool:
        return False


class _ExactHessian(_Hessian):
    def matrix(
        self, alloc: PythonSQPEngine, z: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        return alloc._exact_matrix(z, sj, binding)


class _GaussNewtonHessian(_Hessian):
    def matrix(
        self, alloc: PythonSQPEngine, z: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        return alloc._gauss_newton_matrix(sj)


class _BFGSHessian(_Hessian):
    """The paper's update (eq 12) from the Gauss-Newton matrix at the sample's first iterate,
    restarted from Gauss-Newton at most :data:`_MAX_BFGS_RESTARTS` times on a stall."""

    def __init__(self) -> None:
        self.H: list[float] = []
        self.restarts = 0

    def start(self, alloc: PythonSQPEngine, sj: tuple[float, ...]) -> None:
        self.H = alloc._gauss_newton(sj)
        self.restarts = 0

    def matrix(
        self, alloc: PythonSQPEngine, z: list[float], sj: tuple[float, ...], binding: list[int]
    ) -> tuple[list[float], list[float] | None, bool]:
        if alloc.yaw is not None:
            _decouple(self.H, 2, self.H[10])
        return self.H, cholesky4(self.H), False

    def update(
        self, z: list[float], z_new: list[float], grad: list[float], grad_new: list[float]
    ) -> None:
        step = [z_new[j] - z[j] for j in range(4)]
        dgrad = [grad_new[j] - grad[j] for j in range(4)]
        PythonSQPEngine._bfgs_update(self.H, step, dgrad)

    def restart(self, alloc: PythonSQPEngine, sj: tuple[float, ...]) -> bool:
        # The update has lost the curvature along free yaw's nearly flat direction: start again
        # from Gauss-Newton at this point.
        if self.restarts >= _MAX_BFGS_RESTARTS:
            return False
        self.H = alloc._gauss_newton(sj)
        self.restarts += 1
        return True


_HESSIAN_STRATEGIES: dict[str, type[_Hessian]] = {
    "exact": _ExactHessian,
    "gauss-newton": _GaussNewtonHessian,
    "bfgs": _BFGSHessian,
}


def _curvature_threshold(H: list[float], indices: Iterable[int]) -> float:
    """Curvature magnitude below which negative curvature is treated as numerically flat:
    ``1e-6 * (1 + max |H_jj|)`` over ``indices``."""
    return 1e-6 * (1.0 + max(abs(H[5 * j]) for j in indices))


def _decouple(H: list[float], j: int, diagonal: float) -> None:
    """Zero row and column ``j`` of the row-major 4x4 ``H`` in place, then set ``H[j, j]``."""
    a, b, c, d, e, f = _OFF_DIAGONAL[j]
    H[a] = H[b] = H[c] = H[d] = H[e] = H[f] = 0.0
    H[5 * j] = diagonal


#: Flat indices of row and column ``j`` of a row-major 4x4 matrix, its diagonal excluded.
_OFF_DIAGONAL = tuple(
    tuple(sorted(({4 * j + k for k in range(4)} | {4 * k + j for k in range(4)}) - {5 * j}))
    for j in range(4)
)


def _box_optimality(z: list[float], grad: list[float], lo: list[float], hi: list[float]) -> float:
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


def _largest_change(z: list[float], z_new: list[float]) -> float:
    """``||z_new - z||_inf`` for 4 floats (the step length of the step-tolerance rule)."""
    return max(
        abs(z_new[0] - z[0]), abs(z_new[1] - z[1]), abs(z_new[2] - z[2]), abs(z_new[3] - z[3])
    )


def _binding_sides(
    z: list[float], grad: list[float], lo: list[float], hi: list[float]
) -> list[int]:
    """The bounds that hold at ``z``: -1 at a lower bound the gradient pushes against (it
    points into the box), +1 likewise at an upper bound, 0 elsewhere."""
    z0, z1, z2, z3 = z
    g0, g1, g2, g3 = grad
    return [
        -1 if (z0 <= lo[0] and g0 > 0.0) else (1 if (z0 >= hi[0] and g0 < 0.0) else 0),
        -1 if (z1 <= lo[1] and g1 > 0.0) else (1 if (z1 >= hi[1] and g1 < 0.0) else 0),
        -1 if (z2 <= lo[2] and g2 > 0.0) else (1 if (z2 >= hi[2] and g2 < 0.0) else 0),
        -1 if (z3 <= lo[3] and g3 > 0.0) else (1 if (z3 >= hi[3] and g3 < 0.0) else 0),
    ]


def _clip4(x: list[float], lo: list[float], hi: list[float]) -> list[float]:
    """``[min(max(x_j, lo_j), hi_j)]`` for 4 floats, unrolled with the builtins' semantics."""
    x0, x1, x2, x3 = x
    a0, a1, a2, a3 = lo
    b0, b1, b2, b3 = hi
    m0 = a0 if a0 > x0 else x0
    m1 = a1 if a1 > x1 else x1
    m2 = a2 if a2 > x2 else x2
    m3 = a3 if a3 > x3 else x3
    return [
        b0 if b0 < m0 else m0,
        b1 if b1 < m1 else m1,
        b2 if b2 < m2 else m2,
        b3 if b3 < m3 else m3,
    ]
