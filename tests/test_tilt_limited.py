"""The PX4-style tilt-limited allocator (rtalloc/core/tilt_limited.py), a Python strategy; its
compiled copy in the flight loop is held equal to it in tests/test_native_loop.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rtalloc import AllocationBounds, QuadParams, virtual_control
from rtalloc.core.analytic import ClosedFormAllocator
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.tilt_limited import TiltLimitedAllocator, horizontal_scale, inscribed_tilt

YAW = math.radians(3.5)
NO_RATE = AllocationBounds(
    AllocationBounds.paper().lower, AllocationBounds.paper().upper, np.full(4, np.inf)
)


def settled(alloc: TiltLimitedAllocator, tau: list[float]) -> np.ndarray:
    """zeta for tau with no rate limit in the way (the magnitude limits only)."""
    return alloc.allocate(tau, alloc.hover_zeta()).zeta


def tilt_of(zeta: np.ndarray) -> float:
    return math.acos(math.cos(zeta[0]) * math.cos(zeta[1]))


def test_inside_every_limit_it_is_the_exact_closed_form(params: QuadParams) -> None:
    alloc = TiltLimitedAllocator(params, NO_RATE, YAW)
    exact = ClosedFormAllocator(params, YAW)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(400):
        tau = rng.normal(size=3) * [1.0, 1.0, 2.0]
        z_exact = exact.allocate(tau).zeta
        if not NO_RATE.contains(z_exact) or tilt_of(z_exact) > alloc.tilt_max:
            continue
        r = alloc.allocate(tau, alloc.hover_zeta())
        assert r.status == "converged"
        np.testing.assert_array_equal(r.zeta, z_exact)
        checked += 1
    assert checked > 200


@pytest.mark.parametrize("direction_deg", [0.0, 30.0, 45.0, 90.0, 135.0, -60.0, 180.0])
def test_a_large_horizontal_demand_keeps_its_direction_and_the_vertical(
    params: QuadParams, direction_deg: float
) -> None:
    alloc = TiltLimitedAllocator(params, NO_RATE, YAW)
    d = math.radians(direction_deg)
    tau = [12.0 * math.cos(d), 12.0 * math.sin(d), 0.5]
    r = alloc.allocate(tau, alloc.hover_zeta())
    b = virtual_control(r.zeta, params)
    assert r.status == "saturated"
    assert b[2] == pytest.approx(tau[2], abs=1e-9)  # vertical priority
    # Horizontal achieved along the demand: parallel, same sense, shorter.
    cross = b[0] * tau[1] - b[1] * tau[0]
    assert abs(cross) < 1e-9 and b[0] * tau[0] + b[1] * tau[1] > 0.0
    assert math.hypot(b[0], b[1]) < 12.0
    assert tilt_of(r.zeta) == pytest.approx(alloc.tilt_max, abs=1e-9)
    assert NO_RATE.contains(r.zeta)


def test_the_diagonal_differs_from_per_axis_clipping(params: QuadParams) -> None:
    # Per-axis clipping turns a diagonal demand toward the axis that saturates less; the tilt
    # limit keeps it diagonal.
    tilt = TiltLimitedAllocator(params, NO_RATE, 0.0)
    tau = [8.0, 2.0, 0.0]
    b = virtual_control(settled(tilt, tau), params)
    assert math.atan2(b[1], b[0]) == pytest.approx(math.atan2(2.0, 8.0), abs=1e-9)


def test_a_wide_tilt_limit_is_cut_by_the_roll_pitch_box(params: QuadParams) -> None:
    # PX4's default tilt limit (45 deg) is wider than Table II's 14 deg box: the box binds and
    # the scale is the largest that keeps roll and pitch inside it.
    alloc = TiltLimitedAllocator(params, NO_RATE, YAW, tilt_max=math.radians(45.0))
    rng = np.random.default_rng(1)
    at_bound = 0
    for _ in range(300):
        tau = rng.normal(size=3) * [8.0, 8.0, 2.0]
        z = settled(alloc, tau)
        assert NO_RATE.contains(z, tol=1e-12)
        edge = max(abs(z[0]), abs(z[1]))
        at_bound += edge > math.radians(14.0) - 1e-9
    assert at_bound > 100


@given(
    st.floats(-30.0, 30.0),
    st.floats(-30.0, 30.0),
    st.floats(-12.0, 25.0),
    st.floats(-math.pi, math.pi),
    st.floats(0.05, 1.5),
)
# Found by hypothesis in CI: a demand whose square underflows (below 1e-154 m/s^2) read as no
# demand, so s = 1 kept it at a 90 deg tilt with no vertical force.
@example(0.0, 3.4541943390902566e-294, -10.0, 0.0, 1.0)
@example(1e-300, -1e-300, 25.0, 0.3, 0.2)  # at the thrust bound: no room for any tilt
@example(5e-324, 0.0, 0.0, 1.0, 0.5)
@settings(max_examples=300, deadline=None)
def test_the_scale_is_the_largest_that_holds_every_limit(
    ax: float, ay: float, tz: float, yaw: float, tilt_max: float
) -> None:
    params = QuadParams()
    lo, hi = NO_RATE.lower, NO_RATE.upper
    fmax = hi[3] / params.mass
    az = min(max(tz + params.g, 0.0), fmax)
    s = horizontal_scale(ax, ay, az, tilt_max, fmax, yaw, (lo[0], lo[1]), (hi[0], hi[1]))
    assert 0.0 <= s <= 1.0

    fx, fy = s * ax, s * ay
    norm = math.sqrt(fx * fx + fy * fy + az * az)
    sp, cp = math.sin(yaw), math.cos(yaw)
    phi = math.asin(max(-1.0, min(1.0, (sp * fx - cp * fy) / norm))) if norm > 0 else 0.0
    theta = math.atan2(cp * fx + sp * fy, az)
    tilt = math.atan2(math.hypot(fx, fy), az)
    tol = 1e-9
    # Every limit holds ...
    assert tilt <= tilt_max + tol and norm <= fmax * (1 + tol)
    assert lo[0] - tol <= phi <= hi[0] + tol and lo[1] - tol <= theta <= hi[1] + tol
    # ... and, each being monotone in s, one is active when the demand was cut.
    if s < 1.0:
        active = (
            az == 0.0  # no vertical force: no tilt at all
            or tilt >= tilt_max - tol
            or norm >= fmax * (1 - tol)
            or min(phi - lo[0], hi[0] - phi, theta - lo[1], hi[1] - theta) <= tol
        )
        assert active


def test_rate_limits_and_box_always_hold(params: QuadParams, bounds: AllocationBounds) -> None:
    alloc = TiltLimitedAllocator(params, bounds, YAW)
    rng = np.random.default_rng(3)
    prev = alloc.hover_zeta()
    lo, hi = np.empty(4), np.empty(4)
    saturated = 0
    for _ in range(500):
        tau = rng.normal(size=3) * 8.0
        r = alloc.allocate(tau, prev)
        per_sample_box(bounds, prev, lo, hi)
        lo[2] = hi[2] = YAW
        assert np.all(r.zeta >= lo) and np.all(r.zeta <= hi)
        assert np.all(np.isfinite(r.zeta))
        saturated += r.status == "saturated"
        prev = r.zeta
    assert saturated > 100


def test_free_fall_and_full_descent_give_level_zero_thrust(params: QuadParams) -> None:
    alloc = TiltLimitedAllocator(params, NO_RATE, YAW)
    for tau in ([0.0, 0.0, -params.g], [3.0, -4.0, -15.0]):
        np.testing.assert_array_equal(settled(alloc, tau), [0.0, 0.0, YAW, 0.0])


def test_defaults_and_bad_settings(params: QuadParams, bounds: AllocationBounds) -> None:
    assert inscribed_tilt(bounds) == pytest.approx(math.radians(14.0))
    assert TiltLimitedAllocator(params, bounds).name == "tilt-limited"
    for bad in (0.0, -0.1, math.pi / 2, math.nan, math.inf):
        with pytest.raises(ValueError, match="tilt_max"):
            TiltLimitedAllocator(params, bounds, tilt_max=bad)
    with pytest.raises(ValueError, match="needs AllocationBounds"):
        TiltLimitedAllocator(params, None)  # type: ignore[arg-type]


def test_invalid_input_holds_the_last_reference(params: QuadParams, bounds: AllocationBounds):
    alloc = TiltLimitedAllocator(params, bounds, YAW, on_invalid="hold")
    prev = alloc.hover_zeta()
    r = alloc.allocate([math.nan, 0.0, 0.0], prev)
    assert r.status == "invalid_input" and r.is_fallback
    np.testing.assert_array_equal(r.zeta, prev)
    with pytest.raises(ValueError):
        TiltLimitedAllocator(params, bounds, YAW).allocate([math.inf, 0.0, 0.0], prev)
