"""The closed-loop predicted start (SQPSettings.predicted_start), in both engines."""

from __future__ import annotations

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings, virtual_control
from rtalloc.core.result import AllocationStatus

P = QuadParams()
B = AllocationBounds.paper(sample_time=0.01)


def circle24(n: int) -> np.ndarray:
    """A 3 m circle at 1.2 rad/s: 24 deg of tilt against 14 deg, saturated throughout."""
    t = np.arange(n) * 0.01
    w, r = 1.2, 3.0
    return np.column_stack(
        [-r * w**2 * np.cos(w * t), -r * w**2 * np.sin(w * t), 0.5 * np.sin(0.5 * t)]
    )


def closed_loop(alloc: SQPAllocator, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each answer fed back as the next zeta_prev: (references, iterations)."""
    prev, zs, its = alloc.hover_zeta(), [], []
    for tau in taus:
        r = alloc.allocate(tau, prev)
        assert r.status == AllocationStatus.CONVERGED
        prev = r.zeta
        zs.append(r.zeta)
        its.append(r.iterations)
    return np.array(zs), np.array(its)


@pytest.mark.parametrize("engine", ["python", "native"])
@pytest.mark.parametrize("yaw", [None, 0.05])
def test_the_predicted_start_saves_iterations_and_keeps_the_answer(engine, yaw) -> None:
    taus = circle24(800)
    on = SQPAllocator(P, B, yaw=yaw, engine=engine)
    off = SQPAllocator(P, B, yaw=yaw, settings=SQPSettings(predicted_start=False), engine=engine)
    z_on, it_on = closed_loop(on, taus)
    z_off, it_off = closed_loop(off, taus)
    # Measured over these 800 samples: 1.08 vs 1.87 iterations (free yaw), 1.02 vs 1.82 (fixed).
    assert it_on.mean() < 1.2 < 1.6 < it_off.mean()
    # Both are converged KKT points of the same problems: they differ by the tolerance only.
    assert np.abs(z_on - z_off).max() < 1e-5


def test_both_engines_predict_the_same_way() -> None:
    taus = circle24(600)
    z_py, it_py = closed_loop(SQPAllocator(P, B, engine="python"), taus)
    z_na, it_na = closed_loop(SQPAllocator(P, B, engine="native"), taus)
    np.testing.assert_array_equal(it_na, it_py)
    np.testing.assert_allclose(z_na, z_py, atol=1e-12)


@pytest.mark.parametrize("engine", ["python", "native"])
def test_no_prediction_unless_zeta_prev_is_the_last_answer(engine) -> None:
    """An open-loop caller (zeta_prev not the last answer), a reset, or invalid input in
    between: the start is zeta_prev, exactly as with the prediction off."""
    taus = circle24(40)
    on = SQPAllocator(P, B, engine=engine, on_invalid="hold")
    off = SQPAllocator(P, B, settings=SQPSettings(predicted_start=False), engine=engine)
    prev = on.hover_zeta()
    for k, tau in enumerate(taus):
        fed = prev + 1e-6 if k % 2 else prev  # odd samples: not the last answer
        if k == 20:
            on.reset()
            off.reset()
        if k == 30:
            assert on.allocate(np.array([np.nan, 0.0, 0.0]), prev).status == (
                AllocationStatus.INVALID_INPUT
            )
        a, c = on.allocate(tau, fed), off.allocate(tau, fed)
        if k % 2 or k in (0, 20, 30):
            assert a.function_evaluations == c.function_evaluations, k
            np.testing.assert_array_equal(a.zeta, c.zeta)
        else:  # the prediction costs one evaluation of B
            assert a.function_evaluations <= c.function_evaluations + 1
        prev = a.zeta


@pytest.mark.parametrize("engine", ["python", "native"])
def test_a_zero_budget_never_returns_a_point_worse_than_the_start(engine) -> None:
    """With the deadline already past, the answer is the predicted start when its objective is
    lower than the start point's (status deadline, not fallback), inside the box."""
    taus = circle24(30)
    alloc = SQPAllocator(P, B, engine=engine)
    prev = alloc.hover_zeta()
    for tau in taus[:29]:
        prev = alloc.allocate(tau, prev).zeta
    r = alloc.allocate(taus[29], prev, budget=0.0)
    assert r.status == AllocationStatus.DEADLINE and r.iterations == 0
    lo, hi = np.maximum(B.lower, prev - B.rate), np.minimum(B.upper, prev + B.rate)
    assert np.all(r.zeta >= lo) and np.all(r.zeta <= hi)
    # Lower f than the start point, whose tie-break is 0: so a lower residual too.
    start_residual = np.linalg.norm(taus[29] - virtual_control(np.clip(prev, lo, hi), P))
    assert r.residual < start_residual


@pytest.mark.parametrize("engine", ["python", "native"])
def test_the_last_answer_rounded_in_the_last_bit_still_predicts(engine) -> None:
    """Another engine's answer to the same problem can differ in the last bits: it still
    counts as the last answer, so replaying one engine's closed loop through the other takes the
    same predicted starts."""
    taus = circle24(20)
    exact = SQPAllocator(P, B, engine=engine)
    rounded = SQPAllocator(P, B, engine=engine)
    prev_e = prev_r = exact.hover_zeta()
    for tau in taus:
        a = exact.allocate(tau, prev_e)
        c = rounded.allocate(tau, prev_r)
        assert c.function_evaluations == a.function_evaluations  # the same starts taken
        # A last-bit change of zeta_prev moves the converged answer by far less than 1e-6.
        np.testing.assert_allclose(c.zeta, a.zeta, rtol=0, atol=1e-8)
        prev_e, prev_r = a.zeta, np.nextafter(c.zeta, np.inf)
