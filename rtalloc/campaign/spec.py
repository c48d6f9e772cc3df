"""A campaign spec (TOML), checked key by key, and the paired cases it samples.

A distribution is written as a number ``s`` (normal, standard deviation ``s``; for model error a
relative one: the factor ``1 + N(0, s)``), a pair ``[lo, hi]`` (uniform; relative for model
error: the factor ``1 + U(lo, hi)``), or omitted / 0 (off). Every case is sampled from
``numpy.random.default_rng([seed, case_index])``, so a case does not depend on how many others
there are, and every method flies the same cases (paired).

::

    [campaign]
    cases = 50                  # per method
    seed = 1
    methods = ["analytic-saturated", "sqp-bounded-yaw"]
    duration = 30.0             # s per flight (default: the trajectory's)
    engine = "auto"             # SQP engine
    batch = 0                   # flights per Dask task (0: automatic)
    anti_windup = "conditional" # position loop: conditional (the paper's) | back-calculation

    [trajectory]
    kind = "paper"              # paper | scaled | random | envelope
    time_scale = [0.8, 1.2]     # scaled: the paper path k times faster at 1/k^2 the size
    shape = "straight"          # envelope: straight | diagonal | climb | turn
    demand = [8.0, 30.0]        # envelope: demanded tilt [deg] or thrust (climb: x 20 N)
    direction = [0.0, 0.0]      # envelope: rotation of the manoeuvre about z [deg]
    waypoints = 5               # random: waypoints inside a box, timed for the envelope
    extent = 6.0                # random: half-width of the box [m] (height 1..extent)
    speed = 1.5                 # random: mean speed between waypoints [m/s]

    [wind]
    mean = [0.0, 4.0]           # mean speed [m/s] (direction uniform)
    turbulence = "light"        # none | light | moderate | severe
    w20 = [0.0, 8.0]            # or the W20 intensity itself [m/s]
    gust = [0.0, 3.0]           # amplitude of one 1-cosine gust [m/s] at a random time

    [model_error]               # relative; motor_time_constant [s] and drag absolute
                                # (a motor lag below the 1 ms physics step counts as none)
    mass = 0.1
    inertia = 0.1
    thrust_factor = 0.05
    drag_factor = 0.05
    arm_length = 0.02
    rotor_speed_max = 0.03
    motor_time_constant = [0.0, 0.03]
    drag_linear = [0.0, 0.2]
    drag_quadratic = [0.0, 0.05]

    [sensors]
    position_noise = 0.02
    velocity_noise = 0.05
    attitude_noise = 0.005
    rate_noise = 0.01
    delay_samples = 0

    [initial]                   # offsets of the start state (std or range)
    position = 0.1
    attitude = 0.02
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.core.options import OptionError, check_choice, check_keys, check_number
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp_settings import Engine
from rtalloc.sim.control import AntiWindup
from rtalloc.sim.disturbances import (
    INTENSITY_W20,
    Disturbances,
    DrydenTurbulence,
    Gust,
    SensorModel,
)
from rtalloc.sim.envelope import SHAPES, envelope_trajectory
from rtalloc.sim.methods import METHODS
from rtalloc.sim.trajectory import (
    ScaledTrajectory,
    Trajectory,
    WaypointTrajectory,
    paper_trajectory,
)

Dist = float | tuple[float, float]

_MODEL_RELATIVE = (
    "mass",
    "inertia",
    "thrust_factor",
    "drag_factor",
    "arm_length",
    "rotor_speed_max",
)
_MODEL_ABSOLUTE = ("motor_time_constant", "drag_linear", "drag_quadratic")
_SENSOR_KEYS = ("position_noise", "velocity_noise", "attitude_noise", "rate_noise")
_TABLES: dict[str, tuple[str, ...]] = {
    "campaign": ("cases", "seed", "methods", "duration", "engine", "batch", "anti_windup"),
    "trajectory": (
        "kind",
        "time_scale",
        "waypoints",
        "extent",
        "speed",
        "shape",
        "demand",
        "direction",
    ),
    "wind": ("mean", "turbulence", "w20", "gust"),
    "model_error": _MODEL_RELATIVE + _MODEL_ABSOLUTE,
    "sensors": (*_SENSOR_KEYS, "delay_samples"),
    "initial": ("position", "velocity", "attitude"),
}


class SpecError(OptionError):
    """A malformed campaign spec; the message names the key."""


@dataclass(frozen=True)
class CampaignSpec:
    """The parsed spec (see the module docstring); distributions as ``Dist``."""

    cases: int
    seed: int = 0
    methods: tuple[str, ...] = ("analytic-saturated", "sqp-bounded-yaw")
    duration: float | None = None
    engine: str = Engine.AUTO.value
    batch: int = 0
    anti_windup: str = AntiWindup.CONDITIONAL.value
    trajectory: dict[str, Any] = field(default_factory=lambda: {"kind": "paper"})
    wind: dict[str, Any] = field(default_factory=dict)
    model_error: dict[str, Dist] = field(default_factory=dict)
    sensors: dict[str, Any] = field(default_factory=dict)
    initial: dict[str, Dist] = field(default_factory=dict)

    def case(self, index: int) -> dict[str, Any]:
        """The parameters of case ``index`` (flat, JSON- and Parquet-friendly)."""
        return sample_case(self, index)


def _dist(table: str, key: str, value: Any) -> Dist:
    if isinstance(value, bool):
        raise SpecError(f"[{table}] {key}: expected a number or [lo, hi], got {value!r}")
    if isinstance(value, int | float):
        v = float(value)
        if not (math.isfinite(v) and v >= 0.0):
            raise SpecError(f"[{table}] {key}: a standard deviation must be finite and >= 0")
        return v
    if (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        lo, hi = float(value[0]), float(value[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise SpecError(f"[{table}] {key}: need finite lo <= hi, got {value!r}")
        return (lo, hi)
    raise SpecError(f"[{table}] {key}: expected a number or [lo, hi], got {value!r}")


def _int(table: str, key: str, value: Any, lo: int, hi: int) -> int:
    return int(check_number(f"[{table}]", key, value, lo, hi, integer=True))


def _number(table: str, key: str, value: Any, lo: float, hi: float) -> float:
    return float(check_number(f"[{table}]", key, value, lo, hi))


def parse_spec(doc: dict[str, Any]) -> CampaignSpec:
    """A :class:`CampaignSpec` from a parsed TOML document; :class:`SpecError` names the key."""
    try:
        return _parse(doc)
    except SpecError:
        raise
    except OptionError as exc:  # the shared checks' error, as the spec's own
        raise SpecError(str(exc)) from None


def _parse(doc: dict[str, Any]) -> CampaignSpec:
    for table, value in doc.items():
        if table not in _TABLES:
            raise SpecError(f"unknown table [{table}] (known: {', '.join(_TABLES)})")
        if not isinstance(value, dict):
            raise SpecError(f"[{table}] must be a table")
        check_keys(f"[{table}]", value, _TABLES[table])
    c = doc.get("campaign", {})
    if "cases" not in c:
        raise SpecError("[campaign] cases: required (flights per method)")
    methods = c.get("methods", ["analytic-saturated", "sqp-bounded-yaw"])
    if not (isinstance(methods, list) and methods and all(isinstance(m, str) for m in methods)):
        raise SpecError("[campaign] methods: expected a non-empty list of method names")
    for m in methods:
        if m not in METHODS:
            raise SpecError(
                f"[campaign] methods: unknown method {m!r} (known: {', '.join(METHODS)})"
            )
    engine = check_choice(
        "[campaign]", "engine", c.get("engine", Engine.AUTO.value), [e.value for e in Engine]
    )
    duration = c.get("duration")
    t = dict(doc.get("trajectory", {}))
    kind = check_choice(
        "[trajectory]", "kind", t.get("kind", "paper"), ("paper", "scaled", "random", "envelope")
    )
    traj: dict[str, Any] = {"kind": kind}
    if kind == "scaled":
        traj["time_scale"] = _dist("trajectory", "time_scale", t.get("time_scale", [1.0, 1.0]))
    if kind == "random":
        traj["waypoints"] = _int("trajectory", "waypoints", t.get("waypoints", 5), 2, 50)
        traj["extent"] = _number("trajectory", "extent", t.get("extent", 5.0), 0.5, 1000.0)
        traj["speed"] = _number("trajectory", "speed", t.get("speed", 1.5), 0.05, 50.0)
    if kind == "envelope":
        traj["shape"] = check_choice("[trajectory]", "shape", t.get("shape", "straight"), SHAPES)
        if "demand" not in t:
            raise SpecError("[trajectory] demand: required for kind 'envelope' ([lo, hi])")
        demand = _dist("trajectory", "demand", t["demand"])
        if not (isinstance(demand, tuple) and demand[0] > 0.0):
            raise SpecError("[trajectory] demand: expected [lo, hi] with 0 < lo <= hi")
        limit = 5.0 if traj["shape"] == "climb" else 75.0
        if demand[1] > limit:
            raise SpecError(f"[trajectory] demand: at most {limit:g} for {traj['shape']!r}")
        traj["demand"] = demand
        direction = _dist("trajectory", "direction", t.get("direction", [0.0, 0.0]))
        if not isinstance(direction, tuple) or max(map(abs, direction)) > 360.0:
            raise SpecError("[trajectory] direction: expected [lo, hi] in degrees")
        traj["direction"] = direction
    anti_windup = check_choice(
        "[campaign]",
        "anti_windup",
        c.get("anti_windup", AntiWindup.CONDITIONAL.value),
        [a.value for a in AntiWindup],
    )
    w = doc.get("wind", {})
    wind: dict[str, Any] = {}
    for key in ("mean", "w20", "gust"):
        if key in w:
            wind[key] = _dist("wind", key, w[key])
    if "turbulence" in w:
        level = check_choice("[wind]", "turbulence", w["turbulence"], ("none", *INTENSITY_W20))
        if level != "none":
            wind["w20"] = INTENSITY_W20[level]
    sensors: dict[str, Any] = {}
    for key, value in doc.get("sensors", {}).items():
        if key == "delay_samples":
            sensors[key] = _int("sensors", key, value, 0, 100)
        else:
            sensors[key] = _number("sensors", key, value, 0.0, 10.0)
    return CampaignSpec(
        cases=_int("campaign", "cases", c["cases"], 1, 1_000_000),
        seed=_int("campaign", "seed", c.get("seed", 0), 0, 2**63 - 1),
        methods=tuple(methods),
        duration=None if duration is None else _number("campaign", "duration", duration, 0.1, 1e5),
        engine=engine,
        batch=_int("campaign", "batch", c.get("batch", 0), 0, 10_000),
        anti_windup=anti_windup,
        trajectory=traj,
        wind=wind,
        model_error={k: _dist("model_error", k, v) for k, v in doc.get("model_error", {}).items()},
        sensors=sensors,
        initial={k: _dist("initial", k, v) for k, v in doc.get("initial", {}).items()},
    )


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and check a spec file; :class:`SpecError` (one line, naming the key) if malformed."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise SpecError(f"{path}: {exc.strerror or exc}") from exc
    return parse_spec(doc)


def _draw(rng: np.random.Generator, d: Dist | None, relative: bool = False) -> float:
    """A value of distribution ``d`` (0 or the factor 1 when off)."""
    if d is None:
        return 1.0 if relative else 0.0
    if isinstance(d, tuple):
        v = float(rng.uniform(d[0], d[1])) if d[1] > d[0] else d[0]
    else:
        v = float(rng.normal(0.0, d)) if d > 0.0 else 0.0
    return 1.0 + v if relative else v


def sample_case(spec: CampaignSpec, index: int) -> dict[str, Any]:
    """Case ``index``: its seed and every sampled quantity, in a fixed drawing order."""
    rng = np.random.default_rng([spec.seed, index])
    case: dict[str, Any] = {"case": index, "seed": int(rng.integers(0, 2**31 - 1))}
    t = spec.trajectory
    case["trajectory"] = t["kind"]
    case["time_scale"] = (
        _draw(rng, t.get("time_scale"), relative=False) if "time_scale" in t else 1.0
    )
    w = spec.wind
    case["wind_speed"] = abs(_draw(rng, w.get("mean")))
    case["wind_direction"] = float(rng.uniform(-math.pi, math.pi))
    case["w20"] = (
        abs(_draw(rng, w["w20"])) if isinstance(w.get("w20"), tuple) else float(w.get("w20", 0.0))
    )
    case["gust_amplitude"] = abs(_draw(rng, w.get("gust")))
    case["gust_time"] = float(rng.uniform(0.0, 1.0))  # fraction of the flight
    m = spec.model_error
    for key in _MODEL_RELATIVE:
        case[f"{key}_scale"] = _draw(rng, m.get(key), relative=True)
    for key in _MODEL_ABSOLUTE:
        case[key] = max(0.0, _draw(rng, m.get(key)))
    init = spec.initial
    for key in ("position", "velocity", "attitude"):
        for i, axis in enumerate("xyz"):
            case[f"initial_{key}_{axis}"] = _draw(rng, init.get(key)) if i < 3 else 0.0
    # Drawn last, so that adding them left every other kind's cases as they were.
    if t["kind"] == "envelope":
        case["shape"] = t["shape"]
        case["demand"] = _draw(rng, t["demand"])
        case["direction_deg"] = _draw(rng, t["direction"])
    return case


def trajectory_of(spec: CampaignSpec, case: dict[str, Any]) -> Trajectory:
    """The case's trajectory: the paper's, scaled (same accelerations), or random waypoints
    within the spec's envelope (from the case's seed)."""
    kind = case["trajectory"]
    if kind == "paper":
        return paper_trajectory()
    if kind == "envelope":
        return envelope_trajectory(
            case["shape"], case["demand"], math.radians(case["direction_deg"])
        )
    if kind == "scaled":
        k = max(float(case["time_scale"]), 0.05)
        return ScaledTrajectory(paper_trajectory(), k, 1.0 / k**2)
    t = spec.trajectory
    rng = np.random.default_rng([case["seed"], 7])
    n, extent, speed = t["waypoints"], t["extent"], t["speed"]
    pts = np.column_stack(
        [
            rng.uniform(-extent, extent, n),
            rng.uniform(-extent, extent, n),
            rng.uniform(1.0, extent, n),
        ]
    )
    pts = np.vstack([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], pts, [pts[-1, 0], pts[-1, 1], 0.0]])
    legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    # Time each leg for the mean speed, at least 2 s: a clamped spline then stays within about
    # twice the speed and a few m/s^2.
    times = np.concatenate([[0.0], np.cumsum(np.maximum(legs / speed, 2.0))])
    times = np.concatenate([[0.0], times + 2.0])  # 2 s on the ground first
    pts = np.vstack([pts[:1], pts])
    return WaypointTrajectory(times, pts)


def disturbances_of(
    case: dict[str, Any], nominal: QuadParams, duration: float, sensors: dict[str, Any]
) -> Disturbances:
    """The case's :class:`Disturbances` on ``nominal`` (model error applied to the plant only)."""
    speed, direction = case["wind_speed"], case["wind_direction"]
    mean = (speed * math.cos(direction), speed * math.sin(direction), 0.0)
    turbulence = DrydenTurbulence(case["w20"], 5.0, max(speed, 1.0)) if case["w20"] > 0 else None
    gusts: tuple[Gust, ...] = ()
    if case["gust_amplitude"] > 0.0:
        a = case["gust_amplitude"]
        gusts = (
            Gust(
                case["gust_time"] * duration,
                2.0,
                (a * math.cos(direction), a * math.sin(direction), 0.0),
            ),
        )
    p = nominal
    plant = replace(
        p,
        mass=p.mass * case["mass_scale"],
        Ixx=p.Ixx * case["inertia_scale"],
        Iyy=p.Iyy * case["inertia_scale"],
        Izz=p.Izz * case["inertia_scale"],
        thrust_factor=p.thrust_factor * case["thrust_factor_scale"],
        drag_factor=p.drag_factor * case["drag_factor_scale"],
        arm_length=p.arm_length * case["arm_length_scale"],
        rotor_speed_max=p.rotor_speed_max * case["rotor_speed_max_scale"],
    )
    offset = tuple(
        case[f"initial_{key}_{axis}"]
        for key in ("position", "velocity", "attitude")
        for axis in "xyz"
    )
    return Disturbances(
        wind_mean=mean,
        turbulence=turbulence,
        gusts=gusts,
        plant_params=plant,
        # A lag shorter than the 1 ms physics step is no lag (and RK4 would be unstable).
        motor_time_constant=case["motor_time_constant"]
        if case["motor_time_constant"] >= 1e-3
        else 0.0,
        drag_linear=case["drag_linear"],
        drag_quadratic=case["drag_quadratic"],
        sensors=SensorModel(**sensors) if sensors else None,
        initial_offset=offset,
        seed=case["seed"],
    )
