"""Processor in the loop: the closed loop on the host, every allocation executed by the
cross-compiled allocator on a Cortex-M under QEMU.

:class:`PILAllocator` is an allocator like any other (:class:`~rtalloc.core.allocator_base.
AllocatorBase`): each :meth:`~PILAllocator.allocate` sends ``tau`` and ``zeta_prev`` to the
target over its UART (``csrc/cortexm/cortexm_pil.c``), the target allocates and answers with
``zeta``, its status, its iterations and the instructions it took. One request, one answer:
nothing is batched, so the target sees exactly the sequence the position loop produces,
including the feedback of its own float answers through the plant. It flies in the Python loop
(:func:`rtalloc.sim.simulation.simulate` with ``engine="python"``).
"""

from __future__ import annotations

import math
import select
import struct
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rtalloc.core.allocator_base import AllocatorBase, InvalidInputPolicy
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.native.engine import STATUSES
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult
from rtalloc.core.sqp import SQPAllocator, SQPSettings
from rtalloc.embedded import cortexm
from rtalloc.embedded.codegen import float_settings, generate
from rtalloc.sim.disturbances import (
    INTENSITY_W20,
    Disturbances,
    DrydenTurbulence,
    Gust,
    SensorModel,
)
from rtalloc.sim.methods import PAPER_FIXED_YAW
from rtalloc.sim.simulation import SimulationConfig, simulate
from rtalloc.sim.trajectory import paper_trajectory

_REQUEST = struct.Struct("<c7d")
_ANSWER = struct.Struct("<c4d3i")


