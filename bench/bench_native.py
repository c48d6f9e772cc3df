"""The native SQP engine against the Python engine and CasADi, on saturating and random commands.

Every method solves the same per-sample problems ``(tau_k, zeta_prev_k)``: ``zeta_prev_k`` is the
Python exact-Hessian SQP's previous answer on the smooth sequences (so all see the same boxes and
start points) and a random reference inside the bounds for random commands. Workloads:

* ``circle24``: a 3 m circle at 1.2 rad/s (4.3 m/s^2 centripetal: 24 deg of tilt against Table
  II's 14 deg, so the tilt bound is active about half the time), climbing and sinking gently;
* ``figure8``: a figure eight whose peaks need 1.6x the tilt bound, with yaw free;
* ``random``: ``tau`` uniform in [-15, 15]^3 m/s^2, ``zeta_prev`` uniform in the bounds.

Methods: ``native`` (``SQPAllocator(engine="native")``, timed from Python, the result object
included), ``native, in C`` (the same C code timed inside C: no binding), ``python`` (the Python
exact-Hessian engine) and ``casadi`` (CasADi's ``sqpmethod`` with qpOASES and the exact Hessian,
its functions JIT-compiled with the system compiler when that works), all started at
``zeta_prev``. On the smooth sequences ``zeta_prev`` is the previous answer, as in a closed loop,
so rtalloc's allocators also try their predicted start (``SQPSettings.predicted_start``): the
rows ``python, start at zeta_prev`` (prediction off) and ``casadi, predicted start`` (CasADi
given the same extrapolated start) separate the start from the solver. On random commands
nothing is predicted. Prints a markdown table per
workload with p50 / p99 / max latency in microseconds and the worst residual gap to the Python
engine, then the ratios in the same run; writes ``bench/results/native.json``.

    python bench/bench_native.py [--samples N] [--no-casadi]
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np
from machine_info import machine

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings, virtual_control
from rtalloc.core.bounds import per_sample_box
from rtalloc.core.native.engine import NativeSQPEngine

RESULTS = Path(__file__).resolve().parent / "results"
DT = 0.01


def circle24(n: int) -> np.ndarray:
    t = np.arange(n) * DT
    w, r = 1.2, 3.0
    return np.column_stack(
        [-r * w**2 * np.cos(w * t), -r * w**2 * np.sin(w * t), 0.5 * np.sin(0.5 * t)]
    )


def figure8(n: int) -> np.ndarray:
    t = np.arange(n) * DT
    w, a = 0.9, 3.5
    return np.column_stack(
        [-a * w**2 * np.sin(w * t), -4 * a * w**2 * np.sin(2 * w * t) / 2, 0.0 * t]
    )


def sequence(taus: np.ndarray, params: QuadParams, bounds: AllocationBounds) -> np.ndarray:
    ref = SQPAllocator(params, bounds, engine="python")
    prev = ref.hover_zeta()
    prevs = []
    for tau in taus:
        prevs.append(prev)
        prev = ref.allocate(tau, prev).zeta
    return np.array(prevs)


def random_case(n: int, bounds: AllocationBounds, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-15.0, 15.0, (n, 3)), rng.uniform(bounds.lower, bounds.upper, (n, 4))


class CasadiAllocator:
    """The same per-sample problem (tie-break included) for CasADi's sqpmethod + qpOASES."""

    def __init__(self, params: QuadParams, bounds: AllocationBounds, jit: bool) -> None:
        import casadi as ca

        z = ca.SX.sym("z", 4)
        par = ca.SX.sym("p", 7)  # tau, z0
        phi, theta, psi, u1 = z[0], z[1], z[2], z[3]
        a = u1 / params.mass
        B = ca.vertcat(
            (ca.sin(psi) * ca.sin(phi) + ca.cos(psi) * ca.sin(theta) * ca.cos(phi)) * a,
            (-ca.cos(psi) * ca.sin(phi) + ca.sin(psi) * ca.sin(theta) * ca.cos(phi)) * a,
            ca.cos(theta) * ca.cos(phi) * a - params.g,
        )
        s = par[0:3] - B
        g2 = params.g**2
        w = SQPSettings().tie_break * np.array([g2, g2, g2, 1.0 / params.mass**2])
        d = z - par[3:7]
        f = 0.5 * ca.dot(s, s) + 0.5 * ca.dot(ca.DM(w) * d, d)
        opts: dict = {
            "qpsol": "qpoases",
            "qpsol_options": {"printLevel": "none", "error_on_fail": False},
            "hessian_approximation": "exact",
            "max_iter": 400,
            "tol_pr": 1e-6,
            "tol_du": 1e-6,
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "error_on_fail": False,
        }
        self.jit = False
        if jit:
            try:
                jopts = {
                    **opts,
                    "jit": True,
                    "compiler": "shell",
                    "jit_options": {"flags": ["-O2"]},
                }
                self.solver = ca.nlpsol("S", "sqpmethod", {"x": z, "p": par, "f": f}, jopts)
                self.jit = True
            except RuntimeError:
                pass
        if not self.jit:
            self.solver = ca.nlpsol("S", "sqpmethod", {"x": z, "p": par, "f": f}, opts)
        self.bounds = bounds
        self.lo, self.hi = np.empty(4), np.empty(4)

    def allocate(
        self, tau: np.ndarray, prev: np.ndarray, start: np.ndarray | None = None
    ) -> np.ndarray:
        per_sample_box(self.bounds, prev, self.lo, self.hi)
        z0 = np.clip(prev, self.lo, self.hi)
        x0 = z0 if start is None else np.clip(start, self.lo, self.hi)
        r = self.solver(x0=x0, p=np.concatenate([tau, z0]), lbx=self.lo, ubx=self.hi)
        return np.clip(np.asarray(r["x"]).ravel(), self.lo, self.hi)


