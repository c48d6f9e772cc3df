"""Command line: ``rtalloc <command>``. Degrees appear only here (and in config and plots)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

import numpy as np

from rtalloc import AllocationBounds, AnalyticAllocator, QuadParams, SQPAllocator, SQPSettings


def _allocate(args: argparse.Namespace) -> int:
    params = QuadParams()
    bounds = AllocationBounds.paper(sample_time=args.sample_time)
    tau = np.array(args.tau, dtype=float)
    prev_deg = args.prev if args.prev is not None else [0.0, 0.0, 0.0, params.hover_thrust]
    prev = np.array([*np.deg2rad(prev_deg[:3]), prev_deg[3]])
    yaw = None if args.yaw is None else math.radians(args.yaw)
    fixed = 0.0 if yaw is None else yaw
    settings = SQPSettings(hessian=args.hessian)
    allocators = {
        "analytic": AnalyticAllocator(params, fixed),
        "analytic-saturated": AnalyticAllocator(params, fixed, bounds),
        "sqp": SQPAllocator(params, bounds, yaw=yaw, settings=settings, qp=args.qp),
    }
    chosen = allocators if args.method == "all" else {args.method: allocators[args.method]}
    print(f"tau = {tau.tolist()} m/s^2 (z up), zeta_prev = {prev_deg} (deg, deg, deg, N)")
    print(
        f"{'method':<20} {'phi':>8} {'theta':>8} {'psi':>8} {'U1 [N]':>8} "
        f"{'residual':>10} {'status':<18} {'its':>4} {'time [us]':>9}"
    )
    for name, alloc in chosen.items():
        try:
            r = alloc.allocate(tau, prev)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        phi, theta, psi = np.rad2deg(r.zeta[:3])
        print(
            f"{name:<20} {phi:8.3f} {theta:8.3f} {psi:8.3f} {r.zeta[3]:8.3f} "
            f"{r.residual:10.3e} {r.status.value:<18} {r.iterations:4d} "
            f"{r.solve_time * 1e6:9.0f}"
        )
    print(f"angles in degrees; bounds: Table II at a sample time of {bounds.sample_time} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="rtalloc",
        description="Real-time control allocation for quadrotors: reference attitude and thrust "
        "from desired accelerations, by closed form (eqs 22-24) or SQP with OSQP subproblems "
        "under the bounds of Table II.",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    a = sub.add_parser(
        "allocate",
        help="allocate one desired acceleration and print the references",
        description="Solve one allocation tau -> [phi, theta, psi, U1] and print each method's "
        "answer, residual ||tau - B(zeta)|| and status.",
    )
    a.add_argument(
        "--tau",
        type=float,
        nargs=3,
        required=True,
        metavar=("AX", "AY", "AZ"),
        help="desired world acceleration [m/s^2], z up",
    )
    a.add_argument(
        "--prev",
        type=float,
        nargs=4,
        metavar=("PHI", "THETA", "PSI", "U1"),
        help="previous reference, degrees and N (default: level hover)",
    )
    a.add_argument(
        "--yaw",
        type=float,
        default=None,
        help="fixed yaw [deg] (scenario 1); default: free yaw within bounds",
    )
    a.add_argument(
        "--method", choices=["all", "analytic", "analytic-saturated", "sqp"], default="all"
    )
    a.add_argument("--hessian", choices=["exact", "bfgs", "gauss-newton"], default="exact")
    a.add_argument("--qp", default="osqp", help="QP back end: osqp or qpsolvers:<name>")
    a.add_argument(
        "--sample-time",
        type=float,
        default=0.01,
        help="control period [s] the per-sample rate limits refer to",
    )
    a.set_defaults(func=_allocate)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
