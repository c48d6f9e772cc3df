"""What every allocator shares: parameters, bounds, fixed or free yaw, the per-sample box,
input checks and the safe output for invalid input."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.core.allocation_model import evaluate_into
from rtalloc.core.bounds import AllocationBounds, per_sample_box_values
from rtalloc.core.inputs import (
    MAX_ACCELERATION,
    as_vector,
    is_acceleration,
    is_finite_vector,
    require_finite,
)
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult

InvalidInputPolicy = Literal["raise", "hold"]


class AllocatorBase(ABC):
    """The allocator contract and the state every allocator shares.

    Every allocator answers :meth:`allocate` with the same signature and has a :attr:`name`;
    an allocator that cannot use a deadline (the closed forms) accepts and ignores it, so a
    loop never needs to know which kind it holds.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters (mass and g enter eq 10).
    bounds : AllocationBounds or None
        Magnitude and per-sample rate bounds (eqs 7-8). ``None`` only for the unsaturated
        closed form.
    yaw : float or None
        Fixed yaw ``psi*`` [rad] (paper scenario 1), or ``None`` for yaw free inside its bounds
        (scenario 2). A fixed yaw is a parameter, not a decision variable: its rate limit does not
        apply and it must lie inside the yaw bounds.
    on_invalid : {"raise", "hold"}
        What invalid ``tau`` or ``zeta_prev`` does: not finite, or ``tau`` beyond
        :data:`~rtalloc.core.inputs.MAX_ACCELERATION` (1e6 m/s^2) per axis. ``"raise"`` (default):
        ``ValueError``. ``"hold"`` (for a running loop): return the safe output of
        :meth:`safe_zeta` with status ``"invalid_input"``. Wrong shapes and anything that is not
        real numbers (complex, strings, objects) always raise ``ValueError``.
    """

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds | None,
        yaw: float | None,
        on_invalid: InvalidInputPolicy = "raise",
    ) -> None:
        if on_invalid not in ("raise", "hold"):
            raise ValueError(f"on_invalid must be 'raise' or 'hold', got {on_invalid!r}")
        if yaw is not None:
            yaw = float(yaw)
            if not math.isfinite(yaw):
                raise ValueError(f"yaw must be finite, got {yaw}")
            if bounds is not None and not (bounds.lower[2] <= yaw <= bounds.upper[2]):
                raise ValueError(
                    f"fixed yaw {yaw} rad lies outside the yaw bounds "
                    f"[{bounds.lower[2]}, {bounds.upper[2]}]"
                )
        self.params = params
        self.bounds = bounds
        self.yaw = yaw
        self.on_invalid: InvalidInputPolicy = on_invalid
        self._mass = params.mass
        self._g = params.g
        if bounds is not None:
            self._lower: list[float] = bounds.lower.tolist()
            self._upper: list[float] = bounds.upper.tolist()
            self._rate: list[float] = bounds.rate.tolist()
        # Per-sample box and scratch buffers, reused on every call.
        self._lo = np.empty(4)
        self._hi = np.empty(4)
        self._B = np.empty(3)
        self._J = np.empty((3, 4))

    @property
    @abstractmethod
    def name(self) -> str:
        """Short method name used in outputs (``analytic``, ``sqp-osqp-exact``, ...)."""

    @abstractmethod
    def allocate(
        self,
        tau: ArrayLike,
        zeta_prev: ArrayLike | None = None,
        *,
        deadline: float | None = None,
        budget: float | None = None,
    ) -> AllocationResult:
        """``zeta = [phi, theta, psi, U1]`` for the desired acceleration ``tau`` (z up).

        ``zeta_prev`` is the previous reference (the rate limits of eq 8 are around it);
        ``deadline`` (absolute, on the allocator's clock) and ``budget`` (seconds from now) bound
        the time an iterative allocator may take. ``zeta`` is always finite and inside the
        per-sample box.
        """

    def reset(self) -> None:  # noqa: B027 - a hook with a do-nothing default, not abstract
        """Forget any warm-start state (an SQP's); the closed forms keep none."""

    # -- boundary -------------------------------------------------------------------------------
    def _check_inputs(
        self, tau: ArrayLike, zeta_prev: ArrayLike | None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None, bool]:
        """Shapes always checked; returns ``(tau, zeta_prev, valid)``."""
        tau_arr = as_vector(tau, 3, "tau")
        prev = None if zeta_prev is None else as_vector(zeta_prev, 4, "zeta_prev")
        # Comparisons on a list are cheaper than numpy reductions for 3-4 entries; NaN fails
        # every comparison, so is_acceleration also rejects it.
        valid = is_acceleration(tau_arr.tolist()) and (
            prev is None or all(map(math.isfinite, prev.tolist()))
        )
        if not valid and self.on_invalid == "raise":
            require_finite(tau_arr, "tau")
            if prev is not None:
                require_finite(prev, "zeta_prev")
            raise ValueError(
                f"tau must lie within +-{MAX_ACCELERATION:g} m/s^2 per axis, got {tau_arr}"
            )
        return tau_arr, prev, valid

    def hover_zeta(self) -> NDArray[np.float64]:
        """Level attitude at hover thrust (yaw ``psi*`` or 0), inside the magnitude bounds."""
        z = np.array([0.0, 0.0, 0.0 if self.yaw is None else self.yaw, self.params.hover_thrust])
        if self.bounds is not None:
            np.clip(z, self.bounds.lower, self.bounds.upper, out=z)
        return z

    def safe_zeta(self, zeta_prev: NDArray[np.float64] | None) -> tuple[NDArray[np.float64], bool]:
        """The documented safe output for invalid input: ``zeta_prev`` projected onto this
        sample's box when it is finite (hold the last reference), else :meth:`hover_zeta`.
        Returns ``(zeta, box_relaxed)``."""
        if zeta_prev is None or not is_finite_vector(zeta_prev):
            return self.hover_zeta(), False
        if self.bounds is None:
            return zeta_prev.copy(), False
        relaxed = self._box(zeta_prev)
        return np.clip(zeta_prev, self._lo, self._hi), relaxed

    # -- problem pieces -------------------------------------------------------------------------
    def _box_values(self, zeta_prev: list[float]) -> tuple[list[float], list[float], bool]:
        """This sample's box ``(lo, hi, relaxed)`` as plain floats (fixed yaw: a point)."""
        lo, hi, relaxed = per_sample_box_values(self._lower, self._upper, self._rate, zeta_prev)
        if self.yaw is not None:
            lo[2] = hi[2] = self.yaw
        return lo, hi, relaxed

    def _box(self, zeta_prev: NDArray[np.float64]) -> bool:
        """Fill ``self._lo``/``self._hi`` with this sample's box; True if the rate was relaxed."""
        lo, hi, relaxed = self._box_values(zeta_prev.tolist())
        self._lo[:] = lo
        self._hi[:] = hi
        return relaxed

    def residual_of(self, tau: NDArray[np.float64], zeta: NDArray[np.float64]) -> float:
        """``||tau - B(zeta)||`` (eqs 4-6)."""
        evaluate_into(zeta, self._mass, self._g, self._B, None)
        d0, d1, d2 = tau[0] - self._B[0], tau[1] - self._B[1], tau[2] - self._B[2]
        return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


def box_optimality(
    zeta: NDArray[np.float64],
    grad: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> float:
    """First-order optimality of ``min f`` over the box ``lo <= zeta <= hi``:
    ``||zeta - clip(zeta - grad, lo, hi)||_inf``.

    Zero exactly at a KKT point: each component either has zero gradient, or sits at a bound
    with the gradient pointing out of the box (a non-negative multiplier).
    """
    worst = 0.0
    for j in range(4):
        z = float(zeta[j])
        step = z - float(grad[j])
        lo_j, hi_j = float(lo[j]), float(hi[j])
        proj = lo_j if step < lo_j else (hi_j if step > hi_j else step)
        gap = abs(z - proj)
        if gap > worst:
            worst = gap
    return worst
