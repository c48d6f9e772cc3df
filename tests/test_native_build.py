"""What must agree between the C and Python sides, and between hand-unrolled hot-path copies
and the general code they replace: checked here rather than by comment.

- the ctypes mirrors of the C structs against the layout the C compiler produced (the installed
  extension reports sizeof and offsetof);
- the C header's status and Hessian codes, and the C constants, against their Python twins;
- the OSQP settings baked into the installed workspace against the Python back end's;
- the unrolled 4-variable routines of the Python engine against the general ones, bit for bit.

Tests that need the extension fail (never skip) when it is not installed.
"""

from __future__ import annotations

import ctypes
import itertools
import re
from importlib import resources

import numpy as np
import pytest

from rtalloc.core.allocator_base import box_optimality
from rtalloc.core.engine.python_sqp import engine, line_search, qp_subproblem, saddle, stopping
from rtalloc.core.native import engine as native
from rtalloc.core.native.workspace import WORKSPACE_SETTINGS
from rtalloc.core.qp.active_set import solve_on_active_set, solve_on_active_set4
from rtalloc.core.qp.osqp_solver import OSQPSettings
from rtalloc.core.result import AllocationStatus
from rtalloc.core.small_linalg import cholesky4, cholesky4_solve, solve_spd
from rtalloc.core.sqp_settings import Hessian
from rtalloc.core.valley import GOLDEN_STEPS, GRID_INTERVALS
from rtalloc.rt import native_thread
from rtalloc.sim import native_loop
from rtalloc.sim.control import AntiWindup

CSRC = resources.files("rtalloc.core").joinpath("csrc")


def c_source(name: str) -> str:
    return CSRC.joinpath(name).read_text()


def c_enum(header: str, name: str) -> dict[str, int]:
    body = re.search(r"enum " + name + r"\s*\{(.*?)\};", header, re.S)
    assert body is not None, name
    text = re.sub(r"/\*.*?\*/", "", body.group(1), flags=re.S)
    out = {}
    for item in text.split(","):
        if item.strip():
            key, value = item.split("=")
            out[key.strip()] = int(value)
    return out


def c_defines(source: str) -> dict[str, str]:
    return dict(re.findall(r"^#define (RTALLOC_[A-Z_]+) (\S.*)$", source, re.M))


def test_the_native_engine_is_installed() -> None:
    """The suite runs both engines; the default (auto) must mean the same everywhere, so a
    test run without the extension fails here instead of silently testing only Python."""
    assert native.available(), "the native extension is not installed: pip install -e '.[test]'"
    from rtalloc import QuadParams, SQPAllocator
    from rtalloc.core.bounds import AllocationBounds

    assert SQPAllocator(QuadParams(), AllocationBounds.paper()).engine == "native"


MIRRORS = {
    native.Problem: "rtalloc_problem",
    native.Settings: "rtalloc_settings",
    native.State: "rtalloc_state",
    native.Info: "rtalloc_info",
    native_loop.Flight: "rtalloc_flight",
    native_loop.FlightLog: "rtalloc_flight_log",
    native_loop.FlightState: "rtalloc_flight_state",
    native_thread.LoopConfig: "rtalloc_rtloop_config",
    native_thread.ThreadStats: "rtalloc_rtloop_stats",
}


@pytest.mark.parametrize("mirror", list(MIRRORS), ids=list(MIRRORS.values()))
def test_ctypes_structs_match_the_compiled_layout(mirror: type[ctypes.Structure]) -> None:
    layout = native.extension().layout()
    c_name = MIRRORS[mirror]
    size, offsets = layout[c_name]
    assert ctypes.sizeof(mirror) == size
    names = [f[0] for f in mirror._fields_]
    assert sorted(names) == sorted(offsets)  # every C field mirrored, none invented
    for name in names:
        assert getattr(mirror, name).offset == offsets[name], name


def test_flight_codes_match_the_header() -> None:
    header = c_source("rtalloc_flight.h")
    assert c_enum(header, "rtalloc_flight_allocator") == {
        "RTALLOC_FLIGHT_CLOSED_FORM": native_loop.CLOSED_FORM,
        "RTALLOC_FLIGHT_SATURATED": native_loop.SATURATED,
        "RTALLOC_FLIGHT_SQP": native_loop.SQP,
        "RTALLOC_FLIGHT_TILT_LIMITED": native_loop.TILT_LIMITED,
    }
    assert c_enum(header, "rtalloc_flight_anti_windup") == {
        "RTALLOC_FLIGHT_CONDITIONAL": native_loop.ANTI_WINDUP[AntiWindup.CONDITIONAL],
        "RTALLOC_FLIGHT_BACK_CALCULATION": native_loop.ANTI_WINDUP[AntiWindup.BACK_CALCULATION],
    }
    assert c_enum(header, "rtalloc_flight_end") == {
        "RTALLOC_FLIGHT_DONE": native_loop.DONE,
        "RTALLOC_FLIGHT_CRASHED": native_loop.CRASHED,
        "RTALLOC_FLIGHT_BAD_INPUT": native_loop.BAD_INPUT,
    }
    d = c_defines(header)
    assert int(d["RTALLOC_FLIGHT_MAX_DELAY"]) == native_loop.MAX_DELAY
    saturated = native_loop.FLIGHT_STATUSES[int(d["RTALLOC_FLIGHT_SATURATED_STATUS"])]
    assert saturated is AllocationStatus.SATURATED


