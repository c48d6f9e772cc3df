"""The allocation map ``B(zeta)`` of eq 10, its analytic Jacobian and second derivatives.

``B`` maps the references ``zeta = [phi, theta, psi, U1]`` to the world accelerations they
produce (the positional rows of eq 1, world z up)::

    B1 = ( sin psi sin phi + cos psi sin theta cos phi) U1/m
    B2 = (-cos psi sin phi + sin psi sin theta cos phi) U1/m
    B3 = -g + cos theta cos phi U1/m

so that ``B(zeta) = R(phi, theta, psi) e3 U1/m - g e3`` with ``R = Rz(psi) Ry(theta) Rx(phi)``.
The allocation problem (eqs 4-6) is ``min 1/2 ||tau - B(zeta)||^2``; its gradient needs the
Jacobian ``dB/dzeta`` and its exact Hessian needs ``sum_i s_i d2B_i/dzeta2`` with ``s = tau - B``.

:func:`residual_terms`, :func:`evaluate` and :func:`curvature` work on plain floats (the SQP hot
path); the numpy
functions below wrap them for tests, analysis and callers with arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.core.params import QuadParams


def residual_terms(
    t1: float,
    t2: float,
    t3: float,
    phi: float,
    theta: float,
    psi: float,
    thrust: float,
    mass: float,
    g: float,
) -> tuple[float, ...]:
    """``s = tau - B(zeta)`` and ``J = dB/dzeta`` as 15 floats: ``s1, s2, s3`` then ``J``
    row-major (3 x 4); the SQP's evaluation (``s`` is formed here, so no second tuple is built).

    Plain floats: for a 4-variable problem this is several times faster than numpy calls.
    """
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    a = thrust / mass
    inv_m = 1.0 / mass
    # Unit thrust direction n = R e3 and its partial derivatives.
    nx = sp * sf + cp * st * cf
    ny = -cp * sf + sp * st * cf
    nz = ct * cf
    return (
        t1 - nx * a,
        t2 - ny * a,
        t3 - (nz * a - g),
        (sp * cf - cp * st * sf) * a,  # dB1/dphi
        cp * ct * cf * a,  # dB1/dtheta
        (cp * sf - sp * st * cf) * a,  # dB1/dpsi
        nx * inv_m,  # dB1/dU1
        (-cp * cf - sp * st * sf) * a,
        sp * ct * cf * a,
        nx * a,
        ny * inv_m,
        -ct * sf * a,
        -st * cf * a,
        0.0,
        nz * inv_m,
    )


def evaluate(
    phi: float, theta: float, psi: float, thrust: float, mass: float, g: float
) -> tuple[float, ...]:
    """``B(zeta)`` and ``dB/dzeta`` as 15 floats: ``B1, B2, B3`` then ``J`` row-major (3 x 4)."""
    v = residual_terms(0.0, 0.0, 0.0, phi, theta, psi, thrust, mass, g)
    return (-v[0], -v[1], -v[2], *v[3:])


def curvature(
    phi: float,
    theta: float,
    psi: float,
    thrust: float,
    mass: float,
    s1: float,
    s2: float,
    s3: float,
) -> tuple[float, ...]:
    """``C = sum_i s_i d2B_i/dzeta2`` as its upper triangle, row-major (10 floats:
    C00 C01 C02 C03 C11 C12 C13 C22 C23 C33).

    The exact Hessian of ``1/2 ||s||^2`` with ``s = tau - B(zeta)`` is ``J^T J - C``.
    """
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    a = thrust / mass
    inv_m = 1.0 / mass
    nx = sp * sf + cp * st * cf
    ny = -cp * sf + sp * st * cf
    nz = ct * cf
    # First derivatives of the unit direction n = R e3 (as in evaluate).
    nx_f, nx_t, nx_p = sp * cf - cp * st * sf, cp * ct * cf, cp * sf - sp * st * cf
    ny_f, ny_t, ny_p = -cp * cf - sp * st * sf, sp * ct * cf, nx
    nz_f, nz_t = -ct * sf, -st * cf
    # Second derivatives of n (psi only enters n1, n2).
    nx_ff, nx_tt, nx_pp = -nx, -cp * st * cf, -nx
    nx_ft, nx_fp, nx_tp = -cp * ct * sf, cp * cf + sp * st * sf, -sp * ct * cf
    ny_ff, ny_tt, ny_pp = -ny, -sp * st * cf, -ny
    ny_ft, ny_fp, ny_tp = -sp * ct * sf, sp * cf - cp * st * sf, cp * ct * cf
    nz_ff, nz_tt, nz_ft = -nz, -nz, st * sf
    # B is linear in U1: d2B/dU1^2 = 0 and the mixed terms are (dn/dx) / m.
    return (
        a * (s1 * nx_ff + s2 * ny_ff + s3 * nz_ff),
        a * (s1 * nx_ft + s2 * ny_ft + s3 * nz_ft),
        a * (s1 * nx_fp + s2 * ny_fp),
        inv_m * (s1 * nx_f + s2 * ny_f + s3 * nz_f),
        a * (s1 * nx_tt + s2 * ny_tt + s3 * nz_tt),
        a * (s1 * nx_tp + s2 * ny_tp),
        inv_m * (s1 * nx_t + s2 * ny_t + s3 * nz_t),
        a * (s1 * nx_pp + s2 * ny_pp),
        inv_m * (s1 * nx_p + s2 * ny_p),
        0.0,
    )


def attitude_for_direction(psi: float, nx: float, ny: float, nz: float) -> tuple[float, float]:
    """``(phi, theta)`` that point the thrust along the unit vector ``n`` (``n_z > 0``) at yaw
    ``psi``: eq 10 inverted. With ``R = Rz(psi) Ry(theta) Rx(phi)``, ``Rz(-psi) n = [sin theta
    cos phi, -sin phi, cos theta cos phi]``, so ``phi = arcsin(sin psi n_x - cos psi n_y)`` and
    ``theta = atan2(cos psi n_x + sin psi n_y, n_z)``."""
    sp, cp = math.sin(psi), math.cos(psi)
    sin_phi = sp * nx - cp * ny
    sin_phi = 1.0 if sin_phi > 1.0 else (-1.0 if sin_phi < -1.0 else sin_phi)
    return math.asin(sin_phi), math.atan2(cp * nx + sp * ny, nz)


#: (row, column) of the 10 upper-triangle entries in the order :func:`curvature` returns them.
UPPER_TRIANGLE = tuple((i, j) for i in range(4) for j in range(i, 4))


def evaluate_into(
    zeta: NDArray[np.float64],
    mass: float,
    g: float,
    B: NDArray[np.float64],
    J: NDArray[np.float64] | None,
) -> None:
    """Write ``B(zeta)`` (shape (3,)) and, if ``J`` is given, ``dB/dzeta`` (shape (3, 4))."""
    vals = evaluate(float(zeta[0]), float(zeta[1]), float(zeta[2]), float(zeta[3]), mass, g)
    B[:] = vals[:3]
    if J is not None:
        J.reshape(12)[:] = vals[3:]


def virtual_control(zeta: ArrayLike, params: QuadParams) -> NDArray[np.float64]:
    """``B(zeta)`` of eq 10: the world acceleration [m/s^2] (z up) produced by ``zeta``."""
    z = np.asarray(zeta, dtype=np.float64)
    out = np.empty(3)
    evaluate_into(z, params.mass, params.g, out, None)
    return out


def jacobian(zeta: ArrayLike, params: QuadParams) -> NDArray[np.float64]:
    """Analytic Jacobian ``dB/dzeta`` of eq 10, shape (3, 4)."""
    z = np.asarray(zeta, dtype=np.float64)
    B = np.empty(3)
    J = np.empty((3, 4))
    evaluate_into(z, params.mass, params.g, B, J)
    return J


def residual_curvature(zeta: ArrayLike, s: ArrayLike, params: QuadParams) -> NDArray[np.float64]:
    """``sum_i s_i d2B_i/dzeta2``, shape (4, 4): the second-order term of the exact Hessian."""
    z = np.asarray(zeta, dtype=np.float64)
    r = np.asarray(s, dtype=np.float64)
    phi, theta, psi, thrust = (float(v) for v in z)
    s1, s2, s3 = (float(v) for v in r)
    upper = curvature(phi, theta, psi, thrust, params.mass, s1, s2, s3)
    out = np.empty((4, 4))
    for (i, j), value in zip(UPPER_TRIANGLE, upper, strict=True):
        out[i, j] = out[j, i] = value
    return out
