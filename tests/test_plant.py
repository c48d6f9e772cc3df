"""The internal plant (eqs 1-3): equilibria, invariants, integration order, ground contact."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtalloc import QuadParams
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant


def airborne(params: QuadParams, dt: float = 1e-3, **state: float) -> QuadrotorPlant:
    names = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"]
    x = [state.get(n, 0.0) for n in names]
    return QuadrotorPlant(params, PlantConfig(physics_dt=dt, ground=False), x)


def test_hover_thrust_holds_position(params: QuadParams) -> None:
    plant = airborne(params, z=5.0, x=1.0, y=-2.0)
    plant.set_command(params.hover_thrust, 0.0, 0.0, 0.0)
    plant.advance(2.0)
    s = plant.state
    np.testing.assert_allclose(s[:3], [1.0, -2.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(s[3:12], 0.0, atol=1e-9)
    np.testing.assert_allclose(s[12:], params.hover_rotor_speed, rtol=1e-12)


def test_free_fall_is_exact(params: QuadParams) -> None:
    # Zero thrust: z = z0 - g t^2 / 2, a quadratic that RK4 integrates exactly.
    plant = airborne(params, z=100.0, vx=1.5)
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    plant.advance(3.0)
    s = plant.state
    assert s[2] == pytest.approx(100.0 - 0.5 * params.g * 9.0, abs=1e-9)
    assert s[5] == pytest.approx(-params.g * 3.0, abs=1e-9)
    assert s[0] == pytest.approx(4.5, abs=1e-9)


def test_torque_free_rotation_conserves_energy_and_momentum(params: QuadParams) -> None:
    plant = airborne(params, z=50.0, p=2.0, q=-1.0, r=3.0, vx=0.3, vy=-0.2)
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    inertia = np.array([params.Ixx, params.Iyy, params.Izz])

    def invariants() -> tuple[float, float]:
        w = plant.state[9:12]
        return 0.5 * float(inertia @ (w * w)), float(np.linalg.norm(inertia * w))

    e0, h0 = invariants()
    plant.advance(2.0)
    e1, h1 = invariants()
    assert e1 == pytest.approx(e0, rel=1e-9)
    assert h1 == pytest.approx(h0, rel=1e-9)
    np.testing.assert_allclose(plant.state[3:5], [0.3, -0.2], atol=1e-12)
    # Body rates did change (Euler's equations couple them), so the test is not vacuous.
    assert abs(plant.state[9] - 2.0) > 1e-2


def test_rk4_converges_at_fourth_order(params: QuadParams) -> None:
    def final(dt: float) -> np.ndarray:
        plant = airborne(params, dt, z=10.0, p=0.5, q=-0.3, r=0.2, phi=0.1, theta=-0.05)
        plant.set_command(7.5, 0.01, -0.02, 0.005)
        plant.advance(1.0)
        return plant.state[:12]

    ref = final(1.0 / 4096)
    errs = [np.max(np.abs(final(dt) - ref)) for dt in (1 / 64, 1 / 128, 1 / 256)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.6 < o < 4.4 for o in orders), (errs, orders)


def test_gyroscopic_term_couples_roll_rate_into_pitch(params: QuadParams) -> None:
    # A net rotor speed sum W (from a yaw torque) with a roll rate p drives q' = J_r p W / Iyy.
    plant = airborne(params, z=10.0, p=1.0)
    plant.set_command(params.hover_thrust, 0.0, 0.0, 0.01)
    w1, w2, w3, w4 = plant.state[12:]
    w_sum = -w1 + w2 - w3 + w4
    assert w_sum > 0
    d = plant.derivative(plant.integration_state())
    assert d[11] == pytest.approx(params.rotor_inertia * 1.0 * w_sum / params.Iyy, rel=1e-12)
    no_gyro = airborne(QuadParams(rotor_inertia=0.0), z=10.0, p=1.0)
    no_gyro.set_command(params.hover_thrust, 0.0, 0.0, 0.01)
    assert no_gyro.derivative(no_gyro.integration_state())[11] == 0.0


def test_rotor_command_inverts_eq2_and_saturates(params: QuadParams) -> None:
    plant = QuadrotorPlant(params)
    u = (8.0, 0.05, -0.03, 0.01)
    *w, sat = plant.rotor_command(*u)
    assert sat == 0.0
    np.testing.assert_allclose(plant.wrench(*w), u, rtol=1e-12, atol=1e-15)
    *w, sat = plant.rotor_command(30.0, 0.0, 0.0, 0.0)  # beyond 4 b w_max^2 = 20 N
    assert sat == 1.0 and max(w) == params.rotor_speed_max
    *w, sat = plant.rotor_command(math.nan, 0.0, 0.0, 0.0)
    assert sat == 1.0 and w == [params.rotor_speed_min] * 4


def test_motor_lag_is_first_order(params: QuadParams) -> None:
    tm = 0.05
    plant = QuadrotorPlant(
        params, PlantConfig(motor_time_constant=tm, ground=False), [0, 0, 10] + [0] * 9
    )
    plant.set_command(params.hover_thrust, 0.0, 0.0, 0.0)
    target = params.hover_rotor_speed
    assert plant.state[12] == 0.0  # the rotors have not responded yet
    plant.advance(tm)
    assert plant.state[12] == pytest.approx(target * (1 - math.exp(-1.0)), rel=1e-6)


def test_starts_landed_and_stays_on_ground_below_weight(params: QuadParams) -> None:
    plant = QuadrotorPlant(params)
    assert plant.on_ground
    plant.set_command(0.5 * params.hover_thrust, 0.0, 0.0, 0.0)
    plant.advance(1.0)
    assert plant.on_ground and plant.state[2] == 0.0
    plant.set_command(1.2 * params.hover_thrust, 0.0, 0.0, 0.0)
    plant.advance(1.0)
    assert not plant.on_ground
    # Constant 0.2 g upward from rest (lift-off at the first step).
    assert plant.state[2] == pytest.approx(0.5 * 0.2 * params.g, rel=1e-2)


def test_cannot_sink_below_ground(params: QuadParams) -> None:
    plant = QuadrotorPlant(params, state=[2.0, 0.0, 3.0, 1.0, 0.0, -2.0] + [0.0] * 6)
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    zs = []
    for _ in range(2000):
        plant.step()
        zs.append(plant.state[2])
    assert min(zs) >= 0.0
    assert plant.on_ground
    np.testing.assert_allclose(plant.state[3:6], 0.0)  # inelastic touchdown, friction


def test_bad_configuration_raises(params: QuadParams) -> None:
    with pytest.raises(ValueError, match="physics_dt"):
        PlantConfig(physics_dt=0.0)
    with pytest.raises(ValueError, match="motor_time_constant"):
        PlantConfig(motor_time_constant=-1.0)
    with pytest.raises(ValueError, match="12 or 16"):
        QuadrotorPlant(params, state=[0.0, 0.0])
    with pytest.raises(ValueError, match="below the ground"):
        QuadrotorPlant(params, state=[0.0, 0.0, -1.0] + [0.0] * 9)
