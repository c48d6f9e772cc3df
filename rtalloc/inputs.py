"""Checks of the arrays that cross the allocator's public boundary."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def as_vector(value: ArrayLike, size: int, name: str) -> NDArray[np.float64]:
    """``value`` as a float64 array of shape ``(size,)``; ``ValueError`` on any other shape."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


def is_finite_vector(arr: NDArray[np.float64]) -> bool:
    """True when every entry is finite (no NaN, no +-Inf)."""
    return bool(np.isfinite(arr).all())


def require_finite(arr: NDArray[np.float64], name: str) -> None:
    """``ValueError`` naming ``name`` when ``arr`` holds NaN or Inf."""
    if not is_finite_vector(arr):
        raise ValueError(f"{name} must be finite, got {arr}")
