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
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtalloc.campaign.flight import flight_key, fly
from rtalloc.campaign.results import read_parts, write_results, write_rows
from rtalloc.campaign.spec import CampaignSpec
from rtalloc.core.native import available as native_available
from rtalloc.core.sqp_settings import Engine

if TYPE_CHECKING:  # distributed is imported only when a campaign runs (it takes a second)
    from distributed import LocalCluster

__all__ = ["fly", "fly_batch", "plan", "run_campaign"]


#: The embedded cluster's workers keep freed flight logs in the heap. Dask sets
#: ``MALLOC_TRIM_THRESHOLD_=65536`` for its workers, which also pins glibc's mmap threshold at
#: 128 KiB: every log array of every flight (a few MB) was then mapped, faulted in page by page
#: and unmapped, about 3,800 page faults and 18 ms of system time per 100 s flight (measured in
#: a worker: 101-108 ms per flight, 88-90 ms with these values). A worker holds at most the
#: trim threshold of free heap. Workers of a user's own scheduler keep their own settings.
WORKER_MALLOC = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": 64 << 20,
    "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": 32 << 20,
}
#: Tasks in flight per worker: enough queued that no worker waits for the client to hand it
#: the next task, few enough that the client and scheduler hold a window of the campaign, not
#: all of it.
SUBMIT_WINDOW_PER_WORKER = 4


def embedded_cluster(n_workers: int) -> LocalCluster:
    """The embedded ``LocalCluster``: one single-threaded worker process per flight slot,
    with :data:`WORKER_MALLOC`."""
    import dask
    from distributed import LocalCluster

    dask.config.set(WORKER_MALLOC)
    return LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",  # a free port: campaigns side by side never clash
        silence_logs=40,
    )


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
    spec: CampaignSpec, flights: list[tuple[int, str]], size: int
) -> Iterator[list[tuple[dict[str, Any], str]]]:
    """The flights ``(case index, method)`` in tasks of ``size``, in order, each case sampled
    as its task is made (a case's parameters are about 3.7 KB as a dict: held for a whole
    campaign of 100,000 flights they were 370 MB)."""
    for k in range(0, len(flights), size):
        yield [(spec.case(i), m) for i, m in flights[k : k + size]]


def auto_batch(spec: CampaignSpec, workers: int) -> int:
    """Flights per task: about 2 s of work per task (Dask's overhead is milliseconds), and at
    least 4 tasks per worker so the load balances."""
    if spec.batch:
        return spec.batch
    duration = spec.duration or 100.0
    # Measured per core (bench/bench_campaign.py, 2026-12-23): a disturbed flight in the
    # compiled loop about 4,000x real time, in the Python loop about 60x; the lower figures of
    # slower days keep tasks short rather than long.
    speed = 30.0 if spec.engine == Engine.PYTHON.value or not native_available() else 2000.0
    per_flight = duration / speed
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
    from distributed import Client, as_completed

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
    todo = [(i, m) for i in range(spec.cases) for m in spec.methods if flight_key(i, m) not in done]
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
                cluster = embedded_cluster(n_workers)
                client = Client(cluster)
            else:
                client = Client(scheduler, timeout=30)
                n_workers = max(1, len(client.scheduler_info().get("workers", {})))
            spec_dict = asdict(spec)
            pending = batches(spec, todo, auto_batch(spec, n_workers))
            futures: dict[Any, list[tuple[dict[str, Any], str]]] = {}

            def submit_next() -> Any:
                batch = next(pending, None)
                if batch is None:
                    return None
                fut = client.submit(fly_batch, spec_dict, batch, pure=False)
                futures[fut] = batch
                return fut

            # A bounded window of tasks in flight: every submitted task's arguments (the spec
            # and its cases) live in the client and the scheduler until it ends; submitting all
            # at once held them for the whole campaign (the client's peak at 100,000 flights:
            # 1.15 GB then, 0.99 GB with the window, most of the rest the summary's rows).
            for _ in range(SUBMIT_WINDOW_PER_WORKER * n_workers):
                if submit_next() is None:
                    break
            done_futures = as_completed(list(futures))
            try:
                for fut in done_futures:
                    rows = fut.result()
                    # Dropped once written: a future held by the client keeps its result in
                    # the worker's memory (5 KB per flight, 25 MiB per worker per 5,000).
                    write_rows(parts / _part_name(futures.pop(fut)), rows)
                    fut.release()
                    bar.add(len(rows))
                    if on_batch is not None:
                        on_batch(bar.done, total)
                    following = submit_next()
                    if following is not None:
                        done_futures.add(following)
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