class PredictedStart:
    """CasADi with rtalloc's predicted start: ``2 zeta_prev - zeta_prev_before`` when
    ``zeta_prev`` is the previous answer (the same rule as SQPSettings.predicted_start, without
    the objective comparison)."""

    def __init__(self, casadi: CasadiAllocator) -> None:
        self.casadi = casadi
        self.last: tuple[np.ndarray, np.ndarray] | None = None

    def allocate(self, tau: np.ndarray, prev: np.ndarray) -> np.ndarray:
        start = None
        if self.last is not None and np.array_equal(prev, self.last[1]):
            start = 2.0 * prev - self.last[0]
        z = self.casadi.allocate(tau, prev, start)
        self.last = (prev, z)
        return z


def time_method(fn, taus, prevs) -> tuple[np.ndarray, np.ndarray]:
    """Latency of ``fn(tau, zeta_prev)`` alone: inputs split into row arrays beforehand, the
    answers kept as they are and stacked afterwards."""
    rows = list(zip(list(taus), list(prevs), strict=True))
    ts, out = [], []
    clock = time.perf_counter
    gc.disable()
    try:
        for tau, prev in rows:
            t0 = clock()
            z = fn(tau, prev)
            ts.append(clock() - t0)
            out.append(z)
    finally:
        gc.enable()
    return np.array(ts) * 1e6, np.array(out)


def time_in_c(alloc: SQPAllocator, taus: np.ndarray, prevs: np.ndarray) -> tuple[np.ndarray, ...]:
    native = alloc.implementation
    assert isinstance(native, NativeSQPEngine)
    n = len(taus)
    taus = np.ascontiguousarray(taus)
    prevs = np.ascontiguousarray(prevs)
    z, ns = np.empty((n, 4)), np.empty(n)
    st, it = np.empty(n, dtype=np.intc), np.empty(n, dtype=np.intc)
    vp = ctypes.c_void_p
    native.lib.rtalloc_time_solve(
        ctypes.byref(native.problem), ctypes.byref(native.settings), ctypes.byref(native.state),
        taus.ctypes.data_as(vp), prevs.ctypes.data_as(vp), n, 0, z.ctypes.data_as(vp),
        ns.ctypes.data_as(vp), st.ctypes.data_as(vp), it.ctypes.data_as(vp),
    )  # fmt: skip
    return ns / 1e3, z, st


