"""Embedded allocator latency: the C allocator (timed inside C), the Python SQP with the generated
OSQP back end, and the regular Python SQP, on the same per-sample problems in one run.

Builds the generated code (``rtalloc.embedded.codegen.generate``, free yaw, Table I limits) into a
temporary folder, then solves the smooth sequence of ``bench_allocators.py`` (3000 samples,
``zeta_prev`` from the reference SQP so every method sees the same problems). Targets: C
allocator p99 <= 20 us; Python SQP with the generated QP p50 <= 60 us. Writes
``bench/results/codegen.json``.

    python bench/bench_codegen.py [--samples N]
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_allocators import reference_sequence, smooth_taus
from machine_info import machine

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings, virtual_control
from rtalloc.embedded.codegen import CAllocator, generate, reference_settings

RESULTS = Path(__file__).resolve().parent / "results"


def stats(us: np.ndarray) -> dict[str, float]:
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
    }


def time_python(alloc: SQPAllocator, taus, prevs) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((len(taus), 4))
    us = np.zeros(len(taus))
    clock = time.perf_counter
    for k, (tau, prev) in enumerate(zip(taus, prevs, strict=True)):
        t0 = clock()
        r = alloc.allocate(tau, prev)
        us[k] = (clock() - t0) * 1e6
        out[k] = r.zeta
    return us, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3000)
    args = ap.parse_args(argv)
    params, bounds = QuadParams(), AllocationBounds.paper()
    taus = smooth_taus(args.samples)
    prevs = reference_sequence(taus, params, bounds, True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        built = generate(tmp)
        c = CAllocator(tmp)
        gc.disable()
        try:
            c.reset()
            res = c.time_calls(taus, prevs)
            c_us = res["ns"] / 1e3
            rows.append(
                {
                    "method": "baked C allocator (exact, timed in C)",
                    **stats(c_us),
                    "iterations_max": int(res["iterations"].max()),
                    "zeta": res["zeta"],
                }
            )
            gn = SQPSettings(hessian="gauss-newton")
            for label, qp, settings in (
                ("Python SQP + generated OSQP (exact)", f"osqp-codegen:{tmp}", None),
                ("Python SQP + OSQP (exact, the C reference)", "osqp", reference_settings()),
                ("Python SQP + generated OSQP (GN)", f"osqp-codegen:{tmp}", gn),
                ("Python SQP + OSQP (GN)", "osqp", gn),
            ):
                alloc = SQPAllocator(params, bounds, settings=settings, qp=qp, engine="python")
                us, z = time_python(alloc, taus, prevs)
                rows.append({"method": label, **stats(us), "zeta": z})
        finally:
            gc.enable()
        fp = built.footprint
    ref = rows[2]["zeta"]  # the Python engine with the regular OSQP back end: the C reference
    for r in rows:
        z = r.pop("zeta")
        r["max_abs_zeta_diff_vs_reference"] = float(np.abs(z - ref).max())
        r["max_abs_B_diff_vs_reference"] = float(
            max(
                np.abs(virtual_control(a, params) - virtual_control(b, params)).max()
                for a, b in zip(z, ref, strict=True)
            )
        )
    out = {"machine": machine(), "samples": args.samples, "footprint": fp, "rows": rows}
    print(f"machine: {out['machine']}; smooth sequence, {args.samples} samples\n")
    print("| method | p50 [us] | p99 [us] | max [us] | max abs zeta diff vs the C reference |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['method']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['max_us']:.1f} | "
            f"{r['max_abs_zeta_diff_vs_reference']:.1e} |"
        )
    c_ok = rows[0]["p99_us"] <= 20.0
    py_ok = rows[1]["p50_us"] <= 60.0
    print(
        f"\nC allocator p99 <= 20 us: {'met' if c_ok else 'NOT met'}; "
        f"Python SQP + generated QP p50 <= 60 us: {'met' if py_ok else 'NOT met'}"
    )
    print(
        f"static RAM {fp['static_ram_bytes']} B (data {fp['data_bytes']} + bss "
        f"{fp['bss_bytes']}), code {fp['text_bytes']} B (librtalloc_embedded.a)"
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "codegen.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS / 'codegen.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
