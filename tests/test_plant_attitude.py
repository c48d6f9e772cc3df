"""The plant's quaternion attitude (rtalloc.sim.plant, the Python plant unless a test says it
runs the compiled one): the Euler angles derived from it, rotations against their closed form,
no singularity at 90 deg of pitch, a yaw that stays continuous, and the plant held to the one it
replaced (eq 3 integrated in Euler angles, tests/euler_plant.py) within stated tolerances.

The tolerances, and what was measured on this machine when they were set (2026-12-23):

* open loop, 2 s of tumbling under a varying wrench, 1 ms RK4: every state entry within 1e-9
  (measured 1.6e-12 without motor lag, 5.8e-12 with it);
* the paper flight, 100 s in the closed loop (analytic and SQP): the position within 1e-9 m of
  the Euler plant's at every sample (measured 2.2e-13 and 2.2e-12 m), the attitude within
  1e-8 rad (9.1e-11 and 1.4e-10) and the tracking RMS within 1e-12 m (3.5e-16 and 3.4e-14).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from euler_plant import EulerPlant

from rtalloc import AllocationBounds, QuadParams
from rtalloc.sim import simulation
from rtalloc.sim.plant import (
    PlantConfig,
    QuadrotorPlant,
    euler_from_quaternion,
    quaternion_from_euler,
)
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.trajectory import paper_trajectory

P = QuadParams()


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """``Rz(psi) Ry(theta) Rx(phi)``, written out independently of the plant."""
    cx, sx, cy, sy, cz, sz = (f(a) for a in (phi, theta, psi) for f in (math.cos, math.sin))
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def free(plant_type: type[QuadrotorPlant] = QuadrotorPlant, **kw: float) -> QuadrotorPlant:
    names = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"]
    return plant_type(P, PlantConfig(ground=False), [kw.get(n, 0.0) for n in names])


@pytest.mark.parametrize("phi", [-2.5, -0.3, 0.0, 0.7, 3.0])
@pytest.mark.parametrize("theta", [-1.5, -0.2, 0.0, 0.4, 1.5])
@pytest.mark.parametrize("psi", [-3.0, 0.0, 1.0, 9.0])
def test_euler_angles_round_trip_through_the_quaternion(phi, theta, psi) -> None:
    q = quaternion_from_euler(phi, theta, psi)
    assert math.fsum(v * v for v in q) == pytest.approx(1.0, abs=1e-15)
    back = euler_from_quaternion(*q, psi_near=psi)
    np.testing.assert_allclose(back, (phi, theta, psi), atol=1e-12)
    # The same rotation: the quaternion's matrix is the Euler angles' one.
    w, x, y, z = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(r, rotation(phi, theta, psi), atol=1e-15)


def test_derived_yaw_takes_the_turn_nearest_the_last_one() -> None:
    q = quaternion_from_euler(0.0, 0.0, 0.5)
    assert euler_from_quaternion(*q, psi_near=0.0)[2] == pytest.approx(0.5, abs=1e-15)
    assert euler_from_quaternion(*q, psi_near=6.0)[2] == pytest.approx(0.5 + 2 * math.pi)
    assert euler_from_quaternion(*q, psi_near=-13.0)[2] == pytest.approx(0.5 - 4 * math.pi)
    assert all(math.isnan(a) for a in euler_from_quaternion(math.nan, 0.0, 0.0, 1.0))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_spin_about_a_principal_axis_is_the_closed_form_rotation(axis: int) -> None:
    """Torque-free, rotors stopped, spinning at 1.3 rad/s about one body axis for 3 s (through
    90 deg of pitch about y, where eq 3 divides by zero): R(t) = R0 R_axis(1.3 t), exactly."""
    start = {"phi": 0.2, "theta": -0.1, "psi": 0.4}
    rate = ["p", "q", "r"][axis]
    plant = free(**start, **{rate: 1.3})
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    r0 = rotation(start["phi"], start["theta"], start["psi"])
    for k in range(1, 31):
        plant.advance(0.1)
        angle = 1.3 * 0.1 * k
        body = [0.0, 0.0, 0.0]
        body[axis] = angle
        expected = r0 @ rotation(*body)
        s = plant.state
        assert np.all(np.isfinite(s))
        np.testing.assert_allclose(rotation(*s[6:9]), expected, atol=1e-10)
        np.testing.assert_allclose(s[9:12], [1.3 if i == axis else 0.0 for i in range(3)])
    q = plant.integration_state()[6:10]
    assert math.fsum(v * v for v in q) == pytest.approx(1.0, abs=1e-15)


def test_quaternion_stays_unit_in_a_fast_tumble() -> None:
    """40-60 rad/s about every axis for 10 s (RK4 shrinks |q| by about 1e-12 a step there):
    the normalisation after each step keeps |q| = 1 to rounding."""
    plant = free(z=1000.0, p=30.0, q=-20.0, r=40.0)
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    for _ in range(10):
        plant.advance(1.0)
        q = plant.integration_state()[6:10]
        assert abs(math.fsum(v * v for v in q) - 1.0) <= 1e-15


def test_yaw_is_continuous_over_several_turns() -> None:
    plant = free(z=10.0, r=3.0)
    plant.set_command(0.0, 0.0, 0.0, 0.0)
    psi = []
    for _ in range(100):
        plant.advance(0.1)
        psi.append(plant.state[8])
    np.testing.assert_allclose(psi, 0.3 * np.arange(1, 101), atol=1e-9)  # 30 rad: ~4.8 turns


def test_open_loop_tumble_equals_the_euler_plant() -> None:
    """2 s under a varying wrench from a tilted, rotating start, with and without motor lag."""
    for lag in (0.0, 0.02):
        cfg = PlantConfig(ground=False, motor_time_constant=lag)
        x0 = [0, 0, 10, 1, 0, 0, 0.3, -0.2, 0.5, 0.4, -0.6, 0.8]
        a, b = QuadrotorPlant(P, cfg, x0), EulerPlant(P, cfg, x0)
        worst = 0.0
        for k in range(200):
            u = (P.hover_thrust * (1 + 0.2 * math.sin(k / 9)), 0.02 * math.cos(k / 7),
                 -0.015 * math.sin(k / 5), 0.004)  # fmt: skip
            for plant in (a, b):
                plant.set_command(*u)
                plant.advance(0.01)
            worst = max(worst, float(np.max(np.abs(a.state - b.state))))
        assert worst <= 1e-9, (lag, worst)
        assert abs(a.state[8] - 0.5) > 0.3  # it did tumble


@pytest.mark.parametrize("method", ["analytic", "sqp-bounded-yaw"])
def test_paper_flight_equals_the_euler_plants(method: str, monkeypatch) -> None:
    """The closed loop of ``rtalloc simulate`` (the Python loop), 100 s, once on each plant."""
    b = AllocationBounds.paper()

    def fly():
        return simulation.simulate(make_allocator(method, P, b), paper_trajectory(), P,
                                   engine="python")  # fmt: skip

    quaternion = fly()
    monkeypatch.setattr(simulation, "QuadrotorPlant", EulerPlant)
    euler = fly()
    assert quaternion.n == euler.n == 10_001
    gap = float(np.max(np.abs(quaternion["position"] - euler["position"])))
    angles = float(np.max(np.abs(quaternion["attitude"] - euler["attitude"])))
    rms = [float(np.sqrt(np.mean(np.sum((log["position"] - log["position_ref"]) ** 2, axis=1))))
           for log in (quaternion, euler)]  # fmt: skip
    assert gap <= 1e-9, gap
    assert angles <= 1e-8, angles
    assert abs(rms[0] - rms[1]) <= 1e-12, rms