def residuals(taus: np.ndarray, zs: np.ndarray, params: QuadParams) -> np.ndarray:
    return np.array(
        [np.linalg.norm(t - virtual_control(z, params)) for t, z in zip(taus, zs, strict=True)]
    )


def stats(us: np.ndarray) -> dict[str, float]:
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000, help="samples per workload")
    ap.add_argument("--no-casadi", action="store_true", help="skip CasADi")
    args = ap.parse_args(argv)
    params, bounds = QuadParams(), AllocationBounds.paper(sample_time=DT)
    n = args.samples
    workloads = {}
    for name, gen in (("circle24", circle24), ("figure8", figure8)):
        taus = gen(n)
        workloads[name] = (taus, sequence(taus, params, bounds))
    workloads["random"] = random_case(n, bounds)
    native = SQPAllocator(params, bounds, engine="native")
    python = SQPAllocator(params, bounds, engine="python")
    python_plain = SQPAllocator(
        params, bounds, engine="python", settings=SQPSettings(predicted_start=False)
    )
    casadi = None
    if not args.no_casadi:
        try:
            casadi = CasadiAllocator(params, bounds, jit=True)
        except ImportError:
            print("casadi not installed (pip install -e '.[bench]'): skipped", file=sys.stderr)
    methods = {
        "native": lambda t, p: native.allocate(t, p).zeta,
        "python": lambda t, p: python.allocate(t, p).zeta,
        "python, start at zeta_prev": lambda t, p: python_plain.allocate(t, p).zeta,
    }
    if casadi is not None:
        methods["casadi"] = casadi.allocate
        methods["casadi, predicted start"] = None  # a fresh PredictedStart per workload
    doc: dict = {"machine": machine(), "samples": n, "workloads": {}}
    if casadi is not None:
        doc["casadi_jit"] = casadi.jit
    for wname, (taus, prevs) in workloads.items():
        rows: dict[str, dict] = {}
        res: dict[str, np.ndarray] = {}
        native.reset()
        us, zs, status = time_in_c(native, taus, prevs)
        rows["native, in C"] = stats(us)
        rows["native, in C"]["converged_fraction"] = float(np.mean(status == 0))
        res["native, in C"] = residuals(taus, zs, params)
        for mname, fn in methods.items():
            for alloc in (native, python, python_plain):
                alloc.reset()
            if fn is None:
                assert casadi is not None
                fn = PredictedStart(casadi).allocate
            us, zs = time_method(fn, taus, prevs)
            rows[mname] = stats(us)
            res[mname] = residuals(taus, zs, params)
        ref = res["python"]
        for mname in rows:
            gap = res[mname] - ref
            rows[mname]["worst_residual_gap_to_python"] = float(gap.max())
            rows[mname]["mean_residual"] = float(res[mname].mean())
        saturated = float(np.mean(ref > 1e-3))
        doc["workloads"][wname] = {"methods": rows, "saturated_fraction": saturated}
        print(f"\n### {wname} ({n} samples, residual > 1e-3 m/s^2 in {100 * saturated:.0f} %)\n")
        print("| method | p50 [us] | p99 [us] | max [us] | worst residual gap to python |")
        print("|---|---:|---:|---:|---:|")
        for mname, r in rows.items():
            print(
                f"| {mname} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['max_us']:.1f} | "
                f"{r['worst_residual_gap_to_python']:.1e} |"
            )
        if "casadi" in rows:
            c, nat, py = rows["casadi"], rows["native"], rows["python"]
            plain, cp = rows["python, start at zeta_prev"], rows["casadi, predicted start"]
            print(
                f"\nnative vs casadi: {c['p50_us'] / nat['p50_us']:.0f}x at p50, "
                f"{c['p99_us'] / nat['p99_us']:.0f}x at p99; python vs casadi: "
                f"{c['p50_us'] / py['p50_us']:.2f}x at p50; both started at zeta_prev: "
                f"{c['p50_us'] / plain['p50_us']:.2f}x; both with the predicted start: "
                f"{cp['p50_us'] / py['p50_us']:.2f}x"
            )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "native.json").write_text(json.dumps(doc, indent=2))
    print(f"\n{machine()}; written {RESULTS / 'native.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
