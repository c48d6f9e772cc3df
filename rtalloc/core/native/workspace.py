"""OSQP's generated workspace for the SQP's 4-variable box QP (embedded mode 2, A = I).

This module imports only numpy, scipy and osqp, never ``rtalloc``: ``setup.py`` loads it by path
to generate the workspace of the native engine at install time, and ``rtalloc codegen`` calls it
for firmware. :data:`WORKSPACE_SETTINGS` are the OSQP settings baked into the installed engine;
they are :class:`rtalloc.core.qp.osqp_solver.OSQPSettings`' defaults without the time limit
(embedded OSQP has no clock), which ``tests/test_native_build.py`` holds equal.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

#: The C files compiled into the extension, whose digest it carries (:func:`source_digest`).
EXTENSION_SOURCES = (
    "rtalloc_embedded.h",
    "rtalloc_sqp.c",
    "rtalloc_qp.c",
    "rtalloc_timing.c",
    "rtalloc_flight.h",
    "rtalloc_flight.c",
    "rtalloc_rtloop.h",
    "rtalloc_rtloop.c",
    "rtalloc_pyext.c",
)

#: OSQP settings of the installed native engine (OSQPSettings() without refine_tolerance).
WORKSPACE_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "max_iter": 400,
    "polishing": False,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "check_termination": 5,
    "warm_starting": True,
    "scaling": 10,
}


def source_digest(read: Any) -> str:
    """Digest of what the extension is built from: the C sources (``read(name) -> str``) and
    the workspace's OSQP settings. Baked into the extension at build time and compared at load,
    so a stale build left in the tree (an editable install rebuilt without a compiler) is
    refused instead of run against structs it does not match."""
    h = hashlib.sha256(repr(sorted(WORKSPACE_SETTINGS.items())).encode())
    for name in EXTENSION_SOURCES:
        h.update(name.encode() + b"\0" + read(name).encode() + b"\0")
    return h.hexdigest()[:16]


def generate_workspace(
    folder: str | Path, settings: dict[str, Any] | None = None, single_precision: bool = False
) -> Path:
    """Write OSQP's generated C workspace for ``min 1/2 x'Px + q'x, l <= x <= u`` (``x`` in
    R^4, ``P``'s values updatable) into ``folder``; returns ``folder``."""
    import numpy as np
    import osqp
    import scipy.sparse as sp

    folder = Path(folder)
    kwargs = dict(WORKSPACE_SETTINGS if settings is None else settings)
    kwargs.pop("time_limit", None)
    n = 4
    P0 = sp.csc_matrix(np.triu(np.ones((n, n))) + n * np.eye(n))
    solver = osqp.OSQP()
    solver.setup(P0, np.zeros(n), sp.identity(n, format="csc"), -np.ones(n), np.ones(n),
                 verbose=False, **kwargs)  # fmt: skip
    solver.codegen(
        str(folder),
        parameters="matrices",
        extension_name=None,
        force_rewrite=True,
        use_float=single_precision,
    )
    return folder
