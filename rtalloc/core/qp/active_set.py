"""Exact solution of a small box QP on a guessed active set, verified by its KKT conditions.

For ``min 1/2 x'Px + q'x  s.t.  l <= x <= u`` with ``P`` positive definite, fix each component
of the guess ``side`` at its bound (-1 lower, +1 upper, 0 free) and solve the free ones from
``P_FF x_F = -(q_F + P_FA x_A)``. The result is the QP's unique solution exactly when it is a KKT
point: the free components inside the box, and every fixed component's gradient pointing out of
the box (a multiplier of the right sign). Used by the OSQP back end to polish its ADMM answer and
by the SQP to reuse the previous step's active set before calling a QP solver at all.
"""

from __future__ import annotations

import math

from rtalloc.core.small_linalg import solve_spd, solve_spd_principal4


def solve_on_active_set(
    P: list[list[float]],
    q: list[float],
    l: list[float],  # noqa: E741
    u: list[float],
    side: list[int],
    tol: float,
) -> tuple[list[float], list[float]] | None:
    """``(x, y)`` solving the box QP with the bounds in ``side`` active, or ``None`` if that
    guess is not the solution (to ``tol``). ``y = -(P x + q)`` on active bounds, 0 elsewhere.
    A component with ``l == u`` is an equality: any multiplier sign is accepted."""
    n = len(q)
    x = _on_active_set(P, q, l, u, side, tol)
    if x is None:
        return None
    y = [0.0] * n
    for i in range(n):
        if side[i] == 0:
            continue
        grad = _row_dot(P[i], x) + q[i]
        # At a lower bound the objective must not decrease inwards (grad >= 0), at an upper
        # bound not decrease outwards (grad <= 0).
        if l[i] != u[i] and side[i] * grad > tol * (1.0 + abs(q[i])):
            return None
        y[i] = -grad
    return x, y


def solve_on_active_set4(
    H: list[float],
    q: list[float],
    l: list[float],  # noqa: E741
    u: list[float],
    side: list[int],
    tol: float,
) -> tuple[list[float], list[float]] | None:
    """:func:`solve_on_active_set` for 4 variables with ``H`` row-major flat (the SQP's hot
    path): the same operations in the same order, without building rows or the free block."""
    s0, s1, s2, s3 = side
    x = [
        l[0] if s0 < 0 else (u[0] if s0 > 0 else 0.0),
        l[1] if s1 < 0 else (u[1] if s1 > 0 else 0.0),
        l[2] if s2 < 0 else (u[2] if s2 > 0 else 0.0),
        l[3] if s3 < 0 else (u[3] if s3 > 0 else 0.0),
    ]
    free, fixed = _PARTITIONS[(s0 != 0) | (s1 != 0) << 1 | (s2 != 0) << 2 | (s3 != 0) << 3]
    if free:
        rhs = []
        for i in free:
            acc = 0.0
            k = 4 * i
            for j in fixed:
                acc += H[k + j] * x[j]
            rhs.append(-(q[i] + acc))
        sol = solve_spd_principal4(H, free, rhs)
        if sol is None:
            return None
        for i, v in zip(free, sol, strict=True):
            if not (l[i] - tol <= v <= u[i] + tol):  # also rejects NaN
                return None
            x[i] = v
    y = [0.0, 0.0, 0.0, 0.0]
    x0, x1, x2, x3 = x
    for i in fixed:
        k = 4 * i
        grad = 0.0 + H[k] * x0 + H[k + 1] * x1 + H[k + 2] * x2 + H[k + 3] * x3 + q[i]
        if l[i] != u[i] and side[i] * grad > tol * (1.0 + abs(q[i])):
            return None
        y[i] = -grad
    return x, y


#: (free indices, fixed indices) of a 4-variable active set, by its bitmask of fixed components.
_PARTITIONS = tuple(
    (
        tuple(i for i in range(4) if not mask >> i & 1),
        tuple(i for i in range(4) if mask >> i & 1),
    )
    for mask in range(16)
)


def active_set_iteration(
    P: list[list[float]],
    q: list[float],
    l: list[float],  # noqa: E741
    u: list[float],
    side: list[int],
    tol: float,
    max_iterations: int,
) -> tuple[list[float], list[int]] | None:
    """The box QP by a primal-dual active-set iteration from the guess ``side``.

    Each pass solves the QP on the current active set (free components from their linear
    system, the others at their bounds), frees every bound whose multiplier has the wrong sign
    and fixes every free component that left the box at the bound it crossed. When a pass
    changes nothing, the point satisfies exactly the KKT conditions :func:`solve_on_active_set`
    checks (to ``tol``), so it is the QP's unique solution: ``(x, side)``. ``None`` after
    ``max_iterations`` passes (the iteration can cycle on hard problems) or when a free block is
    not positive definite. Components with ``l == u`` stay fixed.
    """
    n = len(q)
    side = [-1 if l[i] == u[i] else side[i] for i in range(n)]
    for _ in range(max_iterations):
        x = _on_active_set(P, q, l, u, side, math.inf)
        if x is None:
            return None
        new = side[:]
        for i in range(n):
            if l[i] == u[i]:
                continue
            if side[i] == 0:
                if not x[i] >= l[i] - tol:  # NaN also leaves the free set
                    new[i] = -1
                elif x[i] > u[i] + tol:
                    new[i] = 1
            else:
                grad = _row_dot(P[i], x) + q[i]
                if side[i] * grad > tol * (1.0 + abs(q[i])):
                    new[i] = 0  # the bound pulls inwards: free it
        if new == side:
            return [min(max(x[i], l[i]), u[i]) for i in range(n)], side
        side = new
    return None


def _row_dot(row: list[float], x: list[float]) -> float:
    acc = 0.0
    for a, b in zip(row, x, strict=True):
        acc += a * b
    return acc


def _on_active_set(
    P: list[list[float]],
    q: list[float],
    l: list[float],  # noqa: E741
    u: list[float],
    side: list[int],
    tol: float,
) -> list[float] | None:
    """The QP's minimiser with the bounds in ``side`` held (free components from their linear
    system); ``None`` when the free block is not positive definite or a free component lies
    more than ``tol`` outside its bounds (``inf``: no check)."""
    n = len(q)
    x = [l[i] if side[i] < 0 else (u[i] if side[i] > 0 else 0.0) for i in range(n)]
    free = [i for i in range(n) if side[i] == 0]
    if not free:
        return x
    fixed = [j for j in range(n) if side[j] != 0]
    rhs = []
    for i in free:
        Pi, acc = P[i], 0.0
        for j in fixed:
            acc += Pi[j] * x[j]
        rhs.append(-(q[i] + acc))
    sol = solve_spd([[P[i][j] for j in free] for i in free], rhs)
    if sol is None:
        return None
    for i, v in zip(free, sol, strict=True):
        if not (l[i] - tol <= v <= u[i] + tol) and tol != math.inf:  # also rejects NaN
            return None
        x[i] = v
    return x
