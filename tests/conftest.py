"""Shared fixtures: default vehicle, Table II bounds and a few reference cases."""

from __future__ import annotations

import numpy as np
import pytest
from bridge_rig import rig  # noqa: F401  (the process-level bridge fixture)

from rtalloc import AllocationBounds, QuadParams


@pytest.fixture(scope="session")
def params() -> QuadParams:
    return QuadParams()


@pytest.fixture(scope="session")
def bounds() -> AllocationBounds:
    return AllocationBounds.paper()


@pytest.fixture(scope="session")
def hover(params: QuadParams) -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, params.hover_thrust])
