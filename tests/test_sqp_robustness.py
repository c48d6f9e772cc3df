"""Feasibility under random input (hypothesis), bad input, warm starting, back ends, silence; each
test names the engine it runs (both where the engine has the feature)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ENGINES
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtalloc import (
    AllocationBounds,
    AllocationStatus,
    QuadParams,
    SQPAllocator,
    SQPSettings,
    virtual_control,
)
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.qp import OSQPBoxSolver, OSQPSettings

PARAMS = QuadParams()
STATUSES = {s.value for s in AllocationStatus}

finite = st.floats(-60.0, 60.0, allow_nan=False)
angle = st.floats(-1.5, 1.5, allow_nan=False)


@st.composite
def bounds_strategy(draw) -> AllocationBounds:
    a, b = sorted(draw(st.lists(st.floats(-1.5, 1.5), min_size=2, max_size=2)))
    c, d = sorted(draw(st.lists(st.floats(-1.5, 1.5), min_size=2, max_size=2)))
    e, f = sorted(draw(st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2)))
    u0, u1 = sorted(draw(st.lists(st.floats(0.0, 40.0), min_size=2, max_size=2)))
    rate = draw(st.lists(st.one_of(st.floats(0.0, 2.0), st.just(np.inf)), min_size=4, max_size=4))
    return AllocationBounds([a, c, e, u0], [b, d, f, u1], rate)


@pytest.mark.parametrize("engine", ENGINES)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    b=bounds_strategy(),
    tau=st.lists(finite, min_size=3, max_size=3),
    prev=st.lists(st.floats(-3.0, 50.0), min_size=4, max_size=4),
    hessian=st.sampled_from(["exact", "bfgs", "gauss-newton"]),
    fixed_yaw=st.booleans(),
)
def test_result_always_finite_and_inside_box(engine, b, tau, prev, hessian, fixed_yaw) -> None:
    yaw = 0.5 * (b.lower[2] + b.upper[2]) if fixed_yaw else None
    if engine == "native" and hessian == "bfgs":
        hessian = "exact"  # the C SQP has no BFGS
    settings = SQPSettings.realtime(hessian=hessian)
    alloc = SQPAllocator(PARAMS, b, yaw=yaw, settings=settings, engine=engine)
    assert alloc.engine == engine
    prev_a = np.array(prev)
    r = alloc.allocate(tau, prev_a)
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(b, prev_a, lo, hi)
    if yaw is not None:
        lo[2] = hi[2] = yaw
    assert np.isfinite(r.zeta).all()
    assert np.all(r.zeta >= lo) and np.all(r.zeta <= hi)
    assert np.all(r.zeta >= b.lower) and np.all(r.zeta <= b.upper)
    assert r.status in STATUSES
    # The reported residual is the residual of the returned reference (eq 6), not a stale one.
    expected = np.linalg.norm(np.asarray(tau) - virtual_control(r.zeta, PARAMS))
    np.testing.assert_allclose(r.residual, expected, rtol=1e-9, atol=1e-9)
    assert r.iterations <= 10 and r.function_evaluations <= 30


def test_bad_input_raises(engine, bounds) -> None:
    alloc = SQPAllocator(PARAMS, bounds, engine=engine)
    hover = [0, 0, 0, PARAMS.hover_thrust]
    with pytest.raises(ValueError, match=r"tau must have shape \(3,\)"):
        alloc.allocate([1.0, 2.0, 3.0, 4.0], hover)
    with pytest.raises(ValueError, match=r"zeta_prev must have shape \(4,\)"):
        alloc.allocate([0.0, 0.0, 0.0], [0.0, 0.0])
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="tau must be finite"):
            alloc.allocate([bad, 0.0, 0.0], hover)
        with pytest.raises(ValueError, match="zeta_prev must be finite"):
            alloc.allocate([0.0, 0.0, 0.0], [0.0, bad, 0.0, 5.0])
    with pytest.raises(ValueError, match="on_invalid"):
        SQPAllocator(PARAMS, bounds, on_invalid="ignore")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hessian"):
        SQPSettings(hessian="newton")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="QP back end"):
        SQPAllocator(PARAMS, bounds, qp="cvxopt")


def test_hold_policy_returns_flagged_safe_output(engine, bounds) -> None:
    alloc = SQPAllocator(PARAMS, bounds, on_invalid="hold", engine=engine)
    prev = np.array([0.3, -0.3, 0.0, 25.0])  # outside the magnitude bounds
    r = alloc.allocate([np.nan, 0.0, 0.0], prev)
    assert r.status == "invalid_input" and r.is_fallback
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(bounds, prev, lo, hi)
    np.testing.assert_allclose(r.zeta, np.clip(prev, lo, hi))
    r2 = alloc.allocate([0.0, 0.0, 0.0], [np.nan] * 4)
    assert r2.status == "invalid_input"
    np.testing.assert_allclose(r2.zeta, [0.0, 0.0, 0.0, PARAMS.hover_thrust])


def _smooth_taus(n: int = 400) -> np.ndarray:
    t = np.arange(n) * 0.01
    return np.column_stack([3.0 * np.sin(0.8 * t), 2.5 * np.cos(0.6 * t), 1.5 * np.sin(1.1 * t)])


def test_warm_start_reduces_osqp_iterations(bounds) -> None:
    """Over a smooth, often saturating sequence, with every step sent to OSQP."""
    counts = {}
    for warm in (True, False):
        qp = OSQPBoxSolver(4, OSQPSettings(warm_starting=warm))
        alloc = SQPAllocator(
            PARAMS,
            bounds,
            settings=SQPSettings(interior_step=False, active_set_guess=False),
            qp=qp,
            engine="python",  # a back-end object: only the Python engine drives one
        )
        prev = np.array([0.0, 0.0, 0.0, PARAMS.hover_thrust])
        total = 0
        for tau in _smooth_taus():
            r = alloc.allocate(tau, prev)
            assert r.status == "converged"
            total += r.qp_iterations
            prev = r.zeta
        counts[warm] = total
    assert counts[True] < 0.9 * counts[False], counts


@pytest.mark.parametrize("backend", ["qpsolvers:daqp", "qpsolvers:quadprog", "qpsolvers:proxqp"])
def test_qpsolvers_back_ends_agree_with_osqp(backend, bounds) -> None:
    cases = [[6.0, 0.0, 0.0], [3.0, 4.0, -2.0], [0.5, -0.3, 0.2], [-8.0, 3.0, -9.0]]
    hover = np.array([0.0, 0.0, 0.0, PARAMS.hover_thrust])
    for interior in (True, False):
        cfg = SQPSettings(interior_step=interior, active_set_guess=interior)
        ref = SQPAllocator(PARAMS, bounds, settings=cfg, engine="python")
        other = SQPAllocator(PARAMS, bounds, settings=cfg, qp=backend, engine="python")
        for tau in cases:
            a, b = ref.allocate(tau, hover), other.allocate(tau, hover)
            assert b.status == "converged"
            assert abs(a.residual - b.residual) < 1e-6
            # With free yaw the minimiser is a curve; the tie-break fixes the point on it only
            # to about optimality_tolerance / tie-break curvature, so compare what it produces.
            np.testing.assert_allclose(
                virtual_control(a.zeta, PARAMS), virtual_control(b.zeta, PARAMS), atol=1e-6
            )


def test_osqp_is_silent(engine, bounds, capfd) -> None:
    """OSQP prints from C in some settings (polishing); the allocator must not."""
    alloc = SQPAllocator(
        PARAMS,
        bounds,
        settings=SQPSettings(interior_step=False, active_set_guess=False),
        engine=engine,
    )
    prev = np.array([0.0, 0.0, 0.0, PARAMS.hover_thrust])
    for tau in _smooth_taus(200):
        prev = alloc.allocate(tau, prev).zeta
    alloc.allocate([0.0, 0.0, 0.0], prev)  # interior QP: OSQP's polish would print here
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_deadline_zero_budget_returns_flagged_fallback(engine, bounds) -> None:
    alloc = SQPAllocator(PARAMS, bounds, engine=engine)
    prev = np.array([0.3, 0.0, 0.0, 7.0])  # outside roll bound: fallback is its projection
    r = alloc.allocate([5.0, 0.0, 0.0], prev, budget=0.0)
    assert r.status == "fallback" and r.is_fallback and r.iterations == 0
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(bounds, prev, lo, hi)
    np.testing.assert_allclose(r.zeta, np.clip(prev, lo, hi))
    big = alloc.allocate([5.0, 0.0, 0.0], prev, budget=10.0)
    free = alloc.allocate([5.0, 0.0, 0.0], prev)
    assert big.status == free.status == "converged"
    np.testing.assert_allclose(big.zeta, free.zeta, atol=0)


def test_deadline_with_fake_clock_stops_with_best_iterate(bounds) -> None:
    """An injected clock: only the Python engine takes one (the native one reads C's)."""
    ticks = iter(np.arange(0.0, 100.0, 1.0))
    alloc = SQPAllocator(PARAMS, bounds, clock=lambda: float(next(ticks)), engine="python")
    # t0 = 0; deadline 2.5: the clock passes it after a couple of iterations.
    r = alloc.allocate([20.0, -20.0, 30.0], [0, 0, 0, PARAMS.hover_thrust], deadline=2.5)
    assert r.status == "deadline"
    assert r.iterations >= 1
    start = SQPAllocator(PARAMS, bounds, engine="python").allocate(
        [20.0, -20.0, 30.0], [0, 0, 0, PARAMS.hover_thrust], budget=0.0
    )
    assert r.residual < start.residual


def test_active_set_guess_gives_the_same_answers_with_fewer_qp_calls(engine, bounds) -> None:
    """The guessed active set is kept only when KKT-verified, so results match OSQP's."""
    runs = {}
    for guess in (True, False):
        settings = SQPSettings(active_set_guess=guess)
        alloc = SQPAllocator(PARAMS, bounds, settings=settings, engine=engine)
        prev = np.array([0.0, 0.0, 0.0, PARAMS.hover_thrust])
        out = []
        for tau in _smooth_taus():
            r = alloc.allocate(tau, prev)
            assert r.status == "converged"
            out.append((r.residual, virtual_control(r.zeta, PARAMS), r.qp_iterations))
            prev = r.zeta
        runs[guess] = out
    for (ra, ba, _), (rb, bb, _) in zip(runs[True], runs[False], strict=True):
        assert abs(ra - rb) < 1e-6
        np.testing.assert_allclose(ba, bb, atol=1e-5)
    qp_with = sum(x[2] for x in runs[True])
    qp_without = sum(x[2] for x in runs[False])
    assert qp_with < 0.5 * qp_without, (qp_with, qp_without)


def test_solve_on_active_set_verifies_kkt() -> None:
    from rtalloc.core.qp.active_set import solve_on_active_set

    P = [[2.0, 0.5], [0.5, 1.0]]
    q = [-4.0, 1.0]  # unconstrained minimiser (2.43, -2.21)
    lo, hi = [-1.0, -1.0], [1.0, 1.0]
    x, y = solve_on_active_set(P, q, lo, hi, [1, -1], 1e-12)  # the true active set
    assert x == [1.0, -1.0] and y[0] > 0 and y[1] < 0
    assert solve_on_active_set(P, q, lo, hi, [0, -1], 1e-12) is None  # x0 would leave the box
    assert solve_on_active_set(P, q, lo, hi, [1, 1], 1e-12) is None  # wrong multiplier sign
    # An equality (l == u) accepts either multiplier sign.
    assert solve_on_active_set(P, q, [-1.0, 0.5], [1.0, 0.5], [1, 1], 1e-12) is not None
