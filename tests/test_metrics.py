"""rtalloc.sim.metrics against the plain numpy expressions of each number, on a flown log (the
compiled loop, a disturbed flight of the saturated closed form) and on a short Python-loop log."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams
from rtalloc.core.stats import percentile_summary
from rtalloc.sim.disturbances import Disturbances, Gust
from rtalloc.sim.metrics import bound_violations, compute_metrics, smoothness, status_counts
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.simulation import simulate
from rtalloc.sim.trajectory import ScaledTrajectory, paper_trajectory

P = QuadParams()
B = AllocationBounds.paper()


@pytest.fixture(scope="module", params=["native", "python"])
def log(request):
    duration = 30.0 if request.param == "native" else 8.0
    d = Disturbances(wind_mean=(3.0, 0.0, 0.0), gusts=(Gust(4.0, 2.0, (0.0, 4.0, 0.0)),), seed=3)
    alloc = make_allocator("analytic-saturated", P, B)
    fast = ScaledTrajectory(paper_trajectory(), 2.0)  # saturates: several statuses
    return simulate(alloc, fast, P, duration=duration, disturbances=d, engine=request.param)


def test_metrics_are_the_plain_numpy_expressions(log) -> None:
    m = compute_metrics(log, B)
    err = log["position_ref"] - log["position"]
    zeta = log["zeta"]
    steps = np.abs(np.diff(zeta, axis=0))
    np.testing.assert_allclose(m.rms_position_error_m, np.sqrt(np.mean(err**2, axis=0)), rtol=1e-12)
    assert m.max_abs_position_error_m == np.max(np.abs(err), axis=0).tolist()
    assert m.rms_position_error_norm_m == pytest.approx(
        math.sqrt(np.mean(np.sum(err**2, axis=1))), rel=1e-12
    )
    assert m.max_abs_reference_angle_deg == pytest.approx(
        np.rad2deg(np.max(np.abs(zeta[:, :3]), axis=0)).tolist(), rel=1e-15
    )
    assert m.max_abs_reference_rate_deg_per_sample == pytest.approx(
        np.rad2deg(steps[:, :3].max(axis=0)).tolist(), rel=1e-15
    )
    names, counts = np.unique(log["status"], return_counts=True)
    assert m.status_counts == {str(s): int(c) for s, c in zip(names, counts, strict=True)}
    assert len(m.status_counts) >= 2  # the test saw more than one status
    tv = smoothness(log["t"], zeta[:, :3])
    d = np.abs(np.diff(np.rad2deg(zeta[:, :3]), axis=0))
    np.testing.assert_allclose(tv["total_variation_deg"], d.sum(axis=0), rtol=1e-12)
    assert tv["max_step_deg"] == d.max(axis=0).tolist()


def test_bound_violations_count_rows_with_any_component_out() -> None:
    z = np.zeros((6, 4))
    z[:, 3] = 8.0
    z[1, 0] = B.upper[0] + 0.1  # outside, and a step too big into and out of it
    z[4, 3] = B.upper[3] + 1.0
    z[4, 1] = B.lower[1] - 1.0  # two components out in one row count once
    outside, over = bound_violations(z, B)
    expect_out = ((z < B.lower - 1e-9) | (z > B.upper + 1e-9)).any(axis=1).sum()
    expect_over = (np.abs(np.diff(z, axis=0)) > B.rate + 1e-9).any(axis=1).sum()
    assert (outside, over) == (expect_out, expect_over) == (2, 4)


def test_status_counts_over_runs_equal_a_sort() -> None:
    rng = np.random.default_rng(4)
    s = np.array(["b", "a", "c", "aa"], dtype="<U24")[rng.integers(0, 4, 500)]
    names, counts = np.unique(s, return_counts=True)
    assert status_counts(s) == {str(a): int(c) for a, c in zip(names, counts, strict=True)}
    assert list(status_counts(s)) == sorted(status_counts(s))
    assert status_counts(np.array([], dtype="<U24")) == {}


def test_percentile_summary_is_numpy_percentile() -> None:
    v = np.random.default_rng(5).exponential(size=1001)
    got = percentile_summary(v)
    assert got == {"p50": np.percentile(v, 50), "p99": np.percentile(v, 99), "max": v.max()}
    assert all(math.isnan(x) for x in percentile_summary(np.array([])).values())
