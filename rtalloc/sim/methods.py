"""The methods that fly in the paper's scenarios, in one registry.

A :class:`MethodSpec` says everything the rest of the code needs to know about a method: its
name (the key in outputs), the scenario that flies it, whether its yaw is fixed, how to build its
allocator, and how to draw it. :mod:`rtalloc.sim.scenarios`, :mod:`rtalloc.sim.figures`, the
real-time run and the command line all read :data:`METHODS`; a new method is one entry here.

* ``fixed-yaw`` (scenario 1): yaw fixed at 3.5 deg; the closed form (eqs 22-24), the same angles
  saturated to Table II afterwards (the practice the paper argues against), the PX4-style
  tilt limit (:mod:`rtalloc.core.tilt_limited`: the baseline an autopilot user flies), and SQP
  with Table II on roll, pitch and thrust.
* ``bounded-yaw`` (scenario 2): SQP with every reference bounded by Table II, yaw free inside
  its bounds: the paper's problem (``sqp-bounded-yaw``), and its practical variant
  ``sqp-yaw-return``, whose yaw is pulled back to the desired heading with the weight
  :data:`YAW_RETURN_WEIGHT` (README, "The paper's claims, measured": the same tracking within
  0.3 mm, an eighth of the yaw excursion).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.analytic import ClosedFormAllocator, SaturatedClosedFormAllocator
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp import Engine, SQPAllocator, SQPSettings
from rtalloc.core.sqp_settings import YAW_RETURN_WEIGHT
from rtalloc.core.tilt_limited import TiltLimitedAllocator

#: The paper's fixed yaw of scenario 1 [rad].
PAPER_FIXED_YAW = math.radians(3.5)


@dataclass(frozen=True)
class SQPOptions:
    """How the SQP methods run and which problem options they add (the closed forms ignore
    this): the engine (see :class:`~rtalloc.core.sqp.SQPAllocator`), the yaw preference and
    the rate smoothing (0: the paper's problem)."""

    engine: Engine | str = Engine.AUTO
    yaw_preference: float = 0.0
    rate_smoothing: float = 0.0


#: ``factory(params, bounds, settings, qp, yaw, options) -> allocator``.
AllocatorFactory = Callable[
    [QuadParams, AllocationBounds, SQPSettings | None, str, float, SQPOptions], AllocatorBase
]


@dataclass(frozen=True)
class MethodSpec:
    """One method: name, scenario, fixed or free yaw, allocator factory, plot style."""

    name: str
    scenario: str
    fixed_yaw: bool
    factory: AllocatorFactory
    #: matplotlib keyword arguments of its lines (after the paper's legends).
    style: dict[str, str] = field(default_factory=dict)

    def make(
        self,
        params: QuadParams,
        bounds: AllocationBounds,
        settings: SQPSettings | None = None,
        qp: str = "osqp",
        yaw: float = PAPER_FIXED_YAW,
        options: SQPOptions | None = None,
    ) -> AllocatorBase:
        return self.factory(params, bounds, settings, qp, yaw, options or SQPOptions())


def _sqp(fixed: bool, yaw_preference: float = 0.0) -> AllocatorFactory:
    """An SQP method: fixed or free yaw; ``yaw_preference`` unless the options set one."""

    def make(
        p: QuadParams,
        b: AllocationBounds,
        settings: SQPSettings | None,
        qp: str,
        yaw: float,
        options: SQPOptions,
    ) -> AllocatorBase:
        return SQPAllocator(
            p,
            b,
            yaw=yaw if fixed else None,
            settings=settings,
            qp=qp,
            on_invalid="hold",
            engine=options.engine,
            yaw_preference=options.yaw_preference or yaw_preference,
            yaw_target=yaw,
            rate_smoothing=options.rate_smoothing,
        )

    return make


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in (
        MethodSpec(
            "analytic",
            "fixed-yaw",
            True,
            lambda p, b, s, qp, yaw, o: ClosedFormAllocator(p, yaw),
            {"color": "tab:blue", "linestyle": "--", "label": "analytical"},
        ),
        MethodSpec(
            "analytic-saturated",
            "fixed-yaw",
            True,
            lambda p, b, s, qp, yaw, o: SaturatedClosedFormAllocator(p, b, yaw),
            {"color": "tab:gray", "linestyle": ":", "label": "analytical, saturated"},
        ),
        MethodSpec(
            "tilt-limited",
            "fixed-yaw",
            True,
            lambda p, b, s, qp, yaw, o: TiltLimitedAllocator(p, b, yaw),
            {"color": "tab:green", "linestyle": "-", "label": "tilt-limited (PX4)"},
        ),
        MethodSpec(
            "sqp-fixed-yaw",
            "fixed-yaw",
            True,
            _sqp(fixed=True),
            {"color": "tab:red", "linestyle": "-.", "label": "numerical (fixed yaw)"},
        ),
        MethodSpec(
            "sqp-bounded-yaw",
            "bounded-yaw",
            False,
            _sqp(fixed=False),
            {"color": "tab:purple", "linestyle": "-", "label": "numerical (bounded)"},
        ),
        MethodSpec(
            "sqp-yaw-return",
            "bounded-yaw",
            False,
            _sqp(fixed=False, yaw_preference=YAW_RETURN_WEIGHT),
            {"color": "tab:orange", "linestyle": "-", "label": "numerical (bounded, yaw returns)"},
        ),
    )
}


def engine_of(allocator: AllocatorBase) -> str:
    """``"native"`` or ``"python"`` for an SQP allocator, ``"closed-form"`` otherwise."""
    return str(getattr(allocator, "engine", "closed-form"))


#: Methods flown by each scenario, in order.
SCENARIOS: dict[str, tuple[str, ...]] = {}
for _m in METHODS.values():
    SCENARIOS[_m.scenario] = (*SCENARIOS.get(_m.scenario, ()), _m.name)


def method(name: str) -> MethodSpec:
    """The spec of ``name``; ``ValueError`` listing the choices otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose from {list(METHODS)}") from None


def scenario_methods(scenario: str) -> tuple[str, ...]:
    """Methods of ``scenario`` (``fixed-yaw``, ``bounded-yaw`` or ``all``)."""
    if scenario == "all":
        return tuple(METHODS)
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {[*SCENARIOS, 'all']}")
    return SCENARIOS[scenario]
