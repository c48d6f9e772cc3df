"""Magnitude and rate bounds on the allocated references (eqs 7-8, Table II).

The optimiser's variable is ``zeta = [phi, theta, psi, U1]`` (eq 5) in rad, rad, rad, N.
Eq 7 bounds its magnitude, eq 8 bounds its change from one control sample to the next. Both are
boxes, so per sample they combine into one box (see :func:`per_sample_box`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Sample period [s] that Table II's "per sample" rate limits are taken to refer to. The paper does
#: not state it; 0.01 s (a 100 Hz outer loop) is the usual rate of a position loop and gives
#: 850 deg/s and 1000 N/s, which do not bind in normal flight but do in aggressive steps.
PAPER_SAMPLE_TIME = 0.01


def _vector4(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (4,):
        raise ValueError(f"{name} must have 4 entries [phi, theta, psi, U1], got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class AllocationBounds:
    """Box and per-sample rate bounds on ``zeta = [phi, theta, psi, U1]``.

    Attributes
    ----------
    lower, upper : ndarray, shape (4,)
        ``zeta_min`` and ``zeta_max`` of eq 7, in rad, rad, rad, N. Finite, ``lower <= upper``;
        roll and pitch inside (-pi/2, pi/2), U1 >= 0.
    rate : ndarray, shape (4,)
        ``C`` of eq 8: the largest allowed ``|zeta_k - zeta_{k-1}|`` per control sample
        (rad/sample, N/sample). Non-negative; ``inf`` disables a rate limit.
    sample_time : float
        The control period [s] that ``rate`` refers to. :meth:`rescaled` converts the bounds to
        another period with the same limits per second.
    """

    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    rate: NDArray[np.float64]
    sample_time: float = PAPER_SAMPLE_TIME

    def __post_init__(self) -> None:
        lower = _vector4("lower", self.lower)
        upper = _vector4("upper", self.upper)
        rate = _vector4("rate", self.rate)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "rate", rate)
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError("AllocationBounds lower and upper must be finite")
        if np.any(lower > upper):
            raise ValueError(f"AllocationBounds needs lower <= upper, got {lower} > {upper}")
        if np.any(np.isnan(rate)) or np.any(rate < 0.0):
            raise ValueError(f"AllocationBounds rate must be >= 0 (inf allowed), got {rate}")
        half_pi = 0.5 * math.pi
        if np.any(np.abs(lower[:2]) >= half_pi) or np.any(np.abs(upper[:2]) >= half_pi):
            raise ValueError("roll and pitch bounds must lie strictly inside (-pi/2, pi/2)")
        if lower[3] < 0.0:
            raise ValueError(f"U1 lower bound must be >= 0 N (rotors cannot push), got {lower[3]}")
        if not (math.isfinite(self.sample_time) and self.sample_time > 0.0):
            raise ValueError(f"sample_time must be finite and > 0, got {self.sample_time!r}")

    @classmethod
    def paper(cls, sample_time: float = PAPER_SAMPLE_TIME) -> AllocationBounds:
        """Table II of the paper: +-14 deg roll and pitch, +-7 deg yaw, U1 in [0, 20] N, and
        per-sample rates 8.5, 8.5, 5.5 deg and 10 N, at ``sample_time`` (default 0.01 s)."""
        deg = math.pi / 180.0
        return cls(
            lower=np.array([-14.0 * deg, -14.0 * deg, -7.0 * deg, 0.0]),
            upper=np.array([14.0 * deg, 14.0 * deg, 7.0 * deg, 20.0]),
            rate=np.array([8.5 * deg, 8.5 * deg, 5.5 * deg, 10.0]),
            sample_time=sample_time,
        )

    def rescaled(self, sample_time: float) -> AllocationBounds:
        """The same bounds for another control period: rates per second stay equal."""
        return AllocationBounds(
            self.lower, self.upper, self.rate * (sample_time / self.sample_time), sample_time
        )

    def contains(self, zeta: ArrayLike, tol: float = 0.0) -> bool:
        """True when ``zeta`` satisfies eq 7 to within ``tol``."""
        z = np.asarray(zeta, dtype=np.float64)
        return bool(np.all(z >= self.lower - tol) and np.all(z <= self.upper + tol))


def per_sample_box_values(
    lower: list[float], upper: list[float], rate: list[float], zeta_prev: list[float]
) -> tuple[list[float], list[float], bool]:
    """Plain-float core of :func:`per_sample_box`: ``(lo, hi, relaxed)``."""
    lo = [0.0] * 4
    hi = [0.0] * 4
    relaxed = False
    for j in range(4):
        # Comparisons, not min/max calls: this runs on every allocation.
        p, r, lw, up = zeta_prev[j], rate[j], lower[j], upper[j]
        a = p - r
        if a < lw:
            a = lw
        b = p + r
        if b > up:
            b = up
        if not a <= b:
            # zeta_prev is more than one rate step outside the bounds: the magnitude bound
            # nearest to it wins and the rate limit is relaxed for this component.
            a = b = lw if p < lw else (up if p > up else p)
            relaxed = True
        lo[j] = a
        hi[j] = b
    return lo, hi, relaxed


def per_sample_box(
    bounds: AllocationBounds,
    zeta_prev: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> bool:
    """Write the feasible box of one sample into ``lo`` and ``hi``; return True if relaxed.

    Eqs 7 and 8 together give, per component,
    ``max(lower, zeta_prev - rate) <= zeta <= min(upper, zeta_prev + rate)``.

    If ``zeta_prev`` lies more than one rate step outside ``[lower, upper]`` (start-up, or bounds
    changed in flight) that interval is empty. The magnitude bounds are the vehicle's envelope and
    always win: such a component's box collapses to the bound nearest to ``zeta_prev``, which is
    the feasible point closest to what the rate limit allows, and the function returns True so
    that callers can flag the rate relaxation. The box is therefore never empty and always inside
    ``[lower, upper]``.
    """
    lo_v, hi_v, relaxed = per_sample_box_values(
        bounds.lower.tolist(), bounds.upper.tolist(), bounds.rate.tolist(), zeta_prev.tolist()
    )
    lo[:] = lo_v
    hi[:] = hi_v
    return relaxed
