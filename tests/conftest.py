"""Shared fixtures: default vehicle, Table II bounds and a few reference cases."""

from __future__ import annotations

import os

import numpy as np
import pytest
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