class PILAllocator(AllocatorBase):
    """The baked allocator for ``target`` on QEMU, one allocation per UART exchange.

    Parameters
    ----------
    folder : path
        Where the generated sources, objects and ELF go.
    target : {"cortex-m4f", "cortex-m7"}
        The core (QEMU's MPS2 AN386 or AN500 board).
    params, bounds, yaw, settings
        As for :func:`rtalloc.embedded.codegen.generate`; ``yaw`` fixed [rad] or None (free).
    single_precision : bool
        The float build (default) or the double one.
    timeout : float
        Seconds to wait for one answer before the target counts as lost (RuntimeError).

    Notes
    -----
    ``instructions`` collects the target's instruction count of every allocation. Close the
    target with :meth:`close` (or use the allocator as a context manager).
    """

    def __init__(
        self,
        folder: str | Path,
        target: str = "cortex-m4f",
        params: QuadParams | None = None,
        bounds: AllocationBounds | None = None,
        yaw: float | None = 0.0,
        settings: SQPSettings | None = None,
        single_precision: bool = True,
        timeout: float = 10.0,
        on_invalid: InvalidInputPolicy = "hold",
    ) -> None:
        params = params or QuadParams()
        bounds = bounds or AllocationBounds.paper()
        super().__init__(params, bounds, yaw, on_invalid)
        if target not in cortexm.TARGETS:
            raise ValueError(f"target must be one of {sorted(cortexm.TARGETS)}, got {target!r}")
        if not cortexm.tools_available():
            raise RuntimeError(f"{cortexm.GCC} and {cortexm.QEMU} are needed for PIL")
        folder = Path(folder).resolve()
        generate(folder, params=params, bounds=bounds, yaw=yaw, settings=settings,
                 single_precision=single_precision, build=False)  # fmt: skip
        self.build = cortexm.link(folder, cortexm.TARGETS[target], single_precision,
                                  "cortexm_pil.c")  # fmt: skip
        self.target = target
        self.timeout = float(timeout)
        self.instructions: list[int] = []
        self._proc = subprocess.Popen(
            cortexm.qemu_command(self.build.target, self.build.elf, "-serial", "stdio",
                                 "-icount", "shift=0"),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip

    @property
    def name(self) -> str:
        return f"sqp-pil-{self.target}"

    @property
    def engine(self) -> str:
        return f"pil:{self.target}"

    def _exchange(self, tau: list[float], prev: list[float]) -> tuple[list[float], int, int, int]:
        proc = self._proc
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(_REQUEST.pack(b"R", *tau, *prev))
        proc.stdin.flush()
        data = b""
        end = time.monotonic() + self.timeout
        fd = proc.stdout.fileno()
        while len(data) < _ANSWER.size:
            left = end - time.monotonic()
            ready, _, _ = select.select([fd], [], [], max(left, 0.0))
            chunk = proc.stdout.read1(_ANSWER.size - len(data)) if ready else b""  # type: ignore[attr-defined]
            if not chunk:
                raise RuntimeError(
                    f"the {self.target} target did not answer within {self.timeout:g} s "
                    f"(QEMU {'exited ' + str(proc.poll()) if proc.poll() is not None else 'alive'})"
                )
            data += chunk
        tag, *values = _ANSWER.unpack(data)
        if tag != b"A":
            raise RuntimeError(f"the target answered out of step ({tag!r})")
        zeta, (status, iterations, instructions) = list(values[:4]), values[4:]
        return zeta, int(status), int(iterations), int(instructions)

    def allocate(
        self,
        tau: ArrayLike,
        zeta_prev: ArrayLike | None = None,
        *,
        deadline: float | None = None,
        budget: float | None = None,
    ) -> AllocationResult:
        """One allocation on the target (``deadline`` and ``budget`` are not sent: the baked
        allocator has no clock; its limits are its iteration and evaluation caps)."""
        t0 = time.perf_counter()
        tau_arr, prev, _ = self._check_inputs(tau, zeta_prev)
        if prev is None:
            prev = self.hover_zeta()
        zeta, status, iterations, instructions = self._exchange(tau_arr.tolist(), prev.tolist())
        self.instructions.append(instructions)
        z = np.array(zeta)
        residual = self.residual_of(tau_arr, z) if np.all(np.isfinite(z)) else math.inf
        return AllocationResult(z, STATUSES[status], iterations, 0, 0, residual, math.nan,
                                time.perf_counter() - t0)  # fmt: skip

    def close(self) -> None:
        """Stop the target (QEMU exits)."""
        proc = self._proc
        if proc.poll() is None:
            try:
                assert proc.stdin is not None
                proc.stdin.write(b"Q")
                proc.stdin.flush()
                proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()

    def __enter__(self) -> PILAllocator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def disturbed_case(params: QuadParams, seed: int = 3) -> Disturbances:
    """The disturbed flight of the PIL comparison: 3 m/s of mean wind with light turbulence
    and a 2 m/s gust, 5 % heavier plant, 20 ms motor lag, drag, noisy sensors."""
    plant = replace(params, mass=params.mass * 1.05)
    return Disturbances(
        wind_mean=(2.4, 1.8, 0.0),
        turbulence=DrydenTurbulence(INTENSITY_W20["light"], 5.0, 3.0),
        gusts=(Gust(40.0, 2.0, (1.6, 1.2, 0.0)),),
        plant_params=plant,
        motor_time_constant=0.02,
        drag_linear=0.1,
        drag_quadratic=0.02,
        sensors=SensorModel(0.02, 0.05, 0.003, 0.01),
        seed=seed,
    )


def compare_flights(
    folder: str | Path, target: str = "cortex-m4f", duration: float | None = None
) -> dict[str, Any]:
    """The paper flight and :func:`disturbed_case`, each flown twice with the fixed-yaw SQP:
    every allocation on the target (float build, under QEMU) and on the host (the double C
    engine). Returns, per flight: both RMS and max position errors, the largest difference of
    position and of reference between the two, the target's statuses and its instructions per
    allocation (mean, p99, max)."""
    params = QuadParams()
    config = SimulationConfig()
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    settings = float_settings()
    yaw = PAPER_FIXED_YAW
    out: dict[str, Any] = {"target": target, "precision": "float"}
    for name, dist in (("paper", None), ("disturbed", disturbed_case(params))):
        host = SQPAllocator(params, bounds, yaw=yaw, engine="native", on_invalid="hold")
        ref = simulate(host, paper_trajectory(), params, config, duration, disturbances=dist)
        with PILAllocator(Path(folder) / name, target, params, bounds, yaw, settings) as pil:
            t0 = time.perf_counter()
            log = simulate(pil, paper_trajectory(), params, config, duration,
                           disturbances=dist, engine="python")  # fmt: skip
            wall = time.perf_counter() - t0
            instr = np.array(pil.instructions, dtype=float)
        n = min(ref.n, log.n)
        err_host = np.linalg.norm(ref["position_ref"] - ref["position"], axis=1)
        err_pil = np.linalg.norm(log["position_ref"] - log["position"], axis=1)
        statuses = {str(s): int(np.count_nonzero(log["status"] == s)) for s in set(log["status"])}
        out[name] = {
            "samples": int(log.n),
            "crash": log.crash,
            "rms_error_host_m": float(np.sqrt(np.mean(err_host**2))),
            "rms_error_target_m": float(np.sqrt(np.mean(err_pil**2))),
            "max_error_host_m": float(err_host.max()),
            "max_error_target_m": float(err_pil.max()),
            "max_position_difference_m": float(
                np.max(np.linalg.norm(log["position"][:n] - ref["position"][:n], axis=1))
            ),
            "max_reference_difference": float(np.max(np.abs(log["zeta"][:n] - ref["zeta"][:n]))),
            "statuses": statuses,
            "nonfinite_references": int(np.count_nonzero(~np.isfinite(log["zeta"]))),
            "instructions_mean": float(instr.mean()),
            "instructions_p99": float(np.percentile(instr, 99)),
            "instructions_max": float(instr.max()),
            "wall_time_s": wall,
        }
    return out
