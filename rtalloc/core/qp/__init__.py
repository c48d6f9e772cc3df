"""QP back ends for the SQP step subproblem ``min 1/2 d'Pd + q'd  s.t.  l <= d <= u``.

One module per back end, each a class with the :class:`~rtalloc.core.qp.problem.BoxQPSolver`
interface: :mod:`rtalloc.core.qp.osqp_solver` (persistent, warm-started OSQP workspace; the default)
and :mod:`rtalloc.core.qp.qpsolvers_solver` (any solver that ``qpsolvers`` knows, for comparison).
"""

from rtalloc.core.qp.osqp_codegen_solver import OSQPCodegenBoxSolver
from rtalloc.core.qp.osqp_solver import OSQPBoxSolver, OSQPSettings
from rtalloc.core.qp.problem import BoxQPSolution, BoxQPSolver, QPStatus
from rtalloc.core.qp.qpsolvers_solver import QPSolversBoxSolver


def make_box_qp_solver(spec: str, n: int = 4) -> BoxQPSolver:
    """A back end from its name: ``"osqp"``, ``"osqp-codegen[:DIR]"`` (the generated workspace
    of ``rtalloc codegen``) or ``"qpsolvers:<solver>"`` (daqp, quadprog, ...)."""
    if spec == "osqp":
        return OSQPBoxSolver(n)
    if spec == "osqp-codegen" or spec.startswith("osqp-codegen:"):
        if n != 4:
            raise ValueError("the generated OSQP workspace is for n = 4")
        return OSQPCodegenBoxSolver(spec.split(":", 1)[1] if ":" in spec else None)
    if spec.startswith("qpsolvers:"):
        return QPSolversBoxSolver(spec.split(":", 1)[1], n)
    raise ValueError(
        f"unknown QP back end {spec!r}: use 'osqp', 'osqp-codegen[:DIR]' or 'qpsolvers:<solver>'"
    )


__all__ = [
    "BoxQPSolution",
    "BoxQPSolver",
    "OSQPBoxSolver",
    "OSQPCodegenBoxSolver",
    "OSQPSettings",
    "QPSolversBoxSolver",
    "QPStatus",
    "make_box_qp_solver",
]
