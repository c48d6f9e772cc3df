"""Dense linear algebra for 4x4 and smaller symmetric systems on plain Python floats.

For matrices this small, numpy's per-call overhead (argument checks, dispatch; ~10 us for
``np.linalg.cholesky`` on a 4x4 here) is larger than the arithmetic, so the SQP hot path
uses these unrolled or tiny-loop versions instead.
"""

from __future__ import annotations

import math


def cholesky4(H: list[float]) -> list[float] | None:
    """Cholesky factor of a symmetric row-major 4x4 ``H`` (only its lower triangle is read), as
    the 10 entries ``l00 l10 l11 l20 l21 l22 l30 l31 l32 l33``; ``None`` if ``H`` is not
    positive definite. Unrolled plain floats: several times cheaper than numpy for 4x4."""
    a = H[0]
    if not a > 0.0:  # also catches NaN
        return None
    l00 = math.sqrt(a)
    l10 = H[4] / l00
    l20 = H[8] / l00
    l30 = H[12] / l00
    a = H[5] - l10 * l10
    if not a > 0.0:
        return None
    l11 = math.sqrt(a)
    l21 = (H[9] - l20 * l10) / l11
    l31 = (H[13] - l30 * l10) / l11
    a = H[10] - l20 * l20 - l21 * l21
    if not a > 0.0:
        return None
    l22 = math.sqrt(a)
    l32 = (H[14] - l30 * l20 - l31 * l21) / l22
    a = H[15] - l30 * l30 - l31 * l31 - l32 * l32
    if not a > 0.0:
        return None
    return [l00, l10, l11, l20, l21, l22, l30, l31, l32, math.sqrt(a)]


def cholesky4_solve(L: list[float], b: list[float]) -> list[float]:
    """Solve ``L L' x = b`` for the factor returned by :func:`cholesky4`."""
    l00, l10, l11, l20, l21, l22, l30, l31, l32, l33 = L
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    y3 = (b[3] - l30 * y0 - l31 * y1 - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = (y1 - l21 * x2 - l31 * x3) / l11
    x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3) / l00
    return [x0, x1, x2, x3]


def solve_spd(A: list[list[float]], b: list[float]) -> list[float] | None:
    """Solve ``A x = b`` for a small symmetric positive definite ``A`` (list of rows) by
    Cholesky; ``None`` if ``A`` is not positive definite."""
    n = len(b)
    if n == 4:
        L4 = cholesky4([v for row in A for v in row])
        return None if L4 is None else cholesky4_solve(L4, b)
    if n < 4:
        flat = [0.0] * 16
        for i in range(n):
            for j in range(i + 1):
                flat[4 * i + j] = A[i][j]
        return solve_spd_principal4(flat, _LEADING[n], b)
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        Li = L[i]
        for j in range(i + 1):
            Lj = L[j]
            acc = A[i][j]
            for k in range(j):
                acc -= Li[k] * Lj[k]
            if i == j:
                if not acc > 0.0:  # also catches NaN
                    return None
                Li[i] = math.sqrt(acc)
            else:
                Li[j] = acc / Lj[j]
    y = [0.0] * n
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i][k] * y[k]
        y[i] = acc / L[i][i]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= L[k][i] * x[k]
        x[i] = acc / L[i][i]
    return x


def solve_spd_principal4(
    H: list[float], idx: tuple[int, ...], b: list[float]
) -> list[float] | None:
    """Solve ``H[idx, idx] x = b`` for the principal block of a symmetric row-major 4x4 ``H``
    (``idx`` ascending, 1 to 4 indices): :func:`solve_spd` on that block, the same operations in
    the same order, without building the block (the SQP's active-set solves run this on every
    saturated step). ``None`` if the block is not positive definite."""
    n = len(idx)
    if n == 4:
        L4 = cholesky4(H)
        return None if L4 is None else cholesky4_solve(L4, b)
    i0 = idx[0]
    a = H[5 * i0]
    if not a > 0.0:  # also catches NaN
        return None
    l00 = math.sqrt(a)
    if n == 1:
        return [b[0] / l00 / l00]
    i1 = idx[1]
    r1 = 4 * i1
    l10 = H[r1 + i0] / l00
    a = H[r1 + i1] - l10 * l10
    if not a > 0.0:
        return None
    l11 = math.sqrt(a)
    if n == 2:
        y0 = b[0] / l00
        y1 = (b[1] - l10 * y0) / l11
        x1 = y1 / l11
        return [(y0 - l10 * x1) / l00, x1]
    r2 = 4 * idx[2]
    l20 = H[r2 + i0] / l00
    l21 = (H[r2 + i1] - l20 * l10) / l11
    a = H[r2 + idx[2]] - l20 * l20 - l21 * l21
    if not a > 0.0:
        return None
    l22 = math.sqrt(a)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    return [(y0 - l10 * x1 - l20 * x2) / l00, x1, x2]


#: The leading indices ``(0, ..., n-1)`` of a principal block, by ``n``.
_LEADING = ((), (0,), (0, 1), (0, 1, 2))
