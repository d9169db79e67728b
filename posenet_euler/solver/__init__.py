"""Caffe's solvers: ``get_solver(path)`` builds the one the solver prototxt's ``type`` names.

>>> solver = get_solver("solver.prototxt")      # doctest: +SKIP
>>> solver.net.copy_from("init.caffemodel"); solver.step(10); solver.snapshot()   # doctest: +SKIP
"""
from __future__ import annotations

from ..errors import SolverError
from .adaptive import AdaDeltaSolver, AdaGradSolver, AdamSolver, RMSPropSolver
from .base import Solver
from .lr_policy import POLICIES, learning_rate
from .nets import read_param
from .sgd import NesterovSolver, SGDSolver
from .signals import SignalHandler, SolverAction

SOLVERS: dict[str, type[Solver]] = {
    cls.TYPE: cls for cls in (SGDSolver, NesterovSolver, AdaGradSolver, RMSPropSolver,
                              AdaDeltaSolver, AdamSolver)
}


def solver_class(type_name: str) -> type[Solver]:
    try:
        return SOLVERS[type_name]
    except KeyError:
        raise SolverError(f"unknown solver type '{type_name}' (known types: "
                          f"{', '.join(SOLVERS)})") from None


def get_solver(solver, *, device=None, dist=None, fastpath=None) -> Solver:
    """The solver for a prototxt path, prototxt text or SolverParameter, chosen by its ``type``
    (a legacy ``solver_type`` enum is upgraded first, as Caffe does).  ``dist``: a
    :class:`posenet_euler.distributed.Group` to make it one rank of a multi-process job;
    ``fastpath``: a :class:`posenet_euler.fastpath.FastPath` (default: none, Caffe-faithful)."""
    param, source = read_param(solver)
    return solver_class(param.type)(param, device=device, source=source, dist=dist,
                                    fastpath=fastpath)


__all__ = [
    "get_solver", "solver_class", "SOLVERS", "Solver", "SGDSolver", "NesterovSolver",
    "AdaGradSolver", "RMSPropSolver", "AdaDeltaSolver", "AdamSolver", "SignalHandler",
    "SolverAction", "POLICIES", "learning_rate",
]
