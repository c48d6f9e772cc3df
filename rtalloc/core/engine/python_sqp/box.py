"""The box ``lo <= zeta <= hi`` of one sample (eqs 7-8) on 4 plain floats: the projection onto
it and the bounds that hold. Unrolled: these run several times per SQP iteration."""

from __future__ import annotations


def clip4(x: list[float], lo: list[float], hi: list[float]) -> list[float]:
    """``[min(max(x_j, lo_j), hi_j)]`` for 4 floats, unrolled with the builtins' semantics."""
    x0, x1, x2, x3 = x
    a0, a1, a2, a3 = lo
    b0, b1, b2, b3 = hi
    m0 = a0 if a0 > x0 else x0
    m1 = a1 if a1 > x1 else x1
    m2 = a2 if a2 > x2 else x2
    m3 = a3 if a3 > x3 else x3
    return [
        b0 if b0 < m0 else m0,
        b1 if b1 < m1 else m1,
        b2 if b2 < m2 else m2,
        b3 if b3 < m3 else m3,
    ]


def binding_sides(z: list[float], grad: list[float], lo: list[float], hi: list[float]) -> list[int]:
    """The bounds that hold at ``z``: -1 at a lower bound the gradient pushes against (it
    points into the box), +1 likewise at an upper bound, 0 elsewhere."""
    z0, z1, z2, z3 = z
    g0, g1, g2, g3 = grad
    return [
        -1 if (z0 <= lo[0] and g0 > 0.0) else (1 if (z0 >= hi[0] and g0 < 0.0) else 0),
        -1 if (z1 <= lo[1] and g1 > 0.0) else (1 if (z1 >= hi[1] and g1 < 0.0) else 0),
        -1 if (z2 <= lo[2] and g2 > 0.0) else (1 if (z2 >= hi[2] and g2 < 0.0) else 0),
        -1 if (z3 <= lo[3] and g3 > 0.0) else (1 if (z3 >= hi[3] and g3 < 0.0) else 0),
    ]


def largest_change(z: list[float], z_new: list[float]) -> float:
    """``||z_new - z||_inf`` for 4 floats (the step length of the step-tolerance rule)."""
    return max(
        abs(z_new[0] - z[0]), abs(z_new[1] - z[1]), abs(z_new[2] - z[2]), abs(z_new[3] - z[3])
    )
