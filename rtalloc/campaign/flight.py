"""One campaign flight: the case's trajectory, disturbances and allocator, flown and measured.

:func:`fly` turns a sampled case (:mod:`rtalloc.campaign.spec`) and a method name into one row
of ``flights.parquet``; every row has the same columns, and a flight that raises becomes a row
with its error (counted as crashed) instead of an exception.
"""

from __future__ import annotations

import math
import os
import time
import traceback
from typing import Any

import numpy as np

from rtalloc.campaign.spec import CampaignSpec, disturbances_of, trajectory_of
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.sim.control import AntiWindup, ControllerConfig
from rtalloc.sim.methods import SQPOptions, engine_of
from rtalloc.sim.metrics import compute_metrics
from rtalloc.sim.scenarios import is_fixed_yaw, make_allocator
from rtalloc.sim.simulation import SimulationConfig, simulate


def flight_key(case: int, method: str) -> str:
    return f"{case}:{method}"


#: Position error beyond which a flight counts as lost [m].
LOST_ERROR = 5.0
#: Residual above which a sample counts as saturated [m/s^2].
SATURATED_RESIDUAL = 1e-3


#: The result columns of every row (NaN / empty for a flight that failed).
RESULT_COLUMNS: dict[str, Any] = {
    "engine": "",
    "loop": "",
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
    "worker_rss_mib": math.nan,
    "crash_reason": "",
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
        config = SimulationConfig(
            controller=ControllerConfig(anti_windup=AntiWindup(spec.anti_windup))
        )
        bounds = AllocationBounds.paper().rescaled(config.control_period)
        trajectory = trajectory_of(spec, case)
        duration = spec.duration if spec.duration is not None else trajectory.duration
        dist = disturbances_of(case, params, duration, spec.sensors)
        options = SQPOptions(engine=spec.engine)
        alloc = make_allocator(method, params, bounds, options=options)
        flight = simulate(
            alloc, trajectory, params, config, duration, method, disturbances=dist,
            engine=spec.engine,
        )  # fmt: skip
        m = compute_metrics(flight, bounds, fixed_yaw=is_fixed_yaw(method))
        err = flight["position_ref"] - flight["position"]
        # By columns: np.linalg.norm(err, axis=1) is 8x slower on an (n, 3) array.
        norm = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2 + err[:, 2] ** 2)
        z_ref, z = flight["position_ref"][:, 2], flight["position"][:, 2]
        # Back on the ground after having flown, while the reference is well above it.
        flown = np.maximum.accumulate(z) > 0.3
        ground_strike = bool(np.any((z <= 1e-6) & (z_ref > 0.5) & flown))
        row.update(
            engine=engine_of(alloc),
            loop=flight.loop,
            crash_reason=flight.crash or "",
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
            crashed=bool(
                flight.crash is not None
                or ground_strike
                or norm.max() > LOST_ERROR
                or not np.isfinite(norm).all()
            ),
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
    row["worker_rss_mib"] = resident_mib()
    return row


def resident_mib() -> float:
    """This process's resident set size [MiB] after the flight (so a campaign shows whether its
    workers' memory stays flat); NaN where ``/proc`` is missing."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            pages = int(fh.read().split()[1])
    except (OSError, ValueError, IndexError):
        return math.nan
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