def test_status_codes_match_the_header() -> None:
    codes = c_enum(c_source("rtalloc_embedded.h"), "rtalloc_status")
    assert len(codes) == len(native.STATUSES)
    # Every SQP status has a code; only the closed forms' "saturated" has none.
    assert set(AllocationStatus) - set(native.STATUSES) == {AllocationStatus.SATURATED}
    for key, code in codes.items():
        status = native.STATUSES[code]
        assert key == "RTALLOC_STATUS_" + status.name, (key, status)


def test_hessian_codes_match_the_header() -> None:
    codes = c_enum(c_source("rtalloc_embedded.h"), "rtalloc_hessian")
    expected = {"RTALLOC_HESSIAN_" + h.name: c for h, c in native.HESSIAN_CODES.items()}
    assert codes == expected
    assert Hessian.BFGS not in native.HESSIAN_CODES  # the C SQP has no BFGS


def test_c_constants_match_the_python_engine() -> None:
    d = c_defines(c_source("rtalloc_sqp.c"))
    assert int(d["RTALLOC_ACTIVE_SET_PASSES"]) == qp_subproblem.ACTIVE_SET_PASSES
    assert float(d["RTALLOC_SAME_REFERENCE"]) == engine.SAME_REFERENCE
    assert int(d["RTALLOC_VALLEY_ITERATION"]) == engine.VALLEY_ITERATION
    assert int(d["RTALLOC_VALLEY_GRID"]) == GRID_INTERVALS
    assert int(d["RTALLOC_VALLEY_GOLDEN_STEPS"]) == GOLDEN_STEPS
    assert float(d["RTALLOC_FLAT_SLOPE"]) == saddle.FLAT_SLOPE
    # The double build's rounding (the float build has its own epsilon).
    doubles = re.findall(
        r"#define RTALLOC_ROUNDING \(8 \* ([0-9.e-]+)\)", c_source("rtalloc_sqp.c")
    )
    assert [8 * float(v) for v in doubles] == [line_search.ROUNDING]
    assert native.REFINE_TOLERANCE == qp_subproblem.REFINE_TOLERANCE
    assert native.REFINE_TOLERANCE == OSQPSettings().refine_tolerance


def test_installed_workspace_has_the_python_back_ends_osqp_settings() -> None:
    assert WORKSPACE_SETTINGS == OSQPSettings().as_kwargs()


def random_box_qps(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        A = rng.normal(size=(4, 4))
        H = A @ A.T + rng.uniform(1e-3, 1.0) * np.eye(4)
        q = rng.normal(size=4) * 3
        lo = -rng.uniform(0.0, 1.0, 4)
        hi = rng.uniform(0.0, 1.0, 4)
        lo[rng.random(4) < 0.1] = 0.0  # some equalities (a fixed yaw's step box)
        hi[lo == 0.0] = 0.0
        side = [int(v) for v in rng.integers(-1, 2, 4)]
        yield H, q, lo, hi, side


def test_unrolled_active_set_solve_is_the_general_one_bit_for_bit() -> None:
    """Every one of the 81 active-set guesses of random box QPs: the same verdict and, where a
    guess is the solution, the same bits."""
    solved = 0
    for H, q, lo, hi, _ in random_box_qps(300, seed=1):
        rows, flat = H.tolist(), H.reshape(16).tolist()
        ql, ll, ul = q.tolist(), lo.tolist(), hi.tolist()
        for side in itertools.product((-1, 0, 1), repeat=4):
            a = solve_on_active_set(rows, ql, ll, ul, list(side), 1e-9)
            b = solve_on_active_set4(flat, ql, ll, ul, list(side), 1e-9)
            assert (a is None) == (b is None)
            if a is not None and b is not None:
                solved += 1
                assert a[0] == b[0] and a[1] == b[1]
    assert solved >= 300  # each QP has a solution on at least one guess


def test_unrolled_box_optimality_is_the_general_one_bit_for_bit() -> None:
    rng = np.random.default_rng(2)
    for _ in range(5000):
        lo = -rng.uniform(0, 1, 4)
        hi = rng.uniform(0, 1, 4)
        z = np.clip(rng.normal(size=4), lo, hi)
        grad = rng.normal(size=4) * 10.0 ** rng.integers(-8, 2)
        fast = stopping.box_optimality(z.tolist(), grad.tolist(), lo.tolist(), hi.tolist())
        assert fast == box_optimality(z, grad, lo, hi)


def test_unrolled_cholesky_solve_matches_the_general_spd_solve() -> None:
    for H, q, *_ in random_box_qps(2000, seed=3):
        L = cholesky4(H.reshape(16).tolist())
        assert L is not None
        x = cholesky4_solve(L, q.tolist())
        y = solve_spd(H.tolist(), q.tolist())
        assert y is not None
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(H @ np.array(x), q, rtol=1e-8, atol=1e-10)
    assert cholesky4([1.0, 2.0, 0, 0, 2.0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]) is None
