"""The valley of exact solutions with free yaw (rtalloc.core.valley) and the SQP's jump to it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings, virtual_control
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.result import AllocationStatus
from rtalloc.core.valley import valley_point

P = QuadParams()
B = AllocationBounds.paper()
G2 = P.g**2
W = [1e-8 * G2, 1e-8 * G2, 1e-8 * G2, 1e-8 / P.mass**2]


def tie_break(z: np.ndarray, z0: np.ndarray) -> float:
    d = z - z0
    return float(np.dot(W, d * d))


def dense_valley_minimum(tau, z0, lo, hi, n: int = 20_001) -> float:
    """The smallest tie-break over a dense scan of the valley inside the box (inf: none),
    computed with numpy, independently of valley_point."""
    a = np.array([tau[0], tau[1], tau[2] + P.g])
    norm = float(np.linalg.norm(a))
    u = a / norm
    if not (a[2] > 0.0 and lo[3] <= P.mass * norm <= hi[3]):
        return math.inf
    psi = np.linspace(lo[2], hi[2], n)
    phi = np.arcsin(np.clip(np.sin(psi) * u[0] - np.cos(psi) * u[1], -1.0, 1.0))
    theta = np.arctan2(np.cos(psi) * u[0] + np.sin(psi) * u[1], u[2])
    inside = (phi >= lo[0]) & (phi <= hi[0]) & (theta >= lo[1]) & (theta <= hi[1])
    if not inside.any():
        return math.inf
    d = np.stack([phi - z0[0], theta - z0[1], psi - z0[2]])
    cost = (
        W[0] * d[0] ** 2 + W[1] * d[1] ** 2 + W[2] * d[2] ** 2 + W[3] * (P.mass * norm - z0[3]) ** 2
    )
    return float(cost[inside].min())


def test_valley_point_is_exact_inside_the_box_and_minimises_the_tie_break() -> None:
    rng = np.random.default_rng(4)
    found = 0
    for _ in range(1500):
        tau = rng.uniform([-4, -4, -4], [4, 4, 4])
        prev = rng.uniform(B.lower, B.upper)
        # Mostly a thrust the rate box can reach, so that the valley is often in the box.
        prev[3] = P.mass * math.hypot(tau[0], tau[1], tau[2] + P.g) + rng.uniform(-12.0, 12.0)
        lo, hi = np.empty(4), np.empty(4)
        per_sample_box(B, prev, lo, hi)
        z0 = np.clip(prev, lo, hi)
        z = valley_point(
            tuple(tau), z0.tolist(), lo.tolist(), hi.tolist(), W, 0.0, 0.0, P.mass, P.g
        )
        dense = dense_valley_minimum(tau, z0, lo, hi)
        if z is None:
            assert dense == math.inf  # no point of the valley in the box
            continue
        found += 1
        zv = np.array(z)
        assert np.all(zv >= lo) and np.all(zv <= hi)
        np.testing.assert_allclose(virtual_control(zv, P), tau, atol=1e-12)
        # At least as good as the dense scan (up to the scan's own spacing).
        assert tie_break(zv, z0) <= dense * (1 + 1e-9) + 1e-20
    assert found >= 100, found


@pytest.mark.parametrize(
    "tau, lo, hi",
    [
        ((0.0, 0.0, -12.0), [-0.3, -0.3, -0.1, 0.0], [0.3, 0.3, 0.1, 20.0]),  # free fall demanded
        ((1.0, 0.0, 0.0), [-0.3, -0.3, -0.1, 0.0], [0.3, 0.3, 0.1, 1.0]),  # thrust out of the box
        ((9.0, 9.0, 0.0), [-0.3, -0.3, -0.1, 0.0], [0.3, 0.3, 0.1, 20.0]),  # tilt out of the box
        ((1.0, 0.0, 0.0), [-0.3, -0.3, 0.05, 0.0], [0.3, 0.3, 0.05, 20.0]),  # yaw box a point
    ],
)
def test_no_valley_point_where_the_valley_misses_the_box(tau, lo, hi) -> None:
    z0 = [0.0, 0.0, 0.0, 6.0]
    assert valley_point(tau, z0, lo, hi, W, 0.0, 0.0, P.mass, P.g) is None


def test_yaw_preference_moves_the_valley_point_toward_the_target() -> None:
    tau, lo, hi = (2.0, 1.0, 0.5), [-0.3, -0.3, -0.12, 0.0], [0.3, 0.3, 0.12, 20.0]
    z0 = [0.0, 0.0, -0.1, 6.0]
    plain = valley_point(tau, z0, lo, hi, W, 0.0, 0.1, P.mass, P.g)
    pulled = valley_point(tau, z0, lo, hi, W, 100 * W[2], 0.1, P.mass, P.g)
    assert plain is not None and pulled is not None
    assert abs(pulled[2] - 0.1) < abs(plain[2] - 0.1)


def _crawl_case() -> tuple[np.ndarray, np.ndarray]:
    """Random command 6870 of the 10,000 (seed 11): before the valley jump both engines crawled
    along the valley (3e-4 rad per iteration) and stopped at the evaluation limit."""
    rng = np.random.default_rng(11)
    taus = rng.uniform(-15.0, 15.0, (10_000, 3))
    prevs = rng.uniform(B.lower, B.upper, (10_000, 4))
    return taus[6870], prevs[6870]


@pytest.mark.parametrize("engine", ["python", "native"])
def test_the_crawl_converges_after_the_valley_jump(engine: str) -> None:
    tau, prev = _crawl_case()
    r = SQPAllocator(P, B, engine=engine).allocate(tau, prev)  # type: ignore[arg-type]
    assert r.status == AllocationStatus.CONVERGED and r.optimality <= 1e-6
    assert r.function_evaluations < 30  # was 100 (the limit), 66 iterations
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(B, prev, lo, hi)
    z0 = np.clip(prev, lo, hi)
    s = tau - virtual_control(r.zeta, P)
    f = 0.5 * float(s @ s) + 0.5 * tie_break(r.zeta, z0)
    # The best point of the valley (an independent dense scan) bounds the optimum from above.
    assert f <= 0.5 * dense_valley_minimum(tau, z0, lo, hi) + 1e-15


@pytest.mark.parametrize(
    "options",
    [{}, {"settings": SQPSettings.realtime()}, {"yaw_preference": 1e-3, "rate_smoothing": 1e-3}],
)
def test_both_engines_jump_the_same_way(options: dict) -> None:
    """On the random commands that reach the valley jump (8 iterations), the C and Python
    engines take the same iterations and evaluations and return the same reference."""
    rng = np.random.default_rng(3)
    taus = rng.uniform(-15.0, 15.0, (3000, 3))
    prevs = rng.uniform(B.lower, B.upper, (3000, 4))
    py = SQPAllocator(P, B, engine="python", **options)
    na = SQPAllocator(P, B, engine="native", **options)
    jumped = 0
    for tau, prev in zip(taus, prevs, strict=True):
        a, c = py.allocate(tau, prev), na.allocate(tau, prev)  # both keep their warm starts
        if a.iterations < 8:
            continue
        jumped += 1
        assert (c.status, c.iterations, c.function_evaluations) == (
            a.status,
            a.iterations,
            a.function_evaluations,
        )
        np.testing.assert_allclose(c.zeta, a.zeta, atol=1e-12)
    assert jumped >= 2, jumped
