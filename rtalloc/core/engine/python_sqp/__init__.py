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
    (:func:`~rtalloc.core.engine.python_sqp.hessian.make_positive_definite`).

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

Where each step lives (one module per step of the method page):

=============================  ==================================================================
:mod:`.objective`              ``f``, ``grad f``, the Gauss-Newton and exact Hessians (eqs 4-6, 10)
:mod:`.hessian`                the Hessian choice: three strategies, the PD repair (eqs 12-13)
:mod:`.qp_subproblem`          the QP subproblem on the step box (eqs 14-16): interior Newton step,
                               active-set guess, the back end, the projected-gradient fallback
:mod:`.line_search`            the step acceptance (eq 17): Armijo backtracking
:mod:`.saddle`                 the second-order check and the step out of a saddle
:mod:`.stopping`               the stopping tests (Table I) and the deadline
:mod:`.engine`                 the iteration that runs them (``PythonSQPEngine``)
:mod:`.box`, :mod:`.state`     the sample's box on 4 floats; where one sample's iteration stands
=============================  ==================================================================
"""

from rtalloc.core.engine.python_sqp.engine import PythonSQPEngine

__all__ = ["PythonSQPEngine"]
