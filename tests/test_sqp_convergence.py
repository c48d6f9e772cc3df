"""SQP convergence: interior cases against the closed form, constrained cases against the KKT
conditions and an independent solver (scipy), for every Hessian option of both engines (each
test names the engine it runs)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ENGINE_HESSIANS
from scipy.optimize import minimize

from rtalloc import (
    AllocationBounds,
    AnalyticAllocator,
    QuadParams,
    SQPAllocator,
    SQPSettings,
    jacobian,
    virtual_control,
)
from rtalloc.core.bounds import per_sample_box


def _settings(hessian: str) -> SQPSettings:
    """Table I limits, except that Gauss-Newton, which converges only linearly when a large
    residual remains, gets room for it (400 iterations, 1000 evaluations of B)."""
    if hessian == "gauss-newton":
        return SQPSettings(hessian=hessian, max_function_evaluations=1000)
    return SQPSettings(hessian=hessian)


YAW = np.deg2rad(3.5)


def _box(bounds: AllocationBounds, prev: np.ndarray, yaw: float | None):
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(bounds, prev, lo, hi)
    if yaw is not None:
        lo[2] = hi[2] = yaw
    return lo, hi


def _primary_kkt(tau, zeta, lo, hi, params) -> float:
    """Projected gradient of 1/2||tau - B||^2 (no tie-break) at zeta, computed independently."""
    s = tau - virtual_control(zeta, params)
    grad = -jacobian(zeta, params).T @ s
    return float(np.max(np.abs(zeta - np.clip(zeta - grad, lo, hi))))


def _reference_residual(tau, lo, hi, params, starts) -> float:
    """Best residual of scipy L-BFGS-B (finite-difference gradients) from several starts."""
    free = lo < hi
    best = np.inf
    for x0 in starts:
        x0 = np.clip(x0, lo, hi)

        def cost(x, x0=x0):
            z = x0.copy()
            z[free] = x
            r = tau - virtual_control(z, params)
            return 0.5 * float(r @ r)

        res = minimize(
            cost,
            x0[free],
            method="L-BFGS-B",
            jac="3-point",
            bounds=list(zip(lo[free], hi[free], strict=True)),
            options={"ftol": 1e-16, "gtol": 1e-12, "maxiter": 5000},
        )
        best = min(best, float(np.sqrt(2.0 * res.fun)))
    return best


@pytest.mark.parametrize(("engine", "hessian"), ENGINE_HESSIANS)
def test_interior_fixed_yaw_equals_closed_form(engine, hessian, params, bounds) -> None:
    rng = np.random.default_rng(11)
    sqp = SQPAllocator(
        params, bounds, yaw=YAW, settings=SQPSettings(hessian=hessian), engine=engine
    )
    closed = AnalyticAllocator(params, yaw=YAW)
    prev = np.array([0.0, 0.0, YAW, params.hover_thrust])
    for _ in range(40):
        tau = rng.uniform(-1.0, 1.0, size=3)  # small: the exact answer is inside the box
        exact = closed.allocate(tau).zeta
        lo, hi = _box(bounds, prev, YAW)
        free = [0, 1, 3]
        assert np.all(exact[free] > lo[free]) and np.all(exact[free] < hi[free])
        r = sqp.allocate(tau, prev)
        assert r.status == "converged"
        np.testing.assert_allclose(r.zeta, exact, atol=1e-6)
        assert r.residual < 1e-6


@pytest.mark.parametrize(("engine", "hessian"), ENGINE_HESSIANS)
def test_interior_free_yaw_zero_residual(engine, hessian, params, bounds) -> None:
    rng = np.random.default_rng(12)
    sqp = SQPAllocator(params, bounds, settings=SQPSettings(hessian=hessian), engine=engine)
    prev = np.array([0.0, 0.0, 0.0, params.hover_thrust])
    for _ in range(40):
        tau = rng.uniform(-1.0, 1.0, size=3)  # reachable within one sample's rate box
        r = sqp.allocate(tau, prev)
        assert r.status == "converged"
        assert r.residual < 1e-6


def _constrained_cases(params: QuadParams, bounds: AllocationBounds):
    """Saturating tau from hover, and tight rate limits from a tilted start."""
    hover = np.array([0.0, 0.0, 0.0, params.hover_thrust])
    tilted = np.array([0.1, -0.12, 0.05, 9.0])
    tight = AllocationBounds(bounds.lower, bounds.upper, [0.01, 0.01, 0.005, 0.5])
    taus = [
        [6.0, 0.0, 0.0],
        [0.0, -6.0, 2.0],
        [5.0, 5.0, 0.0],
        [3.0, 4.0, -2.0],
        [20.0, -20.0, 30.0],
        [-8.0, 3.0, -9.0],
        [0.0, 0.0, 25.0],
        [1.0, -1.0, -9.81],
    ]
    for tau in taus:
        yield np.array(tau), hover, bounds
    for tau in ([2.0, -1.0, 1.0], [-3.0, 0.5, 4.0], [0.5, 0.5, -3.0]):
        yield np.array(tau), tilted, tight


@pytest.mark.parametrize(("engine", "hessian"), ENGINE_HESSIANS)
@pytest.mark.parametrize("yaw", [None, YAW], ids=["free-yaw", "fixed-yaw"])
def test_constrained_kkt_and_independent_solver(engine, hessian, yaw, params, bounds) -> None:
    settings = _settings(hessian)
    for tau, prev, b in _constrained_cases(params, bounds):
        sqp_b = SQPAllocator(params, b, yaw=yaw, settings=settings, engine=engine)
        assert sqp_b.engine == engine
        if yaw is not None:
            prev = prev.copy()
            prev[2] = yaw
        r = sqp_b.allocate(tau, prev)
        lo, hi = _box(b, prev, yaw)
        assert r.status == "converged", (tau, r)
        assert np.all(r.zeta >= lo) and np.all(r.zeta <= hi)
        # Reported optimality and an independent projected-gradient computation.
        assert r.optimality <= 1e-6
        assert _primary_kkt(tau, r.zeta, lo, hi, params) <= 1e-6
        starts = [prev, (lo + hi) / 2, lo, hi, r.zeta]
        ref = _reference_residual(tau, lo, hi, params, starts)
        assert r.residual <= ref + 1e-6, (tau, r.residual, ref)
        assert abs(r.residual - ref) <= 1e-6


def test_saturation_is_active_and_residual_positive(engine, params, bounds) -> None:
    r = SQPAllocator(params, bounds, engine=engine).allocate(
        [6.0, 0.0, 0.0], [0, 0, 0, params.hover_thrust]
    )
    assert r.zeta[1] == pytest.approx(bounds.upper[1] * 1.0, abs=0) or r.zeta[1] == pytest.approx(
        bounds.rate[1]
    )
    assert r.residual > 1.0


def test_gauss_newton_needs_more_iterations_with_large_residual(engine, params, bounds) -> None:
    """The reason the default is not Gauss-Newton: linear convergence at large residual."""
    prev = np.array([0.0, 0.0, 0.0, params.hover_thrust])
    tau = [20.0, -20.0, 30.0]
    its = {
        h: SQPAllocator(params, bounds, settings=SQPSettings(hessian=h), engine=engine).allocate(
            tau, prev
        )
        for e, h in ENGINE_HESSIANS
        if e == engine
    }
    assert all(r.status == "converged" for r in its.values())
    assert its["gauss-newton"].iterations > 2 * its["exact"].iterations


def test_tie_break_costs_less_than_1e6_in_residual(engine, params, bounds) -> None:
    """Free yaw, unsaturated: the tie-break's residual is far below 1e-6 (exact solution 0)."""
    rng = np.random.default_rng(5)
    sqp = SQPAllocator(params, bounds, engine=engine)
    worst = 0.0
    for _ in range(100):
        prev = np.array([*rng.uniform(-0.1, 0.1, 3), rng.uniform(4.0, 9.0)])
        tau = virtual_control(prev + rng.uniform(-0.05, 0.05, 4) * [1, 1, 1, 20], params)
        worst = max(worst, sqp.allocate(tau, prev).residual)
    assert worst < 1e-6


def test_larger_tie_break_weight_moves_residual(engine, params, bounds) -> None:
    """The tie-break is real: a large weight visibly biases the solution (sanity of the knob)."""
    prev = np.array([0.0, 0.0, 0.0, params.hover_thrust])
    tau = [0.5, -0.4, 0.2]
    small = SQPAllocator(params, bounds, engine=engine).allocate(tau, prev)
    large = SQPAllocator(
        params, bounds, settings=SQPSettings(tie_break=1e-1), engine=engine
    ).allocate(tau, prev)
    assert small.residual < 1e-6 < large.residual
