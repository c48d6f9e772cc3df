"""The compiled closed loop (rtalloc.sim.native_loop) held to the Python loop, the specification.

Every test names the loops it compares. The paper flight is compared for every method over its
whole 100 s, disturbed flights over 20-30 s with every disturbance on, and flights that land,
crash or are refused. Both loops are fed the same reference, wind and sensor noise, so they
agree to rounding: the tolerances of issue 19 (1e-9 nominal, 1e-6 disturbed, relative to
1 + |value|) are asserted, and measured here the two are bit-identical.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams
from rtalloc.sim.control import AntiWindup, ControllerConfig
from rtalloc.sim.disturbances import (
    INTENSITY_W20,
    Disturbances,
    DrydenTurbulence,
    Gust,
    SensorModel,
)
from rtalloc.sim.methods import METHODS, SQPOptions
from rtalloc.sim.native_loop import loop_for
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.simulation import LOG_FIELDS, SimulationConfig, SimulationLog, simulate
from rtalloc.sim.trajectory import ScaledTrajectory, WaypointTrajectory, paper_trajectory

P = QuadParams()
B = AllocationBounds.paper()
#: Wall time of an allocation differs between any two runs.
TIMED = {"solve_time"}


def fly(method: str, loop: str, sqp_engine: str = "native", **kwargs) -> SimulationLog:
    alloc = make_allocator(method, P, B, options=SQPOptions(engine=sqp_engine))
    log = simulate(alloc, kwargs.pop("trajectory", paper_trajectory()), P, engine=loop, **kwargs)
    assert log.loop == loop
    return log


def worst_difference(a: SimulationLog, b: SimulationLog) -> tuple[float, str]:
    """The largest ``|a - b| / (1 + |a|)`` over every log array and sample, and where."""
    assert a.n == b.n
    worst, where = 0.0, ""
    for name in LOG_FIELDS:
        if name in TIMED or a.n == 0:
            continue
        d = float(np.max(np.abs(a[name] - b[name]) / (1.0 + np.abs(a[name]))))
        if math.isnan(d):  # a NaN in either log is the worst difference: nothing overwrites it
            return math.nan, name
        if d > worst:
            worst, where = d, name
    return worst, where


def assert_bit_equal(a: SimulationLog, b: SimulationLog) -> None:
    """Every logged array identical, NaN included in the same places (the docs say
    bit-identical for the nominal flights)."""
    for name in LOG_FIELDS:
        if name not in TIMED:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_worst_difference_keeps_a_nan() -> None:
    """A NaN in one field must not be hidden by a finite difference in a later field."""
    a = fly("analytic", "python", duration=0.5)
    b = fly("analytic", "python", duration=0.5)
    first = next(n for n in LOG_FIELDS if n not in TIMED)
    last = [n for n in LOG_FIELDS if n not in TIMED][-1]
    b[first][3] = np.nan
    b[last][-1] = b[last][-1] + 1.0
    worst, where = worst_difference(a, b)
    assert math.isnan(worst) and where == first
    assert not worst <= 1e-9  # so every "<= tolerance" assertion fails on it


def disturbed(seed: int = 7) -> Disturbances:
    """Every disturbance at once: mean wind, moderate Dryden turbulence, a gust, drag, model
    error on the plant, motor lag, noisy, biased and delayed sensors, initial offsets."""
    plant = dataclasses.replace(
        P, mass=P.mass * 1.08, Ixx=P.Ixx * 0.9, thrust_factor=P.thrust_factor * 0.97
    )
    return Disturbances(
        wind_mean=(2.0, 1.0, 0.0),
        turbulence=DrydenTurbulence(INTENSITY_W20["moderate"], 5.0, 2.2),
        gusts=(Gust(8.0, 2.0, (3.0, -1.0, 0.5)),),
        plant_params=plant,
        motor_time_constant=0.02,
        drag_linear=0.1,
        drag_quadratic=0.05,
        sensors=SensorModel(0.02, 0.05, 0.005, 0.01, position_bias=(0.01, 0.0, 0.0),
                            delay_samples=2),
        initial_offset=(0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 0.02, -0.01, 0.03),
        seed=seed,
    )  # fmt: skip


@pytest.mark.parametrize("method", list(METHODS))
def test_nominal_paper_flight_native_loop_equals_python_loop(method: str) -> None:
    py, na = fly(method, "python"), fly(method, "native")
    assert py.n == na.n == 10_001 and py.crash is None and na.crash is None
    worst, where = worst_difference(py, na)
    assert worst <= 1e-9, (worst, where)
    assert_bit_equal(py, na)
    np.testing.assert_array_equal(py["status"], na["status"])
    np.testing.assert_array_equal(py["fallback"], na["fallback"])


@pytest.mark.parametrize("method", list(METHODS))
def test_disturbed_flight_native_loop_equals_python_loop(method: str) -> None:
    d = disturbed()
    py = fly(method, "python", duration=25.0, disturbances=d)
    na = fly(method, "native", duration=25.0, disturbances=d)
    worst, where = worst_difference(py, na)
    assert worst <= 1e-6, (worst, where)
    np.testing.assert_array_equal(py["status"], na["status"])
    # The disturbances were really there: the flight differs from the nominal one.
    nominal = fly(method, "native", duration=25.0)
    assert np.max(np.abs(nominal["position"] - na["position"])) > 0.01


@pytest.mark.parametrize("method", list(METHODS))
def test_back_calculation_native_loop_equals_python_loop(method: str) -> None:
    """The position loop's back-calculation anti-windup, disturbed, on a flight twice as fast
    as the paper's (so every bounded method saturates and the unmet command feeds back)."""
    cfg = SimulationConfig(controller=ControllerConfig(anti_windup=AntiWindup.BACK_CALCULATION))
    fast = ScaledTrajectory(paper_trajectory(), 2.0)
    d = disturbed(seed=11)
    py = fly(method, "python", trajectory=fast, duration=20.0, disturbances=d, config=cfg)
    na = fly(method, "native", trajectory=fast, duration=20.0, disturbances=d, config=cfg)
    worst, where = worst_difference(py, na)
    assert worst <= 1e-6, (worst, where)
    np.testing.assert_array_equal(py["status"], na["status"])
    if method != "analytic":
        assert np.count_nonzero(na["residual"] > 1e-3) > 50  # the unmet part was not zero
    # The mode changed the flight.
    conditional = fly(method, "native", trajectory=fast, duration=20.0, disturbances=d)
    assert np.max(np.abs(conditional["position"] - na["position"])) > 1e-3 or method == "analytic"


