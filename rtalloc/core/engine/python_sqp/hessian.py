"""The Hessian choice: the matrix ``H_k`` of each iteration's QP subproblem (eqs 12-15).

Three strategies (``SQPSettings.hessian``), each one object with one interface
(:class:`HessianStrategy`): the exact Hessian with a positive-definite repair
(:class:`ExactHessian`, the default), Gauss-Newton ``J'J + W`` (:class:`GaussNewtonHessian`)
and the paper's BFGS update (:class:`BFGSHessian`). A strategy is given the objective at
construction and never calls back into the engine.

Every strategy answers ``(H, L, exact_pd)``: the QP matrix, its Cholesky factor (None: the
interior Newton step is not to be tried) and whether the exact Hessian was PD here (then the
next first-order point needs no saddle check, and a decrease at f's rounding is accepted).
"""

from __future__ import annotations

from collections.abc import Iterable

from rtalloc.core.engine.python_sqp.objective import Objective
from rtalloc.core.small_linalg import cholesky4

# ``(H row-major, cholesky(H) or None, exact Hessian PD)``: one iteration's Hessian choice.
HessianChoice = tuple[list[float], list[float] | None, bool]

#: Times a stalled BFGS iteration is restarted from the Gauss-Newton matrix per sample.
MAX_BFGS_RESTARTS = 3


class HessianStrategy:
    """A Hessian strategy for one engine: :meth:`matrix` per iteration, :meth:`start` per
    sample, :meth:`update` after an accepted step and :meth:`restart` on a stall.

    Parameters
    ----------
    objective : Objective
        The sample's objective (its Hessians and weights).
    fixed_yaw : bool
        Yaw is fixed (its step is 0): its row and column are decoupled.
    """

    def __init__(self, objective: Objective, fixed_yaw: bool) -> None:
        self.objective = objective
        self.fixed_yaw = fixed_yaw

    def start(self, sj: tuple[float, ...]) -> None:
        """A new sample starts at the point whose residual terms are ``sj``."""

    def matrix(self, z: list[float], sj: tuple[float, ...], binding: list[int]) -> HessianChoice:
        """The QP matrix at ``z`` (``binding`` as
        :func:`~rtalloc.core.engine.python_sqp.box.binding_sides` there)."""
        raise NotImplementedError

    def update(
        self, z: list[float], z_new: list[float], grad: list[float], grad_new: list[float]
    ) -> None:
        """A step from ``z`` to ``z_new`` was accepted."""

    def restart(self, sj: tuple[float, ...]) -> bool:
        """The iteration stalled at ``sj``: True if the strategy restarted (the stall is
        forgiven), False if it has nothing else to try."""
        return False


class ExactHessian(HessianStrategy):
    """``J'J + W - sum_i s_i d2B_i/dzeta2``, repaired where it is not PD
    (:func:`make_positive_definite`)."""

    def matrix(self, z: list[float], sj: tuple[float, ...], binding: list[int]) -> HessianChoice:
        H = self.objective.exact_hessian(z, sj)
        if self.fixed_yaw:
            # A fixed yaw's step is 0, so its Hessian row and column do not change the QP
            # solution; decoupling them (GN diagonal) keeps the reduced problem's curvature
            # and lets the interior Newton step apply.
            decouple(H, 2, sj[5] * sj[5] + sj[9] * sj[9] + sj[13] * sj[13] + self.objective.w[2])
        L = cholesky4(H)
        if L is not None:
            return H, L, True
        Hr, L, exact_kept = make_positive_definite(self.objective, H, sj, binding, self.fixed_yaw)
        if exact_kept:
            # Decoupling only the bounds that hold gave a PD matrix: the exact curvature among
            # the other components is PD, so there is no saddle to look for at the next
            # first-order point either (the saddle check looks only at components strictly
            # inside the box).
            return Hr, L, True
        # No curvature below the second-order check's threshold (see
        # saddle.negative_curvature) also counts as PD for skipping that check: free yaw's flat
        # direction is often a hair negative, which is not a saddle.
        shift = curvature_threshold(H, range(4))
        Hs = H[:]
        Hs[0] += shift
        Hs[5] += shift
        Hs[10] += shift
        Hs[15] += shift
        return Hr, L, cholesky4(Hs) is not None


class GaussNewtonHessian(HessianStrategy):
    """``J'J + W``: cheap and PD, but only linearly convergent when saturation leaves a large
    residual."""

    def matrix(self, z: list[float], sj: tuple[float, ...], binding: list[int]) -> HessianChoice:
        H = self.objective.gauss_newton(sj)
        if self.fixed_yaw:
            decouple(H, 2, H[10])
        return H, cholesky4(H), False


