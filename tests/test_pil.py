"""Processor in the loop (rtalloc/embedded/pil.py): the closed loop on the host, every
allocation by the float build on a Cortex-M4F under QEMU, one UART exchange each."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_tools

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings
from rtalloc.embedded import cortexm
from rtalloc.embedded.pil import PILAllocator, compare_flights
from rtalloc.sim.simulation import SimulationConfig, simulate
from rtalloc.sim.trajectory import paper_trajectory

pytestmark = needs_tools(cortexm.tools_available(), "the cross tools")
P = QuadParams()
FLOAT = SQPSettings(optimality_tolerance=1e-4, constraint_tolerance=1e-4, function_tolerance=1e-5)


def test_one_exchange_is_one_allocation_of_the_target(tmp_path: Path) -> None:
    b = AllocationBounds.paper()
    host = SQPAllocator(P, b, yaw=0.0, engine="native")
    with PILAllocator(tmp_path, "cortex-m4f", P, b, yaw=0.0, settings=FLOAT) as pil:
        prev = pil.hover_zeta()
        for tau in ([1.0, 0.0, 0.0], [9.0, -9.0, 3.0], [0.0, 0.0, -20.0]):
            r = pil.allocate(tau, prev)
            h = host.allocate(tau, prev)
            assert r.status == h.status and np.all(np.isfinite(r.zeta))
            np.testing.assert_allclose(r.zeta, h.zeta, atol=1e-3)
            prev = r.zeta
        # Invalid input is handled on the target too: the held reference.
        r = pil.allocate([math.nan, 0.0, 0.0], prev)
        assert r.status == "invalid_input"
        np.testing.assert_allclose(r.zeta, prev, atol=1e-6)
        assert len(pil.instructions) == 4 and min(pil.instructions) > 100


def test_a_lost_target_is_an_error_not_a_hang(tmp_path: Path) -> None:
    pil = PILAllocator(tmp_path, "cortex-m4f", P, None, yaw=0.0, settings=FLOAT, timeout=2.0)
    pil._proc.kill()
    pil._proc.wait()
    with pytest.raises((RuntimeError, OSError)):
        pil.allocate([1.0, 0.0, 0.0], pil.hover_zeta())
    pil.close()


def test_pil_flight_tracks_the_host_flight(tmp_path: Path) -> None:
    """Both comparison flights, shortened: the float target's flight is the host's to well
    under a millimetre, every reference finite and converged or flagged."""
    r = compare_flights(tmp_path, "cortex-m4f", duration=6.0)
    for name in ("paper", "disturbed"):
        f = r[name]
        assert f["samples"] == 601 and f["nonfinite_references"] == 0 and f["crash"] is None
        assert f["max_position_difference_m"] < 1e-3
        assert abs(f["rms_error_target_m"] - f["rms_error_host_m"]) < 1e-3
        assert 0 < f["instructions_mean"] <= f["instructions_max"]


def test_the_pil_loop_is_the_python_loop(tmp_path: Path) -> None:
    """The PIL allocator flies the readable reference loop (no compiled path for it)."""
    b = AllocationBounds.paper().rescaled(0.01)
    with PILAllocator(tmp_path, "cortex-m4f", P, b, yaw=0.0, settings=FLOAT) as pil:
        log = simulate(pil, paper_trajectory(), P, SimulationConfig(), 0.5)
    assert log.loop == "python" and log.n == 51
