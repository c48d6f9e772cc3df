"""What an SQP engine is given and what it must do.

An engine solves, per sample, the allocation problem of ``rtalloc.core.engine.python_sqp``'s
docstring (eqs 4-17) for one vehicle, one set of bounds and one set of weights, fixed at
construction (:class:`SQPProblem`); only the yaw preference's heading changes between calls.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

from numpy.typing import ArrayLike

from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult
from rtalloc.core.sqp_settings import Engine, SQPSettings


@dataclass(frozen=True, slots=True)
class SQPProblem:
    """The per-vehicle data of the allocation problem, as plain floats.

    Attributes
    ----------
    mass, g, hover_thrust : float
        kg, m/s^2, N (eq 10; the level-hover safe output).
    lower, upper, rate : tuple of 4 floats
        Magnitude bounds and per-sample rate bounds of ``[phi, theta, psi, U1]`` (eqs 7-8).
    yaw : float or None
        Fixed yaw [rad] (scenario 1), or None: free inside its bounds (scenario 2).
    weights : tuple of 4 floats
        Absolute weights ``w`` of ``1/2 sum_j w_j (zeta_j - zeta0_j)^2``: the tie-break plus the
        rate smoothing.
    yaw_weight : float
        Absolute weight ``w_psi`` of ``1/2 w_psi (psi - yaw_target)^2`` (0: the paper's problem).
    """

    mass: float
    g: float
    hover_thrust: float
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    rate: tuple[float, ...]
    yaw: float | None
    weights: tuple[float, ...]
    yaw_weight: float

    @classmethod
    def build(
        cls,
        params: QuadParams,
        bounds: AllocationBounds,
        yaw: float | None,
        settings: SQPSettings,
        yaw_preference: float = 0.0,
        rate_smoothing: float = 0.0,
    ) -> SQPProblem:
        """The problem for a vehicle. The relative weights are scaled by the hover diagonal of
        ``J'J`` (``g^2`` for the angles, ``1/m^2`` for the thrust), so they are relative."""
        for label, value in (
            ("yaw_preference", yaw_preference),
            ("rate_smoothing", rate_smoothing),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{label} must be finite and >= 0, got {value!r}")
        g2 = params.g * params.g
        scale = (g2, g2, g2, 1.0 / params.mass**2)
        return cls(
            params.mass,
            params.g,
            params.hover_thrust,
            tuple(bounds.lower.tolist()),
            tuple(bounds.upper.tolist()),
            tuple(bounds.rate.tolist()),
            yaw,
            tuple((settings.tie_break + rate_smoothing) * v for v in scale),
            yaw_preference * g2,
        )


class SQPEngine(ABC):
    """One engine instance: one problem, its settings and its warm-start state."""

    #: Which engine this is.
    kind: Engine

    @abstractmethod
    def allocate(
        self, tau: ArrayLike, zeta_prev: ArrayLike, deadline: float | None, t0: float
    ) -> AllocationResult | None:
        """One allocation from ``zeta_prev``; ``deadline`` is absolute on the allocator's clock
        and ``t0`` the call's start on it. None for invalid input (not finite, or ``tau`` beyond
        :data:`~rtalloc.core.inputs.MAX_ACCELERATION`): the facade applies its policy. Wrong
        shapes or types raise ValueError."""

    @abstractmethod
    def reset(self) -> None:
        """Forget the warm starts (the remembered active set, the QP's iterate, the last
        answer)."""

    @abstractmethod
    def set_yaw_target(self, yaw_target: float) -> None:
        """The yaw preference's heading [rad] (finite: checked by the facade)."""
