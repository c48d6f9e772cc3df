"""The QP subproblem (eq 15) on the step's box, and the step the iteration searches along.

    min_d  1/2 d' H_k d + g_k' d     s.t.   lo - zeta_k <= d <= hi - zeta_k

All constraints are bounds, so the constraint gradients of eq 14 are unit vectors and the QP is
a box QP. :meth:`QPSubproblem.step` tries its exact solution by the cheapest route first: the
interior Newton step when no bound is active, then a KKT-verified guess of the active set (the
last step's, then the bounds that hold), a few passes of the active-set iteration, and only then
the QP back end (OSQP by default), whose answer is refined to an exact active set. A failed or
non-descent step becomes the projected-gradient step (:func:`descent_step`).
"""

from __future__ import annotations

import numpy as np

from rtalloc.core.engine.python_sqp.box import clip4
from rtalloc.core.engine.python_sqp.state import SampleRun
from rtalloc.core.qp import BoxQPSolver
from rtalloc.core.qp.active_set import active_set_iteration, solve_on_active_set4
from rtalloc.core.small_linalg import cholesky4_solve
from rtalloc.core.sqp_settings import SQPSettings

#: KKT tolerance of the exact refinement of a back end's answer (OSQPSettings.refine_tolerance).
REFINE_TOLERANCE = 1e-9
#: Passes of the active-set iteration tried before the QP back end.
ACTIVE_SET_PASSES = 6


