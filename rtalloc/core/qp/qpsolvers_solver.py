"""Back end through ``qpsolvers``: any installed QP solver on the same SQP iterations.

For comparison, not for the hot loop: ``qpsolvers`` builds its problem and converts the box for
solvers without native bounds on every call. The previous solution is passed as ``initvals``
where the solver uses it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.qp.problem import BoxQPSolution, QPStatus

log = logging.getLogger(__name__)


def _iterations(extras: dict[str, object]) -> int:
    """Best-effort iteration count from a ``qpsolvers`` solution's ``extras``."""
    if "iterations" in extras:  # quadprog: [iterations, constraints dropped]
        its = np.asarray(extras["iterations"]).reshape(-1)
        return int(its[0]) if its.size else 0
    info = extras.get("info")
    for attr in ("iter", "iter_ext"):  # proxqp, osqp
        if info is not None and hasattr(info, attr):
            return int(getattr(info, attr))
    return 0


_TIGHT_OPTIONS: dict[str, dict[str, float]] = {
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9},
}


class QPSolversBoxSolver:
    """``min 1/2 x'Px + q'x  s.t.  l <= x <= u`` solved by ``qpsolvers.solve_problem``."""

    def __init__(self, solver: str, n: int = 4) -> None:
        # qpsolvers is imported by the first back end that needs it: a comparison tool, it costs
        # a quarter of a second at import.
        import qpsolvers

        self._qpsolvers = qpsolvers
        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"qpsolvers back end {solver!r} is not installed; available: "
                f"{', '.join(qpsolvers.available_solvers)} (pip install 'rtalloc[bench]')"
            )
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self.n = n
        self._x_prev: NDArray[np.float64] | None = None
        # Iterative back ends default to ~1e-5 accuracy, coarser than the SQP's 1e-6
        # constraint tolerance; active-set ones (daqp, quadprog) are exact.
        self.options: dict[str, Any] = dict(_TIGHT_OPTIONS.get(solver, {}))

    def reset(self) -> None:
        self._x_prev = None

    def solve(
        self,
        P: NDArray[np.float64],
        q: NDArray[np.float64],
        l: NDArray[np.float64],  # noqa: E741
        u: NDArray[np.float64],
        time_limit: float | None = None,
    ) -> BoxQPSolution:
        qpsolvers = self._qpsolvers
        problem = qpsolvers.Problem(P.copy(), q.copy(), lb=l.copy(), ub=u.copy())
        x0 = None
        if self._x_prev is not None:
            x0 = np.clip(self._x_prev, l, u)
        try:
            sol = qpsolvers.solve_problem(problem, solver=self.solver, initvals=x0, **self.options)
        except Exception as exc:  # back ends raise their own types on bad problems
            log.debug("qpsolvers %s raised %r", self.solver, exc)
            return BoxQPSolution(np.zeros(self.n), np.zeros(self.n), QPStatus.FAILED, 0, repr(exc))
        x = sol.x
        if not sol.found or x is None or not np.isfinite(x).all():
            self._x_prev = None
            return BoxQPSolution(
                np.zeros(self.n), np.zeros(self.n), QPStatus.FAILED, 0, "not found"
            )
        y = sol.z_box if sol.z_box is not None else np.zeros(self.n)
        self._x_prev = np.array(x, dtype=np.float64)
        return BoxQPSolution(
            self._x_prev.copy(),
            np.asarray(y, dtype=np.float64),
            QPStatus.SOLVED,
            _iterations(sol.extras or {}),
            "found",
        )
