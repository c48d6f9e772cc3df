"""Physical parameters of the quadrotor (eqs 1-2 of the paper).

The defaults are those of the OS4 quadrotor of EPFL's Autonomous Systems Lab, as published by
S. Bouabdallah and R. Siegwart ("Full control of a quadrotor", IROS 2007, and Bouabdallah's
PhD thesis "Design and control of quadrotors with application to autonomous flying", EPFL 2007),
which the paper cites for its dynamics ([23]). Hover thrust is ``m g = 6.38 N``, well inside
Table II's U1 range of 0-20 N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class QuadParams:
    """Rigid-body and rotor parameters of a "+"-configuration quadrotor.

    Attributes
    ----------
    mass : float
        Vehicle mass ``m`` [kg].
    g : float
        Gravitational acceleration [m/s^2].
    arm_length : float
        Rotor arm ``l``: distance from the centre of mass to a rotor axis [m].
    thrust_factor : float
        ``b`` in eq 2: rotor thrust is ``b * omega^2`` [N s^2].
    drag_factor : float
        ``d`` in eq 2: rotor drag torque is ``d * omega^2`` [N m s^2].
    Ixx, Iyy, Izz : float
        Principal moments of inertia of the body [kg m^2].
    rotor_inertia : float
        ``J_r``, inertia of one rotor about its spin axis [kg m^2] (gyroscopic term of eq 1).
    rotor_speed_min, rotor_speed_max : float
        Motor speed limits [rad/s]. OS4's sources give no maximum; 400 rad/s is chosen here so
        that the maximum collective thrust ``4 b omega_max^2 = 20.03 N`` matches Table II's
        U1 upper bound.
    """

    mass: float = 0.65
    g: float = 9.81
    arm_length: float = 0.23
    thrust_factor: float = 3.13e-5
    drag_factor: float = 7.5e-7
    Ixx: float = 7.5e-3
    Iyy: float = 7.5e-3
    Izz: float = 1.3e-2
    rotor_inertia: float = 6.0e-5
    rotor_speed_min: float = 0.0
    rotor_speed_max: float = 400.0

    def __post_init__(self) -> None:
        positive = {
            "mass": self.mass,
            "g": self.g,
            "arm_length": self.arm_length,
            "thrust_factor": self.thrust_factor,
            "drag_factor": self.drag_factor,
            "Ixx": self.Ixx,
            "Iyy": self.Iyy,
            "Izz": self.Izz,
            "rotor_speed_max": self.rotor_speed_max,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"QuadParams.{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.rotor_inertia) and self.rotor_inertia >= 0.0):
            raise ValueError(f"QuadParams.rotor_inertia must be >= 0, got {self.rotor_inertia!r}")
        if not (0.0 <= self.rotor_speed_min < self.rotor_speed_max):
            raise ValueError(
                "QuadParams needs 0 <= rotor_speed_min < rotor_speed_max, got "
                f"{self.rotor_speed_min!r}, {self.rotor_speed_max!r}"
            )

    @property
    def hover_thrust(self) -> float:
        """Collective thrust that balances gravity, ``m g`` [N]."""
        return self.mass * self.g

    @property
    def max_thrust(self) -> float:
        """Collective thrust at the maximum rotor speed, ``4 b omega_max^2`` [N]."""
        return 4.0 * self.thrust_factor * self.rotor_speed_max**2

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed at hover, ``sqrt(m g / (4 b))`` [rad/s]."""
        return math.sqrt(self.hover_thrust / (4.0 * self.thrust_factor))
