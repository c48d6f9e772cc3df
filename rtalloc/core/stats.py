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
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }
