"""The allocation map ``B(zeta)`` of eq 10, its analytic Jacobian and second derivatives.

``B`` maps the references ``zeta = [phi, theta, psi, U1]`` to the world accelerations they
produce (the positional rows of eq 1, world z up)::

    B1 = ( sin psi sin phi + cos psi sin theta cos phi) U1/m
    B2 = (-cos psi sin phi + sin psi sin theta cos phi) U1/m
    B3 = -g + cos theta cos phi U1/m

so that ``B(zeta) = R(phi, theta, psi) e3 U1/m - g e3`` with ``R = Rz(psi) Ry(theta) Rx(phi)``.
The allocation problem (eqs 4-6) is ``min 1/2 ||tau - B(zeta)||^2``; its gradient needs the
Jacobian ``dB/dzeta`` and its exact Hessian needs ``sum_i s_i d2B_i/dzeta2`` with ``s = tau - B``.

The ``*_into`` functions write into caller-owned arrays and do no allocation (hot path); the
plain functions allocate and are meant for tests and analysis.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.params import QuadParams


def evaluate_into(
    zeta: NDArray[np.float64],
    mass: float,
    g: float,
    B: NDArray[np.float64],
    J: NDArray[np.float64] | None,
) -> None:
    """Write ``B(zeta)`` (shape (3,)) and, if ``J`` is given, ``dB/dzeta`` (shape (3, 4))."""
    phi, theta, psi, thrust = float(zeta[0]), float(zeta[1]), float(zeta[2]), float(zeta[3])
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    a = thrust / mass
    # Thrust direction R e3 (unit vector) and its derivatives.
    nx = sp * sf + cp * st * cf
    ny = -cp * sf + sp * st * cf
    nz = ct * cf
    B[0] = nx * a
    B[1] = ny * a
    B[2] = nz * a - g
    if J is None:
        return
    inv_m = 1.0 / mass
    # d n / d phi, d n / d theta, d n / d psi
    J[0, 0] = (sp * cf - cp * st * sf) * a
    J[0, 1] = cp * ct * cf * a
    J[0, 2] = (cp * sf - sp * st * cf) * a
    J[0, 3] = nx * inv_m
    J[1, 0] = (-cp * cf - sp * st * sf) * a
    J[1, 1] = sp * ct * cf * a
    J[1, 2] = nx * a
    J[1, 3] = ny * inv_m
    J[2, 0] = -ct * sf * a
    J[2, 1] = -st * cf * a
    J[2, 2] = 0.0
    J[2, 3] = nz * inv_m


def curvature_into(
    zeta: NDArray[np.float64],
    s: NDArray[np.float64],
    mass: float,
    out: NDArray[np.float64],
) -> None:
    """Write ``C = sum_i s_i d2B_i/dzeta2`` (symmetric, shape (4, 4)) into ``out``.

    The exact Hessian of ``1/2 ||s||^2`` with ``s = tau - B(zeta)`` is ``J^T J - C``.
    """
    phi, theta, psi, thrust = float(zeta[0]), float(zeta[1]), float(zeta[2]), float(zeta[3])
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    s1, s2, s3 = float(s[0]), float(s[1]), float(s[2])
    a = thrust / mass
    inv_m = 1.0 / mass
    nx = sp * sf + cp * st * cf
    ny = -cp * sf + sp * st * cf
    nz = ct * cf
    # First derivatives of the unit direction n = R e3 (see evaluate_into).
    nx_f, nx_t, nx_p = sp * cf - cp * st * sf, cp * ct * cf, cp * sf - sp * st * cf
    ny_f, ny_t, ny_p = -cp * cf - sp * st * sf, sp * ct * cf, nx
    nz_f, nz_t = -ct * sf, -st * cf
    # Second derivatives of n (psi only enters n1, n2).
    nx_ff, nx_tt, nx_pp = -nx, -cp * st * cf, -nx
    nx_ft, nx_fp, nx_tp = -cp * ct * sf, cp * cf + sp * st * sf, -sp * ct * cf
    ny_ff, ny_tt, ny_pp = -ny, -sp * st * cf, -ny
    ny_ft, ny_fp, ny_tp = -sp * ct * sf, sp * cf - cp * st * sf, cp * ct * cf
    nz_ff, nz_tt, nz_ft = -nz, -nz, st * sf
    c_ff = a * (s1 * nx_ff + s2 * ny_ff + s3 * nz_ff)
    c_tt = a * (s1 * nx_tt + s2 * ny_tt + s3 * nz_tt)
    c_pp = a * (s1 * nx_pp + s2 * ny_pp)
    c_ft = a * (s1 * nx_ft + s2 * ny_ft + s3 * nz_ft)
    c_fp = a * (s1 * nx_fp + s2 * ny_fp)
    c_tp = a * (s1 * nx_tp + s2 * ny_tp)
    # B is linear in U1, so d2B/dU1^2 = 0 and the mixed terms are dn/dx / m.
    c_fu = inv_m * (s1 * nx_f + s2 * ny_f + s3 * nz_f)
    c_tu = inv_m * (s1 * nx_t + s2 * ny_t + s3 * nz_t)
    c_pu = inv_m * (s1 * nx_p + s2 * ny_p)
    out[0, 0] = c_ff
    out[1, 1] = c_tt
    out[2, 2] = c_pp
    out[3, 3] = 0.0
    out[0, 1] = out[1, 0] = c_ft
    out[0, 2] = out[2, 0] = c_fp
    out[1, 2] = out[2, 1] = c_tp
    out[0, 3] = out[3, 0] = c_fu
    out[1, 3] = out[3, 1] = c_tu
    out[2, 3] = out[3, 2] = c_pu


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
    out = np.empty((4, 4))
    curvature_into(
        np.asarray(zeta, dtype=np.float64), np.asarray(s, dtype=np.float64), params.mass, out
    )
    return out
