"""PID layers: eq 21 and eq 28, anti-windup and no derivative kick."""

from __future__ import annotations

import math

import pytest

from rtalloc import QuadParams
from rtalloc.sim.control import (
    AttitudeController,
    PIDGains,
    PositionController,
    default_attitude_gains,
    default_position_gains,
    euler_rates,
    wrap_angle,
)


def test_position_feed_forward_and_terms() -> None:
    g = default_position_gains()
    c = PositionController(g, 0.01)
    ref = (1.0, 2.0, 3.0, 0.5, 0.0, 0.0, 0.2, -0.1, 0.3)
    tau = c.update(ref, (1.0, 2.0, 3.0), (0.5, 0.0, 0.0))
    assert tau == pytest.approx((0.2, -0.1, 0.3))  # no error: pure feed-forward
    c.reset()
    tau = c.update(ref, (0.9, 2.0, 3.0), (0.5, 0.1, 0.0))
    assert tau[0] == pytest.approx(0.2 + g.kp[0] * 0.1 + g.ki[0] * 0.1 * 0.01)
    assert tau[1] == pytest.approx(-0.1 - g.kd[1] * 0.1)


def test_integrator_clamps_and_freezes_when_saturated() -> None:
    g = PIDGains(kp=(0, 0, 0), ki=(1, 1, 1), kd=(0, 0, 0), integral_limit=(0.5, 0.5, 0.5))
    c = PositionController(g, 0.1)
    ref = (1.0,) + (0.0,) * 8
    for _ in range(100):
        c.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert c.integral[0] == pytest.approx(0.5)
    c.reset()
    c.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    before = c.integral[0]
    c.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), saturated=True)
    assert c.integral[0] == before  # would grow: frozen
    back = (-1.0,) + (0.0,) * 8
    c.update(back, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), saturated=True)
    assert c.integral[0] < before  # unwinding is always allowed


def test_attitude_reference_step_does_not_kick(params: QuadParams) -> None:
    g = default_attitude_gains()
    c = AttitudeController(g, params, 0.002)
    u_step = c.update((0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    # Proportional and integral only: no Kd * 0.1 / dt impulse from the step.
    expected = params.Ixx * (g.kp[0] * 0.1 + g.ki[0] * 0.1 * 0.002)
    assert u_step[0] == pytest.approx(expected)
    # The derivative acts on the measured Euler rate.
    c.reset()
    u = c.update((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    assert u[1] == pytest.approx(-params.Iyy * g.kd[1] * 2.0)


def test_yaw_error_is_wrapped(params: QuadParams) -> None:
    c = AttitudeController(default_attitude_gains(), params, 0.002)
    u = c.update((math.pi - 0.01, 0.0, 0.0), (0.0, 0.0, -math.pi + 0.01), (0.0, 0.0, 0.0))
    # psi_r - psi is nearly 2 pi, the short way round is -0.02 rad: a small negative torque.
    u = c.update((0.0, 0.0, math.pi - 0.01), (0.0, 0.0, -math.pi + 0.01), (0.0, 0.0, 0.0))
    assert u[2] < 0.0 and abs(u[2]) < params.Izz * 120.0 * 0.03
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


def test_euler_rates_match_eq3() -> None:
    assert euler_rates(0.0, 0.0, 1.0, 2.0, 3.0) == pytest.approx((1.0, 2.0, 3.0))
    phi, theta = 0.3, -0.2
    d = euler_rates(phi, theta, 0.0, 0.0, 1.0)
    assert d == pytest.approx(
        (math.cos(phi) * math.tan(theta), -math.sin(phi), math.cos(phi) / math.cos(theta))
    )


def test_bad_gains_raise() -> None:
    with pytest.raises(ValueError, match="kp"):
        PIDGains(kp=(-1, 0, 0), ki=(0, 0, 0), kd=(0, 0, 0))
    with pytest.raises(ValueError, match="period"):
        PositionController(default_position_gains(), 0.0)


def test_back_calculation_unwinds_by_the_unmet_command() -> None:
    """I += (e - k_b (tau - B(zeta))) dt: zero unmet command integrates plainly; an unmet one
    pulls the integral back in proportion, without the conditional mode's freeze."""
    from rtalloc.sim.control import AntiWindup, ControllerConfig

    cfg = ControllerConfig(anti_windup=AntiWindup.BACK_CALCULATION)
    assert ControllerConfig().anti_windup is AntiWindup.CONDITIONAL  # the default: the paper's
    assert ControllerConfig.paper().anti_windup is AntiWindup.CONDITIONAL
    kb = cfg.tracking_gains()
    assert kb == pytest.approx(tuple(1.0 / k for k in cfg.position.kp))
    c = PositionController.from_config(cfg, 0.01)
    plain = PositionController(cfg.position, 0.01)  # conditional, never saturated
    ref = (0.3, -0.2, 0.1) + (0.0,) * 6
    for _ in range(50):
        a = c.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), excess=(0.0, 0.0, 0.0))
        b = plain.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert a == b
    before = c.integral
    unmet = (2.0, 0.0, -1.0)
    c.update(ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), saturated=True, excess=unmet)
    after = c.integral
    for i, (e, x) in enumerate(zip((0.3, -0.2, 0.1), unmet, strict=True)):
        assert after[i] == pytest.approx(before[i] + (e - kb[i] * x) * 0.01)
    assert after[0] < before[0] and after[1] < before[1]  # x unwinds, y still integrates
    with pytest.raises(ValueError, match="tracking_gain"):
        ControllerConfig(tracking_gain=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError):
        ControllerConfig(anti_windup="bang-bang")  # type: ignore[arg-type]
