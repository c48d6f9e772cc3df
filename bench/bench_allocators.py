"""Allocation latency and accuracy: closed form, SQP with each Hessian and QP back end, SLSQP.

Two workloads, each a sequence of per-sample problems ``(tau_k, zeta_prev_k)`` that every method
solves identically (``zeta_prev_k`` is the reference SQP's previous solution, so all methods see
the same boxes and start points):

* ``smooth``: the feed-forward acceleration of a smooth 3-D path at 100 Hz (take-off, a loop,
  a fast straight leg that saturates the Table II tilt bound);
* ``random``: independent ``tau`` uniform in [-8, 8]^3 m/s^2 from hover.

The SQP rows run the Python engine (``engine="python"``), so that its Hessians and QP back ends
are compared on the same code; the ``SQP native`` rows are the same SQP in C. Prints a markdown
table per workload and writes ``bench/results/allocators.json``.

    python bench/bench_allocators.py [--samples N] [--quick]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from machine_info import machine
from scipy.optimize import minimize

from rtalloc import (
    AllocationBounds,
    AnalyticAllocator,
    QuadParams,
    SQPAllocator,
    SQPSettings,
    jacobian,
    virtual_control,
)
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.tilt_limited import TiltLimitedAllocator

RESULTS = Path(__file__).resolve().parent / "results"


def smooth_taus(n: int, dt: float = 0.01) -> np.ndarray:
    """Second derivative of a smooth path: climb, circle of radius 2 m, fast straight leg."""
    t = np.arange(n) * dt
    T = t[-1] if n > 1 else 1.0
    # Climb to 2 m with a smooth (raised-cosine) acceleration profile in the first 20 %.
    climb = np.where(t < 0.2 * T, 0.8 * np.sin(2 * np.pi * t / (0.2 * T)), 0.0)
    w = 2 * np.pi / (0.4 * T)  # one loop over 40 % of the run
    in_loop = (t >= 0.2 * T) & (t < 0.6 * T)
    ax = np.where(in_loop, -2.0 * w**2 * np.cos(w * (t - 0.2 * T)), 0.0)
    ay = np.where(in_loop, -2.0 * w**2 * np.sin(w * (t - 0.2 * T)), 0.0)
    # Fast straight leg: 4 m/s^2 peak along x, beyond tan(14 deg) g = 2.45 m/s^2.
    leg = t >= 0.6 * T
    ax = ax + np.where(leg, 4.0 * np.sin(2 * np.pi * (t - 0.6 * T) / (0.4 * T)), 0.0)
    return np.column_stack([ax, ay, climb])


def random_taus(n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-8.0, 8.0, size=(n, 3))


class SLSQPAllocator:
    """``scipy.optimize.minimize(method="SLSQP")`` on the same per-sample problem, with the
    analytic gradient: what a Python user would write first."""

    name = "scipy-slsqp"

    def __init__(self, params: QuadParams, bounds: AllocationBounds) -> None:
        self.params, self.bounds = params, bounds

    def allocate(self, tau: np.ndarray, prev: np.ndarray):
        p = self.params
        lo, hi = np.empty(4), np.empty(4)
        per_sample_box(self.bounds, prev, lo, hi)

        def fun(z):
            s = tau - virtual_control(z, p)
            return 0.5 * float(s @ s), -(jacobian(z, p).T @ s)

        res = minimize(
            fun,
            np.clip(prev, lo, hi),
            jac=True,
            method="SLSQP",
            bounds=list(zip(lo, hi, strict=True)),
            options={"ftol": 1e-12, "maxiter": 400},
        )
        z = np.clip(res.x, lo, hi)
        s = tau - virtual_control(z, p)
        return z, float(np.sqrt(s @ s)), int(res.nit), 0


def reference_sequence(taus: np.ndarray, params, bounds, chained: bool) -> np.ndarray:
    """``zeta_prev_k`` for every sample: the default SQP's own previous solution (smooth) or
    hover (random)."""
    hover = np.array([0.0, 0.0, 0.0, params.hover_thrust])
    if not chained:
        return np.tile(hover, (len(taus), 1))
    ref = SQPAllocator(params, bounds, engine="python")
    prevs = np.empty((len(taus), 4))
    prev = hover
    for k, tau in enumerate(taus):
        prevs[k] = prev
        prev = ref.allocate(tau, prev).zeta
    return prevs


def methods(params: QuadParams, bounds: AllocationBounds, quick: bool):
    """(label, allocate(tau, prev) -> (zeta, residual, iterations, qp_iterations))."""

    def wrap(alloc):
        def run(tau, prev):
            r = alloc.allocate(tau, prev)
            return r.zeta, r.residual, r.iterations, r.qp_iterations

        return run

    yield "closed form (eqs 22-24, yaw 0)", wrap(AnalyticAllocator(params, 0.0))
    yield "closed form, saturated", wrap(AnalyticAllocator(params, 0.0, bounds))
    yield "tilt-limited (PX4-style, yaw 0)", wrap(TiltLimitedAllocator(params, bounds, 0.0))
    # The Python engine throughout, so that Hessians and QP back ends are compared on the same
    # code; the native engine (the same SQP in C) in its own rows.
    for h in ("exact", "bfgs", "gauss-newton"):
        settings = SQPSettings(hessian=h)  # type: ignore[arg-type]
        yield (
            f"SQP+OSQP {h}",
            wrap(SQPAllocator(params, bounds, settings=settings, engine="python")),
        )
    for h in ("exact", "gauss-newton"):
        settings = SQPSettings(hessian=h)  # type: ignore[arg-type]
        yield (
            f"SQP native {h}",
            wrap(SQPAllocator(params, bounds, settings=settings, engine="native")),
        )
    all_qp = SQPSettings(interior_step=False, active_set_guess=False)
    yield (
        "SQP+OSQP exact, every step a QP",
        wrap(SQPAllocator(params, bounds, settings=all_qp, engine="python")),
    )
    if not quick:
        for solver in ("daqp", "quadprog", "proxqp"):
            yield (
                f"SQP+{solver} exact, every step a QP",
                wrap(SQPAllocator(params, bounds, settings=all_qp, qp=f"qpsolvers:{solver}")),
            )
    yield "scipy SLSQP", SLSQPAllocator(params, bounds).allocate


def run_workload(name, taus, prevs, params, bounds, quick) -> list[dict]:
    rows = []
    residuals = {}
    for label, run in methods(params, bounds, quick):
        n = len(taus)
        lat = np.empty(n)
        res = np.empty(n)
        its = np.empty(n)
        qps = np.empty(n)
        outside = 0
        fixed_yaw = label.startswith(("closed form", "tilt-limited"))
        lo, hi = np.empty(4), np.empty(4)
        for k in range(min(20, n)):  # warm-up: imports, caches
            run(taus[k], prevs[k])
        gc.collect()
        gc.disable()
        try:
            for k in range(n):
                t0 = time.perf_counter()
                zeta, r, it, qp = run(taus[k], prevs[k])
                lat[k] = time.perf_counter() - t0
                res[k], its[k], qps[k] = r, it, qp
                per_sample_box(bounds, prevs[k], lo, hi)
                if fixed_yaw:  # a fixed yaw is a parameter, exempt from the yaw rate limit
                    lo[2] = hi[2] = 0.0
                outside += bool(np.any(zeta < lo - 1e-9) or np.any(zeta > hi + 1e-9))
        finally:
            gc.enable()
        residuals[label] = res
        rows.append(
            {
                "workload": name,
                "method": label,
                "samples": n,
                "p50_us": float(np.percentile(lat, 50) * 1e6),
                "p99_us": float(np.percentile(lat, 99) * 1e6),
                "max_us": float(lat.max() * 1e6),
                "iterations_mean": float(its.mean()),
                "iterations_max": int(its.max()),
                "qp_iterations_mean": float(qps.mean()),
                "outside_box": int(outside),
            }
        )
    # Residual gap to the best bounded method, per sample (the unsaturated closed form is not
    # a candidate: it ignores the bounds).
    bounded = [lab for lab in residuals if not lab.startswith("closed form (eqs")]
    best = np.min(np.vstack([residuals[lab] for lab in bounded]), axis=0)
    for row in rows:
        gap = residuals[row["method"]] - best
        row["gap_mean"] = float(gap.mean())
        row["gap_max"] = float(gap.max())
    return rows


def markdown(rows: list[dict]) -> str:
    head = (
        "| method | p50 [us] | p99 [us] | max [us] | SQP its mean/max | QP its/sample "
        "| residual gap mean / max [m/s^2] | outside box |\n|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['method']} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} "
        f"| {r['iterations_mean']:.2f} / {r['iterations_max']} | {r['qp_iterations_mean']:.1f} "
        f"| {r['gap_mean']:.1e} / {r['gap_max']:.1e} | {r['outside_box']} |"
        for r in rows
    ]
    return head + "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3000, help="samples per workload")
    ap.add_argument("--quick", action="store_true", help="skip the qpsolvers back ends")
    args = ap.parse_args(argv)
    params, bounds = QuadParams(), AllocationBounds.paper()
    out = {"machine": machine(), "samples": args.samples, "workloads": {}}
    print(f"machine: {out['machine']}\n")
    for name, taus, chained in (
        ("smooth", smooth_taus(args.samples), True),
        ("random", random_taus(args.samples), False),
    ):
        prevs = reference_sequence(taus, params, bounds, chained)
        rows = run_workload(name, taus, prevs, params, bounds, args.quick)
        out["workloads"][name] = rows
        print(f"### {name} tau sequence ({args.samples} samples)\n\n{markdown(rows)}\n")
        by = {r["method"]: r for r in rows}
        sqp, slsqp = by["SQP+OSQP exact"], by["scipy SLSQP"]
        speedup = slsqp["p50_us"] / sqp["p50_us"]
        out["workloads"][name + "_speedup_vs_slsqp_p50"] = speedup
        print(
            f"SQP+OSQP exact vs SLSQP, p50: {speedup:.1f}x faster; "
            f"mean residual gap {sqp['gap_mean']:.1e} vs {slsqp['gap_mean']:.1e}\n"
        )
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "allocators.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")
    return 0 if all(math.isfinite(r["p50_us"]) for r in out["workloads"]["smooth"]) else 1


if __name__ == "__main__":
    sys.exit(main())
