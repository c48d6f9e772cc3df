"""Shared fixtures: default vehicle, Table II bounds and a few reference cases."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import premise
import pytest
from _pytest.fixtures import pytest_fixture_setup as _pytest_fixture_setup
from bridge_rig import rig  # noqa: F401  (the process-level bridge fixture)
from hypothesis import settings

from rtalloc import AllocationBounds, QuadParams

# Every run replays the same examples, so a red build is the commit's, not the draw's.
# ``pytest --hypothesis-profile=explore`` searches new ones (random draws; 1,000 where a test
# sets no count of its own); a case found that way is pinned with ``@example`` beside its test.
settings.register_profile("replay", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, max_examples=1000, print_blob=True)
settings.load_profile("replay")


@pytest.fixture(scope="session")
def params() -> QuadParams:
    return QuadParams()


@pytest.fixture(scope="session")
def bounds() -> AllocationBounds:
    return AllocationBounds.paper()


@pytest.fixture(scope="session")
def hover(params: QuadParams) -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, params.hover_thrust])


#: Both SQP engines. Every SQP test names the one it runs; a native case fails (never skips)
#: when the extension is not installed: SQPAllocator(engine="native") raises.
ENGINES = ("python", "native")
#: Every (engine, Hessian) pair an engine has (the C SQP has no BFGS).
ENGINE_HESSIANS = [
    (e, h)
    for h in ("gauss-newton", "bfgs", "exact")
    for e in ENGINES
    if (e, h) != ("native", "bfgs")
]


@pytest.fixture(params=ENGINES)
def engine(request: pytest.FixtureRequest) -> str:
    """The SQP engine under test (the test runs once per engine)."""
    return str(request.param)


def needs_tools(available: bool, what: str) -> pytest.MarkDecorator:
    """Skip where the tools are missing on a developer's machine; in CI (``CI`` set, as
    ``.ci/run`` runs) never: there a missing tool is a failed install step, so the tests run
    and fail instead of hiding it."""
    return pytest.mark.skipif(not available and not os.environ.get("CI"), reason=f"needs {what}")


def _hog(nodeid: str) -> bool:
    return Path(nodeid.split("::")[0]).stem in premise.HOG_MODULES


@pytest.hookimpl(tryfirst=True)
def pytest_fixture_setup(fixturedef: pytest.FixtureDef, request: pytest.FixtureRequest):
    """A fixture of a module of the CPU's work (its builds) is set up at a lower priority than
    the flights beside it (:func:`premise.run_niced`); pytest's own set-up, in that thread."""
    if premise.in_niced_thread() or not _hog(request.node.nodeid):
        return None
    return premise.run_niced(_pytest_fixture_setup, fixturedef, request)


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function):
    """A test of a module of the CPU's work runs at a lower priority than the flights beside
    it (:func:`premise.run_niced`)."""
    if not _hog(pyfuncitem.nodeid):
        return None
    names = pyfuncitem._fixtureinfo.argnames
    premise.run_niced(pyfuncitem.obj, **{a: pyfuncitem.funcargs[a] for a in names})
    return True


@pytest.fixture(autouse=True)
def _flight_premise(request: pytest.FixtureRequest):
    """Each test's flight processes sampled (:mod:`premise`), its bounded checks recorded."""
    sampler = premise.Sampler()
    premise.current.update(sampler=sampler, node=request.node)
    try:
        yield
    finally:
        sampler.close()
        premise.current.update(sampler=None, node=None)


_checks: list[dict] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call":
        _checks.extend({**v, "test": report.nodeid} for k, v in report.user_properties
                       if k == premise.KEY)  # fmt: skip


def _excused_too_often() -> tuple[int, int, bool]:
    excused = sum(c["excused"] for c in _checks)
    return len(_checks), excused, premise.too_many_excused(_checks)


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if not _checks:
        return
    total, excused, too_many = _excused_too_often()
    tr = terminalreporter
    tr.section("bounded checks of the flights (tests/premise.py)")
    tr.write_line(f"{total - excused} asserted, {excused} excused (a starved flight) of {total}")
    tr.write_line(premise.machine_facts())
    for c in _checks:
        if c["excused"]:
            tr.write_line(f"  excused: {c['test']}: {c['check']}: {c['detail']}")
    if too_many:
        tr.write_line(
            f"FAILED: more than {premise.MAX_EXCUSED_SHARE:.0%} of the bounded checks excused"
        )


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if hasattr(session.config, "workerinput"):
        return  # an xdist worker: the controller counts
    if _checks and _excused_too_often()[2] and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
