"""Did a flight get its CPU? Measured on the flight's own processes, not on the machine.

The timing and tracking bounds of the process-level flights (peer, daemon, relay) are this
machine's figures when the flight's processes run when they are ready to. The kernel counts,
per thread, the time spent runnable but waiting for a CPU (the second field of
``/proc/<pid>/task/<tid>/schedstat``). A :class:`Sampler` reads it for every process a test
spawns (and the test's own, which runs the relays and monitors) while they live; a flight was
**starved** when one of its processes waited more than :data:`WAIT_SHARE` of the flight's
length, *and* the project's own processes among them (not a real autopilot's) together used
less than :data:`CPU_CEILING` cores: a regression that makes them busy makes them wait too, and
must fail, not excuse itself.

Every bounded check records whether it was asserted or excused (:func:`record`, into the
test's ``user_properties``, so the counts survive xdist); ``conftest.py`` prints the counts
and fails the run when more than :data:`MAX_EXCUSED_SHARE` of them were excused.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: A process of the flight waited for a CPU longer than this share of the flight: starved.
WAIT_SHARE = 0.10
#: The flight's processes together used less than this many cores (else they were the load).
CPU_CEILING = 1.2
#: At most this share of the bounded checks of a run may be excused.
MAX_EXCUSED_SHARE = 0.10
#: How often the processes are sampled [s]: the last sample before a process exits is its
#: figure, so up to this much of its end is not counted.
PERIOD = 0.2
#: The ``user_properties`` key of a record.
KEY = "bounded_check"


def _schedstat(pid: int) -> dict[int, tuple[float, float]] | None:
    """(on-CPU, waiting) seconds of each thread of ``pid``, or None once it is gone."""
    out = {}
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                fields = (task / "schedstat").read_text().split()
            except OSError:
                continue  # a thread that ended between the listing and the read
            out[int(task.name)] = (int(fields[0]) * 1e-9, int(fields[1]) * 1e-9)
    except OSError:
        return None
    return out


@dataclass
class Usage:
    """One process's figures over the time it was sampled: ``cpu`` of all its threads, ``wait``
    of the thread that waited most (a thread waits for a CPU, a process of many threads does
    not wait their sum)."""

    pid: int
    seconds: float
    cpu: float
    wait: float
    ours: bool = True


_TICK = 100.0  # USER_HZ: the clock ticks of /proc/<pid>/stat and /proc/stat per second


def machine() -> dict[str, Any]:
    """What the CPUs did so far: the ticks of every process this test can see, by pid (with
    its name, its own and its reaped children's time), and of the whole machine (busy, steal)."""
    procs = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        name, rest = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :]
        f = rest.split()  # fields from the third on: utime is f[11], cstime f[14]
        procs[int(d.name)] = (name, sum(int(x) for x in f[11:15]))
    cpu = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    idle = cpu[3] + cpu[4]
    return {"procs": procs, "busy": sum(cpu[:8]) - idle, "steal": cpu[7], "at": time.monotonic()}


def where_the_cpu_went(before: dict[str, Any], after: dict[str, Any], top: int = 4) -> str:
    """The machine's busy cores between two :func:`machine` snapshots, and the process names
    that used most of them (a process that started in between counts in full)."""
    span = max(after["at"] - before["at"], 1e-9)
    by_name: dict[str, float] = {}
    for pid, (name, ticks) in after["procs"].items():
        old = before["procs"].get(pid)
        used = ticks - (old[1] if old is not None and old[0] == name else 0)
        by_name[name] = by_name.get(name, 0.0) + used / _TICK / span
    seen = sorted(by_name.items(), key=lambda kv: -kv[1])[:top]
    busy = (after["busy"] - before["busy"]) / _TICK / span
    steal = (after["steal"] - before["steal"]) / _TICK / span
    names = ", ".join(f"{n} {c:.2f}" for n, c in seen if c >= 0.01)
    return f"machine busy {busy:.2f} cores (steal {steal:.2f}); seen: {names}"


