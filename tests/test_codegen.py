"""The embedded allocator: generated OSQP workspace and the C SQP, built with the system
compiler, against the Python allocator on saturated and unsaturated cases."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, virtual_control
from rtalloc.core.result import AllocationStatus
from rtalloc.embedded.codegen import (
    CAllocator,
    generate,
    record_replay,
    reference_settings,
    write_replay,
)

P = QuadParams()
B = AllocationBounds.paper()
YAW = math.radians(3.5)
CASES = [
    ([0.3, -0.2, 0.1], "interior"),
    ([6.0, 0.0, 0.0], "pitch saturates"),
    ([3.0, 4.0, -2.0], "two angles saturate"),
    ([-8.0, 3.0, -9.0], "thrust and angles"),
    ([0.0, 0.0, 25.0], "thrust at its bound"),
]


def smooth(n: int = 600) -> np.ndarray:
    t = np.arange(n) * 0.01
    return np.column_stack([3.5 * np.sin(0.8 * t), 2.5 * np.cos(0.6 * t), 1.5 * np.sin(1.1 * t)])


@pytest.fixture(scope="module")
def free_build(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cg_free")
    r = generate(out)
    assert r.shared_library and r.shared_library.exists() and r.replay and r.replay.exists()
    return out


@pytest.fixture(scope="module")
def fixed_build(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cg_fixed")
    generate(out, yaw=YAW)
    return out


def run_sequence(alloc_py: SQPAllocator, c: CAllocator, taus: np.ndarray):
    c.reset()
    prev = alloc_py.hover_zeta()
    rows = []
    for tau in taus:
        r = alloc_py.allocate(tau, prev)
        zc, info = c.allocate(tau, prev)
        rows.append((tau, prev, r, zc, info))
        prev = r.zeta
    return rows


@pytest.mark.parametrize("fixed", [False, True])
def test_c_matches_python_on_a_flown_sequence(free_build, fixed_build, fixed) -> None:
    folder, yaw = (fixed_build, YAW) if fixed else (free_build, None)
    rows = run_sequence(SQPAllocator(P, B, yaw=yaw, settings=reference_settings(), engine="python"),
                        CAllocator(folder), smooth())  # fmt: skip
    diffs = [np.abs(r.zeta - zc).max() for _, _, r, zc, _ in rows]
    assert max(diffs) <= 1e-6, max(diffs)  # measured: 0 (the same floating-point steps)
    assert all(r.status == info["status"] for _, _, r, _, info in rows)
    saturated = sum(abs(abs(r.zeta[1]) - B.upper[1]) < 1e-12 for _, _, r, _, _ in rows)
    assert saturated > 20  # the sequence does exercise the bounds


@pytest.mark.parametrize(("tau", "what"), CASES)
def test_c_matches_python_case_by_case(free_build, fixed_build, tau, what) -> None:
    for folder, yaw in ((free_build, None), (fixed_build, YAW)):
        c = CAllocator(folder)
        c.reset()
        py = SQPAllocator(P, B, yaw=yaw, settings=reference_settings(), engine="python")
        prev = py.hover_zeta()
        r = py.allocate(tau, prev)
        zc, info = c.allocate(tau, prev)
        assert info["status"] == r.status, what
        assert info["residual"] == pytest.approx(r.residual, abs=1e-6), what
        np.testing.assert_allclose(virtual_control(zc, P), virtual_control(r.zeta, P), atol=1e-6)
        if yaw is not None:
            np.testing.assert_allclose(zc, r.zeta, atol=1e-6)
        lo, hi = np.maximum(B.lower, prev - B.rate), np.minimum(B.upper, prev + B.rate)
        if yaw is not None:
            lo[2] = hi[2] = yaw
        assert np.all(zc >= lo - 1e-12) and np.all(zc <= hi + 1e-12)


def test_replay_harness_agrees_and_reports_worst_case(free_build, tmp_path: Path) -> None:
    csv = tmp_path / "replay.csv"
    record_replay(csv, SQPAllocator(P, B, settings=reference_settings(), engine="python"), smooth())
    out = subprocess.run([str(free_build / "build" / "rtalloc_replay"), str(csv)],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    words = out.stdout.split()
    assert words[1] == "600" and float(words[3]) <= 1e-6
    assert 1 <= int(words[5]) <= 400  # worst-case iterations, within the baked bound
    # A corrupted expectation makes the harness fail.
    bad = np.loadtxt(csv, delimiter=",", skiprows=1)
    bad[10, 7] += 1e-3
    write_replay(csv, bad[:, :3], bad[:, 3:7], bad[:, 7:])
    out = subprocess.run([str(free_build / "build" / "rtalloc_replay"), str(csv)],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 1 and "mismatches 1" in out.stdout


def test_invalid_input_gives_a_flagged_safe_output(free_build) -> None:
    c = CAllocator(free_build)
    prev = np.array([0.05, -0.02, 0.01, 7.0])
    zc, info = c.allocate([math.nan, 0.0, 0.0], prev)
    assert info["status"] == AllocationStatus.INVALID_INPUT
    np.testing.assert_allclose(zc, prev)  # the previous reference, already inside the box
    zc, info = c.allocate([1.0, 0.0, 0.0], [math.inf, 0.0, 0.0, 7.0])
    assert info["status"] == AllocationStatus.INVALID_INPUT and np.all(np.isfinite(zc))


def test_generated_qp_back_end_matches_osqp(free_build) -> None:
    a = SQPAllocator(P, B, qp=f"osqp-codegen:{free_build}", engine="python")
    b = SQPAllocator(P, B, engine="python")  # the same engine, the Python OSQP back end
    assert a.name == "sqp-osqp-codegen-exact"
    prev = a.hover_zeta()
    rng = np.random.default_rng(4)
    for _ in range(200):
        tau = rng.uniform(-8, 8, 3)
        ra, rb = a.allocate(tau, prev), b.allocate(tau, prev)
        assert ra.status == rb.status
        assert abs(ra.residual - rb.residual) < 1e-9
        np.testing.assert_allclose(virtual_control(ra.zeta, P), virtual_control(rb.zeta, P),
                                   atol=1e-6)  # fmt: skip


def test_footprint_and_single_precision_build(free_build, tmp_path: Path) -> None:
    r = generate(tmp_path / "f32", single_precision=True, yaw=YAW)
    assert r.footprint["static_ram_bytes"] < 8192 and r.footprint["text_bytes"] > 0
    header = (tmp_path / "f32" / "rtalloc_params.h").read_text()
    assert "#define RTALLOC_OPTIMALITY_TOLERANCE ((rt_real)0.0001)" in header
    # The float build tracks the double Python allocator to float accuracy on a flown path
    # (fixed yaw: with free yaw the looser tolerance leaves yaw anywhere along its flat valley).
    csv = tmp_path / "replay.csv"
    record_replay(
        csv,
        SQPAllocator(P, B, yaw=YAW, settings=reference_settings(), engine="python"),
        smooth(200),
    )
    out = subprocess.run([str(r.replay), str(csv), "1e-3"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout


def test_codegen_command_with_realtime_limits(tmp_path: Path, capsys) -> None:
    from rtalloc.cli import main

    assert main(["codegen", "--c", "--realtime", "--out", str(tmp_path / "rt")]) == 0
    out = capsys.readouterr().out
    assert "mismatches 0" in out and "bounds: 10 iterations, 30 evaluations" in out
    header = (tmp_path / "rt" / "rtalloc_params.h").read_text()
    assert "#define RTALLOC_MAX_ITERATIONS 10" in header
    assert main(["codegen", "--out", str(tmp_path / "bad"), "--yaw", "30"]) == 2  # outside +-7


def test_codegen_bakes_the_caps_it_is_given(capsys) -> None:
    """--max-iterations / --max-evaluations reach the baked settings (with the float
    tolerances for --float); out-of-range caps are one-line errors."""
    import argparse

    from rtalloc.cli import _codegen_settings, main

    args = argparse.Namespace(realtime=False, max_iterations=3, max_evaluations=9, float=True,
                              target="cortex-m4f")  # fmt: skip
    s = _codegen_settings(args)
    assert s is not None and (s.max_iterations, s.max_function_evaluations) == (3, 9)
    assert s.optimality_tolerance == 1e-4
    assert main(["codegen", "--out", "x", "--max-iterations", "0"]) == 2
    assert main(["codegen", "--out", "x", "--max-evaluations", "1e9"]) == 2
    assert "error" in capsys.readouterr().err
