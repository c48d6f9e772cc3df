"""Campaigns on Dask: a real scheduler and two workers on loopback against the embedded cluster,
resume after an interruption, failing cases recorded, malformed specs, the paired statistic."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rtalloc.campaign import SpecError, load_spec, parse_spec
from rtalloc.campaign.results import median_interval, paired, win_fraction
from rtalloc.campaign.runner import run_campaign
from rtalloc.cli import main

SPEC = """
[campaign]
cases = 4
seed = 3
methods = ["analytic-saturated", "sqp-bounded-yaw"]
duration = 6.0
batch = 2

[wind]
mean = [0.0, 3.0]
turbulence = "light"

[model_error]
mass = 0.1
motor_time_constant = [0.0, 0.03]

[sensors]
position_noise = 0.02
attitude_noise = 0.003
"""
#: Columns that are measurements of the machine (differ between runs) rather than results.
TIMING = {"flight_time_s", "alloc_p50_us", "alloc_p99_us", "worker_rss_mib"}


def _rows(folder: Path) -> list[dict]:
    rows = pq.read_table(folder / "flights.parquet").to_pylist()
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(SPEC)
    return p


def test_real_dask_cluster_gives_the_rows_of_the_embedded_one(tmp_path: Path, spec_file) -> None:
    port = _free_port()
    bindir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    procs = [
        subprocess.Popen(
            [
                str(bindir / "dask"),
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    ]
    try:
        address = f"tcp://127.0.0.1:{port}"
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        str(bindir / "dask"),
                        "worker",
                        address,
                        "--nworkers",
                        "1",
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                )
            )
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # wait for both workers
            try:
                with Client(address, timeout=5) as c:
                    if len(c.scheduler_info()["workers"]) == 2:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "the Dask cluster did not come up"
            time.sleep(0.5)
        remote = tmp_path / "remote"
        argv = ["campaign", str(spec_file), "--out", str(remote), "--scheduler", address]
        assert main([*argv, "--quiet"]) == 0
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    local = tmp_path / "local"
    assert main(["campaign", str(spec_file), "--out", str(local), "--workers", "2", "--quiet"]) == 0
    a, b = _rows(remote), _rows(local)
    assert len(a) == 8 and a == b  # same seeds, same metrics, whichever cluster flew them
    summary = json.loads((local / "summary.json").read_text())
    assert summary["flights"] == 8 and summary["timing"]["workers"] == 2
    # Each worker's resident memory after each flight (Linux /proc): a Python process with
    # numpy, scipy and the extension loaded holds tens of MiB, never nothing or terabytes.
    rss = pq.read_table(local / "flights.parquet").column("worker_rss_mib").to_pylist()
    assert all(30.0 < r < 4096.0 for r in rss)
    assert summary["timing"]["worker_rss_mib"]["max"] == max(rss)
    assert set(summary["paired"]) == {"analytic-saturated vs sqp-bounded-yaw"}
    for name in ("fig_campaign_box.png", "fig_campaign_sensitivity.png", "fig_campaign_worst.png"):
        assert (local / name).stat().st_size > 5_000


def test_interrupted_campaign_resumes_and_keeps_finished_rows(tmp_path: Path) -> None:
    spec = load_spec_text(SPEC)
    out = tmp_path / "run"
    calls = []

    def stop_after_first(done: int, total: int) -> None:
        calls.append(done)
        raise KeyboardInterrupt

    first = run_campaign(spec, out, workers=1, progress=False, on_batch=stop_after_first)
    assert first["interrupted"] and 0 < first["flights"] < 8
    kept = {(r["case"], r["method"]): r for r in _rows(out)}
    second = run_campaign(spec, out, workers=1, progress=False)
    assert not second["interrupted"] and second["flights"] == 8
    rows = {(r["case"], r["method"]): r for r in _rows(out)}
    assert all(rows[k] == v for k, v in kept.items())  # finished rows were not flown again
    assert second["timing"]["wall_time_s"] > 0
    # Another spec in the same folder is refused, not mixed in.
    with pytest.raises(ValueError, match="another spec"):
        run_campaign(load_spec_text(SPEC.replace("seed = 3", "seed = 4")), out, workers=1)


def test_a_failing_case_is_recorded_and_the_campaign_goes_on(tmp_path: Path) -> None:
    text = SPEC.replace("mass = 0.1", "mass = [-2.5, 0.0]")  # some cases get a negative mass
    summary = run_campaign(load_spec_text(text), tmp_path, workers=1, progress=False)
    rows = pq.read_table(tmp_path / "flights.parquet").to_pylist()
    failed = [r for r in rows if r["error"]]
    assert len(rows) == 8 and 0 < len(failed) < 8
    assert all("mass" in r["error"] and r["crashed"] for r in failed)
    assert summary["methods"]["sqp-bounded-yaw"]["failed"] == len(failed) // 2
    assert summary["failures"][0]["error"].startswith("ValueError")


def load_spec_text(text: str):
    import tomllib

    return parse_spec(tomllib.loads(text))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[campaign]\nseed = 1\n", "[campaign] cases: required"),
        ("[campaign]\ncases = 'ten'\n", "[campaign] cases: expected an integer"),
        ("[campaign]\ncases = 2\nmethods = ['sqp-warp']\n", "unknown method 'sqp-warp'"),
        ("[campaign]\ncases = 2\n[wind]\nturbulence = 'gale'\n", "[wind] turbulence"),
        ("[campaign]\ncases = 2\n[wind]\nmean = [3, 1]\n", "[wind] mean: need finite lo <= hi"),
        ("[campaign]\ncases = 2\n[model_error]\nmas = 0.1\n", "[model_error] mas: unknown key"),
        ("[campaign]\ncases = 2\n[windd]\n", "unknown table [windd]"),
        ("[campaign\ncases = 2\n", "not valid TOML"),
    ],
)
def test_malformed_specs_give_one_line_naming_the_key(
    tmp_path: Path, capsys, text, message
) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SpecError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_spec(p)
    assert main(["campaign", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err


def test_paired_statistic() -> None:
    rows = [{"case": i, "method": "a", "rms_error_m": 1.0, "max_error_m": 3.0, "error": ""}
            for i in range(10)]  # fmt: skip
    rows += [{"case": i, "method": "b", "rms_error_m": 2.0 if i < 7 else 0.5, "max_error_m": 1.0,
              "error": ""} for i in range(10)]  # fmt: skip
    rows[3]["error"] = "ValueError: boom"  # a crash of a counts as a loss for a
    r = paired(rows, "a", "b")
    assert r["cases"] == 10 and r["fraction_a_better"] == pytest.approx(0.6)
    lo, hi = r["ci95"]
    # Wilson's interval for 6 of 10 (scipy.stats.binomtest): 0.313 .. 0.832.
    assert (lo, hi) == pytest.approx((0.3127, 0.8318), abs=1e-4)
    assert r["max_a_better"]["wins"] == 0  # a's largest error is always the larger one
    # Every paired RMS difference (a crash excluded): 7 x -1.0, 2 x +0.5; its median and the
    # sign test's interval for 9 differences (order statistics 2 and 8).
    assert r["median_rms_difference_m"] == -1.0
    assert r["median_rms_difference_ci95_m"] == [-1.0, 0.5]


def test_win_fraction_stays_informative_when_every_case_wins() -> None:
    """A percentile bootstrap of 24 wins in 24 collapses to [1, 1]; Wilson's does not."""
    w = win_fraction(24, 24)
    assert w["fraction"] == 1.0 and w["ci95"][1] == 1.0
    assert w["ci95"][0] == pytest.approx(0.862, abs=1e-3)
    assert win_fraction(0, 5)["ci95"][0] == 0.0