class Sampler:
    """Samples the processes added to it every :data:`PERIOD` in a thread of its own."""

    def __init__(self) -> None:
        Threads = dict[int, tuple[float, float]]
        self._first: dict[int, tuple[float, Threads]] = {}
        self._last: dict[int, tuple[float, Threads]] = {}
        self._theirs: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.started = time.monotonic()
        #: The machine's figures when the first process was added (:func:`machine`), for a
        #: verdict to say where the CPU went.
        self.machine_before: dict[str, Any] | None = None

    def add(self, pid: int, ours: bool = True) -> None:
        """Sample ``pid`` from now on; ``ours``: code of this project (a real autopilot is not,
        and its CPU use is not held against the premise)."""
        if self.machine_before is None:
            self.machine_before = machine()
        if not ours:
            self._theirs.add(pid)
        self._sample(pid)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def _sample(self, pid: int) -> None:
        got = _schedstat(pid)
        if got is None:
            return
        row = (time.monotonic(), got)
        with self._lock:
            self._first.setdefault(pid, row)
            self._last[pid] = row

    def _run(self) -> None:
        while not self._stop.wait(PERIOD):
            for pid in list(self._first):
                self._sample(pid)

    def usage(self) -> list[Usage]:
        """Every process's figures so far (it keeps sampling)."""
        for pid in list(self._first):
            self._sample(pid)
        out = []
        with self._lock:
            for pid, (t0, first) in self._first.items():
                t1, last = self._last[pid]
                if t1 <= t0:
                    continue
                before = {tid: first.get(tid, (0.0, 0.0)) for tid in last}
                cpu = sum(last[tid][0] - before[tid][0] for tid in last)
                wait = max((last[tid][1] - before[tid][1] for tid in last), default=0.0)
                out.append(Usage(pid, t1 - t0, cpu, wait, pid not in self._theirs))
        return out

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)


@dataclass
class Verdict:
    starved: bool
    detail: str
    #: Cores the project's own processes of the flight used (0 where none was sampled).
    cores: float = 0.0


def judge(sampler: Sampler | None) -> Verdict:
    """Whether the processes the test spawned (so far) were starved, in words (with where the
    machine's CPU went, when the sampler looked at it first)."""
    verdict = judge_usage([] if sampler is None else sampler.usage())
    if sampler is not None and sampler.machine_before is not None:
        verdict.detail += "; " + where_the_cpu_went(sampler.machine_before, machine())
    return verdict


def judge_usage(usage: list[Usage]) -> Verdict:
    """:func:`judge` of given figures."""
    rows = [u for u in usage if u.seconds > 0.5]
    if not rows:
        return Verdict(False, "no process sampled")
    span = max(u.seconds for u in rows)
    worst = max(rows, key=lambda u: u.wait / u.seconds)
    share = worst.wait / worst.seconds
    cores = sum(u.cpu for u in rows if u.ours) / span
    detail = (
        f"worst run-queue wait {share:.1%} of {worst.seconds:.1f} s (pid {worst.pid}); "
        f"the project's processes of the flight used {cores:.2f} cores"
    )
    return Verdict(share > WAIT_SHARE and cores < CPU_CEILING, detail, cores)


#: The running test's sampler and node (set by ``conftest.py`` around each test).
current: dict[str, Any] = {"sampler": None, "node": None}


def starved() -> Verdict:
    return judge(current["sampler"])


def record(name: str, excused: bool, detail: str) -> None:
    """One bounded check of the running test: asserted, or excused (with why)."""
    node = current["node"]
    if node is not None:
        node.user_properties.append((KEY, {"check": name, "excused": excused, "detail": detail}))


def too_many_excused(checks: list[dict[str, Any]]) -> bool:
    """More than :data:`MAX_EXCUSED_SHARE` of the bounded ``checks`` (records) excused."""
    return sum(bool(c["excused"]) for c in checks) > MAX_EXCUSED_SHARE * len(checks)