class QPSubproblem:
    """The QP step of one engine, with its warm-start state: the last step's active set (the
    next first guess) and the arrays handed to the back end, allocated once.

    Parameters
    ----------
    qp : BoxQPSolver
        The back end (OSQP with a persistent workspace, or any of :mod:`rtalloc.core.qp`).
    settings : SQPSettings
        ``interior_step``, ``active_set_guess`` and ``constraint_tolerance`` are read here.
    fixed_yaw : bool
        Yaw is fixed: its step box is the point 0 and its row of ``H`` is decoupled.
    """

    def __init__(self, qp: BoxQPSolver, settings: SQPSettings, fixed_yaw: bool) -> None:
        self.qp = qp
        self.settings = settings
        self.fixed_yaw = fixed_yaw
        self._H = np.empty((4, 4))
        self._H_flat = self._H.reshape(16)
        self._g = np.empty(4)
        self._dl = np.empty(4)
        self._du = np.empty(4)
        # Active set of the last QP step (-1 lower, +1 upper, 0 free), the next first guess.
        self._side: list[int] = [0, 0, 0, 0]

    def reset(self) -> None:
        """Forget the remembered active set and the back end's warm start."""
        self._side = [0, 0, 0, 0]
        reset = getattr(self.qp, "reset", None)
        if reset is not None:
            reset()

    def step(
        self,
        escape: list[float] | None,
        H: list[float],
        L: list[float] | None,
        grad: list[float],
        z: list[float],
        binding: list[int],
        lo: list[float],
        hi: list[float],
        time_left: float | None,
        run: SampleRun,
    ) -> tuple[list[float], float] | None:
        """The step chain: the escape direction, else the first of the interior Newton step,
        the KKT-verified active-set guess and the QP back end that gives one; a failed or
        non-descent step becomes the projected-gradient step. ``(step, slope)``, or None when
        there is no descent direction in the box. The back end's iterations and failures are
        counted in ``run``."""
        cfg = self.settings
        z_0, z_1, z_2, z_3 = z
        dl = [lo[0] - z_0, lo[1] - z_1, lo[2] - z_2, lo[3] - z_3]
        du = [hi[0] - z_0, hi[1] - z_1, hi[2] - z_2, hi[3] - z_3]
        d = escape
        if d is None and cfg.interior_step and L is not None:
            d = self.interior_step(L, grad, dl, du)
        if d is None and cfg.active_set_guess:
            d = self.guess_active_set(H, grad, dl, du, binding)
        if d is None:
            d, its = self.backend_step(H, grad, dl, du, time_left)
            run.qp_iterations += its
            run.qp_failures += d is None
        d, slope = descent_step(d, escape is not None, H, grad, dl, du)
        return None if d is None else (d, slope)

    def interior_step(
        self, L: list[float], grad: list[float], dl: list[float], du: list[float]
    ) -> list[float] | None:
        """The Newton step ``-H^-1 g`` if it lies strictly inside the step box: then it is the
        QP's exact solution (no bound active) and the back end is not needed. A fixed yaw is
        decoupled in H; its zero gradient entry gives a zero step."""
        fixed_yaw = self.fixed_yaw
        g2 = 0.0 if fixed_yaw else -grad[2]
        n0, n1, n2, n3 = cholesky4_solve(L, [-grad[0], -grad[1], g2, -grad[3]])
        if (
            dl[0] < n0 < du[0]
            and dl[1] < n1 < du[1]
            and (fixed_yaw or dl[2] < n2 < du[2])
            and dl[3] < n3 < du[3]
        ):
            return [n0, n1, n2, n3]
        return None

    def guess_active_set(
        self,
        H: list[float],
        grad: list[float],
        dl: list[float],
        du: list[float],
        binding: list[int],
    ) -> list[float] | None:
        """The QP step from a guessed active set, if KKT-verified (``active_set_guess``);
        ``binding``: the bounds that hold at the iterate
        (:func:`~rtalloc.core.engine.python_sqp.box.binding_sides`)."""
        if self.fixed_yaw:
            binding = binding[:]
            binding[2] = -1  # the fixed yaw's step box is the point 0
        tol = self.settings.constraint_tolerance
        for side in (self._side, binding):
            if not (side[0] or side[1] or side[2] or side[3]):
                continue
            sol = solve_on_active_set4(H, grad, dl, du, side, tol)
            if sol is not None:
                self._side = side
                return clip4(sol[0], dl, du)
            if side == binding:
                break
        # Neither guess: iterate the active set from the binding bounds (a few exact solves of
        # at most 4x4, each far cheaper than the back end) before calling the back end.
        rows = [H[0:4], H[4:8], H[8:12], H[12:16]]
        found = active_set_iteration(rows, grad, dl, du, binding, tol, ACTIVE_SET_PASSES)
        if found is None:
            return None
        self._side = found[1]
        return found[0]

    def backend_step(
        self,
        H: list[float],
        grad: list[float],
        dl: list[float],
        du: list[float],
        time_left: float | None,
    ) -> tuple[list[float] | None, int]:
        """The QP through the back end: ``(step or None, back-end iterations)``."""
        self._H_flat[:] = H
        self._g[:] = grad
        self._dl[:] = dl
        self._du[:] = du
        sol = self.qp.solve(self._H, self._g, self._dl, self._du, time_left)
        x = sol.x.tolist() if sol.status.usable else None
        if x is not None:
            # An ADMM answer whose active set did not refine exactly: iterate the active set
            # from it, so that an inexact step cannot turn a flat valley into a crawl.
            y = sol.y.tolist()
            side = [
                -1 if x[j] - dl[j] < -y[j] else (1 if du[j] - x[j] < y[j] else 0) for j in range(4)
            ]
            rows = [H[0:4], H[4:8], H[8:12], H[12:16]]
            found = active_set_iteration(
                rows, grad, dl, du, side, REFINE_TOLERANCE, ACTIVE_SET_PASSES
            )
            if found is not None:
                x = found[0]
        tol = self.settings.constraint_tolerance
        if x is None or not all(dl[j] - tol <= x[j] <= du[j] + tol for j in range(4)):
            return None, sol.iterations
        d = [min(max(x[j], dl[j]), du[j]) for j in range(4)]
        self._side = [-1 if d[j] <= dl[j] else (1 if d[j] >= du[j] else 0) for j in range(4)]
        return d, sol.iterations


def descent_step(
    d: list[float] | None,
    escaping: bool,
    H: list[float],
    grad: list[float],
    dl: list[float],
    du: list[float],
) -> tuple[list[float] | None, float]:
    """The step to search along and its slope ``grad' d``: an escape step as it is (any
    decrease of f is accepted); a failed or non-descent QP step replaced by the gradient step
    scaled by the largest curvature and clipped to the step box, a descent direction wherever the
    gradient is not zero in the box. ``(None, slope)`` when even that does not descend."""
    slope = 0.0 if d is None else grad[0] * d[0] + grad[1] * d[1] + grad[2] * d[2] + grad[3] * d[3]
    if escaping:
        return d, min(slope, 0.0)
    if d is not None and slope < 0.0:
        return d, slope
    scale = 1.0 / max(max(abs(h) for h in H), 1e-12)
    d = [min(max(-scale * grad[j], dl[j]), du[j]) for j in range(4)]
    slope = sum(grad[j] * d[j] for j in range(4))
    return (d if slope < 0.0 else None), slope
