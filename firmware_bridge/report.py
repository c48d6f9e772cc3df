"""What the daemon says about a flight: ``bridge.json`` (the outcome, the vehicle's state at the
end, counters, commands, timing, the link, the state's age, events) and ``metrics.json`` (in
the schema of ``rtalloc simulate`` and ``run``, mode "bridge")."""

from __future__ import annotations

import logging
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

from firmware_bridge.flight import Flight
from firmware_bridge.session import Session
from rtalloc.sim.methods import engine_of
from rtalloc.sim.metrics import compute_metrics
from rtalloc.sim.outputs import metrics_document, write_json
from rtalloc.sim.simulation import SimulationLog

log = logging.getLogger(__name__)


def summary(s: Session, flight: Flight, vehicle_state: str) -> dict[str, Any]:
    """The content of ``bridge.json``."""
    sp = s.setpoints
    return {
        "outcome": s.outcome,
        "vehicle_state": vehicle_state,
        "stage": s.stage,
        "failsafe_reason": flight.failsafe_reason,
        "flavor": s.flavor.name,
        "hover_fraction": sp.hover_fraction,
        "angle_boost_undone": sp.angle_boost,
        "config": asdict(s.config),
        "counts": {**s.counts, **s.vehicle.counts},
        "link": dict(s.link.counters),
        "commands": [c.__dict__ for c in s.commander.history],
        "loop": flight.loop_stats.summary() if flight.loop_stats else None,
        "max_setpoint_gap_s": round(sp.max_gap[0], 6),
        "max_setpoint_gap_stage": sp.max_gap[1] or None,
        "setpoint_gaps_in_flight": sp.gaps_in_flight.summary_ms(),
        "link_budget": None if s.budget is None else s.budget.to_json(),
        "link_in_flight": flight.link_in_flight,
        "trajectory_clock": flight.trajectory_clock,
        "state": _state_summary(s, flight),
        "notifications": [n.__dict__ for n in s.vehicle.notifications],
        "events": s.events,
    }


def _state_summary(s: Session, flight: Flight) -> dict[str, Any]:
    v = s.vehicle
    rtt = v.clock.round_trip()
    return {
        "age_source": v.clock.source,
        "clock_rate": round(v.clock.rate, 6),
        "ages_in_flight": flight.state_ages.summary_ms(),
        "rate_hz_last_second": round(v.state_rate(), 1),
        "timesync_round_trip_ms": round(rtt * 1e3, 2) if math.isfinite(rtt) else None,
        **v.clock.counts,
    }


def write_metrics(
    log_dir: Path | None, whole: SimulationLog | None, s: Session, flight: Flight
) -> None:
    """``metrics.json`` of the flight's log ``whole`` (nothing without a folder or a flight);
    a failure is counted in ``log_errors`` and warned about, never raised."""
    bounds = flight.bounds
    if log_dir is None or whole is None or whole.n < 2 or bounds is None:
        return
    try:
        metrics = compute_metrics(whole, bounds, fixed_yaw=s.config.yaw_mode == "hold")
        setup = {"control_period_s": s.period, "flavor": s.flavor.name}
        alloc = flight.allocator
        entry = {
            **metrics.to_json(),
            "allocator": s.config.allocator,
            "engine": "unknown" if alloc is None else engine_of(alloc),
        }
        doc = metrics_document("bridge", {"bridge": entry}, setup, bounds)
        write_json(log_dir / "metrics.json", doc)
    except (OSError, ValueError, ArithmeticError) as exc:
        s.count("log_errors")
        log.warning("metrics.json not written: %s", exc)
