"""rtalloc: real-time control allocation for quadrotors.

A position controller asks for a world acceleration ``tau = [x'', y'', z'']`` (z up); an
allocator returns the reference attitude and collective thrust ``zeta = [phi, theta, psi, U1]``
that produce it (eq 10 of "Trajectory Control of a Quadrotor Using a Control Allocation
Approach"), either in closed form (eqs 22-24) or by SQP under magnitude and per-sample rate bounds
(eqs 4-17, Table II).
"""

from rtalloc.allocation_model import jacobian, residual_curvature, virtual_control
from rtalloc.allocator_base import AllocatorBase
from rtalloc.analytic import AnalyticAllocator, ClosedFormAllocator, SaturatedClosedFormAllocator
from rtalloc.bounds import AllocationBounds, per_sample_box
from rtalloc.params import QuadParams
from rtalloc.plant import PlantConfig, QuadrotorPlant
from rtalloc.realtime import FixedRateLoop, LoopStats
from rtalloc.result import AllocationResult, AllocationStatus
from rtalloc.simulation import ClosedLoop, SimulationConfig, SimulationLog, simulate
from rtalloc.sqp import SQPAllocator, SQPSettings
from rtalloc.trajectory import WaypointTrajectory, load_waypoints, paper_trajectory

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
