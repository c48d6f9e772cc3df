"""OSQP back end: one persistent workspace, updated in place and warm-started.

The SQP subproblem always has the same structure: a dense 4x4 ``P`` (stored as its upper
triangle, 10 non-zeros, as OSQP requires) and ``A = I`` (the step's box). The workspace is set up
once; each solve only updates ``P``'s values and ``q, l, u`` and re-solves from the previous
primal/dual solution (OSQP's ``warm_starting``), across SQP iterations and across samples.

Speed: the public ``osqp.OSQP.update``/``solve`` wrappers cost about 25 us + 15 us per call on
top of the C solver (argument caching for derivatives, a ``SimpleNamespace`` per result),
measured here with osqp 1.1.3; this module calls the compiled workspace object directly
(``OSQP._solver``) when it has the expected methods, and the public API otherwise.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from rtalloc.core.qp.active_set import solve_on_active_set
from rtalloc.core.qp.problem import BoxQPSolution, QPStatus

log = logging.getLogger(__name__)

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_INACCURATE = {
    int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE),
    int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED),
    int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED),
}
#: OSQP's own "no time limit" value (seconds).
_NO_TIME_LIMIT = 1e10


@dataclass(frozen=True, slots=True)
class OSQPSettings:
    """OSQP settings for the 4-variable box QP, chosen by measurement (see bench/README).

    Attributes
    ----------
    eps_abs, eps_rel : float
        ADMM termination tolerances. The active-set refinement makes the final ``x`` exact, so
        ADMM only has to identify the active set. Measured over a smooth saturating sequence
        (400 samples, every step through OSQP): 1e-4 needs 9185 ADMM iterations warm vs 11510
        cold; 1e-5 needs more (16535) and warm starting then stops paying off.
    max_iter : int
        ADMM iteration cap per QP (bounds the worst case).
    polishing : bool
        OSQP's own polishing. Off: it prints "Polishing not needed ..." to stdout from C
        whenever no bound is active, whatever ``verbose`` says (osqp 1.1.3). The same
        refinement is done here instead, silently (``refine_active_set``).
    adaptive_rho : bool
        Let OSQP adapt the ADMM step size.
    adaptive_rho_interval : int
        Fixed number of iterations between rho updates. OSQP's default (0) times its own setup to
        choose it, which makes the iteration sequence depend on machine load; a fixed value keeps
        the solver deterministic.
    check_termination : int
        Iterations between convergence checks.
    warm_starting : bool
        Start each solve from the previous primal and dual solution.
    scaling : int
        Ruiz equilibration passes (the angle and thrust columns differ by ~100x in curvature).
    refine_tolerance : float
        Feasibility and multiplier-sign tolerance when checking the refined solution.
    """

    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 400
    polishing: bool = False
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25
    check_termination: int = 5
    warm_starting: bool = True
    scaling: int = 10
    refine_tolerance: float = 1e-9

    def as_kwargs(self) -> dict[str, float | int | bool]:
        """The OSQP settings as keyword arguments of ``OSQP.setup``."""
        kwargs = asdict(self)
        del kwargs["refine_tolerance"]
        return kwargs


def refine_active_set(
    P: NDArray[np.float64],
    q: NDArray[np.float64],
    l: NDArray[np.float64],  # noqa: E741
    u: NDArray[np.float64],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    tol: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Exact solution of the box QP on the active set that an approximate ``(x, y)`` suggests.

    A bound is taken as active when it is closer than its multiplier says (OSQP's polishing
    rule): lower if ``x_i - l_i < -y_i``, upper if ``u_i - x_i < y_i``. With the active
    components fixed at their bounds, the free ones solve ``P_FF x_F = -(q_F + P_FA x_A)``. The
    result is returned only if it is a KKT point: inside the box and with every active bound's
    multiplier of the right sign (to ``tol``); otherwise ``None`` and the caller keeps ``x``.
    Returns ``(x, y)`` with ``y = -(P x + q)`` on active bounds and 0 on free ones.
    """
    ql, ll, ul, xl, yl = q.tolist(), l.tolist(), u.tolist(), x.tolist(), y.tolist()
    side = [0] * len(ql)  # -1 lower active, +1 upper active, 0 free
    for i in range(len(ql)):
        if xl[i] - ll[i] < -yl[i]:
            side[i] = -1
        elif ul[i] - xl[i] < yl[i]:
            side[i] = 1
    sol = solve_on_active_set(P.tolist(), ql, ll, ul, side, tol)
    if sol is None:
        return None
    return np.array(sol[0]), np.array(sol[1])


