"""Python binding of the native SQP (``rtalloc_solve`` in ``csrc/rtalloc_sqp.c``).

The problem, settings and warm-start state are ctypes structures owned here (built once, changed
between calls through ctypes). The call itself goes, by measurement, through the small CPython
extension type of ``csrc/rtalloc_pyext.c`` when it was built (Python and numpy headers present):
it reads ``tau`` and ``zeta_prev`` straight from float64 arrays and builds the
:class:`AllocationResult` in C, about 1 us of overhead on this machine, against about 4-6 us for
the same call through ctypes (argument conversion, a numpy copy in and out, six reads of the
info structure and the result built in Python). Without the headers the ctypes path is used.
Both keep the GIL (``ctypes.PyDLL``; the extension does not release it), so two Python threads
never enter the shared OSQP workspace at once.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.inputs import MAX_ACCELERATION
from rtalloc.core.native.build import is_extension, library_path
from rtalloc.core.result import AllocationResult, AllocationStatus

if TYPE_CHECKING:
    from rtalloc.core.bounds import AllocationBounds
    from rtalloc.core.params import QuadParams
    from rtalloc.core.sqp import SQPSettings

_real = ctypes.c_double
_CLOCK = ctypes.CFUNCTYPE(ctypes.c_double)


class Problem(ctypes.Structure):
    _fields_ = [
        ("mass", _real),
        ("g", _real),
        ("hover_thrust", _real),
        ("lower", _real * 4),
        ("upper", _real * 4),
        ("rate", _real * 4),
        ("fixed_yaw", ctypes.c_int),
        ("yaw", _real),
        ("weight", _real * 4),
        ("yaw_weight", _real),
        ("yaw_target", _real),
        ("max_acceleration", _real),
    ]


class Settings(ctypes.Structure):
    _fields_ = [
        ("max_iterations", ctypes.c_int),
        ("max_function_evaluations", ctypes.c_int),
        ("stall_iterations", ctypes.c_int),
        ("hessian", ctypes.c_int),
        ("interior_step", ctypes.c_int),
        ("active_set_guess", ctypes.c_int),
        ("second_order", ctypes.c_int),
        ("predicted_start", ctypes.c_int),
        ("optimality_tolerance", _real),
        ("function_tolerance", _real),
        ("constraint_tolerance", _real),
        ("step_tolerance", _real),
        ("armijo", _real),
        ("backtrack", _real),
        ("refine_tolerance", _real),
    ]


class State(ctypes.Structure):
    _fields_ = [
        ("side", ctypes.c_int * 4),
        ("qp_x", _real * 4),
        ("qp_y", _real * 4),
        ("qp_rho", ctypes.c_double),
        ("clock", ctypes.c_void_p),
        ("last_prev", _real * 4),
        ("last_out", _real * 4),
        ("have_last", ctypes.c_int),
    ]


class Info(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_int),
        ("iterations", ctypes.c_int),
        ("qp_iterations", ctypes.c_int),
        ("qp_calls", ctypes.c_int),
        ("function_evaluations", ctypes.c_int),
        ("box_relaxed", ctypes.c_int),
        ("residual", _real),
        ("optimality", _real),
    ]


#: C status codes (rtalloc_embedded.h) as AllocationStatus, indexed by code.
STATUSES = (
    AllocationStatus.CONVERGED,
    AllocationStatus.FUNCTION_TOLERANCE,
    AllocationStatus.STEP_TOLERANCE,
    AllocationStatus.MAX_ITERATIONS,
    AllocationStatus.MAX_FUNCTION_EVALUATIONS,
    AllocationStatus.QP_FAILED,
    AllocationStatus.INVALID_INPUT,
    AllocationStatus.DEADLINE,
    AllocationStatus.FALLBACK,
)
HESSIAN_CODES = {"exact": 0, "gauss-newton": 1}

_LIBRARY: ctypes.PyDLL | None = None
_EXTENSION: ModuleType | None = None


def load_library() -> ctypes.PyDLL:
    """The native library, built on first use (one per process), and its extension module
    when it is one (:data:`_EXTENSION`)."""
    global _LIBRARY, _EXTENSION
    if _LIBRARY is None:
        path = library_path()
        if is_extension(path):
            loader = importlib.machinery.ExtensionFileLoader("_rtalloc_native", str(path))
            spec = importlib.util.spec_from_file_location("_rtalloc_native", path, loader=loader)
            assert spec is not None
            module = importlib.util.module_from_spec(spec)
            loader.exec_module(module)
            _EXTENSION = module
        lib = ctypes.PyDLL(str(path))  # the same loaded object: one OSQP workspace
        lib.rtalloc_solve.restype = ctypes.c_int
        lib.rtalloc_monotonic.restype = ctypes.c_double
        lib.rtalloc_state_reset.restype = None
        _LIBRARY = lib
    return _LIBRARY


class NativeSQP:
    """One native allocator: its problem, settings and warm-start state in C structs.

    ``solve(budget)`` reads ``tau`` and ``zeta_prev`` from :attr:`inputs` (7 doubles) and leaves
    ``zeta`` in :attr:`output` and the counters in :attr:`info`.
    """

    def __init__(
        self,
        params: QuadParams,
        bounds: AllocationBounds,
        yaw: float | None,
        settings: SQPSettings,
        weights: list[float],
        yaw_weight: float,
        yaw_target: float,
    ) -> None:
        if settings.hessian not in HESSIAN_CODES:
            raise ValueError(
                "the native engine has the exact and Gauss-Newton Hessians, "
                f"not {settings.hessian!r}"
            )
        self.lib = lib = load_library()
        self.problem = Problem(
            params.mass,
            params.g,
            params.hover_thrust,
            (_real * 4)(*bounds.lower.tolist()),
            (_real * 4)(*bounds.upper.tolist()),
            (_real * 4)(*bounds.rate.tolist()),
            int(yaw is not None),
            0.0 if yaw is None else float(yaw),
            (_real * 4)(*weights),
            yaw_weight,
            yaw_target,
            MAX_ACCELERATION,
        )
        s = settings
        self.settings = Settings(
            s.max_iterations,
            s.max_function_evaluations,
            s.stall_iterations,
            HESSIAN_CODES[s.hessian],
            int(s.interior_step),
            int(s.active_set_guess),
            int(s.second_order),
            int(s.predicted_start),
            s.optimality_tolerance,
            s.function_tolerance,
            s.constraint_tolerance,
            s.step_tolerance,
            s.armijo,
            s.backtrack,
            1e-9,
        )
        self.state = State()
        self.state.clock = ctypes.cast(lib.rtalloc_monotonic, ctypes.c_void_p).value
        lib.rtalloc_state_reset(ctypes.byref(self.state))
        self.info = Info()
        self._in = (_real * 7)()
        self._out = (_real * 4)()
        #: numpy views of the C buffers: tau (3) + zeta_prev (4), and zeta.
        self.inputs: NDArray[np.float64] = np.ctypeslib.as_array(self._in)
        self.output: NDArray[np.float64] = np.ctypeslib.as_array(self._out)
        self._solve = lib.rtalloc_solve
        self._args = (
            ctypes.byref(self.problem),
            ctypes.byref(self.settings),
            ctypes.byref(self.state),
            ctypes.byref(self._in),
            ctypes.byref(self._in, 3 * 8),
        )
        self._out_ref = ctypes.byref(self._out)
        self._info_ref = ctypes.byref(self.info)
        #: ``caller(tau, zeta_prev, budget) -> AllocationResult`` (float64 arrays of shape (3,)
        #: and (4,); TypeError otherwise), or None without the extension.
        self.caller: Any = None
        if _EXTENSION is not None:
            self.caller = _EXTENSION.Caller(
                ctypes.addressof(self.problem),
                ctypes.addressof(self.settings),
                ctypes.addressof(self.state),
                AllocationResult,
                STATUSES,
            )

    def solve(self, budget: float) -> int:
        """Run ``rtalloc_solve`` on :attr:`inputs`; ``budget`` seconds (inf: none)."""
        p, s, st, tau, prev = self._args
        return int(
            self._solve(p, s, st, tau, prev, ctypes.c_double(budget), self._out_ref, self._info_ref)
        )

    def reset(self) -> None:
        self.lib.rtalloc_state_reset(ctypes.byref(self.state))

    def set_yaw_target(self, yaw_target: float) -> None:
        """The yaw preference's heading [rad] (checked by the caller)."""
        self.problem.yaw_target = yaw_target
