"""Attitude conversions shared by the plant (the paper's z-up frame) and the MAVLink boundary
(NED/FRD): both use ZYX Euler angles, ``R = Rz(c) Ry(b) Rx(a)``."""

from __future__ import annotations

import math


def quaternion_from_euler(a: float, b: float, c: float) -> tuple[float, float, float, float]:
    """The unit quaternion ``(w, x, y, z)`` of ``R = Rz(c) Ry(b) Rx(a)``.

    ``(a, b, c)`` is the paper's ``(phi, theta, psi)`` in its z-up frame, or roll, pitch and yaw
    of FRD in NED: the formula is the same, only the frames differ.
    """
    ca, sa = math.cos(0.5 * a), math.sin(0.5 * a)
    cb, sb = math.cos(0.5 * b), math.sin(0.5 * b)
    cc, sc = math.cos(0.5 * c), math.sin(0.5 * c)
    return (
        ca * cb * cc + sa * sb * sc,
        sa * cb * cc - ca * sb * sc,
        ca * sb * cc + sa * cb * sc,
        ca * cb * sc - sa * sb * cc,
    )
