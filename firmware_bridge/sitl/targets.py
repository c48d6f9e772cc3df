"""SET_ATTITUDE_TARGET as the SITL peer receives it: validation, rate integration, tilt limit."""

from __future__ import annotations

import math
from typing import Any

from firmware_bridge import frames


class AttitudeTargetInput:
    """The last accepted attitude target, in the paper's frame.

    A non-unit quaternion (off by more than 1e-3) or non-finite rates or thrust reject the
    message (counted in ``rejected``); the previous target stays.
    """

    def __init__(self) -> None:
        #: World-frame Euler angles [rad].
        self.angles: tuple[float, float, float] = (0.0, 0.0, 0.0)
        #: Body rates (FLU) [rad/s] when the target gives rates instead of an attitude.
        self.rates: tuple[float, float, float] | None = None
        #: Normalised thrust 0..1.
        self.thrust = 0.0
        #: Peer time [s] of the last accepted target (-inf: none yet).
        self.time = -math.inf
        self.mask = 0
        self.received = 0
        self.rejected = 0

    def accept(self, msg: Any, now: float) -> bool:
        """Take a SET_ATTITUDE_TARGET received at ``now``; False (counted) if rejected."""
        mask = int(msg.type_mask)
        q = list(msg.q)
        self.rates = None
        if not mask & frames.IGNORE_ATTITUDE:
            n = math.sqrt(sum(v * v for v in q))
            if not (math.isfinite(n) and abs(n - 1.0) <= 1e-3):
                self.rejected += 1
                return False
            self.angles = frames.world_euler_from_ned_quaternion(q)
        elif (mask & frames.IGNORE_BODY_RATES) != frames.IGNORE_BODY_RATES:
            # Rates only: integrated into the attitude reference each period (FRD -> FLU).
            rates = (msg.body_roll_rate, -msg.body_pitch_rate, -msg.body_yaw_rate)
            if not all(math.isfinite(v) for v in rates):
                self.rejected += 1
                return False
            self.rates = rates
        if not mask & frames.IGNORE_THRUST:
            thrust = float(msg.thrust)
            if not math.isfinite(thrust):
                self.rejected += 1
                return False
            self.thrust = min(max(thrust, 0.0), 1.0)
        self.mask = mask
        self.time = now
        self.received += 1
        return True

    def advance(
        self, dt: float, rate_limits: tuple[float, float, float], tilt_limit: float
    ) -> tuple[float, float, float]:
        """The attitude to fly this period: a rate target integrated over ``dt`` within the
        autopilot's rate limits, then the autopilot's tilt limit (which also keeps an
        integrated rate target bounded)."""
        if self.rates is not None:
            a, w, lim = self.angles, self.rates, rate_limits
            self.angles = (
                a[0] + min(max(w[0], -lim[0]), lim[0]) * dt,
                a[1] + min(max(w[1], -lim[1]), lim[1]) * dt,
                a[2] + min(max(w[2], -lim[2]), lim[2]) * dt,
            )
        self.angles = limit_tilt(self.angles, tilt_limit)
        return self.angles


def limit_tilt(angles: tuple[float, ...], limit: float) -> tuple[float, float, float]:
    """Roll and pitch scaled down together so that the tilt ``acos(cos phi cos theta)`` stays
    within ``limit``; yaw unchanged."""
    phi, theta, psi = angles[0], angles[1], angles[2]
    tilt = math.acos(min(1.0, math.cos(phi) * math.cos(theta)))
    if tilt <= limit:
        return phi, theta, psi
    k = limit / tilt
    for _ in range(3):  # the scaled tilt is a little below k * tilt; refine
        t = math.acos(min(1.0, math.cos(k * phi) * math.cos(k * theta)))
        if t <= 0.0:
            break
        k *= limit / t
    k = min(k, 1.0)
    return k * phi, k * theta, psi