def bounded(name: str, within: bool, what: str, fault: str | None = None) -> bool:
    """A bounded check: True when it is to be asserted (it held, or the flight got its CPU),
    False when excused (it failed on a starved flight; recorded with the measurement).

    ``fault``: what a real autopilot reported of a fault of its own in the flight (PX4 SIH:
    "No valid data from Baro 0", then its own failsafe), which excuses the check too, unless
    the project's processes used :data:`CPU_CEILING` cores or more (then they may have starved
    the autopilot into it)."""
    if within:
        record(name, False, what)
        return True
    verdict = starved()
    if fault is not None and not verdict.starved:
        excused = verdict.cores < CPU_CEILING
        why = "the autopilot's own fault" if excused else "not excused by the autopilot's fault"
        record(name, excused, f"{what}; {why}: {fault}; {verdict.detail}")
        return not excused
    if not verdict.starved:
        record(name, False, f"{what}; {verdict.detail}")
        return True
    record(name, True, f"{what}; starved: {verdict.detail}")
    return False


def ticks_missed(name: str, missed: int, waiting: int | None) -> bool:
    """The loop's missed ticks, judged tick by tick: True when "none missed" is to be asserted,
    False when excused because the loop thread's own wait for a CPU explains every miss
    (``LoopStats.missed_waiting``: runnable, not running, for at least the tick's overrun)
    and the project's processes of the flight were not the load (under
    :data:`CPU_CEILING` cores). A miss the wait does not explain is the code's own, never
    excused; a flight that was starved as a whole is excused as :func:`bounded` would."""
    what = f"{missed} missed, {waiting} of them explained by the loop's run-queue wait"
    if missed == 0:
        record(name, False, what)
        return True
    verdict = starved()
    explained = waiting is not None and waiting == missed
    if verdict.starved or (explained and verdict.cores < CPU_CEILING):
        record(name, True, f"{what}; {verdict.detail}")
        return False
    record(name, False, f"{what}; {verdict.detail}")
    return True


#: Test modules whose work is the machine's CPU (compilers, the docs build, Python loops at full
#: speed, Dask): their fixtures and tests run at a lower priority (:data:`HOG_NICE`) beside the
#: flights, which keep theirs, so that a flight's processes are not the ones that wait. They
#: lose nothing when the CPU is idle.
HOG_MODULES = frozenset({
    "test_docs", "test_c_library", "test_codegen", "test_realtime", "test_campaign",
    "test_native_loop", "test_native_build", "test_pil", "test_cortexm", "test_envelope",
    "test_simulation", "test_sqp_convergence", "test_fuzz_inputs",
})  # fmt: skip
HOG_NICE = 10
_NICED_THREAD = "rtalloc-tests-niced"


def in_niced_thread() -> bool:
    """Whether the caller runs in a thread of :func:`run_niced`."""
    return threading.current_thread().name == _NICED_THREAD


def run_niced(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a thread of its own at niceness :data:`HOG_NICE`; its result,
    or its exception raised here.

    Linux keeps a niceness per thread, and what a thread starts (a compiler, Sphinx, a Dask
    worker) inherits it. Raising a thread's niceness needs no privilege, and lowering it again
    would (CAP_SYS_NICE, which a container often lacks); the thread ends with the call, so
    nothing is ever lowered and the worker's own thread keeps its priority for the flights
    that follow."""
    import os

    out: dict[str, Any] = {}

    def body() -> None:
        with contextlib.suppress(OSError):  # refused (seccomp): run anyway; the summary says
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), HOG_NICE)
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as e:  # handed to the caller as is
            out["error"] = e

    t = threading.Thread(target=body, name=_NICED_THREAD)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out.get("value")


def machine_facts() -> str:
    """The facts of this machine that decide how the flights get their CPU, in one line."""
    import os

    try:
        quota = Path("/sys/fs/cgroup/cpu.max").read_text().strip()
    except OSError:
        quota = "none"
    niced = run_niced(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
    return (
        f"machine: {os.cpu_count()} CPUs, {len(os.sched_getaffinity(0))} usable, cgroup cpu.max "
        f"{quota}; CPU-bound test modules run in threads of their own at niceness {niced} "
        f"(the flights at {os.getpriority(os.PRIO_PROCESS, 0)})"
    )