class BFGSHessian(HessianStrategy):
    """The paper's update (eq 12) from the Gauss-Newton matrix at the sample's first iterate,
    restarted from Gauss-Newton at most :data:`MAX_BFGS_RESTARTS` times on a stall."""

    def __init__(self, objective: Objective, fixed_yaw: bool) -> None:
        super().__init__(objective, fixed_yaw)
        self.H: list[float] = []
        self.restarts = 0

    def start(self, sj: tuple[float, ...]) -> None:
        self.H = self.objective.gauss_newton(sj)
        self.restarts = 0

    def matrix(self, z: list[float], sj: tuple[float, ...], binding: list[int]) -> HessianChoice:
        if self.fixed_yaw:
            decouple(self.H, 2, self.H[10])
        return self.H, cholesky4(self.H), False

    def update(
        self, z: list[float], z_new: list[float], grad: list[float], grad_new: list[float]
    ) -> None:
        step = [z_new[j] - z[j] for j in range(4)]
        dgrad = [grad_new[j] - grad[j] for j in range(4)]
        bfgs_update(self.H, step, dgrad)

    def restart(self, sj: tuple[float, ...]) -> bool:
        # The update has lost the curvature along free yaw's nearly flat direction: start again
        # from Gauss-Newton at this point.
        if self.restarts >= MAX_BFGS_RESTARTS:
            return False
        self.H = self.objective.gauss_newton(sj)
        self.restarts += 1
        return True


#: The strategies by ``SQPSettings.hessian``.
HESSIAN_STRATEGIES: dict[str, type[HessianStrategy]] = {
    "exact": ExactHessian,
    "gauss-newton": GaussNewtonHessian,
    "bfgs": BFGSHessian,
}


def make_positive_definite(
    objective: Objective,
    H: list[float],
    sj: tuple[float, ...],
    binding: list[int],
    fixed_yaw: bool,
) -> HessianChoice:
    """Repair an indefinite exact Hessian (large residual, or free yaw's flat direction):
    ``(H, cholesky(H) or None, exact curvature kept)``.

    Components at a bound whose gradient pushes outwards stay there in the QP whatever their
    curvature, so they are decoupled and keep only their Gauss-Newton diagonal (as in
    projected Newton methods); the free components keep their exact curvature, which is
    what gives fast local convergence with a large residual. If the free block is still
    indefinite, this iteration uses the Gauss-Newton matrix, which is always PD.

    The factor is None when a decoupled component rules out the interior Newton step: its
    Newton component is ``-g_j / H_jj``, which points out of the box at the bound it holds
    (a fixed yaw's component is not checked by that step, so it does not count).
    """
    if binding[0] or binding[1] or binding[2] or binding[3]:
        Hd = H[:]
        w = objective.wh
        for j in range(4):
            if binding[j]:
                # The Gauss-Newton diagonal entry (as in Objective.gauss_newton).
                a, b, c = sj[3 + j], sj[7 + j], sj[11 + j]
                decouple(Hd, j, a * a + b * b + c * c + w[j])
        Ld = cholesky4(Hd)
        if Ld is not None:
            interior_possible = not (
                binding[0] or binding[1] or binding[3] or (binding[2] and not fixed_yaw)
            )
            return Hd, (Ld if interior_possible else None), True
    gn = objective.gauss_newton(sj)
    return gn, cholesky4(gn), False


def bfgs_update(H: list[float], step: list[float], dgrad: list[float]) -> None:
    """Eq 12 in place, with Powell's damping keeping ``H`` PD when ``q'l`` is not positive.

    Bounds are linear, so the multiplier terms of eq 13 cancel and ``q`` (``dgrad``) is the
    change of ``grad f`` along ``l`` (``step``)."""
    Hl = [sum(H[4 * i + k] * step[k] for k in range(4)) for i in range(4)]
    lHl = sum(step[i] * Hl[i] for i in range(4))
    if not lHl > 1e-300:
        return
    q = dgrad
    ql = sum(q[i] * step[i] for i in range(4))
    if ql < 0.2 * lHl:
        theta = 0.8 * lHl / (lHl - ql)
        q = [theta * q[i] + (1.0 - theta) * Hl[i] for i in range(4)]
        ql = sum(q[i] * step[i] for i in range(4))
    for i in range(4):
        for j in range(4):
            H[4 * i + j] += q[i] * q[j] / ql - Hl[i] * Hl[j] / lHl


def curvature_threshold(H: list[float], indices: Iterable[int]) -> float:
    """Curvature magnitude below which negative curvature is treated as numerically flat:
    ``1e-6 * (1 + max |H_jj|)`` over ``indices``."""
    return 1e-6 * (1.0 + max(abs(H[5 * j]) for j in indices))


def decouple(H: list[float], j: int, diagonal: float) -> None:
    """Zero row and column ``j`` of the row-major 4x4 ``H`` in place, then set ``H[j, j]``."""
    a, b, c, d, e, f = _OFF_DIAGONAL[j]
    H[a] = H[b] = H[c] = H[d] = H[e] = H[f] = 0.0
    H[5 * j] = diagonal


#: Flat indices of row and column ``j`` of a row-major 4x4 matrix, its diagonal excluded.
_OFF_DIAGONAL = tuple(
    tuple(sorted(({4 * j + k for k in range(4)} | {4 * k + j for k in range(4)}) - {5 * j}))
    for j in range(4)
)
