"""The two PID layers of the paper's hierarchy (Fig. 2): position (eq 21) and attitude (eq 28).

Both run on plain floats at fixed periods, with their integrals clamped to a limit. Anti-windup
of the attitude loop, and of the position loop in the paper's configuration
(:attr:`AntiWindup.CONDITIONAL`): while the layer below reports saturation, an integral is not
allowed to grow in magnitude (conditional integration, switched on a flag). The position loop's
other mode (:attr:`AntiWindup.BACK_CALCULATION`) uses what the allocator achieved instead: the
part of the command it could not realise, ``tau - B(zeta)`` (eq 10), is fed back into the
integral through a tracking gain, the same for every allocator (an exact allocator feeds back
zero), so the integral unwinds in proportion to the unmet command rather than freezing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from rtalloc.core.allocation_model import residual_terms
from rtalloc.core.params import QuadParams


def _triple(name: str, value: tuple[float, float, float], allow_inf: bool = False) -> None:
    if len(value) != 3:
        raise ValueError(f"{name} needs 3 entries, got {value!r}")
    for v in value:
        if math.isnan(v) or v < 0.0 or (not allow_inf and math.isinf(v)):
            raise ValueError(f"{name} entries must be finite and >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class PIDGains:
    """Gains of three decoupled PID channels (x, y, z or roll, pitch, yaw).

    Attributes
    ----------
    kp, ki, kd : tuple of 3 floats
        Proportional [1/s^2], integral [1/s^3] and derivative [1/s] gains, >= 0.
    integral_limit : tuple of 3 floats
        Bound on ``|integral of e dt|`` (error units times s); ``inf`` disables it.
    """

    kp: tuple[float, float, float]
    ki: tuple[float, float, float]
    kd: tuple[float, float, float]
    integral_limit: tuple[float, float, float] = (math.inf, math.inf, math.inf)

    def __post_init__(self) -> None:
        _triple("kp", self.kp)
        _triple("ki", self.ki)
        _triple("kd", self.kd)
        _triple("integral_limit", self.integral_limit, allow_inf=True)


def default_position_gains() -> PIDGains:
    """Position loop, per axis a double integrator with PID: closed-loop poles (roots of
    ``s^3 + kd s^2 + kp s + ki``) at ``-1.37 +- 0.64j, -0.26`` rad/s for x and y and
    ``-1.58 +- 0.65j, -0.34`` for z, a decade below the attitude loop; the integral is limited
    to 1 m s (0.6 m/s^2 of command at the x/y gain)."""
    return PIDGains(
        kp=(3.0, 3.0, 4.0), ki=(0.6, 0.6, 1.0), kd=(3.0, 3.0, 3.5), integral_limit=(1.0, 1.0, 1.0)
    )


def default_attitude_gains() -> PIDGains:
    """Attitude loop (eq 28, per unit inertia): roll and pitch poles at ``-10.9 +- 8.8j``
    (natural frequency 14 rad/s, damping 0.78) and ``-0.10``; yaw at ``-9.0 +- 6.2j, -0.08``;
    the integral is limited to 0.05 rad s."""
    return PIDGains(
        kp=(200.0, 200.0, 120.0),
        ki=(20.0, 20.0, 10.0),
        kd=(22.0, 22.0, 18.0),
        integral_limit=(0.05, 0.05, 0.05),
    )


class AntiWindup(StrEnum):
    """How the position loop's integral reacts to an allocation that misses ``tau``."""

    #: The paper's controller: the integral does not grow while the residual exceeds
    #: ``saturation_tolerance`` (conditional integration).
    CONDITIONAL = "conditional"
    #: Back-calculation: ``I += (e - k_b (tau - B(zeta))) dt``, per axis, with the tracking
    #: gain ``k_b`` (default ``1 / kp``: the unmet acceleration counted as the position error
    #: that would ask for it; the best of 0.5, 1, 2 and 4 over kp on the nominal flights).
    #: Not the default: under wind and model error it loses (README "The paper's claims,
    #: measured"), most likely because the integral it unwinds holds the wind estimate.
    BACK_CALCULATION = "back-calculation"


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Gains and periods of the two loops.

    Attributes
    ----------
    position, attitude : PIDGains
        Gains of eq 21 and eq 28.
    saturation_tolerance : float
        Allocation residual ``||tau - B(zeta)||`` [m/s^2] above which the position loop treats
        its command as saturated (conditional anti-windup only).
    anti_windup : AntiWindup
        The position loop's anti-windup, the same for every allocator: conditional
        integration (default, the paper's, :meth:`paper`) or back-calculation from what the
        allocator achieved.
    tracking_gain : tuple of 3 floats, optional
        ``k_b`` of back-calculation per axis [s^2]; default ``1 / kp`` (0 where ``kp = 0``).
    """

    position: PIDGains = field(default_factory=default_position_gains)
    attitude: PIDGains = field(default_factory=default_attitude_gains)
    saturation_tolerance: float = 1e-3
    anti_windup: AntiWindup = AntiWindup.CONDITIONAL
    tracking_gain: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "anti_windup", AntiWindup(self.anti_windup))
        if not (math.isfinite(self.saturation_tolerance) and self.saturation_tolerance >= 0.0):
            raise ValueError(
                f"saturation_tolerance must be finite and >= 0, got {self.saturation_tolerance!r}"
            )
        if self.tracking_gain is not None:
            _triple("tracking_gain", self.tracking_gain)

    @classmethod
    def paper(cls) -> ControllerConfig:
        """The paper's controller: default gains, conditional integration."""
        return cls(anti_windup=AntiWindup.CONDITIONAL)

    def tracking_gains(self) -> tuple[float, float, float]:
        """``k_b`` per axis: :attr:`tracking_gain`, or ``1 / kp`` (0 where ``kp = 0``)."""
        if self.tracking_gain is not None:
            return self.tracking_gain
        kp = self.position.kp
        k = [1.0 / v if v > 0.0 else 0.0 for v in kp]
        return k[0], k[1], k[2]


class _Integrator:
    """Three clamped integrals with conditional integration."""

    __slots__ = ("limit", "value")

    def __init__(self, limit: tuple[float, float, float]) -> None:
        self.limit = limit
        self.value = [0.0, 0.0, 0.0]

    def update(self, e0: float, e1: float, e2: float, dt: float, saturated: bool) -> None:
        v = self.value
        for i, e in enumerate((e0, e1, e2)):
            new = v[i] + e * dt
            if saturated and abs(new) > abs(v[i]):
                continue  # anti-windup: do not grow while the command cannot be realised
            lim = self.limit[i]
            v[i] = lim if new > lim else (-lim if new < -lim else new)

    def update_tracking(
        self,
        e: tuple[float, float, float],
        excess: tuple[float, float, float],
        gain: tuple[float, float, float],
        dt: float,
    ) -> None:
        """Back-calculation: ``v += (e - gain * excess) dt``, clamped."""
        v = self.value
        for i in range(3):
            new = v[i] + (e[i] - gain[i] * excess[i]) * dt
            lim = self.limit[i]
            v[i] = lim if new > lim else (-lim if new < -lim else new)

    def reset(self) -> None:
        self.value = [0.0, 0.0, 0.0]


_ZERO3 = (0.0, 0.0, 0.0)


def unmet_acceleration(
    tau: tuple[float, float, float], zeta: Sequence[float], params: QuadParams
) -> tuple[float, float, float]:
    """``tau - B(zeta)`` (eq 10 on the controllers' vehicle; ``zeta`` as plain floats): the
    part of the command the allocation did not realise, which back-calculation feeds to the
    position integral."""
    z = zeta
    s = residual_terms(tau[0], tau[1], tau[2], z[0], z[1], z[2], z[3], params.mass, params.g)
    return s[0], s[1], s[2]


class PositionController:
    """Eq 21: ``mu = a_r + Kp e + Kd e' + Ki int(e)`` with ``e = p_r - p``, per axis.

    The reference velocity and acceleration come from the trajectory analytically, so ``e'``
    is ``v_r - v`` and has no kick. The output ``mu`` is the virtual control ``tau`` handed to
    the allocator.
    """

    def __init__(
        self,
        gains: PIDGains,
        period: float,
        anti_windup: AntiWindup | str = AntiWindup.CONDITIONAL,
        tracking_gain: tuple[float, float, float] = _ZERO3,
    ) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period must be finite and > 0, got {period!r}")
        self.gains = gains
        self.period = float(period)
        self.anti_windup = AntiWindup(anti_windup)
        self.tracking_gain = tracking_gain
        self._int = _Integrator(gains.integral_limit)

    @classmethod
    def from_config(cls, config: ControllerConfig, period: float) -> PositionController:
        """The position loop of ``config`` (gains and anti-windup)."""
        return cls(config.position, period, config.anti_windup, config.tracking_gains())

    def reset(self) -> None:
        self._int.reset()

    @property
    def integral(self) -> list[float]:
        return list(self._int.value)

    def update(
        self,
        ref: tuple[float, ...],
        pos: tuple[float, ...] | list[float],
        vel: tuple[float, ...] | list[float],
        saturated: bool = False,
        excess: tuple[float, float, float] = _ZERO3,
    ) -> tuple[float, float, float]:
        """``tau`` from the reference sample ``ref = (p_r, v_r, a_r)`` (9 floats) and the
        measured position and velocity. What the previous allocation missed: ``saturated``
        (conditional anti-windup) or ``excess = tau - B(zeta)`` (back-calculation)."""
        g = self.gains
        e = (ref[0] - pos[0], ref[1] - pos[1], ref[2] - pos[2])
        if self.anti_windup is AntiWindup.CONDITIONAL:
            self._int.update(*e, self.period, saturated)
        else:
            self._int.update_tracking(e, excess, self.tracking_gain, self.period)
        i = self._int.value
        out = []
        for k in range(3):
            out.append(
                ref[6 + k] + g.kp[k] * e[k] + g.kd[k] * (ref[3 + k] - vel[k]) + g.ki[k] * i[k]
            )
        return out[0], out[1], out[2]


def euler_rates(
    phi: float, theta: float, p: float, q: float, r: float
) -> tuple[float, float, float]:
    """Euler angle rates from body rates (eq 3)."""
    sf, cf = math.sin(phi), math.cos(phi)
    ct = math.cos(theta)
    e = sf * q + cf * r
    return p + e * math.sin(theta) / ct, cf * q - sf * r, e / ct


def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class AttitudeController:
    """Eq 28: ``U2 = Ixx (phi_r'' + Kp e + Kd e' + Ki int(e))`` and likewise ``U3, U4``.

    The references change in steps at the allocation rate, so their derivatives are impulses.
    The derivative acts on the measurement (``e' = -phi'``, the measured Euler rate) and the
    feed-forward ``phi_r''`` is taken as zero: no derivative kick on a reference step. The yaw
    error is wrapped to ``[-pi, pi)``.
    """

    def __init__(self, gains: PIDGains, params: QuadParams, period: float) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period must be finite and > 0, got {period!r}")
        self.gains = gains
        self.period = float(period)
        self._inertia = (params.Ixx, params.Iyy, params.Izz)
        self._int = _Integrator(gains.integral_limit)

    def reset(self) -> None:
        self._int.reset()

    def update(
        self,
        ref_angles: tuple[float, float, float] | list[float],
        attitude: tuple[float, ...] | list[float],
        body_rates: tuple[float, ...] | list[float],
        saturated: bool = False,
    ) -> tuple[float, float, float]:
        """Torques ``U2, U3, U4`` [N m] for reference angles ``[phi_r, theta_r, psi_r]``, the
        measured Euler angles and body rates ``p, q, r``; ``saturated``: rotors were clipped."""
        phi, theta = attitude[0], attitude[1]
        rates = euler_rates(phi, theta, body_rates[0], body_rates[1], body_rates[2])
        e = (
            ref_angles[0] - phi,
            ref_angles[1] - theta,
            wrap_angle(ref_angles[2] - attitude[2]),
        )
        self._int.update(*e, self.period, saturated)
        g, i, inertia = self.gains, self._int.value, self._inertia
        out = []
        for k in range(3):
            out.append(inertia[k] * (g.kp[k] * e[k] - g.kd[k] * rates[k] + g.ki[k] * i[k]))
        return out[0], out[1], out[2]
