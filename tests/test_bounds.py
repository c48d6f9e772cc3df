"""Per-sample box of eqs 7-8 and AllocationBounds validation."""

from __future__ import annotations

import numpy as np
import pytest

from rtalloc import AllocationBounds, per_sample_box


def _box(b: AllocationBounds, prev: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    lo, hi = np.empty(4), np.empty(4)
    relaxed = per_sample_box(b, prev, lo, hi)
    return lo, hi, relaxed


def test_paper_bounds_are_table_ii(bounds: AllocationBounds) -> None:
    np.testing.assert_allclose(np.rad2deg(bounds.upper[:3]), [14, 14, 7])
    np.testing.assert_allclose(np.rad2deg(bounds.lower[:3]), [-14, -14, -7])
    np.testing.assert_allclose(np.rad2deg(bounds.rate[:3]), [8.5, 8.5, 5.5])
    assert bounds.lower[3] == 0.0 and bounds.upper[3] == 20.0 and bounds.rate[3] == 10.0
    assert bounds.sample_time == 0.01


def test_box_combines_magnitude_and_rate(bounds: AllocationBounds) -> None:
    prev = np.array([0.2, 0.0, 0.0, 15.0])
    lo, hi, relaxed = _box(bounds, prev)
    assert not relaxed
    np.testing.assert_allclose(lo, [0.2 - bounds.rate[0], -bounds.rate[1], -bounds.rate[2], 5.0])
    np.testing.assert_allclose(hi, [bounds.upper[0], bounds.rate[1], bounds.rate[2], 20.0])


def test_prev_far_outside_bounds_gives_nonempty_box_at_nearest_bound(
    bounds: AllocationBounds,
) -> None:
    prev = np.array([1.0, -1.0, 0.0, 50.0])  # roll, pitch and U1 far outside
    lo, hi, relaxed = _box(bounds, prev)
    assert relaxed
    assert np.all(lo <= hi)
    np.testing.assert_allclose(lo[[0, 1, 3]], [bounds.upper[0], bounds.lower[1], 20.0])
    np.testing.assert_allclose(hi[[0, 1, 3]], [bounds.upper[0], bounds.lower[1], 20.0])
    assert np.all(lo >= bounds.lower) and np.all(hi <= bounds.upper)


def test_prev_slightly_outside_keeps_rate_box(bounds: AllocationBounds) -> None:
    prev = np.array([bounds.upper[0] + 0.5 * bounds.rate[0], 0.0, 0.0, 6.0])
    lo, hi, relaxed = _box(bounds, prev)
    assert not relaxed
    assert lo[0] == pytest.approx(prev[0] - bounds.rate[0]) and hi[0] == bounds.upper[0]


def test_rescaled_keeps_rate_per_second(bounds: AllocationBounds) -> None:
    fast = bounds.rescaled(0.002)
    np.testing.assert_allclose(fast.rate / fast.sample_time, bounds.rate / bounds.sample_time)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lower": [0.1, 0, 0, 0], "upper": [0.0, 1, 1, 1], "rate": [1, 1, 1, 1]}, "lower <="),
        ({"lower": [0, 0, 0, 0], "upper": [1, 1, 1, 1], "rate": [1, -1, 1, 1]}, "rate"),
        ({"lower": [0, 0, 0, 0], "upper": [1, 1, 1, 1], "rate": [1, np.nan, 1, 1]}, "rate"),
        ({"lower": [0, 0, 0, 0], "upper": [2, 1, 1, 1], "rate": [1, 1, 1, 1]}, "pi/2"),
        ({"lower": [0, 0, 0, -1], "upper": [1, 1, 1, 1], "rate": [1, 1, 1, 1]}, "U1"),
        ({"lower": [0, 0, 0], "upper": [1, 1, 1, 1], "rate": [1, 1, 1, 1]}, "4 entries"),
        ({"lower": [0, 0, 0, np.inf], "upper": [1, 1, 1, 1], "rate": [1, 1, 1, 1]}, "finite"),
    ],
)
def test_invalid_bounds_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AllocationBounds(**kwargs)


def test_bounds_arrays_are_read_only(bounds: AllocationBounds) -> None:
    with pytest.raises(ValueError):
        bounds.lower[0] = 1.0
