"""The baked C allocator on a Cortex-M4F and M7 under QEMU, against the Python engine.

Runs when ``arm-none-eabi-gcc`` and ``qemu-system-arm`` are installed (``.ci/run`` installs
them); each build and run takes a few seconds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import needs_tools

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings
from rtalloc.cli import main
from rtalloc.embedded import cortexm

pytestmark = needs_tools(cortexm.tools_available(), "arm-none-eabi-gcc and qemu-system-arm")
P = QuadParams()
B = AllocationBounds.paper()


def recorded(yaw: float | None, settings: SQPSettings, n: int = 200):
    t = np.arange(n) * 0.01
    taus = np.column_stack([-4.3 * np.cos(1.2 * t), -4.3 * np.sin(1.2 * t), np.sin(0.5 * t)])
    py = SQPAllocator(P, B, yaw=yaw, settings=settings, engine="python")
    prev, prevs, zetas = py.hover_zeta(), [], []
    for tau in taus:
        prevs.append(prev)
        prev = py.allocate(tau, prev).zeta
        zetas.append(prev)
    return taus, np.array(prevs), np.array(zetas)


@pytest.mark.parametrize(
    ("target", "single", "tolerance"),
    [("cortex-m7", False, 1e-9), ("cortex-m4f", True, 1e-3), ("cortex-m7", True, 1e-3)],
)
def test_target_replays_the_python_engine(tmp_path: Path, target, single, tolerance) -> None:
    loose = {"optimality_tolerance": 1e-4, "constraint_tolerance": 1e-4, "function_tolerance": 1e-5}
    settings = SQPSettings(**loose) if single else SQPSettings()  # type: ignore[arg-type]
    yaw = 0.0 if single else None  # float cannot pin free yaw's flat valley: fixed yaw
    taus, prevs, zetas = recorded(yaw, settings)
    built = cortexm.build(
        tmp_path, target, taus, prevs, zetas, tolerance, yaw=yaw, settings=settings,
        single_precision=single,
    )  # fmt: skip
    run = cortexm.run(built)
    assert run.rows == 200 and run.mismatches == 0, run
    assert run.max_abs_diff <= tolerance
    assert 1_000 < run.instructions_mean <= run.instructions_max
    if single:  # the embedded budget for the float build
        assert built.footprint["flash_bytes"] <= 48 * 1024
        assert built.footprint["static_ram_bytes"] + run.stack_bytes <= 4 * 1024


def test_a_wrong_expectation_fails_on_target(tmp_path: Path) -> None:
    taus, prevs, zetas = recorded(None, SQPSettings(), n=20)
    zetas[5, 1] += 1e-3
    built = cortexm.build(tmp_path, "cortex-m7", taus, prevs, zetas, 1e-6)
    run = cortexm.run(built)
    assert run.mismatches == 1 and run.max_abs_diff == pytest.approx(1e-3, rel=1e-6)


def test_codegen_target_command(tmp_path: Path, capsys) -> None:
    assert main(["codegen", "--target", "cortex-m4f", "--float", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "0 mismatches" in out and "instructions per allocation" in out and "168 MHz" in out
