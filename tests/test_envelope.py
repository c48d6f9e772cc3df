"""Envelope trajectories (rtalloc/sim/envelope.py) demand what they say, and an envelope
campaign samples, flies and summarises them per demand (Python loop and compiled loop)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rtalloc import QuadParams
from rtalloc.campaign import SpecError, parse_spec
from rtalloc.campaign.flight import fly
from rtalloc.campaign.results import TIE_TOLERANCE_M, by_demand, summarise
from rtalloc.sim.envelope import ALTITUDE, THRUST_MAX, TURN_RADIUS, envelope_trajectory
from rtalloc.sim.trajectory import sample_many

P = QuadParams()


def peaks(shape: str, demand: float, direction: float = 0.0) -> np.ndarray:
    tr = envelope_trajectory(shape, demand, direction)
    return sample_many(tr, np.arange(0.0, tr.duration, 0.005))


@pytest.mark.parametrize("tilt", [8.0, 14.0, 25.0])
@pytest.mark.parametrize("shape", ["straight", "diagonal", "turn"])
def test_the_demanded_tilt_is_reached(shape: str, tilt: float) -> None:
    s = peaks(shape, tilt)
    horizontal = np.hypot(s[:, 6], s[:, 7])
    demanded = np.degrees(np.arctan2(horizontal, s[:, 8] + P.g)).max()
    assert demanded == pytest.approx(tilt, rel=2e-3)
    if shape == "diagonal":
        a = s[np.argmax(horizontal)]
        assert abs(abs(a[6]) - abs(a[7])) < 1e-9  # roll and pitch share it
    if shape == "turn":
        r = np.hypot(s[:, 0] - TURN_RADIUS, s[:, 1])
        moving = np.hypot(s[:, 3], s[:, 4]) > 1e-6
        np.testing.assert_allclose(r[moving], TURN_RADIUS, atol=1e-9)


def test_the_climb_demands_its_thrust_and_then_less_than_none() -> None:
    s = peaks("climb", 1.2)
    thrust = P.mass * (s[:, 8] + P.g)
    assert thrust.max() == pytest.approx(1.2 * THRUST_MAX, rel=1e-3)
    assert thrust.min() < 0.0  # braking asks for more than gravity gives


@pytest.mark.parametrize("shape", ["straight", "diagonal", "climb", "turn"])
def test_every_manoeuvre_starts_landed_and_ends_hovering(shape: str) -> None:
    tr = envelope_trajectory(shape, 1.0 if shape == "climb" else 20.0, direction=0.7)
    start, end = tr.sample(0.0), tr.sample(tr.duration)
    assert start[:3] == (0.0, 0.0, 0.0)
    assert end[2] >= ALTITUDE and max(map(abs, end[3:])) < 1e-12


def test_bad_envelopes_are_refused() -> None:
    bad = [(("loop", 10.0), "shape"), (("straight", 0.0), "demand"),
           (("turn", 85.0), "80 deg"), (("straight", math.nan), "demand")]  # fmt: skip
    for args, match in bad:
        with pytest.raises(ValueError, match=match):
            envelope_trajectory(*args)


SPEC = {
    "campaign": {"cases": 6, "seed": 2, "methods": ["tilt-limited", "sqp-fixed-yaw"]},
    "trajectory": {"kind": "envelope", "shape": "straight", "demand": [10.0, 28.0]},
    "wind": {"mean": [0.0, 2.0]},
}


@pytest.mark.parametrize("engine", ["python", "native"])
def test_an_envelope_campaign_flies_and_summarises_per_demand(engine: str) -> None:
    spec = parse_spec({**SPEC, "campaign": {**SPEC["campaign"], "engine": engine}})
    rows = [fly(spec, spec.case(i), m) for i in range(spec.cases) for m in spec.methods]
    assert all(not r["error"] for r in rows), [r["error"] for r in rows]
    assert {r["loop"] for r in rows} == {engine}
    demands = sorted({r["demand"] for r in rows})
    assert len(demands) == 6 and 10.0 <= demands[0] and demands[-1] <= 28.0
    # The demand was really beyond 14 deg in some cases: those saturated.
    assert max(r["saturation_time_s"] for r in rows) > 0.5
    bins = by_demand(rows, "sqp-fixed-yaw", "tilt-limited")
    assert sum(b["cases"] for b in bins) == 6
    s = summarise(spec, rows, 1.0, 1)
    assert s["by_demand"]["tilt-limited vs sqp-fixed-yaw"]
    # The pairing, recomputed from the rows (A = tilt-limited): wins and ties as summarised.
    pair = s["paired"]["tilt-limited vs sqp-fixed-yaw"]
    rms = {(r["method"], r["case"]): r["rms_error_m"] for r in rows}
    cases = sorted({r["case"] for r in rows})
    gaps = [rms["tilt-limited", c] - rms["sqp-fixed-yaw", c] for c in cases]
    assert pair["cases"] == len(cases) == 6
    assert pair["rms_ties"] == sum(abs(g) <= TIE_TOLERANCE_M for g in gaps)
    assert pair["rms_a_better"]["wins"] == sum(g < -TIE_TOLERANCE_M for g in gaps)


def test_the_demand_draws_leave_other_kinds_unchanged() -> None:
    paper = parse_spec({"campaign": {"cases": 3, "seed": 2}, "wind": SPEC["wind"]})
    env = parse_spec(SPEC)
    a, b = paper.case(1), env.case(1)
    shared = set(a) - {"trajectory"}
    assert {k: a[k] for k in shared} == {k: b[k] for k in shared}
    assert set(b) - set(a) == {"shape", "demand", "direction_deg"}


@pytest.mark.parametrize(
    ("trajectory", "message"),
    [
        ({"kind": "envelope", "shape": "straight"}, "demand: required"),
        ({"kind": "envelope", "demand": [0.0, 20.0]}, "0 < lo <= hi"),
        ({"kind": "envelope", "demand": 3.0}, "0 < lo <= hi"),
        ({"kind": "envelope", "shape": "spiral", "demand": [1, 2]}, "shape"),
        ({"kind": "envelope", "shape": "climb", "demand": [1, 9]}, "at most 5"),
        ({"kind": "envelope", "demand": [5, 10], "direction": [0, 720]}, "direction"),
    ],
)
def test_malformed_envelope_specs_name_the_key(trajectory: dict, message: str) -> None:
    with pytest.raises(SpecError, match=message):
        parse_spec({"campaign": {"cases": 2}, "trajectory": trajectory})


def test_the_shipped_envelope_specs_parse() -> None:
    root = Path(__file__).resolve().parent.parent / "examples"
    from rtalloc.campaign import load_spec

    for shape in ("straight", "diagonal", "climb", "turn", "paper"):
        spec = load_spec(root / f"envelope_{shape}.toml")
        assert spec.cases >= 1000 and "tilt-limited" in spec.methods
