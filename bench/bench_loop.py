"""Real-time loop: wake-up lateness, compute time, deadline misses and memory at 100-1000 Hz.

Flies the closed loop (SQP allocator, bounded yaw, real-time profile, deadline at half the
period) against the wall clock with the internal plant advanced inside the loop, as
``rtalloc run`` does, at each rate for ``--seconds`` (the paper trajectory; it restarts when it
ends so the allocator keeps working). Reports wake-up lateness and compute time p50/p99/max, the
deadline-miss rate and RSS at start and end; with ``--tracemalloc`` also the traced memory over
10,000 steps. ``--long S`` adds one run of S seconds at 1 kHz with RSS sampled every 10 s (the
issue's 10-minute flatness check is ``--long 600``). Targets at 1 kHz: p99 lateness <= 50 us,
misses <= 0.1 %, RSS flat. Writes ``bench/results/loop.json``.

    python bench/bench_loop.py [--seconds 20] [--rates 100 250 500 1000] [--long 600]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from machine_info import machine

from rtalloc import AllocationBounds, QuadParams, SQPSettings
from rtalloc.rt.realtime import FixedRateLoop
from rtalloc.rt.realtime_sim import NativeRealTimeStep, RealTimeStep, loop_config
from rtalloc.sim.methods import SQPOptions
from rtalloc.sim.native_loop import NativeFlight
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.simulation import ClosedLoop, LogRecorder, plant_setup
from rtalloc.sim.trajectory import paper_trajectory

RESULTS = Path(__file__).resolve().parent / "results"


def rss_kib() -> int:
    """Resident set size of this process [KiB] (Linux /proc)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


class LoopUnderTest:
    """The step of ``rtalloc run`` (:class:`RealTimeStep`), restarting the trajectory when it
    ends and keeping a one-row log (the logging work without keeping the whole flight)."""

    def __init__(self, rate: float) -> None:
        self.params = QuadParams()
        self.config = loop_config(rate)
        bounds = AllocationBounds.paper().rescaled(self.config.control_period)
        self.alloc = make_allocator("sqp-bounded-yaw", self.params, bounds, SQPSettings.realtime())
        self.traj = paper_trajectory()
        self.step = RealTimeStep(self._new_flight(), LogRecorder(1))
        self.t_start = time.perf_counter()

    def _new_flight(self) -> ClosedLoop:
        return ClosedLoop(self.alloc, self.traj, self.params, self.config)

    def __call__(self, k: int, deadline: float) -> None:
        self.step.recorder.n = 0
        self.step(k, deadline)
        if self.step.closed.time >= self.traj.duration:
            self.step.closed = self._new_flight()
            self.step.offset = k + 1


class NativeLoopUnderTest:
    """The compiled step of ``rtalloc run`` (:class:`NativeRealTimeStep`: the whole loop in C,
    one call per tick), restarting the flight when the trajectory ends (the log is reused)."""

    def __init__(self, rate: float) -> None:
        self.params = QuadParams()
        self.config = loop_config(rate)
        bounds = AllocationBounds.paper().rescaled(self.config.control_period)
        self.alloc = make_allocator("sqp-bounded-yaw", self.params, bounds, SQPSettings.realtime(),
                                    options=SQPOptions(engine="native"))  # fmt: skip
        self.traj = paper_trajectory()
        self.n = int(self.traj.duration * rate) + 2
        period = self.config.control_period
        self.ref = np.array([self.traj.sample(k * period) for k in range(self.n)])
        self.recorder = LogRecorder(self.n)
        self.step = self._new_step()
        self.t_start = time.perf_counter()

    def _new_step(self) -> NativeRealTimeStep:
        _, plant_cfg, x0 = plant_setup(self.traj, self.params, self.config, None)
        cfg = self.config
        flight = NativeFlight(self.alloc, (self.params, plant_cfg), cfg.controller,
                              (cfg.control_period, cfg.attitude_period), x0, self.ref)  # fmt: skip
        return NativeRealTimeStep(flight, self.n, cfg.control_period, 0.5, self.recorder)

    def __call__(self, k: int, deadline: float) -> None:
        self.step.count = 0  # the logging work without keeping the whole flight
        self.step(k, deadline)
        if self.step.flight.state.k >= self.n - 1:
            self.step = self._new_step()
            self.step.offset = k + 1