def test_median_interval_covers_the_median_at_the_stated_rate() -> None:
    rng = np.random.default_rng(4)
    covered = sum(
        lo <= 0.0 <= hi for lo, hi in (median_interval(rng.normal(size=41)) for _ in range(2000))
    )
    assert 0.94 <= covered / 2000 <= 0.985  # at least 95 % by construction (discrete law)


@pytest.mark.e2e  # wall clock: the signal must land while flights are still running
def test_ctrl_c_stops_cleanly_and_a_rerun_resumes(tmp_path: Path) -> None:
    """SIGINT to the real command mid-campaign: exit 130, finished flights kept; the same
    command again completes the campaign. (SIGTERM is raised as a KeyboardInterrupt too and
    takes this same path: tests/test_cli.py; flown once more here, it was one more Dask
    campaign beside the suite's wall-clock flights.)"""
    import signal

    sig, status = signal.SIGINT, 130
    spec = tmp_path / "spec.toml"
    # The Python loop (0.1-0.3 s per 6 s flight): in the compiled loop all 20 flights took
    # about 30 ms, over before the signal landed, and the test measured nothing.
    spec.write_text(SPEC.replace("cases = 4", "cases = 10").replace("batch = 2", "batch = 1")
                    .replace("duration = 6.0", 'duration = 6.0\nengine = "python"'))  # fmt: skip
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "rtalloc", "campaign", str(spec), "--out", str(out), "--quiet",
           "--workers", "1"]  # fmt: skip
    # The command gets the signal's default disposition whatever this run inherited: a test run
    # started in the background of a non-interactive shell (as CI scripts do) has SIGINT
    # ignored, Python then installs no KeyboardInterrupt handler, and the campaign (rightly)
    # flew on to 20 of 20 with exit 0 in three CI runs.
    default = lambda: signal.signal(sig, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default)  # fmt: skip
    deadline = time.monotonic() + 120
    while not list((out / "parts").glob("*.parquet")):  # wait for the first finished flight
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == status, stdout + stderr
    assert "interrupted" in stdout
    kept = len(pq.read_table(out / "flights.parquet"))
    assert 0 < kept < 20
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert len(pq.read_table(out / "flights.parquet")) == 20


