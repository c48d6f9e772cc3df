"""Frame conventions at the MAVLink boundary: the only place NED/FRD meets the paper's frame.

MAVLink uses a local NED world frame (x north, y east, z down) and FRD body axes. rtalloc uses
the paper's frame with world z up (eqs 1 and 10). The paper frame here is **NWU** (x north,
y west, z up) with **FLU** body axes: both are NED/FRD turned half a turn about x, ``C =
diag(1, -1, -1)``, so

* positions, velocities, accelerations: ``(x, y, z)_NWU = (x, -y, -z)_NED``;
* attitude: ``R_NWU = C R_NED C``, which for ZYX Euler angles is ``(phi, -theta, -psi)``, and for
  quaternions ``(w, x, y, z) -> (w, x, -y, -z)``;
* collective thrust: U1 along body +z (FLU) is along -z in FRD, as MAVLink's thrust expects.

:class:`ThrustModel` maps rtalloc's U1 [N] to MAVLink's normalised thrust 0..1 and back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as _mavlink2

from rtalloc.core.rotation import quaternion_from_euler

#: SET_ATTITUDE_TARGET / ATTITUDE_TARGET type_mask: the three body rates ignored, i.e.
#: attitude and thrust used (the dialect's ATTITUDE_TARGET_TYPEMASK_* bits).
IGNORE_BODY_RATES = (
    _mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | _mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | _mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
IGNORE_THRUST = _mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
IGNORE_ATTITUDE = _mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def ned_to_world(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A NED vector in the paper's NWU frame."""
    return x, -y, -z


def world_to_ned(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A paper-frame (NWU) vector in NED (the map is its own inverse)."""
    return x, -y, -z


def euler_ned_to_world(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """ZYX Euler angles of FRD-in-NED to the paper's ``(phi, theta, psi)`` (FLU-in-NWU)."""
    return roll, -pitch, -yaw


def euler_world_to_ned(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """The paper's ``(phi, theta, psi)`` to ZYX Euler angles of FRD-in-NED."""
    return phi, -theta, -psi


def yaw_world_to_ned(psi: float) -> float:
    """The paper's heading ``psi`` (about z up) as a NED yaw (about z down)."""
    return -psi


def euler_from_quaternion(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles ``(roll, pitch, yaw)`` of a quaternion (normalised first)."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError("quaternion must be finite and non-zero")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def attitude_quaternion_ned(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """SET_ATTITUDE_TARGET's ``q`` (FRD to NED, unit) for paper-frame reference angles."""
    return quaternion_from_euler(*euler_world_to_ned(phi, theta, psi))


def world_euler_from_ned_quaternion(
    q: tuple[float, ...] | list[float],
) -> tuple[float, float, float]:
    """Paper-frame ``(phi, theta, psi)`` from an FRD-to-NED quaternion ``(w, x, y, z)``."""
    return euler_ned_to_world(*euler_from_quaternion(q[0], q[1], q[2], q[3]))


@dataclass(frozen=True, slots=True)
class ThrustModel:
    """Normalised thrust ``T`` (0..1) to collective thrust ``U1`` [N]: linear through hover,
    ``U1 = hover_thrust_N * T / hover_fraction``, saturating at ``T = 1``.

    ``hover_fraction`` is the autopilot's hover throttle (PX4 ``MPC_THR_HOVER``, ArduPilot
    ``MOT_THST_HOVER``); the bridge reads it from the vehicle, the SITL peer publishes it.
    """

    hover_thrust_N: float
    hover_fraction: float

    def __post_init__(self) -> None:
        if not (self.hover_thrust_N > 0.0 and math.isfinite(self.hover_thrust_N)):
            raise ValueError(f"hover_thrust_N must be > 0, got {self.hover_thrust_N!r}")
        if not (0.0 < self.hover_fraction < 1.0):
            raise ValueError(f"hover_fraction must lie in (0, 1), got {self.hover_fraction!r}")

    @property
    def max_thrust_N(self) -> float:
        return self.hover_thrust_N / self.hover_fraction

    def to_normalised(self, u1: float) -> float:
        """``T`` for ``U1`` [N], clipped to [0, 1]; NaN gives 0 (never sent as NaN)."""
        t = u1 / self.max_thrust_N
        if not t > 0.0:  # also NaN
            return 0.0
        return 1.0 if t > 1.0 else t

    def to_newton(self, thrust: float) -> float:
        """``U1`` [N] for ``T``, clipped to [0, 1]; NaN gives 0."""
        if not thrust > 0.0:
            return 0.0
        return self.max_thrust_N * (1.0 if thrust > 1.0 else thrust)
