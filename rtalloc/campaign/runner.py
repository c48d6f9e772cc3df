"""Fly a campaign on Dask: one row per flight, written as it arrives, resumable.

Each Dask task flies a batch of (case, method) flights in one worker process
(:func:`fly_batch`): short flights are batched so that the per-task overhead of Dask (a few
milliseconds) stays a small share. By default :func:`run_campaign` starts an embedded
``distributed.LocalCluster`` with one single-threaded worker process per core; with
``scheduler="tcp://HOST:8786"`` the same tasks go to a running Dask cluster (its workers need
rtalloc installed). Finished batches land in ``DIR/parts/`` as Parquet files named by their
flights, so a re-run of the same spec skips them (resume), Ctrl-C keeps them, and a flight that
raises becomes a row with its ``error`` instead of ending the campaign.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.campaign.spec import CampaignSpec, disturbances_of, trajectory_of
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.sim.methods import SQPOptions, engine_of
from rtalloc.sim.metrics import compute_metrics
from rtalloc.sim.scenarios import is_fixed_yaw, make_allocator
from rtalloc.sim.simulation import SimulationConfig, simulate

#: Position error beyond which a flight counts as lost [m].
LOST_ERROR = 5.0
#: Residual above which a sample counts as saturated [m/s^2].
SATURATED_RESIDUAL = 1e-3


def flight_key(case: int, method: str) -> str:
    return f"{case}:{method}"


#: The result columns of every row (NaN / empty for a flight that failed).
RESULT_COLUMNS: dict[str, Any] = {
    "engine": "",
    "rms_error_m": math.nan,
    "max_error_m": math.nan,
    "landing_error_m": math.nan,
    "samples_outside_bounds": -1,
    "samples_over_rate_limit": -1,
    "saturation_time_s": math.nan,
    "alloc_p50_us": math.nan,
    "alloc_p99_us": math.nan,
    "fallbacks": -1,
    "crashed": True,
    "ground_strike": False,
    "flight_time_s": math.nan,
    "error": "",
    "traceback": "",
}


def fly(spec: CampaignSpec, case: dict[str, Any], method: str, log: bool = False) -> dict[str, Any]:
    """One flight of ``method`` on ``case``: its row (case parameters, metrics, error). Every
    row has the same columns; a flight that raised counts as crashed, with its error."""
    row: dict[str, Any] = {"method": method, **case, **RESULT_COLUMNS}
    t0 = time.perf_counter()
    try:
        params = QuadParams()
        config = SimulationConfig()
        bounds = AllocationBounds.paper().rescaled(config.control_period)
        trajectory = trajectory_of(spec, case)
        duration = spec.duration if spec.duration is not None else trajectory.duration
        dist = disturbances_of(case, params, duration, spec.sensors)
        options = SQPOptions(engine=spec.engine)  # type: ignore[arg-type]  # checked in the spec
        alloc = make_allocator(method, params, bounds, options=options)
        flight = simulate(alloc, trajectory, params, config, duration, method, disturbances=dist)
        m = compute_metrics(flight, bounds, fixed_yaw=is_fixed_yaw(method))
        err = flight["position_ref"] - flight["position"]
        norm = np.linalg.norm(err, axis=1)
        z_ref, z = flight["position_ref"][:, 2], flight["position"][:, 2]
        # Back on the ground after having flown, while the reference is well above it.
        flown = np.maximum.accumulate(z) > 0.3
        ground_strike = bool(np.any((z <= 1e-6) & (z_ref > 0.5) & flown))
        row.update(
            engine=engine_of(alloc),
            rms_error_m=m.rms_position_error_norm_m,
            max_error_m=float(norm.max()),
            landing_error_m=m.landing_error_m,
            samples_outside_bounds=m.samples_outside_bounds,
            samples_over_rate_limit=m.samples_over_rate_limit,
            saturation_time_s=float(np.count_nonzero(flight["residual"] > SATURATED_RESIDUAL))
            * config.control_period,
            alloc_p50_us=m.allocation_time_us["p50"],
            alloc_p99_us=m.allocation_time_us["p99"],
            fallbacks=m.fallback_samples,
            crashed=bool(ground_strike or norm.max() > LOST_ERROR or not np.isfinite(norm).all()),
            ground_strike=ground_strike,
            flight_time_s=time.perf_counter() - t0,
        )
        if log:
            row["_log"] = flight
    except Exception as exc:  # a failing case is recorded, never fatal
        row.update(
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(limit=3),
            flight_time_s=time.perf_counter() - t0,
        )
    return row


def fly_batch(
    spec_dict: dict[str, Any], items: list[tuple[dict[str, Any], str]]
) -> list[dict[str, Any]]:
    """A Dask task: the flights of ``items`` in order (the spec travels as a plain dict)."""
    spec = CampaignSpec(**spec_dict)
    return [fly(spec, case, method) for case, method in items]


def plan(spec: CampaignSpec) -> list[tuple[dict[str, Any], str]]:
    """Every flight, case-major (each case's methods together: paired)."""
    return [(spec.case(i), m) for i in range(spec.cases) for m in spec.methods]


def batches(
    flights: list[tuple[dict[str, Any], str]], size: int
) -> list[list[tuple[dict[str, Any], str]]]:
    return [flights[i : i + size] for i in range(0, len(flights), size)]


def auto_batch(spec: CampaignSpec, workers: int) -> int:
    """Flights per task: about 2 s of work per task (Dask's overhead is milliseconds), and at
    least 4 tasks per worker so the load balances."""
    if spec.batch:
        return spec.batch
    duration = spec.duration or 100.0
    per_flight = duration / 30.0  # ~30x real time per flight on one core
    total = spec.cases * len(spec.methods)
    by_time = max(1, int(2.0 / per_flight))
    by_balance = max(1, total // max(1, 4 * workers))
    return max(1, min(by_time, by_balance))


def _part_name(items: Iterable[tuple[dict[str, Any], str]]) -> str:
    keys = ",".join(flight_key(c["case"], m) for c, m in items)
    return hashlib.sha256(keys.encode()).hexdigest()[:16] + ".parquet"


def _spec_fingerprint(spec: CampaignSpec) -> str:
    return hashlib.sha256(
        json.dumps(asdict(spec), sort_keys=True, default=str).encode()
    ).hexdigest()


def read_parts(parts: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for f in sorted(parts.glob("*.parquet")):
        rows.extend(pq.read_table(f).to_pylist())
    return rows


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows to Parquet, atomically (a temporary file renamed into place)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    table = pa.Table.from_pylist(clean)
    tmp = path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


class Progress:
    """``done/total flights, rate, ETA`` on one stderr line (interactive stderr only)."""

    def __init__(self, total: int, done: int, enabled: bool | None = None) -> None:
        self.total, self.done = total, done
        self.start_done = done
        self.t0 = time.monotonic()
        self.enabled = sys.stderr.isatty() if enabled is None else enabled

    def add(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        dt = time.monotonic() - self.t0
        rate = (self.done - self.start_done) / dt if dt > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        eta = "--" if not math.isfinite(left) else f"{int(left // 60)}:{int(left % 60):02d}"
        width = 30
        filled = width * self.done // max(self.total, 1)
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} flights  "
            f"{rate:.1f}/s  ETA {eta} "
        )
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run_campaign(
    spec: CampaignSpec,
    out_dir: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool | None = None,
    on_batch: Callable[[int, int], None] | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Fly every flight of ``spec`` not already in ``out_dir/parts`` and write the outputs
    (:func:`rtalloc.campaign.results.write_results`). Returns the summary, with
    ``"interrupted": True`` after Ctrl-C (the finished rows are kept)."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    from rtalloc.campaign.results import write_results

    out = Path(out_dir)
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    fingerprint = _spec_fingerprint(spec)
    stamp = out / "spec.json"
    if stamp.exists() and json.loads(stamp.read_text()).get("fingerprint") != fingerprint:
        raise ValueError(
            f"{out} holds a campaign of another spec: use a new --out (or delete {parts})"
        )
    stamp.write_text(json.dumps({"fingerprint": fingerprint, "spec": asdict(spec)}, default=str))
    done = {flight_key(r["case"], r["method"]) for r in read_parts(parts)}
    todo = [(c, m) for c, m in plan(spec) if flight_key(c["case"], m) not in done]
    total = spec.cases * len(spec.methods)
    n_workers = workers or os.cpu_count() or 1
    cluster = None
    interrupted = False
    t0 = time.perf_counter()
    bar = Progress(total, total - len(todo), progress)
    try:
        if todo:
            # Dask's statistical profiler samples the worker's stacks every 10 ms and competes
            # with the flights for the GIL; the campaign does not need it.
            dask.config.set({"distributed.worker.profile.enabled": False})
            if scheduler is None:
                cluster = LocalCluster(
                    n_workers=n_workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=40,
                )
                client = Client(cluster)
            else:
                client = Client(scheduler, timeout=30)
                n_workers = max(1, len(client.scheduler_info().get("workers", {})))
            size = auto_batch(spec, n_workers)
            spec_dict = asdict(spec)
            futures = {
                client.submit(fly_batch, spec_dict, b, pure=False): b for b in batches(todo, size)
            }
            try:
                for fut in as_completed(futures):
                    rows = fut.result()
                    write_rows(parts / _part_name(futures[fut]), rows)
                    bar.add(len(rows))
                    if on_batch is not None:
                        on_batch(bar.done, total)
            except KeyboardInterrupt:
                interrupted = True
                for fut in futures:
                    fut.cancel()
            finally:
                client.close()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if cluster is not None:
            cluster.close()
    rows = read_parts(parts)
    wall = time.perf_counter() - t0
    summary = write_results(spec, rows, out, wall_time=wall, workers=n_workers, figures=figures)
    summary["interrupted"] = interrupted
    return summary
