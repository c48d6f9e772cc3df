"""The curve of exact solutions of eq 10 with free yaw, and the tie-break's best point on it.

With yaw free, an attainable command ``tau`` has a one-parameter family of exact solutions: the
thrust direction ``n = (tau + g e3) / ||tau + g e3||`` and ``U1 = m ||tau + g e3||`` are fixed,
and every yaw ``psi`` has its roll and pitch
(eq 10 inverted, ``rtalloc.core.allocation_model.attitude_for_direction``)::

    phi(psi) = arcsin(sin psi n_x - cos psi n_y)
    theta(psi) = atan2(cos psi n_x + sin psi n_y, n_z)

The SQP's objective is ``1/2 ||tau - B||^2`` plus the tie-break ``T = 1/2 sum_j w_j (zeta_j -
zeta0_j)^2`` (plus the yaw preference), whose weights are about 1e-8 of the residual's
curvature. Its minimiser lies within ~1e-8 of this curve, at the point where ``T`` is smallest;
but the curve is curved, so the SQP's straight steps along it leave it and are cut short by the
residual's curvature: the iteration can crawl along the valley for a hundred evaluations (one in
10,000 random commands did, 3e-4 rad per iteration). :func:`valley_point` finds that point
directly (a grid over the yaw box, then golden-section search next to the best grid point; no
evaluation of ``B``), and the SQP jumps there when it lowers ``f``; exact Newton steps then
converge from it. The C engine (``rtalloc_sqp.c``, ``valley_point``) does the same operations.
"""

from __future__ import annotations

import math

from rtalloc.core.allocation_model import attitude_for_direction

#: Intervals of the grid over the yaw box.
GRID_INTERVALS = 32
#: Golden-section steps next to the best grid point (the bracket shrinks 0.618x per step:
#: 60 steps take a grid interval of 0.01 rad below 1e-14).
GOLDEN_STEPS = 60
_INV_PHI = 0.6180339887498949  # (sqrt(5) - 1) / 2


def valley_point(
    tau: tuple[float, float, float],
    z0: list[float],
    lo: list[float],
    hi: list[float],
    weights: list[float],
    yaw_weight: float,
    yaw_target: float,
    mass: float,
    g: float,
) -> list[float] | None:
    """The point of the exact-solution curve inside the box ``[lo, hi]`` with the smallest
    tie-break (weights ``weights`` on ``zeta - z0``, ``yaw_weight`` on ``psi - yaw_target``), or
    None when no point of the curve is in the box (the command is not attainable there) or the
    yaw box is a point."""
    ax, ay, az = tau[0], tau[1], tau[2] + g
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    if not (az > 0.0 and lo[2] < hi[2]):
        return None
    thrust = mass * norm
    if not (lo[3] <= thrust <= hi[3]):
        return None
    nx, ny, nz = ax / norm, ay / norm, az / norm

    def cost(psi: float) -> float:
        """The tie-break at the curve's point of yaw ``psi``; inf outside the box."""
        phi, theta = attitude_for_direction(psi, nx, ny, nz)
        if not (lo[0] <= phi <= hi[0] and lo[1] <= theta <= hi[1]):
            return math.inf
        d0, d1, d2, e = phi - z0[0], theta - z0[1], psi - z0[2], psi - yaw_target
        return (
            weights[0] * d0 * d0 + weights[1] * d1 * d1 + weights[2] * d2 * d2 + yaw_weight * e * e
        )

    width = (hi[2] - lo[2]) / GRID_INTERVALS
    best, best_cost = 0, math.inf
    for k in range(GRID_INTERVALS + 1):
        c = cost(lo[2] + k * width)
        if c < best_cost:
            best, best_cost = k, c
    if best_cost == math.inf:
        return None
    # Golden section on the grid intervals either side of the best grid point.
    a = lo[2] + (best - 1 if best > 0 else 0) * width
    b = lo[2] + (best + 1 if best < GRID_INTERVALS else GRID_INTERVALS) * width
    psi, psi_cost = lo[2] + best * width, best_cost
    x1, x2 = b - _INV_PHI * (b - a), a + _INV_PHI * (b - a)
    c1, c2 = cost(x1), cost(x2)
    for _ in range(GOLDEN_STEPS):
        if c1 <= c2:
            b, x2, c2 = x2, x1, c1
            x1 = b - _INV_PHI * (b - a)
            c1 = cost(x1)
        else:
            a, x1, c1 = x1, x2, c2
            x2 = a + _INV_PHI * (b - a)
            c2 = cost(x2)
    if c1 < psi_cost and c1 <= c2:
        psi = x1
    elif c2 < psi_cost:
        psi = x2
    phi, theta = attitude_for_direction(psi, nx, ny, nz)
    return [phi, theta, psi, thrust]
