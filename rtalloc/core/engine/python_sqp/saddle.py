"""The second-order check at a first-order point, and the step out of a saddle.

A first-order point can be a saddle: from hover with free yaw and a pure x command,
roll = yaw = 0 has zero gradient in both, but tilting and yawing together reduces the residual
once pitch saturates. The engine checks (``SQPSettings.second_order``) unless the exact Hessian
was PD one step before, and leaves a saddle along its direction of negative curvature.
"""

from __future__ import annotations

import numpy as np

from rtalloc.core.engine.python_sqp.hessian import curvature_threshold
from rtalloc.core.engine.python_sqp.objective import Objective
from rtalloc.core.small_linalg import solve_spd

#: Slope along a saddle-escape direction treated as zero (rounding) when choosing its sign.
FLAT_SLOPE = 1e-12


def negative_curvature(
    objective: Objective, z: list[float], sj: tuple[float, ...], lo: list[float], hi: list[float]
) -> list[float] | None:
    """A direction of negative curvature of the exact Hessian among the components strictly
    inside the box, or ``None``.

    Only curvature below ``-1e-6 * (1 + max |H_ii|)``
    (:func:`~rtalloc.core.engine.python_sqp.hessian.curvature_threshold`) counts, so free yaw's
    numerically flat direction is not mistaken for one.
    """
    free = [j for j in range(4) if lo[j] < z[j] < hi[j]]
    if len(free) < 2:
        return None
    H = objective.exact_hessian(z, sj)
    shift = curvature_threshold(H, free)
    block = [[H[4 * i + j] + (shift if i == j else 0.0) for j in free] for i in free]
    if solve_spd(block, [0.0] * len(free)) is not None:
        return None
    eigval, eigvec = np.linalg.eigh(np.array(block))
    if not eigval[0] < 0.0:
        return None
    direction = [0.0] * 4
    for k, j in enumerate(free):
        direction[j] = float(eigvec[k, 0])
    # An eigenvector's sign is arbitrary (it differs between LAPACK and the C engine's
    # Jacobi): fix it so that the largest component is positive.
    big = max(range(4), key=lambda j: abs(direction[j]))
    if direction[big] < 0.0:
        direction = [-v for v in direction]
    return direction


def saddle_escape(
    objective: Objective,
    z: list[float],
    sj: tuple[float, ...],
    grad: list[float],
    lo: list[float],
    hi: list[float],
) -> list[float] | None:
    """At a saddle, the negative-curvature direction scaled to the box, in the sign that
    does not increase f to first order; None at a true first-order minimum."""
    escape = negative_curvature(objective, z, sj, lo, hi)
    if escape is None:
        return None
    # Downhill to first order; at a symmetric saddle (slope 0 up to rounding) the fixed
    # orientation of the eigenvector decides, so both engines leave the same way.
    slope = sum(g * e for g, e in zip(grad, escape, strict=True))
    sign = -1.0 if slope > FLAT_SLOPE else 1.0
    reach = min(
        (hi[j] - z[j]) / (sign * e) if sign * e > 0 else (lo[j] - z[j]) / (sign * e)
        for j, e in enumerate(escape)
        if e != 0.0
    )
    return [sign * e * min(reach, 1.0) for e in escape]
