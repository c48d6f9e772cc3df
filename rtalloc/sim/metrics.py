"""Numbers that compare closed-loop runs: tracking, boundedness, smoothness and cost.

Angles are reported in degrees here (this is an output edge, read by people); everything else is
SI. Rates of the references are per control sample (the unit of Table II) unless named ``_per_s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.stats import percentile_summary
from rtalloc.sim.simulation import SimulationLog

#: Slack for "outside the bounds" checks: floating-point rounding of a value clipped to a bound.
BOUND_SLACK = 1e-9

# The log's arrays are (n, 3) or (n, 4), rows contiguous. numpy reduces such an array over
# either axis an order of magnitude slower than over its columns one at a time (measured: max
# over axis 0 of (10,001, 3) 377 us, over three strided columns about 30 us), and a campaign
# computes these for every flight: the helpers below go column by column.


def _column_max(x: NDArray[np.float64]) -> list[float]:
    return [float(x[:, j].max()) for j in range(x.shape[1])]


def _column_sum(x: NDArray[np.float64]) -> list[float]:
    return [float(x[:, j].sum()) for j in range(x.shape[1])]


def _rows_any(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    out = mask[:, 0].copy()
    for j in range(1, mask.shape[1]):
        out |= mask[:, j]
    return out


def status_counts(status: NDArray[np.str_]) -> dict[str, int]:
    """How many samples had each status, in sorted order (as ``np.unique``): counted over runs
    of equal statuses (a log's status changes rarely; sorting 10,000 strings took 1.7 ms)."""
    if status.size == 0:
        return {}
    starts = np.concatenate(([0], np.flatnonzero(status[1:] != status[:-1]) + 1))
    lengths = np.diff(np.concatenate((starts, [status.size])))
    counts: dict[str, int] = {}
    for value, length in zip(status[starts].tolist(), lengths.tolist(), strict=True):
        counts[value] = counts.get(value, 0) + length
    return dict(sorted(counts.items()))


def bound_violations(
    zeta: NDArray[np.float64], bounds: AllocationBounds, fixed_yaw: bool = False
) -> tuple[int, int]:
    """Samples with ``zeta`` outside the magnitude bounds (eq 7), and sample-to-sample changes
    beyond the rate bounds (eq 8). With ``fixed_yaw`` the yaw is a parameter, not bounded by rate.

    The first sample's change is measured from its predecessor in the log only, so ``n - 1``
    changes are checked.
    """
    outside = (zeta < bounds.lower - BOUND_SLACK) | (zeta > bounds.upper + BOUND_SLACK)
    steps = np.abs(np.diff(zeta, axis=0)) > bounds.rate + BOUND_SLACK
    if fixed_yaw:
        steps[:, 2] = False
    return int(np.count_nonzero(_rows_any(outside))), int(np.count_nonzero(_rows_any(steps)))


def window_mask(t: NDArray[np.float64], windows: Sequence[tuple[float, float]]) -> NDArray:
    """Boolean mask of the samples with ``a <= t <= b`` for any window ``(a, b)``."""
    mask = np.zeros(t.shape, dtype=bool)
    for a, b in windows:
        mask |= (t >= a) & (t <= b)
    return mask


def smoothness(
    t: NDArray[np.float64],
    angles: NDArray[np.float64],
    windows: Sequence[tuple[float, float]] | None = None,
) -> dict[str, list[float]]:
    """Total variation ``sum |delta angle|`` [deg] and the largest per-sample change [deg] of each
    reference angle, over the whole run or only inside ``windows``."""
    d = np.abs(np.diff(np.rad2deg(angles), axis=0))
    if windows is not None:
        d = d[window_mask(t[1:], windows)]
    if d.shape[0] == 0:
        zero = [0.0] * angles.shape[1]
        return {"total_variation_deg": zero, "max_step_deg": zero}
    return {"total_variation_deg": _column_sum(d), "max_step_deg": _column_max(d)}


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run (one method, one flight): tracking, bounds, smoothness and cost.

    Positions in m, angles in deg (as reported), times in us where named so. ``to_json()``
    gives the entry of ``metrics.json`` (:mod:`rtalloc.sim.outputs`), the same for ``rtalloc
    simulate``, ``rtalloc run`` and the bridge.
    """

    samples: int
    duration_s: float
    rms_position_error_m: list[float]
    max_abs_position_error_m: list[float]
    rms_position_error_norm_m: float
    landing_error_m: float
    max_abs_reference_angle_deg: list[float]
    max_abs_reference_rate_deg_per_sample: list[float]
    max_abs_reference_rate_deg_per_s: list[float]
    max_abs_thrust_rate_N_per_sample: float
    thrust_range_N: list[float]
    samples_outside_bounds: int
    samples_over_rate_limit: int
    total_variation_deg: list[float]
    #: Reversals of the yaw reference's direction from one sample to the next (steps above
    #: 1e-4 deg): chatter shows as many.
    yaw_reversals: int
    #: Time the yaw reference spends at a yaw magnitude bound [s] (free yaw parked there).
    time_at_yaw_bound_s: float
    #: ``windows_s``, ``total_variation_deg`` and ``max_step_deg`` in the transition windows.
    transitions: dict[str, Any]
    #: ``p50``, ``p99``, ``max``.
    allocation_time_us: dict[str, float]
    #: ``p50``, ``max``.
    sqp_iterations: dict[str, float]
    status_counts: dict[str, int]
    fallback_samples: int
    #: None where the log has no rotor speeds (the bridge flies a real autopilot).
    max_rotor_speed_rad_s: float | None
    wall_time_s: float | None = None
    real_time_factor: float | None = None

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        if self.wall_time_s is None:
            del out["wall_time_s"], out["real_time_factor"]
        return out


def yaw_reversals(psi: NDArray[np.float64], threshold: float = math.radians(1e-4)) -> int:
    """How often the yaw reference changes direction between consecutive samples, counting
    only steps larger than ``threshold`` [rad] (rounding is not chatter)."""
    steps = np.diff(psi)
    signs = np.sign(steps[np.abs(steps) > threshold])
    return int(np.count_nonzero(signs[1:] != signs[:-1])) if signs.size > 1 else 0


def compute_metrics(
    log: SimulationLog,
    bounds: AllocationBounds,
    fixed_yaw: bool = False,
    transitions: Sequence[tuple[float, float]] = (),
    wall_time: float | None = None,
) -> RunMetrics:
    """Metrics of one run (:class:`RunMetrics`).

    Parameters
    ----------
    log : SimulationLog
        The run.
    bounds : AllocationBounds
        The bounds the references are judged against (Table II in the paper's scenarios), also
        for allocators that do not enforce them.
    fixed_yaw : bool
        Whether the method held the yaw fixed (its yaw then has no rate limit).
    transitions : sequence of (start, end)
        Time windows [s] (hover-to-straight transitions) for the windowed smoothness numbers.
    wall_time : float, optional
        Wall time of the run [s], to report the speed against real time.
    """
    t = log["t"]
    pos, ref = log["position"], log["position_ref"]
    errors = [ref[:, j] - pos[:, j] for j in range(3)]  # the position error per axis
    squares = [e * e for e in errors]
    zeta = log["zeta"]
    angles = zeta[:, :3]
    dt = float(t[1] - t[0]) if t.size > 1 else math.nan
    steps = np.abs(np.diff(zeta, axis=0))
    outside, over_rate = bound_violations(zeta, bounds, fixed_yaw)
    iters = log["iterations"]
    final = pos[-1]
    final_ref = ref[-1]
    rate = np.rad2deg(_column_max(steps[:, :3])) if steps.size else np.zeros(3)
    out: dict[str, Any] = {
        "samples": int(t.size),
        "duration_s": float(t[-1]) if t.size else 0.0,
        "rms_position_error_m": [math.sqrt(float(np.mean(s))) for s in squares],
        "max_abs_position_error_m": [float(np.abs(e).max()) for e in errors],
        "rms_position_error_norm_m": math.sqrt(
            float(np.mean(squares[0] + squares[1] + squares[2]))
        ),
        "landing_error_m": float(np.linalg.norm(final - final_ref)),
        "max_abs_reference_angle_deg": np.rad2deg(_column_max(np.abs(angles))).tolist(),
        "max_abs_reference_rate_deg_per_sample": rate.tolist(),
        "max_abs_reference_rate_deg_per_s": (rate / dt).tolist() if steps.size else rate.tolist(),
        "max_abs_thrust_rate_N_per_sample": float(steps[:, 3].max()) if steps.size else 0.0,
        "thrust_range_N": [float(zeta[:, 3].min()), float(zeta[:, 3].max())],
        "samples_outside_bounds": outside,
        "samples_over_rate_limit": over_rate,
        "total_variation_deg": smoothness(t, angles)["total_variation_deg"],
        "yaw_reversals": yaw_reversals(zeta[:, 2]),
        "time_at_yaw_bound_s": float(
            np.count_nonzero(
                (zeta[:, 2] <= bounds.lower[2] + 1e-9) | (zeta[:, 2] >= bounds.upper[2] - 1e-9)
            )
            * (dt if math.isfinite(dt) else 0.0)
        ),
        "transitions": {
            "windows_s": [list(w) for w in transitions],
            **smoothness(t, angles, transitions),
        },
        "allocation_time_us": {
            k: v * 1e6 for k, v in percentile_summary(log["solve_time"]).items()
        },
        "sqp_iterations": {"p50": float(np.median(iters)), "max": int(iters.max())},
        "status_counts": status_counts(log["status"]),
        "fallback_samples": int(np.count_nonzero(log["fallback"])),
        # Unknown (None) where the log has no rotor speeds (the bridge flies a real autopilot).
        "max_rotor_speed_rad_s": float(np.nanmax(log["rotor_speeds"]))
        if np.isfinite(log["rotor_speeds"]).any()
        else None,
    }
    if wall_time is not None:
        out["wall_time_s"] = float(wall_time)
        out["real_time_factor"] = float(t[-1] / wall_time) if wall_time > 0 else math.inf
    return RunMetrics(**out)
