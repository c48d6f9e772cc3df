"""Summary statistics shared by the timing reports (loop statistics, simulation metrics)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def percentile_summary(values: NDArray[np.float64]) -> dict[str, float]:
    """``{"p50", "p99", "max"}`` of ``values`` (NaN for none): the statistics every timing
    report here uses."""
    if values.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    p50, p99 = np.percentile(values, [50, 99])  # one partial sort for both
    return {"p50": float(p50), "p99": float(p99), "max": float(values.max())}
