"""The baseline a PX4 user flies: the thrust vector's tilt limited, vertical first
(:class:`TiltLimitedAllocator`).

A multicopter position controller such as PX4's does not clip roll and pitch one by one; it
limits the desired *specific force* ``a = tau + g e3`` (the thrust per unit mass the vehicle
must produce) before turning it into an attitude:

1. vertical priority: ``a_z`` is kept, within what the thrust range gives level
   (``[U1_min, U1_max] / m``);
2. the horizontal part ``h = (a_x, a_y)`` is scaled down *in its own direction* by one factor
   ``s`` in ``[0, 1]``, the largest that keeps the tilt of ``a`` within ``tilt_max``
   (``s |h| <= a_z tan tilt_max``), the thrust within ``U1_max`` (``s |h| <=
   sqrt((U1_max/m)^2 - a_z^2)``) and the roll and pitch of the resulting attitude inside the
   magnitude box of eq 7;
3. the attitude for the limited ``a`` at the fixed yaw (eqs 22-24 in the form of
   :mod:`rtalloc.core.analytic`), then the per-sample box of eqs 7-8 (the rate limits), which
   this strategy knows nothing better to do with than clip.

Only step 2 differs from the saturated closed form (which clips roll, pitch and thrust each on
its own, so a diagonal demand changes direction). The roll and pitch bounds of step 2 are
exact, not found by search: with ``c = cos psi a_x + sin psi a_y`` and
``d = sin psi a_x - cos psi a_y`` (the demand in the yaw frame), ``tan theta = s c / a_z`` and
``sin phi = s d / |a_s|`` (``|a_s|^2 = a_z^2 + s^2 |h|^2``), both monotone in ``s``, so
``|theta| <= theta_max`` gives ``s <= a_z tan theta_max / |c|`` and ``|phi| <= phi_max`` gives
``s <= a_z sin phi_max / sqrt(d^2 - sin^2 phi_max |h|^2)`` when ``d^2 > sin^2 phi_max |h|^2``
(otherwise roll never reaches its bound). With the default ``tilt_max`` (the largest cone inside
the roll/pitch box) those two never bind; a larger ``tilt_max`` (PX4's default
``MPC_TILTMAX_AIR`` is 45 deg) makes them the limit.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.allocator_base import InvalidInputPolicy
from rtalloc.core.analytic import FixedYawAllocator
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams


def inscribed_tilt(bounds: AllocationBounds) -> float:
    """The largest tilt [rad] whose cone lies inside the roll/pitch magnitude box (a tilt of
    ``t`` in any direction has ``|phi| <= t`` and ``|theta| <= t``)."""
    return float(min(-bounds.lower[0], bounds.upper[0], -bounds.lower[1], bounds.upper[1]))


def horizontal_scale(
    ax: float,
    ay: float,
    az: float,
    tilt_max: float,
    force_max: float,
    yaw: float,
    angle_lower: tuple[float, float],
    angle_upper: tuple[float, float],
) -> float:
    """The factor ``s`` in ``[0, 1]`` of step 2 (module docstring) for the specific force
    ``(ax, ay, az)`` with ``az`` already within the thrust range (``az >= 0``)."""
    big = max(abs(ax), abs(ay))
    if big == 0.0:
        return 1.0
    # |h| and the unit direction (ux, uy) without squaring the demand itself: the square of a
    # demand below 1e-154 m/s^2 underflows to zero, which would read as "no demand".
    ux, uy = ax / big, ay / big
    n = math.sqrt(ux * ux + uy * uy)  # in [1, sqrt 2]
    h, ux, uy = big * n, ux / n, uy / n
    limit = az * math.tan(tilt_max)
    rest = force_max * force_max - az * az
    thrust_limit = math.sqrt(rest) if rest > 0.0 else 0.0
    if thrust_limit < limit:
        limit = thrust_limit
    s = 1.0 if h <= limit else limit / h
    sp, cp = math.sin(yaw), math.cos(yaw)
    c = cp * ux + sp * uy  # drives pitch (c |h| in the module docstring's terms)
    d = sp * ux - cp * uy  # drives roll
    # Each bound as "reach < s * demand", so that the division only runs when its quotient is
    # below s (no overflow for a vanishing demand).
    if c != 0.0:
        theta_max = angle_upper[1] if c > 0.0 else -angle_lower[1]
        reach, demand = az * math.tan(theta_max), abs(c) * h
        if reach < s * demand:
            s = reach / demand
    if d != 0.0:
        phi_max = angle_upper[0] if d > 0.0 else -angle_lower[0]
        k = math.sin(phi_max)
        excess = d * d - k * k
        if excess > 0.0:
            reach, demand = az * k, h * math.sqrt(excess)
            if reach < s * demand:
                s = reach / demand
    return s if s > 0.0 else 0.0


class TiltLimitedAllocator(FixedYawAllocator):
    """PX4-style allocation: vertical priority, then the horizontal demand scaled in its own
    direction until tilt, thrust and the roll/pitch box hold, then the per-sample box.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters.
    bounds : AllocationBounds
        Magnitude and per-sample rate bounds (eqs 7-8).
    yaw : float
        Fixed yaw ``psi*`` [rad], inside the yaw bounds.
    tilt_max : float, optional
        Largest tilt of the thrust vector [rad], in ``(0, pi/2)``; default
        :func:`inscribed_tilt` of ``bounds`` (14 deg for Table II).
    on_invalid : {"raise", "hold"}
        See :class:`rtalloc.core.allocator_base.AllocatorBase`.

    Notes
    -----
    Status ``"saturated"`` when any limit acted (vertical, tilt, thrust, box or rate), else
    ``"converged"`` (then ``B(zeta) = tau`` exactly, as the closed form). Not an optimiser: the
    reported optimality is that of the least-squares problem of eq 4 at its output, which is
    not zero when it saturates.
    """

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds,
        yaw: float = 0.0,
        tilt_max: float | None = None,
        on_invalid: InvalidInputPolicy = "raise",
    ) -> None:
        if bounds is None:
            raise ValueError("the tilt-limited allocator needs AllocationBounds")
        super().__init__(params, bounds, yaw, on_invalid)
        tilt = inscribed_tilt(bounds) if tilt_max is None else float(tilt_max)
        if not (0.0 < tilt < 0.5 * math.pi):
            raise ValueError(f"tilt_max must lie in (0, pi/2) rad, got {tilt_max!r}")
        self.tilt_max = tilt
        m = params.mass
        self._force_min = float(bounds.lower[3]) / m
        self._force_max = float(bounds.upper[3]) / m
        self._angle_lower = (float(bounds.lower[0]), float(bounds.lower[1]))
        self._angle_upper = (float(bounds.upper[0]), float(bounds.upper[1]))

    @property
    def name(self) -> str:
        return "tilt-limited"

    def unclipped_zeta(self, tau: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        ax, ay, az = float(tau[0]), float(tau[1]), float(tau[2]) + self._g
        # 1. Vertical priority: the vertical specific force the thrust range gives level.
        lo, hi = self._force_min, self._force_max
        vz = lo if az < lo else (hi if az > hi else az)
        # 2. The horizontal demand scaled in its own direction.
        s = horizontal_scale(
            ax, ay, vz, self.tilt_max, hi, self._yaw, self._angle_lower, self._angle_upper
        )
        limited = vz != az or s < 1.0
        return self.zeta_for_force(s * ax, s * ay, vz), limited
