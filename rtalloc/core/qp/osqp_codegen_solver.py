"""Generated OSQP back end: the QP step through the C workspace of ``rtalloc codegen``.

The workspace is OSQP's generated code for this very problem (4 variables, dense upper
triangular P, A = I, the settings of :class:`~rtalloc.core.qp.OSQPSettings`), compiled into
``librtalloc_embedded_shared.so`` and called with ctypes. Its solution goes through the same
exact active-set refinement as the regular OSQP back end, so both give the same steps to
solver tolerance. Embedded OSQP has no clock: ``time_limit`` is ignored (the iteration cap
bounds the time).
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.qp.osqp_solver import osqp_solution
from rtalloc.core.qp.problem import BoxQPSolution, QPStatus

#: Where ``qp="osqp-codegen"`` looks for the build (``qp="osqp-codegen:DIR"`` overrides).
DEFAULT_DIR_ENV = "RTALLOC_CODEGEN_DIR"
DEFAULT_DIR = "rtalloc-codegen"
#: The generated QP step built as a shared library, in ``<folder>/build`` (``rtalloc codegen``).
SHARED_LIBRARY = "librtalloc_embedded_shared.so"
#: Flat indices of P's upper triangle in CSC order.
_TRIU = np.array([i * 4 + j for j in range(4) for i in range(j + 1)], dtype=np.intp)


def find_shared_library(folder: str | Path) -> Path:
    path = Path(folder) / "build" / SHARED_LIBRARY
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: run `rtalloc codegen --out {folder}` first")
    return path


class OSQPCodegenBoxSolver:
    """``min 1/2 x'Px + q'x  s.t.  l <= x <= u`` (n = 4) through the generated workspace."""

    name = "osqp-codegen"

    def __init__(self, folder: str | Path | None = None, refine_tolerance: float = 1e-9) -> None:
        folder = folder or os.environ.get(DEFAULT_DIR_ENV, DEFAULT_DIR)
        self.lib = ctypes.CDLL(str(find_shared_library(folder)))
        self.lib.rtalloc_qp_solve.restype = ctypes.c_int
        self.lib.rtalloc_qp_solve.argtypes = [ctypes.c_void_p] * 6 + [ctypes.c_void_p]
        self.refine_tolerance = refine_tolerance
        self._Px = np.zeros(10)
        self._q = np.zeros(4)
        self._l = np.zeros(4)
        self._u = np.zeros(4)
        self._x = np.zeros(4)
        self._y = np.zeros(4)
        self._it = ctypes.c_int(0)
        self._args = (
            self._Px.ctypes.data, self._q.ctypes.data, self._l.ctypes.data,
            self._u.ctypes.data, self._x.ctypes.data, self._y.ctypes.data,
            ctypes.addressof(self._it),
        )  # fmt: skip

    def reset(self) -> None:
        self.lib.rtalloc_qp_reset()

    def solve(
        self,
        P: NDArray[np.float64],
        q: NDArray[np.float64],
        l: NDArray[np.float64],  # noqa: E741
        u: NDArray[np.float64],
        time_limit: float | None = None,
    ) -> BoxQPSolution:
        np.take(P, _TRIU, out=self._Px)
        self._q[:] = q
        self._l[:] = l
        self._u[:] = u
        status_val = self.lib.rtalloc_qp_solve(*self._args)
        sol = osqp_solution(
            status_val,
            self._x.copy(),
            self._y.copy(),
            int(self._it.value),
            f"status_val {status_val}",
            P,
            q,
            l,
            u,
            self.refine_tolerance,
        )
        if sol.status is QPStatus.FAILED:
            self.reset()
        return sol
