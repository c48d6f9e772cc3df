"""Closed form (eqs 22-24, general fixed-yaw form) and its saturated variant."""

from __future__ import annotations

import numpy as np
import pytest

from rtalloc import AllocationBounds, AnalyticAllocator, QuadParams, virtual_control
from rtalloc.core.bounds import per_sample_box


@pytest.mark.parametrize("yaw_deg", [0.0, 3.5, -7.0, 45.0, 120.0, -179.0])
def test_closed_form_is_exact_for_any_fixed_yaw(yaw_deg: float, params: QuadParams) -> None:
    alloc = AnalyticAllocator(params, yaw=np.deg2rad(yaw_deg))
    rng = np.random.default_rng(int(yaw_deg * 10) % 1000)
    for _ in range(500):
        tau = rng.normal(size=3) * 6.0
        r = alloc.allocate(tau)
        assert r.zeta[2] == pytest.approx(np.deg2rad(yaw_deg))
        np.testing.assert_allclose(virtual_control(r.zeta, params), tau, atol=1e-9)
        assert r.status == "converged" and r.residual < 1e-9


def test_same_thrust_direction_as_paper_formulas_at_zero_yaw(params: QuadParams) -> None:
    # Eqs 22-24 as printed (per unit mass): U1 = |mu + g e3|, theta = -asin(mu_x/U1),
    # phi = asin(mu_y/(U1 cos theta)). They use another rotation order and signs, so the angles
    # differ, but both must point the thrust along mu + g e3 with the same magnitude.
    mu = np.array([0.8, -0.5, 0.3])
    u = np.linalg.norm(mu + np.array([0.0, 0.0, params.g]))
    theta_p = -np.arcsin(mu[0] / u)
    phi_p = np.arcsin(mu[1] / (u * np.cos(theta_p)))
    paper_direction_xy = np.array([-np.sin(theta_p), np.sin(phi_p) * np.cos(theta_p)])
    r = AnalyticAllocator(params, yaw=0.0).allocate(mu)
    phi, theta = r.zeta[0], r.zeta[1]
    ours_xy = np.array([np.sin(theta) * np.cos(phi), -np.sin(phi)])
    assert r.zeta[3] == pytest.approx(params.mass * u)
    np.testing.assert_allclose(ours_xy, paper_direction_xy, atol=1e-12)
    np.testing.assert_allclose(paper_direction_xy, mu[:2] / u, atol=1e-12)


def test_free_fall_command_gives_level_zero_thrust(params: QuadParams) -> None:
    r = AnalyticAllocator(params, yaw=0.1).allocate([0.0, 0.0, -params.g])
    np.testing.assert_allclose(r.zeta, [0.0, 0.0, 0.1, 0.0])


def test_saturated_variant_stays_in_box(params: QuadParams, bounds: AllocationBounds) -> None:
    alloc = AnalyticAllocator(params, yaw=np.deg2rad(3.5), bounds=bounds)
    rng = np.random.default_rng(3)
    prev = np.array([0.0, 0.0, np.deg2rad(3.5), params.hover_thrust])
    lo, hi = np.empty(4), np.empty(4)
    saturated = 0
    for _ in range(300):
        tau = rng.normal(size=3) * 8.0
        r = alloc.allocate(tau, prev)
        per_sample_box(bounds, prev, lo, hi)
        lo[2] = hi[2] = np.deg2rad(3.5)
        assert np.all(r.zeta >= lo) and np.all(r.zeta <= hi)
        saturated += r.status == "saturated"
        prev = r.zeta
    assert saturated > 50  # the case is meant to saturate often


def test_fixed_yaw_outside_bounds_rejected(params: QuadParams, bounds: AllocationBounds) -> None:
    with pytest.raises(ValueError, match="yaw"):
        AnalyticAllocator(params, yaw=0.5, bounds=bounds)


def test_bad_input(params: QuadParams, bounds: AllocationBounds) -> None:
    alloc = AnalyticAllocator(params)
    with pytest.raises(ValueError, match="tau"):
        alloc.allocate([1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        alloc.allocate([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="zeta_prev"):
        AnalyticAllocator(params, bounds=bounds).allocate([0.0, 0.0, 0.0])