@pytest.mark.parametrize("method", ["sqp-fixed-yaw", "sqp-bounded-yaw"])
def test_native_loop_against_the_python_loop_on_the_python_sqp_engine(method: str) -> None:
    """The other SQP engine in the reference loop: the same flight to the engines' agreement
    (free yaw's valley picks its point to the tie-break's tolerance)."""
    d = disturbed(seed=3)
    py = fly(method, "python", sqp_engine="python", duration=20.0, disturbances=d)
    na = fly(method, "native", sqp_engine="native", duration=20.0, disturbances=d)
    worst, where = worst_difference(py, na)
    assert worst <= 1e-6, (worst, where)


def test_touchdown_and_ground_contact_agree() -> None:
    """Up, across and down onto the ground, then idle on it: landing (inelastic contact,
    settle, rest steps with yaw) in both loops."""
    hop = WaypointTrajectory(
        [0, 2, 5, 8, 12], [[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 0], [1, 0, 0]]
    )
    for method in ("analytic-saturated", "sqp-bounded-yaw"):
        py = fly(method, "python", trajectory=hop, disturbances=disturbed(seed=5))
        na = fly(method, "native", trajectory=hop, disturbances=disturbed(seed=5))
        worst, where = worst_difference(py, na)
        assert worst <= 1e-6, (method, worst, where)
        z = na["position"][:, 2]
        assert z.max() > 0.8 and np.any(z[-200:] == 0.0)  # flew, then stood on the ground


class Jump:
    """Hover at 1 m, then at t = 2 s a reference 1e7 m away."""

    duration = 10.0

    def sample(self, t: float) -> tuple[float, ...]:
        return (1e7 if t >= 2.0 else 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("case", ["non-finite state", "command beyond"])
def test_a_lost_flight_ends_both_loops_as_the_same_recorded_crash(case: str) -> None:
    """A gust growing from t = 2 s to 1e100 m/s, with quadratic drag (the drag overflows the
    velocity to inf and NaN 0.64 s into it), or a reference that jumps 1e7 m (a command no
    allocator takes): both loops stop at the same sample, keep the finite part and say why; no
    exception, no hang, no NaN in the log."""
    kwargs: dict = {"duration": 10.0}
    if case == "non-finite state":
        airborne = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0)
        gust = Gust(2.0, 1.0, (1e100, 0.0, 0.0))
        kwargs["disturbances"] = Disturbances(
            gusts=(gust,), drag_quadratic=0.05, initial_offset=airborne
        )
    else:
        kwargs["trajectory"] = Jump()
    py = fly("analytic-saturated", "python", **dict(kwargs))
    na = fly("analytic-saturated", "native", **dict(kwargs))
    assert py.crash is not None and py.crash == na.crash and case in py.crash
    assert 0 < py.n == na.n < 1001
    if case == "non-finite state":
        assert py.n == 264  # the sample at 2.64 s
    for name in LOG_FIELDS:
        assert np.all(np.isfinite(na[name][: na.n])), name
    assert worst_difference(py, na)[0] <= 1e-9


