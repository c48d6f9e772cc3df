"""The disturbance models against their definitions: Dryden variance and correlation, gusts,
drag direction and scaling, sensor noise statistics, and the nominal case unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator
from rtalloc.sim.disturbances import (
    INTENSITY_W20,
    Disturbances,
    DrydenTurbulence,
    Gust,
    SensorModel,
    Sensors,
    WindField,
    dryden_scales,
)
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant
from rtalloc.sim.simulation import simulate
from rtalloc.sim.trajectory import paper_trajectory


def test_dryden_scales_follow_mil_f_8785c() -> None:
    sigma, L = dryden_scales(INTENSITY_W20["moderate"], altitude=30 * 0.3048)
    k = 0.177 + 0.000823 * 30.0
    assert sigma[2] == pytest.approx(0.1 * 30 * 0.514444)
    assert sigma[0] == pytest.approx(sigma[2] / k**0.4)
    assert L[2] == pytest.approx(30 * 0.3048) and L[0] == pytest.approx(30 / k**1.2 * 0.3048)
    assert dryden_scales(10.0, 0.5)[1][2] == pytest.approx(10 * 0.3048)  # h floored at 10 ft


def _autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.mean(x[:-lag] * x[lag:]))


def test_dryden_variance_and_correlation_from_a_long_sample() -> None:
    dt, V = 0.05, 20.0  # T = L / V of 0.5-3.4 s: thousands of correlation times
    turb = DrydenTurbulence(INTENSITY_W20["moderate"], altitude=10.0, airspeed=V)
    wind = WindField(turbulence=turb, dt=dt, seed=4)
    n = 200_000
    w = np.array([wind.velocity(k) for k in range(n)])
    sigma, L = turb.scales()
    for i in range(3):  # calm mean wind: u along x, v along y, w up
        assert np.var(w[:, i]) == pytest.approx(sigma[i] ** 2, rel=0.08)
        lag = round(L[i] / V / dt)  # tau = L / V
        r = _autocorrelation(w[:, i], lag) / sigma[i] ** 2
        expected = math.exp(-1.0) if i == 0 else 0.5 * math.exp(-1.0)
        assert r == pytest.approx(expected, abs=0.05)


def test_gust_is_one_minus_cosine() -> None:
    g = Gust(start=2.0, duration=4.0, amplitude=(3.0, 0.0, -1.0))
    assert g.velocity(1.9) == (0.0, 0.0, 0.0) and g.velocity(6.1) == (0.0, 0.0, 0.0)
    assert g.velocity(4.0) == pytest.approx((3.0, 0.0, -1.0))  # the peak at mid-duration
    assert g.velocity(3.0)[0] == pytest.approx(1.5)


def test_drag_opposes_the_airspeed_and_scales_as_stated() -> None:
    p = QuadParams()
    plant = QuadrotorPlant(p, PlantConfig(drag_linear=0.2, drag_quadratic=0.05, ground=False))
    plant.wind = (1.0, -2.0, 0.0)
    x = list(plant.integration_state())  # level, rotors stopped
    x[2], x[3] = 10.0, 3.0  # flying at 3 m/s along x, the air moving at (1, -2, 0)
    d = plant.derivative(x)
    v_rel = np.array([2.0, 2.0, 0.0])
    a_drag = np.array(d[3:6]) - np.array([0.0, 0.0, -p.g])  # rotors stopped: only gravity
    expected = -(0.2 + 0.05 * np.linalg.norm(v_rel)) * v_rel / p.mass
    np.testing.assert_allclose(a_drag, expected, rtol=1e-12)
    assert float(a_drag @ v_rel) < 0.0


def test_sensor_noise_statistics_and_delay() -> None:
    model = SensorModel(position_noise=0.1, attitude_noise=0.01, position_bias=(0.5, 0, 0))
    s = Sensors(model, seed=2)
    x = [1.0, 2.0, 3.0] + [0.0] * 9
    pos = np.array([s.position_velocity(x)[0] for _ in range(20_000)])
    assert pos.mean(axis=0) == pytest.approx([1.5, 2.0, 3.0], abs=0.005)
    assert pos.std(axis=0) == pytest.approx([0.1] * 3, rel=0.03)
    att = np.array([s.attitude_rates(x)[0] for _ in range(20_000)])
    assert att.std(axis=0) == pytest.approx([0.01] * 3, rel=0.03)
    delayed = Sensors(SensorModel(delay_samples=3), seed=0)
    out = [delayed.position_velocity([float(k)] + [0.0] * 11)[0][0] for k in range(10)]
    assert out == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_no_disturbances_is_the_paper_case_and_a_seed_reproduces() -> None:
    p, b = QuadParams(), AllocationBounds.paper()
    plain = simulate(SQPAllocator(p, b, engine="python"), paper_trajectory(), p, duration=5.0)
    none = simulate(SQPAllocator(p, b, engine="python"), paper_trajectory(), p, duration=5.0,
                    disturbances=Disturbances())  # fmt: skip
    np.testing.assert_array_equal(plain["position"], none["position"])
    d = Disturbances(
        wind_mean=(2.0, 0.0, 0.0),
        turbulence=DrydenTurbulence(INTENSITY_W20["light"]),
        drag_linear=0.1,
        sensors=SensorModel(position_noise=0.02),
        seed=9,
    )
    a = simulate(
        SQPAllocator(p, b, engine="python"), paper_trajectory(), p, duration=20.0, disturbances=d
    )
    c = simulate(
        SQPAllocator(p, b, engine="python"), paper_trajectory(), p, duration=20.0, disturbances=d
    )
    np.testing.assert_array_equal(a["position"], c["position"])
    assert not np.array_equal(a["position"], plain["position"][: len(a["position"])])


def test_bad_disturbance_settings_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="drag_linear"):
        Disturbances(drag_linear=-1.0)
    with pytest.raises(ValueError, match="initial_offset"):
        Disturbances(initial_offset=(0.0,))
    with pytest.raises(ValueError, match="position_noise"):
        SensorModel(position_noise=math.nan)
    with pytest.raises(ValueError, match="below the physics step"):
        PlantConfig(motor_time_constant=1e-6)


def test_the_sitl_peer_flies_in_the_wind() -> None:
    """The SITL peer's plant feels the configured wind through its drag: disarmed on the
    ground nothing moves, and an armed hover drifts downwind less than the wind's speed."""
    from firmware_bridge.flavors import PX4
    from firmware_bridge.sitl import SitlConfig, SitlPeer

    dist = Disturbances(wind_mean=(3.0, 0.0, 0.0), drag_linear=0.3)
    clock = [0.0]
    peer = SitlPeer(["udpin:127.0.0.1:0"], PX4, SitlConfig(disturbances=dist, spool_up=False),
                    clock=lambda: clock[0])  # fmt: skip
    try:
        assert peer.plant.config.drag_linear == 0.3
        peer._arm(True)
        assert peer._takeoff(2.0) == 0  # MAV_RESULT_ACCEPTED
        for _ in range(1500):  # 6 s at 250 Hz
            clock[0] += peer.period
            peer.control_step(clock[0])
        assert peer.plant.wind == (3.0, 0.0, 0.0)
        x = peer.plant.state_values()
        assert x[2] > 1.0  # airborne
        assert 0.0 < x[0] < 3.0 * 6.0  # pushed downwind, held back by the position hold
    finally:
        for link in peer.links:
            link.close()


def test_turbulence_in_c_and_in_python_is_the_same_air() -> None:
    """The shaping filters run in C where the extension is installed and in plain floats
    otherwise: the same bits, whether read all at once or sample by sample (blocks grow)."""
    from rtalloc.sim.disturbances import INTENSITY_W20, Gust, WindField

    def field(native: bool) -> WindField:
        w = WindField((2.0, 1.0, 0.0), DrydenTurbulence(INTENSITY_W20["severe"], 5.0, 2.0),
                      (Gust(3.0, 2.0, (1.0, 2.0, 3.0)),), 0.01, seed=4)  # fmt: skip
        w.native = native
        return w

    c = field(True).samples(5000).copy()
    python = field(False)
    one_by_one = np.array([python.velocity(k) for k in range(5000)])
    np.testing.assert_array_equal(c, one_by_one)
    assert np.std(c[:, 2]) > 0.1  # it is turbulent
