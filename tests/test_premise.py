"""The flights' premise (tests/premise.py) on figures given to it, and on a process of this
test's own: what counts as starved, what does not excuse itself, the share rule. Python only."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import premise
import pytest
from premise import Sampler, Usage, judge_usage, too_many_excused


def test_a_flight_whose_process_waited_is_starved_unless_it_was_the_load() -> None:
    calm = [Usage(1, 30.0, 3.0, 0.3), Usage(2, 30.0, 6.0, 1.0)]
    assert not judge_usage(calm).starved  # 3 % wait: asserted
    starved = [Usage(1, 30.0, 3.0, 0.3), Usage(2, 30.0, 6.0, 9.0)]
    v = judge_usage(starved)
    assert v.starved and "30.0%" in v.detail
    busy = [Usage(1, 30.0, 20.0, 0.3), Usage(2, 30.0, 25.0, 9.0)]  # 1.5 cores of their own
    assert not judge_usage(busy).starved
    # A real autopilot's own CPU is not held against the premise.
    theirs = [Usage(1, 30.0, 3.0, 0.3), Usage(2, 30.0, 6.0, 9.0), Usage(3, 30.0, 40.0, 1.0, False)]
    assert judge_usage(theirs).starved
    assert not judge_usage([]).starved


def test_missed_ticks_are_excused_only_when_the_run_queue_wait_explains_each(monkeypatch):
    """Per tick: every miss explained by the loop's wait for a CPU, on a flight whose own
    processes were not the load, is excused; one unexplained miss, or the flight's processes
    as the load, is asserted (and fails the check)."""
    monkeypatch.setitem(premise.current, "node", None)  # not this run's own checks
    got_its_cpu = premise.Verdict(False, "calm", cores=0.6)
    monkeypatch.setattr(premise, "starved", lambda: got_its_cpu)
    assert premise.ticks_missed("ticks", 0, 0)  # none missed: asserted (and holds)
    assert not premise.ticks_missed("ticks", 6, 6)  # all six explained: excused
    assert premise.ticks_missed("ticks", 6, 5)  # one is the code's own: asserted
    assert premise.ticks_missed("ticks", 6, None)  # not measured: asserted
    busy = premise.Verdict(False, "busy", cores=1.5)  # the flight's own processes, the load
    monkeypatch.setattr(premise, "starved", lambda: busy)
    assert premise.ticks_missed("ticks", 6, 6)
    starved = premise.Verdict(True, "starved", cores=0.4)
    monkeypatch.setattr(premise, "starved", lambda: starved)
    assert not premise.ticks_missed("ticks", 6, 0)  # a starved flight, as bounded() excuses


def test_an_autopilots_own_fault_excuses_unless_the_flight_was_the_load(monkeypatch) -> None:
    """A check that failed on a flight in which the real autopilot reported a fault of its
    own (PX4 SIH: "No valid data from Baro 0") is excused, recorded with the fault, when the
    project's processes were not the load; asserted when they were, or when nothing was
    reported (and the flight got its CPU); a check that held is asserted whatever was said."""
    records: list[tuple[str, bool, str]] = []
    monkeypatch.setattr(premise, "record", lambda *r: records.append(r))
    fault = "Preflight Fail: No valid data from Baro 0"
    monkeypatch.setattr(premise, "starved", lambda: premise.Verdict(False, "calm", cores=0.6))
    assert not premise.bounded("done", False, "failsafe", fault)
    assert records[-1][1] and fault in records[-1][2]
    assert premise.bounded("done", False, "failsafe")  # no fault reported: asserted
    assert premise.bounded("done", True, "done", fault)  # held: asserted
    monkeypatch.setattr(premise, "starved", lambda: premise.Verdict(False, "busy", cores=1.5))
    assert premise.bounded("done", False, "failsafe", fault)  # they were the load: asserted
    assert not records[-1][1] and "not excused" in records[-1][2]


def test_one_excused_check_in_ten_is_allowed_two_are_not() -> None:
    checks = [{"excused": False}] * 9 + [{"excused": True}]
    assert not too_many_excused(checks)
    assert too_many_excused([*checks, {"excused": True}])
    assert not too_many_excused([])


def test_the_sampler_sees_a_process_wait_beside_busy_ones() -> None:
    """A sleeper waits for nothing; beside two busy loops per core, a busy loop does."""
    burn = "while True: pass\n"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(4)"])
    time.sleep(0.7)  # asleep by now
    sampler = Sampler()
    sampler.add(sleeper.pid)
    n = 2 * (os.cpu_count() or 1) + 1
    burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(n)]
    sampler.add(burners[0].pid)
    try:
        time.sleep(2.0)
        usage = {u.pid: u for u in sampler.usage()}
    finally:
        for b in burners:
            b.kill()
            b.wait()
        sleeper.kill()
        sleeper.wait()
        sampler.close()
    assert usage[sleeper.pid].wait < 0.05 and usage[sleeper.pid].cpu < 0.1
    busy = usage[burners[0].pid]
    assert busy.wait > 0.3 * busy.seconds, busy  # more runnable than cores: it waited
    assert premise.judge_usage([busy]).starved  # one of ours waited; the others were the load


def test_cpu_bound_work_runs_niced_in_a_thread_and_the_caller_keeps_its_priority() -> None:
    """What :func:`premise.run_niced` runs, and what that starts, runs at ``HOG_NICE``; the
    calling thread's niceness is untouched (no privilege is needed to get it back); an
    exception comes through."""
    import threading

    here = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def inside() -> tuple[int, int]:
        child = subprocess.run(
            [sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), int(child.stdout)

    assert premise.run_niced(inside) == (premise.HOG_NICE, premise.HOG_NICE)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == here
    with pytest.raises(ZeroDivisionError):
        premise.run_niced(lambda: 1 / 0)


def test_every_cpu_bound_module_named_exists() -> None:
    """A renamed module would run at the flights' priority unnoticed."""
    tests = Path(__file__).parent
    assert {m for m in premise.HOG_MODULES if not (tests / f"{m}.py").exists()} == set()


def test_the_hooks_run_a_cpu_bound_modules_tests_and_fixtures_niced(monkeypatch) -> None:
    """``conftest.py``'s hooks on stand-ins for pytest's objects: a test or fixture of a module
    in ``HOG_MODULES`` runs niced, one of another module is left to pytest (None)."""
    import threading
    from types import SimpleNamespace

    import conftest

    def niceness() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    got = []
    item = SimpleNamespace(
        nodeid="tests/test_docs.py::test_x",
        obj=lambda: got.append(niceness()),
        funcargs={},
        _fixtureinfo=SimpleNamespace(argnames=()),
    )
    assert conftest.pytest_pyfunc_call(item) is True and got == [premise.HOG_NICE]
    item.nodeid = "tests/test_cli.py::test_x"
    assert conftest.pytest_pyfunc_call(item) is None and got == [premise.HOG_NICE]
    monkeypatch.setattr(conftest, "_pytest_fixture_setup", lambda fixturedef, request: niceness())
    module = SimpleNamespace(node=SimpleNamespace(nodeid="tests/test_c_library.py"))
    assert conftest.pytest_fixture_setup(None, module) == premise.HOG_NICE
    assert (
        conftest.pytest_fixture_setup(None, SimpleNamespace(node=SimpleNamespace(nodeid="")))
        is None
    )
