"""rtalloc: real-time control allocation for quadrotors.

A position controller asks for a world acceleration ``tau = [x'', y'', z'']`` (z up); an
allocator returns the reference attitude and collective thrust ``zeta = [phi, theta, psi, U1]``
that produce it (eq 10 of "Trajectory Control of a Quadrotor Using a Control Allocation
Approach"), either in closed form (eqs 22-24) or by SQP under magnitude and per-sample rate bounds
(eqs 4-17, Table II).
"""

from rtalloc.core.allocation_model import jacobian, residual_curvature, virtual_control
from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.analytic import (
    AnalyticAllocator,
    ClosedFormAllocator,
    SaturatedClosedFormAllocator,
)
from rtalloc.core.bounds import AllocationBounds, per_sample_box
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult, AllocationStatus
from rtalloc.core.sqp import SQPAllocator, SQPSettings
from rtalloc.rt.realtime import FixedRateLoop, LoopStats
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant
from rtalloc.sim.simulation import ClosedLoop, SimulationConfig, SimulationLog, simulate
from rtalloc.sim.trajectory import WaypointTrajectory, load_waypoints, paper_trajectory

__version__ = "0.1.0"

__all__ = [
    "AllocationBounds",
    "AllocationResult",
    "AllocationStatus",
    "AllocatorBase",
    "AnalyticAllocator",
    "ClosedFormAllocator",
    "ClosedLoop",
    "FixedRateLoop",
    "LoopStats",
    "PlantConfig",
    "QuadParams",
    "QuadrotorPlant",
    "SQPAllocator",
    "SQPSettings",
    "SaturatedClosedFormAllocator",
    "SimulationConfig",
    "SimulationLog",
    "WaypointTrajectory",
    "__version__",
    "jacobian",
    "load_waypoints",
    "paper_trajectory",
    "per_sample_box",
    "residual_curvature",
    "simulate",
    "virtual_control",
]
