"""The native SQP engine (C, the installed extension) against the Python engine and the maths.

Every test names the engine it runs; a native case fails (never skips) when the extension is
not installed."""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings, virtual_control
from rtalloc.core.allocation_model import jacobian
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.native import NativeUnavailableError
from rtalloc.core.result import AllocationStatus

P = QuadParams()
B = AllocationBounds.paper()
G2 = P.g**2


def random_cases(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random commands (most of them saturate Table II's bounds) and random previous
    references inside the bounds."""
    rng = np.random.default_rng(seed)
    taus = rng.uniform(-15.0, 15.0, (n, 3))
    prevs = rng.uniform(B.lower, B.upper, (n, 4))
    return taus, prevs


def box(prev: np.ndarray, yaw: float | None) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.empty(4), np.empty(4)
    per_sample_box(B, prev, lo, hi)
    if yaw is not None:
        lo[2] = hi[2] = yaw
    return lo, hi


def projected_gradient(alloc: SQPAllocator, tau, zeta, prev, lo, hi) -> float:
    """First-order optimality of the allocation objective, computed independently with numpy
    (tie-break included: it is part of the problem the SQP solves)."""
    s = np.asarray(tau) - virtual_control(zeta, P)
    z0 = np.clip(prev, lo, hi)
    w = alloc.settings.tie_break * np.array([G2, G2, G2, 1.0 / P.mass**2])
    grad = -jacobian(zeta, P).T @ s + w * (zeta - z0)
    return float(np.max(np.abs(zeta - np.clip(zeta - grad, lo, hi))))


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
@pytest.mark.parametrize("yaw", [None, 0.05])
def test_native_matches_python(hessian: str, yaw: float | None) -> None:
    settings = SQPSettings(hessian=hessian)  # type: ignore[arg-type]
    py = SQPAllocator(P, B, yaw=yaw, settings=settings, engine="python")
    na = SQPAllocator(P, B, yaw=yaw, settings=settings, engine="native")
    assert (py.engine, na.engine) == ("python", "native")
    taus, prevs = random_cases(400, seed=3)
    for tau, prev in zip(taus, prevs, strict=True):
        a, c = py.allocate(tau, prev), na.allocate(tau, prev)
        assert c.status == a.status
        # Never worse than the Python engine; the same reference where the optimum is unique
        # (fixed yaw: free yaw has a valley of minimisers, picked by the tie-break to rounding).
        assert c.residual <= a.residual + 1e-6
        assert c.iterations == a.iterations or yaw is None
        if yaw is not None:
            np.testing.assert_allclose(c.zeta, a.zeta, atol=1e-9)
        lo, hi = box(prev, yaw)
        assert np.all(c.zeta >= lo) and np.all(c.zeta <= hi)
        # Every field is filled and means the same.
        assert c.residual == pytest.approx(np.linalg.norm(tau - virtual_control(c.zeta, P)))
        assert c.function_evaluations >= c.iterations + 1 and c.solve_time > 0.0


@pytest.mark.parametrize("engine", ["native", "python"])
def test_both_engines_converge_on_random_commands_to_a_kkt_point(engine: str) -> None:
    """10,000 random commands with Table I's limits: all converge in both engines (9,999
    before the valley jump: one crawled along the curved valley of exact solutions that free
    yaw leaves, see rtalloc.core.valley), and the optimality the engine reports agrees with an
    independent numpy computation."""
    alloc = SQPAllocator(P, B, engine=engine)
    taus, prevs = random_cases(10_000, seed=11)
    worst, iterations = 0.0, []
    for k, (tau, prev) in enumerate(zip(taus, prevs, strict=True)):
        r = alloc.allocate(tau, prev)
        assert r.status == AllocationStatus.CONVERGED, (k, r)
        assert r.optimality <= 1e-6
        iterations.append(r.iterations)
        if k % 20 == 0 or k == 6870:  # the independent check on a sample, and the old crawl
            lo, hi = box(prev, None)
            worst = max(worst, projected_gradient(alloc, tau, r.zeta, prev, lo, hi))
    assert worst <= 1e-6, worst
    assert max(iterations) <= 40, max(iterations)


def test_native_and_python_reject_the_same_input() -> None:
    na = SQPAllocator(P, B, engine="native")
    prev = na.hover_zeta()
    for tau in ([math.nan, 0, 0], [2e6, 0, 0], [0, -math.inf, 0]):
        with pytest.raises(ValueError):
            na.allocate(tau, prev)
    with pytest.raises(ValueError, match="shape"):
        na.allocate([1.0, 2.0], prev)
    with pytest.raises(ValueError, match="shape"):
        na.allocate(5.0, prev)  # a scalar must not broadcast
    with pytest.raises(ValueError, match="real numbers"):
        na.allocate(np.array([1j, 0, 0]), prev)
    with pytest.raises(ValueError, match="zeta_prev"):
        na.allocate([0, 0, 0], None)
    hold = SQPAllocator(P, B, engine="native", on_invalid="hold")
    ref = SQPAllocator(P, B, engine="python", on_invalid="hold")
    for tau, p in (([math.nan, 0, 0], prev), ([1, 0, 0], [0.1, math.inf, 0, 7.0])):
        r, e = hold.allocate(tau, p), ref.allocate(tau, p)
        assert r.status == e.status == AllocationStatus.INVALID_INPUT
        np.testing.assert_array_equal(r.zeta, e.zeta)
        assert math.isinf(r.residual) and r.iterations == 0


def test_zero_budget_gives_the_flagged_start_point() -> None:
    alloc = SQPAllocator(P, B, engine="native")
    prev = alloc.hover_zeta()
    r = alloc.allocate([6.0, 0.0, 0.0], prev, budget=0.0)
    assert r.status == AllocationStatus.FALLBACK
    np.testing.assert_array_equal(r.zeta, prev)
    assert alloc.allocate([6.0, 0.0, 0.0], prev, budget=1.0).status == AllocationStatus.CONVERGED


def test_allocators_sharing_the_workspace_do_not_disturb_each_other() -> None:
    """The OSQP workspace is static in C: interleaved allocators must give exactly what each
    gives alone (each restores its own warm start)."""
    taus, _ = random_cases(200, seed=5)
    alone = []
    a = SQPAllocator(P, B, engine="native", settings=SQPSettings(interior_step=False))
    prev = a.hover_zeta()
    for tau in taus:
        prev = a.allocate(tau, prev).zeta
        alone.append(prev)
    a2 = SQPAllocator(P, B, engine="native", settings=SQPSettings(interior_step=False))
    other = SQPAllocator(P, B, yaw=0.0, engine="native")
    prev, prev_o = a2.hover_zeta(), other.hover_zeta()
    for tau, expected in zip(taus, alone, strict=True):
        prev_o = other.allocate(-tau, prev_o).zeta
        prev = a2.allocate(tau, prev).zeta
        np.testing.assert_allclose(prev, expected, atol=1e-9)


def test_engine_selection() -> None:
    assert SQPAllocator(P, B, settings=SQPSettings(hessian="bfgs")).engine == "python"
    with pytest.raises(ValueError, match="BFGS"):
        SQPAllocator(P, B, settings=SQPSettings(hessian="bfgs"), engine="native")
    with pytest.raises(ValueError, match="clock"):
        SQPAllocator(P, B, engine="native", clock=lambda: 0.0)
    with pytest.raises(ValueError, match="engine"):
        SQPAllocator(P, B, engine="fortran")  # type: ignore[arg-type]
    assert SQPAllocator(P, B).engine == "native"


def _run(code: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env}
    )


def test_the_native_engine_needs_no_compiler_at_run_time(tmp_path: Path) -> None:
    """Built at install: with no compiler on PATH and an empty cache, engine='native' loads
    and allocates, and nothing is written to the cache."""
    env = {"RTALLOC_CACHE_DIR": str(tmp_path / "cache"), "CC": "/nonexistent/cc", "PATH": ""}
    code = (
        "from rtalloc import SQPAllocator, QuadParams, AllocationBounds\n"
        "a = SQPAllocator(QuadParams(), AllocationBounds.paper(), engine='native')\n"
        "print(a.engine, a.allocate([6.0, 0.0, 0.0], a.hover_zeta()).status)\n"
    )
    out = _run(code, env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["native", "converged"]
    assert not (tmp_path / "cache").exists()


def test_without_the_extension_auto_warns_once_and_native_raises() -> None:
    """An install whose build had no compiler: auto uses Python (one warning per process) and
    engine='native' is a clear error, not a crash."""
    code = (
        "import logging, sys; logging.basicConfig()\n"
        "sys.modules['rtalloc.core.native._rtalloc_native'] = None  # as if never built\n"
        "from rtalloc import SQPAllocator, QuadParams, AllocationBounds\n"
        "from rtalloc.core.native import available\n"
        "a = SQPAllocator(QuadParams(), AllocationBounds.paper())\n"
        "b = SQPAllocator(QuadParams(), AllocationBounds.paper())\n"
        "print(a.engine, b.engine, available())\n"
        "SQPAllocator(QuadParams(), AllocationBounds.paper(), engine='native')\n"
    )
    out = _run(code, {})
    assert out.stdout.split() == ["python", "python", "False"]
    assert out.stderr.count("native SQP engine unavailable") == 1
    assert "NativeUnavailableError" in out.stderr and "not installed" in out.stderr


@pytest.mark.parametrize(
    "error", [NativeUnavailableError("not installed"), OSError("bad ELF"), RuntimeError("bug")]
)
def test_any_native_failure_falls_back_under_auto(monkeypatch, caplog, error) -> None:
    import rtalloc.core.sqp as sqp_module

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(sqp_module, "NativeSQPEngine", broken)
    monkeypatch.setattr(sqp_module, "_warned_fallback", False)
    with caplog.at_level(logging.WARNING):
        assert SQPAllocator(P, B).engine == "python"
    assert str(error) in caplog.text
    with pytest.raises(NativeUnavailableError, match="not available"):
        SQPAllocator(P, B, engine="native")


@pytest.mark.parametrize("engine", ["native", "python"])
def test_yaw_preference_pulls_a_free_yaw_back_without_chatter(engine: str) -> None:
    """A saturating command that needs yaw, then one that does not: without the preference yaw
    stays where saturation left it; with it, yaw returns to the target, monotonically."""

    def fly(pref: float) -> np.ndarray:
        a = SQPAllocator(P, B, engine=engine, yaw_preference=pref)  # type: ignore[arg-type]
        prev, yaws = a.hover_zeta(), []
        for k in range(300):
            tau = [6.0, 4.0, 0.0] if k < 100 else [0.5, 0.3, 0.0]
            prev = a.allocate(tau, prev).zeta
            yaws.append(prev[2])
        return np.array(yaws)

    plain, pulled = fly(0.0), fly(1e-3)
    assert abs(plain[99]) > math.radians(3.0)  # saturation used the yaw
    assert abs(plain[-1]) > math.radians(3.0)  # ... and the paper's problem leaves it there
    assert abs(pulled[-1]) < math.radians(0.2)
    steps = np.diff(pulled[100:])
    assert np.all(steps * np.sign(pulled[100]) <= 1e-12)  # back toward 0, never overshooting


@pytest.mark.parametrize("engine", ["native", "python"])
def test_rate_smoothing_shrinks_the_largest_step(engine: str) -> None:
    t = np.arange(600) * 0.01
    taus = np.column_stack([-4.3 * np.cos(1.2 * t), -4.3 * np.sin(1.2 * t), 0.8 * np.sin(3 * t)])

    def largest_step(smoothing: float) -> float:
        a = SQPAllocator(P, B, engine=engine, rate_smoothing=smoothing)  # type: ignore[arg-type]
        prev, zs = a.hover_zeta(), []
        for tau in taus:
            prev = a.allocate(tau, prev).zeta
            zs.append(prev)
        # After the start from hover (where the per-sample rate bound itself is the step).
        return float(np.abs(np.diff(np.array(zs)[100:, :2], axis=0)).max())

    plain, smoothed = largest_step(0.0), largest_step(0.5)
    assert smoothed < 0.8 * plain, (plain, smoothed)


def test_native_input_layouts_give_the_float64_answer() -> None:
    """Lists, strided views and other dtypes go through the checked conversion and give
    exactly what contiguous float64 arrays give."""
    fast = SQPAllocator(P, B, engine="native")
    slow = SQPAllocator(P, B, engine="native")
    taus, prevs = random_cases(300, seed=9)
    for k, (tau, prev) in enumerate(zip(taus, prevs, strict=True)):
        layouts = (tau.tolist(), np.repeat(tau, 2)[::2], tau.astype(np.float32), tuple(tau))
        t = layouts[k % 4]
        a, b = fast.allocate(np.asarray(t, dtype=np.float64), prev), slow.allocate(t, prev)
        assert a.status == b.status and a.iterations == b.iterations
        np.testing.assert_array_equal(a.zeta, b.zeta)
        assert a.residual == b.residual and a.box_relaxed == b.box_relaxed


def test_a_stale_extension_is_refused_not_run(monkeypatch, caplog) -> None:
    """An extension built from other C sources than the installed ones (an editable install
    whose rebuild failed) could mismatch the structs: refused, and auto uses Python."""
    import rtalloc.core.native.engine as native_engine
    import rtalloc.core.sqp as sqp_module

    monkeypatch.setattr(native_engine, "_EXTENSION", None)
    monkeypatch.setattr(native_engine, "source_digest", lambda read: "0123456789abcdef")
    monkeypatch.setattr(sqp_module, "_warned_fallback", False)
    with pytest.raises(NativeUnavailableError, match="stale build"):
        native_engine.extension()
    with caplog.at_level(logging.WARNING):
        assert SQPAllocator(P, B).engine == "python"
    assert "stale build" in caplog.text