def test_embedded_workers_keep_flight_logs_in_the_heap() -> None:
    """Dask's default MALLOC_TRIM_THRESHOLD_=65536 cost 18 ms of system time per flight (page
    faults on every log array); the embedded cluster's workers get larger thresholds and still
    Dask's one-thread limits for BLAS. Fails if Dask renames the setting (silently ignored)."""
    import dask
    from distributed import Client

    from rtalloc.campaign.runner import embedded_cluster

    assert "MALLOC_TRIM_THRESHOLD_" in dask.config.get("distributed.nanny.pre-spawn-environ")
    with embedded_cluster(1) as cluster, Client(cluster) as client:
        env = next(iter(client.run(lambda: dict(os.environ)).values()))
    assert int(env["MALLOC_TRIM_THRESHOLD_"]) == 64 << 20
    assert int(env["MALLOC_MMAP_THRESHOLD_"]) == 32 << 20
    assert env["OPENBLAS_NUM_THREADS"] == "1"


def sixteen_one_flight_tasks():
    """SPEC with 8 cases of 2 s, one flight per task: 16 tasks."""
    return load_spec_text(
        SPEC.replace("cases = 4", "cases = 8").replace("batch = 2", "batch = 1")
        .replace("duration = 6.0", "duration = 2.0")
    )  # fmt: skip


def test_finished_batches_do_not_stay_in_the_workers_memory(tmp_path: Path) -> None:
    """A future the client keeps holds its result in the worker: 5 KB per flight, 25 MiB per
    worker over the 10,000-flight campaign before the runner dropped each batch once written.
    Counted in the workers (their ``data``) at every batch, on the embedded cluster."""
    from distributed import default_client

    spec = sixteen_one_flight_tasks()
    held: list[int] = []

    def count(done: int, total: int) -> None:
        per_worker = default_client().run(lambda dask_worker: len(dask_worker.data))
        held.append(sum(per_worker.values()))

    summary = run_campaign(spec, tmp_path / "run", workers=1, progress=False, on_batch=count)
    assert summary["flights"] == 16 and len(held) == 16
    # At the last batch every result has been collected; those released may still be on their
    # way to the worker (one message each). Keeping them all held 16 here (measured: 16, 16),
    # releasing them 1 (1, 1, 1), while the worker ran up to 7 batches ahead of the client: the
    # bound separates the two whatever the machine's load (a lag of up to 7 releases passes).
    assert held[-1] < len(held) // 2, held


def test_the_scheduler_holds_a_window_of_the_campaign(tmp_path: Path) -> None:
    """At most SUBMIT_WINDOW_PER_WORKER tasks per worker are in flight: every submitted task's
    arguments live in the client and the scheduler until it ends, and submitting all of them at
    once held them for the whole campaign. Counted in the embedded cluster's scheduler at
    every batch, 16 one-flight tasks on one worker."""
    from distributed import default_client

    from rtalloc.campaign.runner import SUBMIT_WINDOW_PER_WORKER

    spec = sixteen_one_flight_tasks()
    known: list[int] = []

    def count(done: int, total: int) -> None:
        known.append(
            default_client().run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
        )

    summary = run_campaign(spec, tmp_path / "run", workers=1, progress=False, on_batch=count)
    assert summary["flights"] == 16 and len(known) == 16
    rows = pq.read_table(tmp_path / "run" / "flights.parquet").to_pylist()
    assert sorted((r["case"], r["method"]) for r in rows) == sorted(
        {(r["case"], r["method"]) for r in rows}
    )  # every flight once
    # Submitting all 16 at once, the scheduler knew 16, 15, 14, 12 ... at the batches
    # (measured, the window removed); with it 4, 3, 3, 4 ...: SUBMIT_WINDOW_PER_WORKER plus
    # the finished ones whose release is on its way.
    print("tasks known to the scheduler at each batch:", known)
    assert max(known) <= 2 * SUBMIT_WINDOW_PER_WORKER, known
