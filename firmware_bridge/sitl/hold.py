"""The SITL peer's own flight modes: position hold, take-off and land, and climb-rate thrust.

Like an autopilot's position controller: rtalloc's position PID with a bounded horizontal
demand, never more downward acceleration than a reduced thrust gives (no flipping over to push
down), the closed-form allocation at the captured yaw and a tilt limit.
"""

from __future__ import annotations

import math

from rtalloc.core.analytic import ClosedFormAllocator
from rtalloc.core.params import QuadParams
from rtalloc.sim.control import PositionController, default_position_gains

#: Tilt limit of the autopilot's own position hold [rad].
HOLD_TILT = math.radians(20.0)
#: Horizontal acceleration limit of the autopilot's own position hold [m/s^2].
HOLD_ACCEL = 3.0
#: Descent speed of the land mode [m/s].
LAND_SPEED = 0.7


class PositionHold:
    """Hold a point (hover, take-off target) or descend to land."""

    def __init__(self, params: QuadParams, period: float) -> None:
        self.params = params
        self.position = PositionController(default_position_gains(), period)
        self.allocator = ClosedFormAllocator(params, 0.0)
        self.point: tuple[float, float, float] | None = None
        self._land_start: tuple[float, float] | None = None

    def capture(self, x: list[float]) -> None:
        """Hold where the vehicle is, at its current yaw (on entering a mode or arming)."""
        self.point = (x[0], x[1], x[2])
        self.allocator = ClosedFormAllocator(self.params, x[8])
        self.position.reset()
        self._land_start = None

    def take_off(self, x: list[float], altitude: float) -> None:
        self.point = (x[0], x[1], altitude)

    def references(
        self, now: float, x: list[float], landing: bool
    ) -> tuple[tuple[float, float, float], float]:
        """Attitude and thrust references ``((phi, theta, psi), U1)`` for this period."""
        if self.point is None:
            self.point = (x[0], x[1], x[2])
        hx, hy, hz = self.point
        vz_ref = 0.0
        if landing:
            if self._land_start is None:
                self._land_start = (now, x[2])
            t0, z0 = self._land_start
            hz = max(z0 - LAND_SPEED * (now - t0), -0.5)  # a little below ground: firm touchdown
            vz_ref = -LAND_SPEED if hz > 0.0 else 0.0
        ref = (hx, hy, hz, 0.0, 0.0, vz_ref, 0.0, 0.0, 0.0)
        ax, ay, az = self.position.update(ref, x[0:3], x[3:6])
        h = math.hypot(ax, ay)
        if h > HOLD_ACCEL:
            ax, ay = ax * HOLD_ACCEL / h, ay * HOLD_ACCEL / h
        az = min(max(az, -0.7 * self.params.g), 2.0 * HOLD_ACCEL)
        phi, theta, psi, u1 = self.allocator.allocate((ax, ay, az)).zeta.tolist()
        lim = HOLD_TILT
        return (min(max(phi, -lim), lim), min(max(theta, -lim), lim), psi), u1


def climb_rate_thrust(
    params: QuadParams,
    thrust: float,
    vz: float,
    angles: tuple[float, ...],
    speed_up: float,
    speed_down: float,
) -> float:
    """ArduPilot's default thrust semantics as a thrust [N]: 0.5 holds altitude, 1.0 climbs at
    ``speed_up``, 0.0 sinks at ``speed_down`` [m/s]; ``vz`` is the vertical speed (z up)."""
    d = 2.0 * (thrust - 0.5)
    vz_des = d * (speed_up if d > 0 else speed_down)
    tilt = max(math.cos(angles[0]) * math.cos(angles[1]), 0.5)
    return params.mass * (params.g + 2.0 * (vz_des - vz)) / tilt
