"""The internal 6-DOF quadrotor plant: eqs 1-3 of the paper, integrated by fixed-step RK4.

State (world frame z up, the paper's frame; angles in rad)::

    x, y, z, vx, vy, vz, phi, theta, psi, p, q, r, w1, w2, w3, w4

with ``p, q, r`` the body rates and ``w1..w4`` the speeds of the front, right, rear and left
rotors [rad/s]. The equations:

* translation, eq 1 rows 1-3: ``a = R(phi, theta, psi) e3 U1/m - g e3`` with
  ``R = Rz(psi) Ry(theta) Rx(phi)`` (the same map as the allocator's ``B``);
* rotation, eq 1 rows 4-6 in the standard form of Bouabdallah & Siegwart (IROS 2007, eq 5),
  where the gyroscopic term carries the body rate and the rotor speed sum that the paper's
  print drops::

      p' = ((Iyy - Izz) q r - J_r q W + U2) / Ixx
      q' = ((Izz - Ixx) p r + J_r p W + U3) / Iyy
      r' = ((Ixx - Iyy) p q + U4) / Izz,      W = -w1 + w2 - w3 + w4

* eq 2 maps rotor speeds to ``U1..U4``; :meth:`QuadrotorPlant.rotor_command` inverts it and
  saturates each rotor to the motor limits (the wrench actually applied is recomputed from the
  saturated speeds);
* eq 3 maps body rates to Euler rates. The plant integrates the attitude as the unit
  quaternion ``q = (qw, qx, qy, qz)`` of the same rotation instead, ``q' = q (0, p, q, r) / 2``
  (the Hamilton product), and derives the Euler angles only where they are read: eq 3 is the
  same kinematics in other coordinates, without its trigonometry in every RK4 stage and without
  its singularity at ``theta = +-90 deg``. ``R e3 = (2 (qx qz + qw qy), 2 (qy qz - qw qx),
  qw^2 - qx^2 - qy^2 + qz^2)``. The quaternion is normalised after each step. ``psi`` is
  reported continuous (not wrapped), as eq 3 integrates it: the derived yaw takes the whole
  number of turns that puts it nearest the last one;
* optional first-order motor lag ``w_i' = (w_cmd_i - w_i) / T_m`` (``motor_time_constant``).

Ground contact: the vehicle starts landed at ``z = 0`` and cannot sink below it. While the thrust
cannot lift it (vertical thrust below the weight) it rests on its legs: level, with zero
velocity and zero roll and pitch rate; yaw may still turn. A touchdown is inelastic.

The hot path works on plain floats: for a 17-entry state this is several times faster here than
numpy calls, and the plant is advanced at a kilohertz in the simulations. The compiled plant
(``rtalloc_flight.c``) follows this code operation for operation.

The integration state (:meth:`QuadrotorPlant.integration_state`, ``INTEGRATION_SIZE``
entries)::

    x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r, w1, w2, w3, w4
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.core.params import QuadParams
from rtalloc.core.rotation import quaternion_from_euler

#: Number of state entries.
STATE_SIZE = 16
#: Index ranges into the state vector.
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
ATTITUDE = slice(6, 9)
BODY_RATES = slice(9, 12)
ROTOR_SPEEDS = slice(12, 16)
#: Entries of the integration state: the state with the quaternion in place of the angles.
INTEGRATION_SIZE = 17
#: The quaternion's and the body rates' slots in the integration state.
QUATERNION = slice(6, 10)
_TWO_PI = 2.0 * math.pi


def euler_from_quaternion(
    qw: float, qx: float, qy: float, qz: float, psi_near: float = 0.0
) -> tuple[float, float, float]:
    """``(phi, theta, psi)`` of the unit quaternion, ``theta`` in [-pi/2, pi/2] and ``psi`` the
    one of its values ``2 pi k`` apart nearest ``psi_near`` (a NaN quaternion gives NaNs)."""
    phi = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    s = 2.0 * (qw * qy - qz * qx)
    s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)  # rounding past +-1; NaN passes
    theta = math.asin(s)
    raw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    turns = (psi_near - raw) / _TWO_PI
    psi = raw + _TWO_PI * round(turns) if math.isfinite(turns) else math.nan
    return phi, theta, psi


@dataclass(frozen=True, slots=True)
class PlantConfig:
    """Integration and actuator options of :class:`QuadrotorPlant`.

    Attributes
    ----------
    physics_dt : float
        RK4 step [s]. Independent of the control period; the default 1 ms is ten steps per
        100 Hz control sample.
    motor_time_constant : float
        First-order rotor speed lag ``T_m`` [s]; 0 (default, as in the paper) makes the rotors
        follow their command instantly.
    ground : bool
        Enforce the ground plane ``z >= 0`` (default True).
    drag_linear, drag_quadratic : float
        Translational drag ``F = -(c1 + c2 |v_rel|) v_rel`` [N s/m, N s^2/m^2] on the velocity
        relative to the air (:attr:`QuadrotorPlant.wind`); 0 (default, as in the paper): none.
    """

    physics_dt: float = 1e-3
    motor_time_constant: float = 0.0
    ground: bool = True
    drag_linear: float = 0.0
    drag_quadratic: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.physics_dt) and self.physics_dt > 0.0):
            raise ValueError(f"physics_dt must be finite and > 0, got {self.physics_dt!r}")
        if not (math.isfinite(self.motor_time_constant) and self.motor_time_constant >= 0.0):
            raise ValueError(
                f"motor_time_constant must be finite and >= 0, got {self.motor_time_constant!r}"
            )
        if 0.0 < self.motor_time_constant < self.physics_dt:
            raise ValueError(
                f"motor_time_constant {self.motor_time_constant!r} s is below the physics step "
                f"{self.physics_dt!r} s, where RK4 is unstable: use 0 (no lag) or a lag >= the step"
            )
        for name in ("drag_linear", "drag_quadratic"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


def _rk4(f: Callable[..., list[float]], x: list[float], h: float, *args: float) -> list[float]:
    """One classical RK4 step of ``x' = f(x, *args)``. ``f`` may return the derivative of a
    leading part of ``x`` only; the remaining entries are held constant over the step."""
    hh = 0.5 * h
    k1 = f(x, *args)
    k2 = f([xi + hh * ki for xi, ki in zip(x, k1)], *args)  # noqa: B905 (k may be shorter)
    k3 = f([xi + hh * ki for xi, ki in zip(x, k2)], *args)  # noqa: B905
    k4 = f([xi + h * ki for xi, ki in zip(x, k3)], *args)  # noqa: B905
    h6 = h / 6.0
    new = [xi + h6 * (a + 2.0 * (b + c) + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]  # noqa: B905
    return new + x[len(new) :]


class QuadrotorPlant:
    """Nonlinear quadrotor dynamics (eqs 1-3) with rotor saturation and ground contact.

    Parameters
    ----------
    params : QuadParams
        Vehicle parameters.
    config : PlantConfig, optional
        Step size, motor lag and ground contact.
    state : array_like, shape (12,) or (16,), optional
        Initial state; default landed at the origin, level, rotors stopped. A 12-entry state
        takes rotor speeds of zero.

    Notes
    -----
    Use :meth:`set_command` to set the wrench ``U1..U4`` (held over the following steps, as a
    zero-order hold from the controller), then :meth:`step` or :meth:`advance`.
    """

    def __init__(
        self,
        params: QuadParams,
        config: PlantConfig | None = None,
        state: ArrayLike | None = None,
    ) -> None:
        self.params = params
        self.config = config if config is not None else PlantConfig()
        p = params
        self._m = p.mass
        self._g = p.g
        self._b = p.thrust_factor
        self._lb = p.arm_length * p.thrust_factor
        self._d = p.drag_factor
        self._Ixx, self._Iyy, self._Izz = p.Ixx, p.Iyy, p.Izz
        # Reciprocals: the step multiplies (a division in each of the four stages costs more
        # than the rest of eq 1's rotation rows; the compiled plant does the same).
        self._inv_I = (1.0 / p.Ixx, 1.0 / p.Iyy, 1.0 / p.Izz)
        self._inv_m = 1.0 / p.mass
        self._Jr = p.rotor_inertia
        self._w2_min = p.rotor_speed_min**2
        self._w2_max = p.rotor_speed_max**2
        tm = self.config.motor_time_constant
        self._inv_tm = 0.0 if tm == 0.0 else 1.0 / tm
        self._cmd = [0.0, 0.0, 0.0, 0.0]
        self._saturated = False
        self._c1 = self.config.drag_linear / p.mass
        self._c2 = self.config.drag_quadratic / p.mass
        self._drag = self._c1 > 0.0 or self._c2 > 0.0
        #: Wind velocity [m/s, world xyz], held until changed (drag acts on v - wind).
        self.wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.time = 0.0
        self._x: list[float] = [0.0] * STATE_SIZE  # the reported state (Euler angles)
        self._s: list[float] = [0.0] * INTEGRATION_SIZE  # the integrated one (quaternion)
        self._s[6] = 1.0
        self._stale = False  # _x's angles lag _s's quaternion
        if state is not None:
            self.reset(state)
        self._update_contact()

    # -- state ----------------------------------------------------------------------------------
    def reset(self, state: ArrayLike | None = None, time: float = 0.0) -> None:
        """Set the state (default: landed at the origin) and the clock."""
        if state is None:
            values = [0.0] * STATE_SIZE
        else:
            arr = np.asarray(state, dtype=np.float64).reshape(-1)
            if arr.shape not in ((12,), (STATE_SIZE,)):
                raise ValueError(f"plant state must have 12 or 16 entries, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError("plant state must be finite")
            values = arr.tolist() + [0.0] * (STATE_SIZE - arr.size)
            if self.config.ground and values[2] < 0.0:
                raise ValueError(f"initial z = {values[2]} m is below the ground")
        self._x = values
        self._s = values[0:6] + list(quaternion_from_euler(*values[6:9])) + values[9:16]
        self._stale = False
        self.time = float(time)
        self._update_contact()

    @property
    def state(self) -> NDArray[np.float64]:
        """A copy of the 16-entry state."""
        return np.array(self.state_values())

    def state_values(self) -> list[float]:
        """The 16-entry state as a plain list (do not modify; a new list after a step)."""
        if self._stale:
            s = self._s
            angles = euler_from_quaternion(s[6], s[7], s[8], s[9], self._x[8])
            self._x = [*s[0:6], *angles, *s[10:17]]
            self._stale = False
        return self._x

    def integration_state(self) -> list[float]:
        """The integrated state (``INTEGRATION_SIZE`` entries, the quaternion in place of
        the angles; live, do not modify)."""
        return self._s

    @property
    def on_ground(self) -> bool:
        """True while the vehicle rests on the ground."""
        return self._landed

    @property
    def rotors_saturated(self) -> bool:
        """True when the last command needed a rotor speed outside the motor limits."""
        return self._saturated

    # -- actuators (eq 2) -----------------------------------------------------------------------
    def rotor_command(self, u1: float, u2: float, u3: float, u4: float) -> tuple[float, ...]:
        """Rotor speeds [rad/s] for the wrench ``U1..U4`` (eq 2 inverted), saturated to the
        motor limits. Returns ``(w1, w2, w3, w4, saturated)`` with ``saturated`` 1.0 or 0.0."""
        t = u1 / (4.0 * self._b)
        r = u2 / (2.0 * self._lb)
        s = u3 / (2.0 * self._lb)
        y = u4 / (4.0 * self._d)
        lo, hi = self._w2_min, self._w2_max
        out = []
        sat = 0.0
        for w2 in (t - s - y, t - r + y, t + s - y, t + r + y):
            if not w2 >= lo:  # also catches NaN: a NaN command stops the rotor at its minimum
                w2 = lo
                sat = 1.0
            elif w2 > hi:
                w2 = hi
                sat = 1.0
            out.append(math.sqrt(w2))
        out.append(sat)
        return tuple(out)

    def wrench(
        self, w1: float, w2: float, w3: float, w4: float
    ) -> tuple[float, float, float, float]:
        """``U1..U4`` produced by rotor speeds (eq 2)."""
        a, b, c, d = w1 * w1, w2 * w2, w3 * w3, w4 * w4
        return (
            self._b * (a + b + c + d),
            self._lb * (d - b),
            self._lb * (c - a),
            self._d * (b - a + d - c),
        )

    def set_command(self, u1: float, u2: float, u3: float, u4: float) -> None:
        """Hold the wrench ``U1..U4`` until the next call (rotor-saturated per eq 2)."""
        w1, w2, w3, w4, sat = self.rotor_command(u1, u2, u3, u4)
        self._cmd = [w1, w2, w3, w4]
        self._saturated = sat > 0.0
        if self._inv_tm == 0.0:
            self._s[13:17] = self._cmd
            self._x[12:16] = self._cmd
        self._update_contact()

    def applied_wrench(self) -> tuple[float, float, float, float]:
        """``U1..U4`` from the current rotor speeds."""
        s = self._s
        return self.wrench(s[13], s[14], s[15], s[16])

    # -- dynamics (eqs 1-3) ---------------------------------------------------------------------
    def _rigid_body(
        self, s: list[float], f: float, t2: float, t3: float, t4: float, w_sum: float
    ) -> list[float]:
        """Derivative of the first 13 integration states for specific thrust ``f = U1/m``,
        torques ``t2..t4 = U2..U4`` and rotor speed sum ``w_sum`` held over the stage."""
        qw, qx, qy, qz, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11], s[12]
        Ixx, Iyy, Izz, Jr = self._Ixx, self._Iyy, self._Izz, self._Jr
        iIxx, iIyy, iIzz = self._inv_I
        ax = ay = az = 0.0
        if self._drag:
            w = self.wind
            vx, vy, vz = s[3] - w[0], s[4] - w[1], s[5] - w[2]
            k = -(self._c1 + self._c2 * math.sqrt(vx * vx + vy * vy + vz * vz))
            ax, ay, az = k * vx, k * vy, k * vz
        return [
            s[3],
            s[4],
            s[5],
            2.0 * (qx * qz + qw * qy) * f + ax,  # eq 1, row 1: (R e3)_x U1/m (+ drag)
            2.0 * (qy * qz - qw * qx) * f + ay,  # eq 1, row 2
            (qw * qw - qx * qx - qy * qy + qz * qz) * f - self._g + az,  # eq 1, row 3
            0.5 * (-qx * p - qy * q - qz * r),  # q' = q (0, p, q, r) / 2: eq 3's kinematics
            0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q + qz * p - qx * r),
            0.5 * (qw * r + qx * q - qy * p),
            ((Iyy - Izz) * q * r - Jr * q * w_sum + t2) * iIxx,  # eq 1, rows 4-6 (standard form)
            ((Izz - Ixx) * p * r + Jr * p * w_sum + t3) * iIyy,
            ((Ixx - Iyy) * p * q + t4) * iIzz,
        ]

    def _rotor_terms(self, s: list[float]) -> tuple[float, float, float, float, float]:
        """``U1/m, U2, U3, U4`` (eq 2) and the rotor speed sum from the rotor speeds in ``s``."""
        w1, w2, w3, w4 = s[13], s[14], s[15], s[16]
        a1, a2, a3, a4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
        return (
            self._b * (a1 + a2 + a3 + a4) * self._inv_m,
            self._lb * (a4 - a2),
            self._lb * (a3 - a1),
            self._d * (a2 + a4 - a1 - a3),
            w2 + w4 - w1 - w3,
        )

    def derivative(self, s: list[float]) -> list[float]:
        """Time derivative of the integration state ``s`` (:meth:`integration_state`'s layout;
        airborne, ground is handled by ``step``)."""
        d = self._rigid_body(s, *self._rotor_terms(s))
        if self._inv_tm == 0.0:
            d += [0.0, 0.0, 0.0, 0.0]
        else:
            k, c = self._inv_tm, self._cmd
            d += [(c[i] - s[13 + i]) * k for i in range(4)]
        return d

    def step(self) -> None:
        """Advance one RK4 step of ``config.physics_dt``."""
        h = self.config.physics_dt
        if self._landed:
            self._rest_step(h)
            return
        s = self._s
        if self._inv_tm == 0.0:
            # Rotor speeds are constant over the step: the wrench is evaluated once and only the
            # 13 rigid-body states are integrated.
            new = _rk4(self._rigid_body, s, h, *self._rotor_terms(s))
        else:
            new = _rk4(self.derivative, s, h)
        qw, qx, qy, qz = new[6], new[7], new[8], new[9]
        # Back to unit norm: RK4 leaves |q|^2 = 1 + e with e of the order of the rounding, so
        # one Newton step for 1/sqrt (1.5 - |q|^2/2, error e^2) is the normalisation, exact to
        # rounding, without the square root and the division.
        k = 1.5 - 0.5 * (qw * qw + qx * qx + qy * qy + qz * qz)
        new[6], new[7], new[8], new[9] = qw * k, qx * k, qy * k, qz * k
        self._s = new
        self._stale = True
        self.time += h
        if self.config.ground and new[2] <= 0.0:
            self._touch_down()

    def advance(self, duration: float) -> None:
        """Advance by ``duration`` seconds: ``round(duration / physics_dt)`` steps (at least 1)."""
        for _ in range(max(1, round(duration / self.config.physics_dt))):
            self.step()

    # -- ground contact -------------------------------------------------------------------------
    def _lift_exceeds_weight(self) -> bool:
        s = self._s
        u1 = self.wrench(s[13], s[14], s[15], s[16])[0]
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        return u1 * (qw * qw - qx * qx - qy * qy + qz * qz) > self._m * self._g

    def _update_contact(self) -> None:
        s = self._s
        self._landed = (
            self.config.ground and s[2] <= 0.0 and s[5] <= 0.0 and not self._lift_exceeds_weight()
        )

    def _touch_down(self) -> None:
        s = self._s
        s[2] = 0.0
        if s[5] < 0.0:
            s[5] = 0.0  # inelastic impact
        self._update_contact()
        if self._landed:
            self._settle()

    def _settle(self) -> None:
        """Rest on the legs: level at the current yaw, no velocity, no roll or pitch rate."""
        x = self.state_values()
        self._level(x[8])
        s = self._s
        s[3] = s[4] = s[5] = 0.0
        s[10] = s[11] = 0.0
        x[0:6] = s[0:6]
        x[9], x[10] = 0.0, 0.0

    def _level(self, psi: float) -> None:
        """Set the attitude level at yaw ``psi`` (on the ground the yaw angle is integrated
        itself, eq 3 with ``phi = theta = 0``, and the quaternion follows it)."""
        self._s[6:10] = quaternion_from_euler(0.0, 0.0, psi)
        x = self._x
        x[6], x[7], x[8] = 0.0, 0.0, psi

    def _rest_step(self, h: float) -> None:
        """On the ground: only yaw (about the contact normal) and the motors evolve."""
        self._settle()
        s, x = self._s, self._x
        d = self.derivative(s)
        # Yaw: r' from eq 1 with p = q = 0, Euler rate psi' = r when level (eq 3).
        s[12] += h * d[12]
        x[11] = s[12]
        self._level(x[8] + h * s[12])
        for i in range(13, 17):
            s[i] += h * d[i]
            x[i - 1] = s[i]
        self.time += h
        self._update_contact()
