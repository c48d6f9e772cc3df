"""Worst case of the embedded allocator on Cortex-M4F and M7 under QEMU: instructions per
allocation over 10,000 random commands and the saturating sequences, and the stack.

For each target, precision and limits (:data:`LIMITS`), the baked allocator (fixed yaw 0) is
cross-compiled with the replay harness of
``rtalloc.embedded.cortexm`` and fed, per sample, the command and the previous reference the
double-precision reference engine saw; the harness counts instructions with QEMU's ``-icount``
(one cycle per instruction is assumed for the microseconds, at 168 MHz for the M4F and 480 MHz
for the M7), checks each answer against the reference (a mismatch beyond the tolerance, or a
non-finite answer, counts) and paints the stack; ``-fstack-usage`` gives each function's frame
(:attr:`rtalloc.embedded.cortexm.TargetBuild.stack_frames`).

Sequences: ``random`` 10,000 commands (normal, 5 m/s^2 per axis, a tenth of them 30 m/s^2),
each from the previous answer, and ``random-2`` another draw of the same (a cap chosen on one
draw is checked on the other); ``steps`` +-9 m/s^2 steps every 0.1 s (the rate limits bind);
``saturated-circle`` the 500-sample circle of ``rtalloc codegen --target`` (the tilt bound
binds). Writes ``bench/results/wcet.json``.

    python bench/bench_wcet.py [--samples N]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from machine_info import machine

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings
from rtalloc.core.native.engine import STATUSES
from rtalloc.core.sqp_settings import REALTIME_MAX_FUNCTION_EVALUATIONS, REALTIME_MAX_ITERATIONS
from rtalloc.embedded import cortexm
from rtalloc.embedded.codegen import float_settings, reference_settings

RESULTS = Path(__file__).resolve().parent / "results"
YAW = 0.0
#: (target, float?, limits of LIMITS); float builds with the float tolerances
#: (rtalloc.embedded.codegen.FLOAT_TOLERANCES).
STATUS_NAMES = [s.value for s in STATUSES]
CONFIGS = (
    ("cortex-m4f", True, "table-i"),
    ("cortex-m4f", True, "realtime"),
    ("cortex-m4f", True, "caps-5-12"),
    ("cortex-m7", True, "table-i"),
    ("cortex-m7", True, "realtime"),
    ("cortex-m7", False, "table-i"),
    ("cortex-m7", False, "realtime"),
)
_TABLE_I = SQPSettings()
#: The limits of each profile: (max_iterations, max_function_evaluations): Table I's (400,
#: 100), the real-time profile's (SQPSettings.realtime: 10, 30), and 5 and 12, which converge
#: at least 99.9 % of both random draws and keep the M4F float build within 100 us at 168 MHz
#: (measured 2026-12-23: 4 / 12 converges 99.90-99.91 %, 5 / 15 reaches 104 us on random-2).
LIMITS = {
    "table-i": (_TABLE_I.max_iterations, _TABLE_I.max_function_evaluations),
    "realtime": (REALTIME_MAX_ITERATIONS, REALTIME_MAX_FUNCTION_EVALUATIONS),
    "caps-5-12": (5, 12),
}


def random_commands(n: int, seed: int) -> np.ndarray:
    """n commands, normal with 5 m/s^2 per axis, a tenth of them 30 m/s^2."""
    rng = np.random.default_rng(seed)
    scale = np.where(rng.uniform(size=n) < 0.1, 30.0, 5.0)[:, None]
    return rng.normal(size=(n, 3)) * scale


def sequences(n: int) -> dict[str, np.ndarray]:
    k = np.arange(600)
    steps = np.column_stack([np.where(k % 20 < 10, 9.0, -9.0), np.where(k % 40 < 20, 6.0, -6.0),
                             np.where(k % 30 < 15, 4.0, -4.0)])  # fmt: skip
    t = np.arange(500) * 0.01
    circle = np.column_stack([-4.3 * np.cos(1.2 * t), -4.3 * np.sin(1.2 * t), np.sin(0.5 * t)])
    return {"random": random_commands(n, 7), "random-2": random_commands(n, 11), "steps": steps,
            "saturated-circle": circle}  # fmt: skip


def reference(taus: np.ndarray, settings: SQPSettings) -> tuple[np.ndarray, np.ndarray, dict]:
    """The double engine's answers, each from the previous one; the statuses it reported."""
    alloc = SQPAllocator(QuadParams(), AllocationBounds.paper(), yaw=YAW, settings=settings,
                         engine="native")  # fmt: skip
    prev, prevs, zetas, statuses = alloc.hover_zeta(), [], [], {}
    for tau in taus:
        prevs.append(prev)
        r = alloc.allocate(tau, prev)
        statuses[r.status.value] = statuses.get(r.status.value, 0) + 1
        prev = r.zeta
        zetas.append(prev)
    return np.array(prevs), np.array(zetas), statuses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000)
    args = ap.parse_args(argv)
    seqs = sequences(args.samples)
    rows = []
    for target, single, profile in CONFIGS:
        its, fev = LIMITS[profile]
        make = float_settings if single else reference_settings
        settings = make(max_iterations=its, max_function_evaluations=fev)
        tol = 1e-3 if single else 1e-6
        clock = cortexm.TARGETS[target].clock_mhz
        for name, taus in seqs.items():
            prevs, zetas, statuses = reference(taus, settings)
            with tempfile.TemporaryDirectory() as tmp:
                built = cortexm.build(tmp, target, taus, prevs, zetas, tol, yaw=YAW,
                                      settings=settings, single_precision=single)  # fmt: skip
                run = cortexm.run(built, timeout=1800)
            mean_us, max_us = run.microseconds(clock)
            row = {
                "target": target,
                "precision": "float" if single else "double",
                "limits": profile,
                "max_iterations": settings.max_iterations,
                "max_function_evaluations": settings.max_function_evaluations,
                "sequence": name,
                "samples": run.rows,
                "mismatches": run.mismatches,
                "max_abs_diff": run.max_abs_diff,
                "instructions_mean": run.instructions_mean,
                "instructions_max": run.instructions_max,
                "clock_mhz": clock,
                "us_mean": mean_us,
                "us_max": max_us,
                "stack_bytes": run.stack_bytes,
                "nonfinite": run.nonfinite,
                "worst_sample": run.worst_sample,
                "statuses": dict(zip([*STATUS_NAMES, "unknown"], run.statuses, strict=True)),
                "reference_statuses": statuses,
                "largest_frames": built.stack_frames[:8],
                "flash_bytes": built.footprint["flash_bytes"],
                "static_ram_bytes": built.footprint["static_ram_bytes"],
            }
            rows.append(row)
            converged = run.statuses[0] if run.statuses else -1
            print(f"{target:10s} {row['precision']:6s} {profile:8s} {name:16s} n {run.rows:5d} "
                  f"converged {converged:5d} nonfinite {run.nonfinite} mismatches "
                  f"{run.mismatches:3d} instr mean {run.instructions_mean:6d} max "
                  f"{run.instructions_max:7d} = {max_us:6.1f} us at {clock:g} MHz; stack "
                  f"{run.stack_bytes} B", flush=True)  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "wcet.json").write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
