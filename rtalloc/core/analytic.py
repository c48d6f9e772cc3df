"""Closed-form reference attitude and thrust (eqs 22-24): :class:`ClosedFormAllocator` (exact)
and :class:`SaturatedClosedFormAllocator` (clipped to the bounds afterwards).

The paper prints (with world z up and a yaw of zero)::

    U1 = sqrt(mu_X^2 + mu_Y^2 + (mu_Z + g)^2)            (22, per unit mass)
    theta_r = -arcsin(mu_X / U1)                         (23)
    phi_r = arcsin(mu_Y / (U1 cos theta_r))               (24)

Those formulas belong to another Euler convention than eq 10 (thrust direction
``[-sin theta, sin phi cos theta, ...]``, i.e. the other rotation order and signs) and hold only for
psi = 0; they point the thrust the same way but give different angles.
Derived here from eq 10 itself for any fixed yaw psi*: eq 10 says
``tau + g e3 = R e3 U1/m`` with ``R = Rz(psi) Ry(theta) Rx(phi)``, so with
``a = tau + g e3``, ``U1 = m ||a||`` and the unit thrust direction ``n = a / ||a||``;
rotating by ``-psi*`` gives ``n' = Rz(-psi*) n = Ry(theta) Rx(phi) e3 =
[sin theta cos phi, -sin phi, cos theta cos phi]``, hence

    phi_r = arcsin(sin psi* n_x - cos psi* n_y)
    theta_r = atan2(cos psi* n_x + sin psi* n_y, n_z)

which reproduces ``tau`` exactly (``B(zeta) = tau``) whenever nothing is clipped.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.core.allocation_model import attitude_for_direction, evaluate_into
from rtalloc.core.allocator_base import AllocatorBase, InvalidInputPolicy, box_optimality
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult, AllocationStatus


class FixedYawAllocator(AllocatorBase):
    """The exact inverse of eq 10 for a fixed yaw, shared by the closed forms and the
    tilt-limited allocator (which limits ``tau`` before inverting)."""

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds | None,
        yaw: float,
        on_invalid: InvalidInputPolicy,
    ) -> None:
        super().__init__(params, bounds, yaw, on_invalid)
        self._yaw = float(yaw)
        self._grad = np.empty(4)

    def exact_zeta(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """The unclipped closed-form ``zeta`` for ``tau`` (no checks)."""
        return self.zeta_for_force(float(tau[0]), float(tau[1]), float(tau[2]) + self._g)

    def zeta_for_force(self, ax: float, ay: float, az: float) -> NDArray[np.float64]:
        """``zeta`` whose thrust per unit mass is the specific force ``a = tau + g e3``."""
        m, psi = self._mass, self._yaw
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm == 0.0:
            return np.array([0.0, 0.0, psi, 0.0])
        phi, theta = attitude_for_direction(psi, ax / norm, ay / norm, az / norm)
        return np.array([phi, theta, psi, m * norm])

    def unclipped_zeta(self, tau: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """``zeta`` before the per-sample box, and whether the strategy limited ``tau`` on the
        way (the closed forms never do; ``TiltLimitedAllocator``
        does)."""
        return self.exact_zeta(tau), False

    def allocate(
        self,
        tau: ArrayLike,
        zeta_prev: ArrayLike | None = None,
        *,
        deadline: float | None = None,
        budget: float | None = None,
    ) -> AllocationResult:
        """Closed-form ``zeta`` for the desired acceleration ``tau`` (shape (3,), z up).

        ``zeta_prev`` is needed only with bounds (for the rate limits of eq 8). The closed form
        takes microseconds: ``deadline`` and ``budget`` are accepted and ignored.
        """
        t0 = time.perf_counter()
        tau_arr, prev, valid = self._check_inputs(tau, zeta_prev)
        if self.bounds is not None and prev is None:
            raise ValueError("the saturated closed form needs zeta_prev for the rate limits")
        if not valid:
            zeta, relaxed = self.safe_zeta(prev)
            # tau is not usable, so the residual is unknown: reported as inf.
            return AllocationResult(
                zeta,
                AllocationStatus.INVALID_INPUT,
                0,
                0,
                0,
                math.inf,
                math.inf,
                time.perf_counter() - t0,
                relaxed,
            )
        zeta, limited = self.unclipped_zeta(tau_arr)
        status = AllocationStatus.SATURATED if limited else AllocationStatus.CONVERGED
        relaxed = False
        if self.bounds is not None:
            assert prev is not None
            relaxed = self._box(prev)
            clipped = np.clip(zeta, self._lo, self._hi)
            if np.any(clipped != zeta):
                status = AllocationStatus.SATURATED
            zeta = clipped
            lo, hi = self._lo, self._hi
        else:
            lo = np.array([-np.inf, -np.inf, self._yaw, -np.inf])
            hi = np.array([np.inf, np.inf, self._yaw, np.inf])
        residual = self.residual_of(tau_arr, zeta)
        # Gradient of 1/2 ||tau - B||^2 is -J^T s.
        evaluate_into(zeta, self._mass, self._g, self._B, self._J)
        s = tau_arr - self._B
        np.dot(-s, self._J, out=self._grad)
        optimality = box_optimality(zeta, self._grad, lo, hi)
        return AllocationResult(
            zeta, status, 0, 0, 1, residual, optimality, time.perf_counter() - t0, relaxed
        )


class ClosedFormAllocator(FixedYawAllocator):
    """Closed-form allocation with a fixed yaw (eqs 22-24, general fixed-yaw form): the exact
    inverse of eq 10, with no bounds.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters.
    yaw : float
        Fixed yaw ``psi*`` [rad].
    on_invalid : {"raise", "hold"}
        See :class:`rtalloc.core.allocator_base.AllocatorBase`.

    Notes
    -----
    When ``tau + g e3 = 0`` (free fall commanded) the direction is undefined; the result is then
    a level attitude with yaw ``psi*`` and zero thrust, which is exact.
    """

    def __init__(
        self, params: QuadParams, yaw: float = 0.0, on_invalid: InvalidInputPolicy = "raise"
    ) -> None:
        super().__init__(params, None, yaw, on_invalid)

    @property
    def name(self) -> str:
        return "analytic"


class SaturatedClosedFormAllocator(FixedYawAllocator):
    """The closed form with its angles and thrust clipped to the per-sample box (eqs 7-8): the
    "saturate afterwards" practice the paper's introduction argues against.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters.
    bounds : AllocationBounds
        Magnitude and per-sample rate bounds.
    yaw : float
        Fixed yaw ``psi*`` [rad], inside the yaw bounds.
    on_invalid : {"raise", "hold"}
        See :class:`rtalloc.core.allocator_base.AllocatorBase`.
    """

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds,
        yaw: float = 0.0,
        on_invalid: InvalidInputPolicy = "raise",
    ) -> None:
        if bounds is None:
            raise ValueError("the saturated closed form needs AllocationBounds")
        super().__init__(params, bounds, yaw, on_invalid)

    @property
    def name(self) -> str:
        return "analytic-saturated"


# The name of the class this replaced, kept for callers: it picks one of the two.
def AnalyticAllocator(
    params: QuadParams,
    yaw: float = 0.0,
    bounds: AllocationBounds | None = None,
    on_invalid: InvalidInputPolicy = "raise",
) -> ClosedFormAllocator | SaturatedClosedFormAllocator:
    """:class:`ClosedFormAllocator` without bounds, :class:`SaturatedClosedFormAllocator` with."""
    if bounds is None:
        return ClosedFormAllocator(params, yaw, on_invalid)
    return SaturatedClosedFormAllocator(params, bounds, yaw, on_invalid)
