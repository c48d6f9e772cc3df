"""The objective of one sample's allocation problem, its gradient and its Hessians (eqs 4-6).

    f(zeta) = 1/2 ||tau - B(zeta)||^2 + 1/2 sum_j w_j (zeta_j - zeta0_j)^2
              + 1/2 w_psi (psi - psi_target)^2

``B`` is eq 10 (``rtalloc.core.allocation_model.residual_terms`` gives ``s = tau - B`` and
``J = dB/dzeta`` in one pass), ``w`` the tie-break plus the rate smoothing and ``w_psi`` the yaw
preference (0: the paper's problem).
"""

from __future__ import annotations

from rtalloc.core.allocation_model import curvature, residual_terms
from rtalloc.core.engine.base import SQPProblem

# ``f``, the residual terms ``(s1, s2, s3, J row-major...)`` and ``grad f`` at one point.
Evaluation = tuple[float, tuple[float, ...], list[float]]


class Objective:
    """``f`` for one vehicle and one set of weights, on plain floats (4 variables: numpy's
    per-call overhead would dominate).

    Attributes
    ----------
    w : list of 4 floats
        The weights of ``zeta - zeta0`` (tie-break and smoothing).
    wh : list of 4 floats
        The Hessians' diagonal weights: ``w`` with the yaw preference's curvature added to psi's.
    yaw_weight, yaw_target : float
        ``w_psi`` and the heading it prefers [rad] (the engine sets the heading per call).
    """

    __slots__ = ("g", "mass", "w", "wh", "yaw_target", "yaw_weight")

    def __init__(self, problem: SQPProblem, yaw_target: float) -> None:
        self.mass = problem.mass
        self.g = problem.g
        self.w = list(problem.weights)
        self.yaw_weight = problem.yaw_weight
        self.yaw_target = yaw_target
        self.wh = [self.w[0], self.w[1], self.w[2] + self.yaw_weight, self.w[3]]

    def evaluate(
        self, tau: tuple[float, float, float], z: list[float], z0: list[float]
    ) -> Evaluation:
        """``(f(z), (s1, s2, s3, J row-major...), grad f(z))``, with
        ``grad f = -J' s + w o (z - z0)`` (plus the yaw preference's term)."""
        sj = residual_terms(tau[0], tau[1], tau[2], z[0], z[1], z[2], z[3], self.mass, self.g)
        s1, s2, s3 = sj[0], sj[1], sj[2]
        w = self.w
        d0, d1, d2, d3 = z[0] - z0[0], z[1] - z0[1], z[2] - z0[2], z[3] - z0[3]
        grad = [
            w[0] * d0 - (s1 * sj[3] + s2 * sj[7] + s3 * sj[11]),
            w[1] * d1 - (s1 * sj[4] + s2 * sj[8] + s3 * sj[12]),
            w[2] * d2 - (s1 * sj[5] + s2 * sj[9] + s3 * sj[13]),
            w[3] * d3 - (s1 * sj[6] + s2 * sj[10] + s3 * sj[14]),
        ]
        f = 0.5 * (
            s1 * s1
            + s2 * s2
            + s3 * s3
            + w[0] * d0 * d0
            + w[1] * d1 * d1
            + w[2] * d2 * d2
            + w[3] * d3 * d3
        )
        yw = self.yaw_weight
        if yw:
            e = z[2] - self.yaw_target
            grad[2] += yw * e
            f += 0.5 * yw * e * e
        return f, sj, grad

    def gauss_newton(self, sj: tuple[float, ...]) -> list[float]:
        """``J'J + W`` row-major (``sj`` as returned by :meth:`evaluate`)."""
        _, _, _, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = sj
        w0, w1, w2, w3 = self.wh
        h01 = a0 * a1 + b0 * b1 + c0 * c1
        h02 = a0 * a2 + b0 * b2 + c0 * c2
        h03 = a0 * a3 + b0 * b3 + c0 * c3
        h12 = a1 * a2 + b1 * b2 + c1 * c2
        h13 = a1 * a3 + b1 * b3 + c1 * c3
        h23 = a2 * a3 + b2 * b3 + c2 * c3
        return [
            a0 * a0 + b0 * b0 + c0 * c0 + w0, h01, h02, h03,
            h01, a1 * a1 + b1 * b1 + c1 * c1 + w1, h12, h13,
            h02, h12, a2 * a2 + b2 * b2 + c2 * c2 + w2, h23,
            h03, h13, h23, a3 * a3 + b3 * b3 + c3 * c3 + w3,
        ]  # fmt: skip

    def exact_hessian(self, z: list[float], sj: tuple[float, ...]) -> list[float]:
        """``J'J + W - sum_i s_i d2B_i/dzeta2`` row-major: the exact Hessian of ``f``.

        Unrolled (the Gauss-Newton part of :meth:`gauss_newton` minus the curvature): this runs
        once per SQP iteration and a loop over the triangle costs twice as much here."""
        _, _, _, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = sj
        w0, w1, w2, w3 = self.wh
        k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = curvature(
            z[0], z[1], z[2], z[3], self.mass, sj[0], sj[1], sj[2]
        )
        h01 = a0 * a1 + b0 * b1 + c0 * c1 - k01
        h02 = a0 * a2 + b0 * b2 + c0 * c2 - k02
        h03 = a0 * a3 + b0 * b3 + c0 * c3 - k03
        h12 = a1 * a2 + b1 * b2 + c1 * c2 - k12
        h13 = a1 * a3 + b1 * b3 + c1 * c3 - k13
        h23 = a2 * a3 + b2 * b3 + c2 * c3 - k23
        return [
            a0 * a0 + b0 * b0 + c0 * c0 + w0 - k00, h01, h02, h03,
            h01, a1 * a1 + b1 * b1 + c1 * c1 + w1 - k11, h12, h13,
            h02, h12, a2 * a2 + b2 * b2 + c2 * c2 + w2 - k22, h23,
            h03, h13, h23, a3 * a3 + b3 * b3 + c3 * c3 + w3 - k33,
        ]  # fmt: skip
