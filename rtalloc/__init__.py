"""rtalloc: real-time control allocation for quadrotors.

A position controller asks for a world acceleration ``tau = [x'', y'', z'']`` (z up); an
allocator returns the reference attitude and collective thrust ``zeta = [phi, theta, psi, U1]``
that produce it (eq 10 of "Trajectory Control of a Quadrotor Using a Control Allocation
Approach"), either in closed form (eqs 22-24) or by SQP under magnitude and per-sample rate bounds
(eqs 4-17, Table II).
"""

from rtalloc.allocation_model import jacobian, residual_curvature, virtual_control
from rtalloc.analytic import AnalyticAllocator
from rtalloc.bounds import AllocationBounds, per_sample_box
from rtalloc.params import QuadParams
from rtalloc.result import AllocationResult, AllocationStatus
from rtalloc.sqp import SQPAllocator, SQPSettings

__version__ = "0.1.0"

__all__ = [
    "AllocationBounds",
    "AllocationResult",
    "AllocationStatus",
    "AnalyticAllocator",
    "QuadParams",
    "SQPAllocator",
    "SQPSettings",
    "__version__",
    "jacobian",
    "per_sample_box",
    "residual_curvature",
    "virtual_control",
]