def osqp_solution(
    status_val: int,
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    iterations: int,
    detail: str,
    P: NDArray[np.float64],
    q: NDArray[np.float64],
    l: NDArray[np.float64],  # noqa: E741
    u: NDArray[np.float64],
    refine_tolerance: float,
) -> BoxQPSolution:
    """Classify OSQP's ``status_val`` and never trust ``x`` blindly: solved, or inaccurate
    (inaccurate, iteration or time limit) with a finite iterate, is usable and is then refined
    exactly on its active set (``refine_active_set``); anything else (infeasible, non-convex,
    non-finite) is FAILED. Shared by the Python-interface and the generated-code back ends."""
    if status_val == _SOLVED:
        status = QPStatus.SOLVED
    elif status_val in _INACCURATE:
        status = QPStatus.INACCURATE
    else:
        status = QPStatus.FAILED
    if status.usable and not (np.isfinite(x).all() and np.isfinite(y).all()):
        status = QPStatus.FAILED
    if status.usable:
        refined = refine_active_set(P, q, l, u, x, y, refine_tolerance)
        if refined is not None:
            x, y = refined
            status = QPStatus.SOLVED
    return BoxQPSolution(x, y, status, iterations, detail)


def _upper_triangle_csc_indices(n: int) -> NDArray[np.intp]:
    """Flat indices into an (n, n) C-ordered array of the upper triangle, in CSC order."""
    return np.array([i * n + j for j in range(n) for i in range(j + 1)], dtype=np.intp)


class OSQPBoxSolver:
    """Persistent OSQP workspace for ``min 1/2 x'Px + q'x  s.t.  l <= x <= u``, ``x in R^n``."""

    name = "osqp"

    def __init__(self, n: int = 4, settings: OSQPSettings | None = None) -> None:
        self.n = n
        self.settings = settings or OSQPSettings()
        self._triu = _upper_triangle_csc_indices(n)
        self._Px = np.empty(self._triu.size)
        self._time_limit = _NO_TIME_LIMIT
        self._setup()

    def _setup(self) -> None:
        n = self.n
        # Dense upper-triangular pattern with a PD placeholder; only values change later.
        P0 = sp.csc_matrix(np.triu(np.ones((n, n))) + n * np.eye(n))
        A = sp.identity(n, format="csc")
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            P0, np.zeros(n), A, -np.ones(n), np.ones(n), verbose=False, **self.settings.as_kwargs()
        )
        ext = getattr(self._osqp, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None
        self._time_limit = _NO_TIME_LIMIT

    def reset(self) -> None:
        """Forget the warm start (zero primal and dual start point)."""
        self._osqp.warm_start(x=np.zeros(self.n), y=np.zeros(self.n))

    def _set_time_limit(self, time_limit: float | None) -> None:
        limit = _NO_TIME_LIMIT if time_limit is None else max(float(time_limit), 1e-9)
        if limit != self._time_limit:
            self._osqp.update_settings(time_limit=limit)
            self._time_limit = limit

    def solve(
        self,
        P: NDArray[np.float64],
        q: NDArray[np.float64],
        l: NDArray[np.float64],  # noqa: E741
        u: NDArray[np.float64],
        time_limit: float | None = None,
    ) -> BoxQPSolution:
        np.take(P, self._triu, out=self._Px)
        if time_limit is not None or self._time_limit != _NO_TIME_LIMIT:
            self._set_time_limit(time_limit)
        ext = self._ext
        if ext is not None:
            ext.update_data_mat(P_x=self._Px, P_i=None, A_x=None, A_i=None)
            ext.update_data_vec(q=q, l=l, u=u)
            ext.solve()
            info = ext.info
            status_val = int(info.status_val)
            iterations = int(info.iter)
            x = ext.solution.x
            y = ext.solution.y
            detail = info.status
        else:  # pragma: no cover - only with an osqp whose internals differ
            self._osqp.update(Px=self._Px, q=q, l=l, u=u)
            res = self._osqp.solve(raise_error=False)
            status_val = int(res.info.status_val)
            iterations = int(res.info.iter)
            x, y, detail = res.x, res.y, res.info.status
        sol = osqp_solution(
            status_val, x, y, iterations, str(detail), P, q, l, u, self.settings.refine_tolerance
        )
        if sol.status is QPStatus.FAILED:
            log.debug("OSQP returned %s after %d iterations", detail, iterations)
            # A failed solve can leave a poisoned iterate as the next warm start.
            self.reset()
        return sol
