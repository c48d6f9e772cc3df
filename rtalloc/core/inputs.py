"""Checks of the arrays that cross the allocator's public boundary."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Largest desired acceleration accepted [m/s^2] (about 100,000 g). Beyond it the products in
#: eq 10 and in ``||tau - B||^2`` overflow double precision (``|tau| >= 1e154`` gave an infinite
#: residual), and no vehicle can ask for it: such input is handled like non-finite input.
MAX_ACCELERATION = 1.0e6


def as_vector(value: ArrayLike, size: int, name: str) -> NDArray[np.float64]:
    """``value`` as a float64 array of shape ``(size,)``; ``ValueError`` on any other shape and
    on anything that is not real numbers (complex, strings, objects)."""
    raw = np.asarray(value)
    if raw.dtype.kind not in "biuf":
        raise ValueError(f"{name} must hold real numbers, got dtype {raw.dtype}")
    arr = raw.astype(np.float64, copy=False)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


def is_acceleration(values: Sequence[float]) -> bool:
    """True when every entry is finite and within :data:`MAX_ACCELERATION`."""
    return all(-MAX_ACCELERATION <= v <= MAX_ACCELERATION for v in values)


def is_finite_vector(arr: NDArray[np.float64]) -> bool:
    """True when every entry is finite (no NaN, no +-Inf)."""
    return bool(np.isfinite(arr).all())


def require_finite(arr: NDArray[np.float64], name: str) -> None:
    """``ValueError`` naming ``name`` when ``arr`` holds NaN or Inf."""
    if not is_finite_vector(arr):
        raise ValueError(f"{name} must be finite, got {arr}")
