"""Trajectories that leave the flight envelope of Table II on purpose, by a chosen demand.

Every one takes off to :data:`ALTITUDE`, flies one manoeuvre whose peak demand is the case's
``demand``, then hovers for :data:`RECOVERY` seconds (the recovery after saturation is part of
what is measured). The demand is the quantity the bounds limit:

* ``straight``: a rest-to-rest leg along the x axis (pitch only at the paper's yaw), with peak
  horizontal acceleration ``g tan(demand)``, ``demand`` the demanded tilt [deg] (Table II
  allows 14 deg);
* ``diagonal``: the same along 45 deg (roll and pitch both reach the bound);
* ``climb``: a rest-to-rest climb whose peak vertical acceleration makes the demanded thrust
  ``demand`` times Table II's 20 N while accelerating, and less than zero (the lower bound)
  while braking once ``demand`` exceeds ``2 m g / 20 N`` (0.64);
* ``turn``: one horizontal loop of radius :data:`TURN_RADIUS` at the speed whose largest
  horizontal acceleration (centripetal, and tangential while speeding up) demands a tilt of
  ``demand`` [deg] (the direction sweeps through every heading, so free yaw can turn the box
  toward it).

``direction`` (rad) rotates the manoeuvre about the vertical (0 for the shapes above).
"""

from __future__ import annotations

import math

import numpy as np

from rtalloc.core.params import QuadParams
from rtalloc.sim.trajectory import Circle, Hold, Line, PiecewiseTrajectory

#: Hover height of the manoeuvres [m].
ALTITUDE = 3.0
#: Hover after the manoeuvre [s].
RECOVERY = 4.0
#: Radius of the turn [m].
TURN_RADIUS = 5.0
#: Duration and blend time of a leg [s] (peak acceleration = length / 4.5 s^2).
LEG_TIME, LEG_BLEND = 6.0, 1.5
#: Table II's largest thrust [N] (the climb's demand is relative to it).
THRUST_MAX = 20.0

SHAPES = ("straight", "diagonal", "climb", "turn")


def _leg_length(peak_acceleration: float) -> float:
    # SmoothProfile: peak = 1.5 v_c / Tb with v_c = L / (T - Tb).
    return peak_acceleration * (LEG_TIME - LEG_BLEND) * LEG_BLEND / 1.5


def _turn_speed(peak: float, blend: float) -> float:
    """The cruise speed of the turn whose largest horizontal acceleration (centripetal plus
    the blend's tangential one, :class:`~rtalloc.sim.trajectory.SmoothProfile`) is ``peak``."""
    u = np.linspace(0.0, 1.0, 401)

    def largest(v: float) -> float:
        tangential = 6.0 * v * u * (1.0 - u) / blend
        speed = v * (3.0 - 2.0 * u) * u * u
        return float(np.max(np.hypot(tangential, speed * speed / TURN_RADIUS)))

    lo, hi = 0.0, math.sqrt(peak * TURN_RADIUS)  # the cruise alone reaches peak at hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if largest(mid) < peak else (lo, mid)
    return lo


def envelope_trajectory(
    shape: str, demand: float, direction: float = 0.0, params: QuadParams | None = None
) -> PiecewiseTrajectory:
    """The manoeuvre ``shape`` at ``demand`` (module docstring); ``ValueError`` otherwise."""
    p = params or QuadParams()
    if shape not in SHAPES:
        raise ValueError(f"unknown envelope shape {shape!r}; choose from {list(SHAPES)}")
    if not (math.isfinite(demand) and demand > 0.0):
        raise ValueError(f"envelope demand must be finite and > 0, got {demand!r}")
    if shape != "climb" and not demand < 80.0:
        raise ValueError(f"a demanded tilt must lie below 80 deg, got {demand!r}")
    ground, top = (0.0, 0.0, 0.0), (0.0, 0.0, ALTITUDE)
    segments: list[Hold | Line | Circle] = [
        Hold(ground, 1.0),
        Line(ground, top, 5.0, 1.5),
        Hold(top, 1.0),
    ]
    if shape in ("straight", "diagonal"):
        heading = direction + (0.25 * math.pi if shape == "diagonal" else 0.0)
        length = _leg_length(p.g * math.tan(math.radians(demand)))
        end = (length * math.cos(heading), length * math.sin(heading), ALTITUDE)
        segments += [Line(top, end, LEG_TIME, LEG_BLEND), Hold(end, RECOVERY)]
    elif shape == "climb":
        accel = max(demand * THRUST_MAX / p.mass - p.g, 0.1)
        end = (0.0, 0.0, ALTITUDE + _leg_length(accel))
        segments += [Line(top, end, LEG_TIME, LEG_BLEND), Hold(end, RECOVERY)]
    else:
        blend = 2.0
        speed = _turn_speed(p.g * math.tan(math.radians(demand)), blend)
        loop = 2.0 * math.pi * TURN_RADIUS
        centre = (TURN_RADIUS * math.cos(direction), TURN_RADIUS * math.sin(direction), ALTITUDE)
        start = direction + math.pi  # the loop starts and ends at ``top``
        segments += [
            Circle(centre, TURN_RADIUS, start, 2.0 * math.pi, loop / speed + blend, blend),
            Hold(top, RECOVERY),
        ]
    return PiecewiseTrajectory(ground, segments)