def test_the_loop_switch() -> None:
    py_sqp = make_allocator("sqp-bounded-yaw", P, B, options=SQPOptions(engine="python"))
    assert loop_for("auto", py_sqp).value == "python"  # the C loop runs the C SQP only
    with pytest.raises(ValueError, match="Python engine"):
        simulate(py_sqp, paper_trajectory(), P, duration=1.0, engine="native")
    with pytest.raises(ValueError, match="engine"):
        simulate(py_sqp, paper_trajectory(), P, duration=1.0, engine="fortran")
    native_sqp = make_allocator("sqp-bounded-yaw", P, B, options=SQPOptions(engine="native"))
    assert loop_for("auto", native_sqp).value == "native"
    assert simulate(native_sqp, paper_trajectory(), P, duration=1.0).loop == "native"
    assert simulate(native_sqp, paper_trajectory(), P, duration=1.0, engine="python").loop == (
        "python"
    )
    # Bad input gets the same clear error in both loops.
    for loop in ("python", "native"):
        with pytest.raises(ValueError, match="duration"):
            simulate(native_sqp, paper_trajectory(), P, duration=math.nan, engine=loop)


def test_native_plant_is_the_python_plant() -> None:
    """The SITL peer's plant in C against QuadrotorPlant: random wrench commands (saturating
    rotors too), a motor lag, drag in a changing wind, a take-off and a touchdown; the same
    bits every step, and the same ground contact flags."""
    from rtalloc.sim.native_loop import NativePlant, make_plant
    from rtalloc.sim.plant import PlantConfig, QuadrotorPlant

    cfg = PlantConfig(physics_dt=1e-3, motor_time_constant=0.02, drag_linear=0.1,
                      drag_quadratic=0.05)  # fmt: skip
    py, na = QuadrotorPlant(P, cfg), NativePlant(P, cfg)
    rng = np.random.default_rng(8)
    hover = P.hover_thrust
    heights, grounded = [], []
    for k in range(3000):
        if k % 25 == 0:
            u1 = hover * (1.6 if k < 1200 else 0.3 if k < 2200 else 1.0) + rng.normal(0, 2)
            u = (u1, *rng.normal(0, 0.05, 3))
            wind = tuple(rng.normal(0, 2, 3))
            for plant in (py, na):
                plant.wind = wind
                plant.set_command(*u)
            assert py.rotors_saturated == na.rotors_saturated
        py.step()
        na.step()
        assert py.state_values() == na.state_values(), k
        assert py.on_ground == na.on_ground
        heights.append(py.state_values()[2])
        grounded.append(py.on_ground)
    top = int(np.argmax(heights))
    assert heights[top] > 0.5 and grounded[0] and any(grounded[top:])  # took off, touched down
    assert py.applied_wrench() == na.applied_wrench()
    assert isinstance(make_plant(P, cfg, "native"), NativePlant)
    assert isinstance(make_plant(P, cfg, "python"), QuadrotorPlant)
    with pytest.raises(ValueError, match="below the ground"):
        na.reset([0.0, 0.0, -1.0] + [0.0] * 9)


@pytest.mark.parametrize(
    "rates", [(0.0, 2.0, 0.0), (0.3, 0.2, 4.0)], ids=["through 90 deg of pitch", "yaw turns"]
)
def test_native_plant_tumbles_as_the_python_plant(rates: tuple[float, float, float]) -> None:
    """The compiled plant against QuadrotorPlant, airborne and spinning: about the pitch axis
    through +-90 deg (where the derived Euler angles are degenerate), or mostly in yaw over
    several turns (where the derived yaw takes whole turns): the same bits, read after every
    step and after ten steps in one call (as the SITL peer steps it)."""
    from rtalloc.sim.native_loop import NativePlant
    from rtalloc.sim.plant import PlantConfig, QuadrotorPlant

    cfg = PlantConfig(ground=False)
    start = [0.0, 0.0, 50.0, 0.0, 0.0, 0.0, 0.0, 0.2, 3.0, *rates]
    for stride in (1, 10):
        py, na = QuadrotorPlant(P, cfg, start), NativePlant(P, cfg)
        na.reset(start)
        for plant in (py, na):  # torque-free: the spin stays about its axis
            plant.set_command(0.0, 0.0, 0.0, 0.0)
        pitch = []
        for k in range(4000 // stride):
            for _ in range(stride):
                py.step()
            na.steps(stride)
            assert py.state_values() == na.state_values(), (stride, k)
            pitch.append(py.state_values()[7])
        if rates[1] > 1.0:
            assert max(pitch) > 1.55 and min(pitch) < -1.55  # within 1.2 deg of +-90, both ways
        else:
            assert py.state_values()[8] > 3.0 + 4 * math.pi  # two turns and more
