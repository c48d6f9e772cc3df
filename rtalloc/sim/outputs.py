"""Run outputs, one schema for ``rtalloc simulate`` and ``rtalloc run``.

* ``<method>.npz``: a :class:`~rtalloc.sim.simulation.SimulationLog`'s arrays (no pickle needed);
* ``metrics.json``: :func:`metrics_document`: ``schema``, ``mode`` (``simulate``,
  ``real-time`` or ``bridge``), ``scenario``, ``trajectory``, the loop ``setup``, the
  ``bounds`` the references were judged against, and ``methods`` (one
  :func:`~rtalloc.sim.metrics.compute_metrics` dict each);
* ``loop.json`` (real time only): the :class:`~rtalloc.rt.realtime.LoopStats` summary.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.core.bounds import AllocationBounds
from rtalloc.sim.simulation import SimulationConfig, SimulationLog

#: Version of the ``metrics.json`` layout.
METRICS_SCHEMA = "rtalloc.sim.metrics/2"


def save_log(log: SimulationLog, path: Path) -> None:
    """Write the log's arrays to ``path`` (``.npz``, loadable without pickle)."""
    np.savez(path, **log.arrays)  # type: ignore[arg-type]  # numpy's stub types allow_pickle


def simulation_setup(config: SimulationConfig) -> dict[str, float]:
    """The ``setup`` entry of a simulated run: the loop periods and the motor lag."""
    return {
        "control_period_s": config.control_period,
        "attitude_period_s": config.attitude_period,
        "physics_dt_s": config.plant.physics_dt,
        "motor_time_constant_s": config.plant.motor_time_constant,
    }


def metrics_document(
    mode: str,
    methods: Mapping[str, dict[str, Any]],
    setup: Mapping[str, Any],
    bounds: AllocationBounds,
    scenario: str | None = None,
    trajectory: str = "paper",
) -> dict[str, Any]:
    """The ``metrics.json`` content (see the module docstring); ``mode`` is ``simulate``,
    ``real-time`` or ``bridge``."""
    return {
        "schema": METRICS_SCHEMA,
        "mode": mode,
        "scenario": scenario,
        "trajectory": trajectory,
        "setup": dict(setup),
        "bounds": {
            "lower": bounds.lower.tolist(),
            "upper": bounds.upper.tolist(),
            "rate_per_sample": bounds.rate.tolist(),
            "sample_time_s": bounds.sample_time,
        },
        "methods": dict(methods),
    }


def write_json(path: Path, document: Mapping[str, Any]) -> None:
    path.write_text(json.dumps(document, indent=2) + "\n")