def run_rate(rate: float, seconds: float, sample_rss: bool = False, loop: str = "python") -> dict:
    body = LoopUnderTest(rate) if loop == "python" else NativeLoopUnderTest(rate)
    rss0 = rss_kib()
    samples: list[tuple[float, int]] = []
    last = [time.perf_counter()]

    def on_tick(stats) -> None:
        now = time.perf_counter()
        if sample_rss and now - last[0] >= 10.0:
            last[0] = now
            samples.append((round(now - body.t_start, 1), rss_kib()))

    stats = FixedRateLoop(rate, body, on_tick=on_tick).run(duration=seconds)
    out = stats.summary()
    out["rss_start_kib"] = rss0
    out["rss_end_kib"] = rss_kib()
    if sample_rss:
        out["rss_samples_kib"] = samples
    return out


def traced_memory(steps: int = 10_000) -> dict:
    """Traced Python memory over ``steps`` loop steps at 1 kHz (no clock, no sleep)."""
    body = LoopUnderTest(1000.0)
    for k in range(1000):
        body(k, float("inf"))
    tracemalloc.start()
    base, _ = tracemalloc.get_traced_memory()
    for k in range(1000, 1000 + steps):
        body(k, float("inf"))
    end, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"steps": steps, "start_bytes": base, "end_bytes": end, "peak_bytes": peak}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="run length per rate [s]")
    ap.add_argument("--rates", type=float, nargs="*", default=[100.0, 250.0, 500.0, 1000.0])
    ap.add_argument("--long", type=float, default=0.0, help="extra 1 kHz run of this length [s]")
    ap.add_argument("--tracemalloc", action="store_true", help="traced memory over 10,000 steps")
    ap.add_argument(
        "--loops",
        nargs="*",
        default=["native", "python"],
        choices=["native", "python"],
        help="the compiled loop (one C call per tick) and/or the Python one",
    )
    args = ap.parse_args(argv)
    out: dict = {"machine": machine(), "seconds": args.seconds, "rates": {}}
    print(f"machine: {out['machine']}; {args.seconds:g} s per rate, SQP bounded yaw in the loop\n")
    for rate in args.rates:
        for loop in args.loops:  # alternated per rate: the machine's drift hits both
            out["rates"][f"{int(rate)} {loop}"] = run_rate(rate, args.seconds, loop=loop)
    print("| rate [Hz] loop | lateness p50 / p99 / max [us] | compute p50 / p99 / max [us] | "
          "missed | miss rate | RSS start / end [MiB] |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for rate, s in out["rates"].items():
        lat, comp = s["lateness_us"], s["compute_us"]
        print(
            f"| {rate} | {lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.0f} | "
            f"{comp['p50']:.0f} / {comp['p99']:.0f} / {comp['max']:.0f} | {s['missed']} | "
            f"{100 * s['miss_rate']:.3f} % | {s['rss_start_kib'] / 1024:.1f} / "
            f"{s['rss_end_kib'] / 1024:.1f} |"
        )
    for loop in args.loops:
        if f"1000 {loop}" in out["rates"]:
            s = out["rates"][f"1000 {loop}"]
            ok = s["lateness_us"]["p99"] <= 50.0 and s["miss_rate"] <= 0.001
            print(f"\n1 kHz target, {loop} loop (p99 lateness <= 50 us, misses <= 0.1 %): "
                  f"{'met' if ok else 'NOT met'}")  # fmt: skip
    if "1000 native" in out["rates"] and "1000 python" in out["rates"]:
        na, py = out["rates"]["1000 native"], out["rates"]["1000 python"]
        ratio = py["compute_us"]["p99"] / na["compute_us"]["p99"]
        print(f"compute p99 at 1 kHz, python / native: {ratio:.1f}x")
    if args.tracemalloc:
        tm = traced_memory()
        out["tracemalloc"] = tm
        print(
            f"\ntracemalloc over {tm['steps']} steps: start {tm['start_bytes']} B, end "
            f"{tm['end_bytes']} B, peak {tm['peak_bytes']} B"
        )
    if args.long > 0:
        s = run_rate(1000.0, args.long, sample_rss=True, loop=args.loops[0])
        out["long_run"] = s
        rss = [r for _, r in s["rss_samples_kib"]]
        print(
            f"\nlong run, 1 kHz for {args.long:g} s: {s['steps']} steps, missed {s['missed']} "
            f"({100 * s['miss_rate']:.3f} %), lateness p99 {s['lateness_us']['p99']:.1f} us; "
            f"RSS start {s['rss_start_kib']} KiB, samples min/max "
            f"{min(rss, default=-1)}/{max(rss, default=-1)} KiB, end {s['rss_end_kib']} KiB"
        )
    RESULTS.mkdir(exist_ok=True)
    name = "loop_long.json" if args.long > 0 and not args.rates else "loop.json"
    (RESULTS / name).write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
