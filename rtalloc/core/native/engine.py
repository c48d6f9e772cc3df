"""The native SQP engine: ``rtalloc_solve`` of ``csrc/rtalloc_sqp.c``, built at install.

``pip install`` compiles the C SQP, OSQP's generated workspace and the CPython call of
``csrc/rtalloc_pyext.c`` into one extension module, ``rtalloc.core.native._rtalloc_native``
(``setup.py``). Nothing is compiled at run time. The problem, settings and warm-start state are
ctypes structures owned here (built once; the yaw target changes between calls); the extension's
``Caller`` reads ``tau`` and ``zeta_prev`` straight from float64 arrays and builds the
:class:`~rtalloc.AllocationResult` in C, about 1 us of overhead on this machine. The same
shared object is opened with ctypes (one OSQP workspace) for the state reset and for timing inside
C. The GIL is held throughout (``ctypes.PyDLL``; the extension does not release it), so two Python
threads never enter the shared OSQP workspace at once.
"""

from __future__ import annotations

import ctypes
import importlib
import math
from importlib import resources
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rtalloc.core.engine.base import SQPEngine, SQPProblem
from rtalloc.core.inputs import MAX_ACCELERATION, as_vector
from rtalloc.core.native.workspace import source_digest
from rtalloc.core.result import AllocationResult, AllocationStatus
from rtalloc.core.sqp_settings import Engine, Hessian, SQPSettings

#: The installed extension module (setup.py).
EXTENSION_MODULE = "rtalloc.core.native._rtalloc_native"
_real = ctypes.c_double


class NativeUnavailableError(RuntimeError):
    """The native engine is not installed here (the install had no working C compiler)."""


class Problem(ctypes.Structure):
    """``rtalloc_problem`` (rtalloc_embedded.h); the layout is checked against C by a test."""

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
    """``rtalloc_settings``."""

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
    """``rtalloc_state``."""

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
    """``rtalloc_info``."""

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


#: C status codes (``enum rtalloc_status``) as AllocationStatus, indexed by code.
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
#: ``enum rtalloc_hessian``: the Hessians the C SQP has.
HESSIAN_CODES = {Hessian.EXACT: 0, Hessian.GAUSS_NEWTON: 1}
#: The active-set refinement's KKT tolerance (OSQPSettings.refine_tolerance).
REFINE_TOLERANCE = 1e-9

_EXTENSION: ModuleType | None = None
_LIBRARY: ctypes.PyDLL | None = None


def extension() -> ModuleType:
    """The installed extension module; :class:`NativeUnavailableError` when it is missing."""
    global _EXTENSION
    if _EXTENSION is None:
        try:
            module = importlib.import_module(EXTENSION_MODULE)
        except ImportError as exc:
            raise NativeUnavailableError(
                f"the native engine is not installed ({exc}); reinstall rtalloc with a C "
                "compiler (pip install -e .) or use engine='python'"
            ) from exc
        csrc = resources.files("rtalloc.core").joinpath("csrc")
        expected = source_digest(lambda name: csrc.joinpath(name).read_text())
        built = getattr(module, "source_digest", None)
        if built != expected:
            raise NativeUnavailableError(
                f"the installed native engine was built from other sources ({built} vs "
                f"{expected}: a stale build); reinstall rtalloc (pip install -e .)"
            )
        _EXTENSION = module
    return _EXTENSION


def load_library() -> ctypes.PyDLL:
    """The extension's shared object through ctypes (the same loaded object: one workspace)."""
    global _LIBRARY
    if _LIBRARY is None:
        path = extension().__file__
        assert path is not None
        lib = ctypes.PyDLL(path)
        lib.rtalloc_solve.restype = ctypes.c_int
        lib.rtalloc_monotonic.restype = ctypes.c_double
        lib.rtalloc_state_reset.restype = None
        _LIBRARY = lib
    return _LIBRARY


def available() -> bool:
    """Whether the native engine is installed and loads."""
    try:
        load_library()
    except (NativeUnavailableError, OSError):
        return False
    return True


def c_settings(settings: SQPSettings) -> Settings:
    """``settings`` as the C struct; ValueError for a Hessian the C SQP does not have."""
    if settings.hessian not in HESSIAN_CODES:
        raise ValueError(
            f"the native engine has the exact and Gauss-Newton Hessians, not {settings.hessian!r}"
        )
    s = settings
    return Settings(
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
        REFINE_TOLERANCE,
    )


class NativeSQPEngine(SQPEngine):
    """One native allocator: its problem, settings and warm-start state in C structs."""

    kind = Engine.NATIVE

    def __init__(self, problem: SQPProblem, settings: SQPSettings, yaw_target: float) -> None:
        self.settings = c_settings(settings)
        self.lib = lib = load_library()
        self.problem = Problem(
            problem.mass,
            problem.g,
            problem.hover_thrust,
            (_real * 4)(*problem.lower),
            (_real * 4)(*problem.upper),
            (_real * 4)(*problem.rate),
            int(problem.yaw is not None),
            0.0 if problem.yaw is None else problem.yaw,
            (_real * 4)(*problem.weights),
            problem.yaw_weight,
            yaw_target,
            MAX_ACCELERATION,
        )
        self.state = State()
        self.state.clock = ctypes.cast(lib.rtalloc_monotonic, ctypes.c_void_p).value
        lib.rtalloc_state_reset(ctypes.byref(self.state))
        #: ``caller(tau, zeta_prev, budget) -> AllocationResult`` (float64 arrays of shape (3,)
        #: and (4,); TypeError otherwise).
        self.caller: Any = extension().Caller(
            ctypes.addressof(self.problem),
            ctypes.addressof(self.settings),
            ctypes.addressof(self.state),
            AllocationResult,
            STATUSES,
        )

    def allocate(
        self, tau: ArrayLike, zeta_prev: ArrayLike, deadline: float | None, t0: float
    ) -> AllocationResult | None:
        budget = math.inf if deadline is None else deadline - t0
        try:
            result: AllocationResult = self.caller(tau, zeta_prev, budget)
        except TypeError:  # not float64 vectors: the checked conversion, then again
            tau_v = np.ascontiguousarray(as_vector(tau, 3, "tau"))
            prev_v = np.ascontiguousarray(as_vector(zeta_prev, 4, "zeta_prev"))
            result = self.caller(tau_v, prev_v, budget)
        if result.status is AllocationStatus.INVALID_INPUT:
            return None
        return result

    def reset(self) -> None:
        self.lib.rtalloc_state_reset(ctypes.byref(self.state))

    def set_yaw_target(self, yaw_target: float) -> None:
        self.problem.yaw_target = yaw_target
