"""Where one sample's SQP iteration stands (shared by the engine's steps)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(slots=True)
class SampleRun:
    """The current iterate, its residual terms ``sj`` (see
    :meth:`~rtalloc.core.engine.python_sqp.objective.Objective.evaluate`; empty: not
    evaluated), its optimality measure and the counters of the result."""

    z: list[float]
    optimality: float
    sj: tuple[float, ...] = ()
    nfev: int = 0
    iterations: int = 0
    qp_iterations: int = 0
    qp_failures: int = 0

    @property
    def residual(self) -> float:
        """``||tau - B(zeta)||`` at the current iterate (inf when not evaluated)."""
        if not self.sj:
            return math.inf
        s1, s2, s3 = self.sj[0], self.sj[1], self.sj[2]
        return math.sqrt(s1 * s1 + s2 * s2 + s3 * s3)
