"""pycaffe's solvers (_caffe.cpp's Solver classes) over posenet_euler's solvers.

``caffe.SGDSolver(path)`` builds that type whatever the file's ``type`` says (Caffe does the same;
our solver logs the mismatch); ``caffe.get_solver(path)`` builds the type the file names.
``solver.net`` / ``solver.test_nets`` are pycaffe Nets over the solver's own nets, so blobs read
after ``step`` show that step's last forward. ``add_callback(on_start, on_gradients_ready)`` calls
``on_start()`` at the start of each iteration (after a due test, before the forward/backward
passes) and ``on_gradients_ready()`` before each update, as Caffe's Solver::Step does.
"""
from __future__ import annotations

from .. import solver as _solvers
from ..solver.lr_policy import learning_rate
from .net import Net


class _Solver:
    """The pycaffe face of a posenet_euler solver (``self.core``)."""

    _CORE: type | None = None

    def __init__(self, filename):
        core = (self._CORE or _solvers.SGDSolver)(str(filename))
        self._attach(core)

    @classmethod
    def wrap(cls, core) -> "_Solver":
        obj = cls.__new__(cls)
        obj._attach(core)
        return obj

    def _attach(self, core) -> None:
        self.core = core
        self._net = Net.wrap(core.net)
        self._test_nets = [Net.wrap(n) for n in core.test_nets]
        self._on_start: list = []
        self._on_gradients: list = []
        self._started_iter = None
        self._core_update = core.apply_update
        self._core_forward_backward = core._forward_backward
        core._forward_backward = self._forward_backward_hook
        core.apply_update = self._apply_update_hook

    # The hooks sit where Caffe's Solver::Step calls its callbacks.
    def _forward_backward_hook(self):
        if self._started_iter != self.core.iter:
            self._started_iter = self.core.iter
            for f in self._on_start:
                f()
        return self._core_forward_backward()

    def _apply_update_hook(self):
        for f in self._on_gradients:
            f()
        self._started_iter = None
        return self._core_update()

    # -- pycaffe's Solver ------------------------------------------------------------------------
    @property
    def net(self) -> Net:
        return self._net

    @property
    def test_nets(self) -> list[Net]:
        return list(self._test_nets)

    @property
    def iter(self) -> int:
        return int(self.core.iter)

    @property
    def param(self):
        """The SolverParameter (max_iter, display, base_lr, ...)."""
        return self.core.param

    @property
    def lr(self) -> float:
        """SGDSolver::GetLearningRate at the current iteration (nothing is logged or advanced)."""
        return float(learning_rate(self.core.param, self.core.iter, self.core.current_step)[0])

    def step(self, iters: int) -> None:
        self.core.step(int(iters))

    def solve(self, resume_file=None) -> None:
        self.core.solve(str(resume_file) if resume_file else None)

    def restore(self, state_file) -> None:
        self.core.restore(str(state_file))

    def snapshot(self) -> None:
        self.core.snapshot()

    def apply_update(self) -> None:
        """One update from the diffs as they are (no callbacks, as Caffe's ApplyUpdate)."""
        self._core_update()

    def add_callback(self, on_start, on_gradients_ready) -> None:
        self._on_start.append(on_start)
        self._on_gradients.append(on_gradients_ready)

    def share_weights(self, net: Net) -> None:
        """``net`` uses this solver's train net parameters (Caffe's share_weights)."""
        net.share_with(self._net)


def _solver_class(name: str, core_cls) -> type:
    return type(name, (_Solver,), {"_CORE": core_cls, "__doc__": f"Caffe's {name}."})


SGDSolver = _solver_class("SGDSolver", _solvers.SGDSolver)
NesterovSolver = _solver_class("NesterovSolver", _solvers.NesterovSolver)
AdaGradSolver = _solver_class("AdaGradSolver", _solvers.AdaGradSolver)
RMSPropSolver = _solver_class("RMSPropSolver", _solvers.RMSPropSolver)
AdaDeltaSolver = _solver_class("AdaDeltaSolver", _solvers.AdaDeltaSolver)
AdamSolver = _solver_class("AdamSolver", _solvers.AdamSolver)
_BY_TYPE = {c._CORE.TYPE: c for c in (SGDSolver, NesterovSolver, AdaGradSolver, RMSPropSolver,
                                      AdaDeltaSolver, AdamSolver)}


def get_solver(filename) -> _Solver:
    """The solver of the type the file names (Caffe's SolverRegistry::CreateSolver)."""
    core = _solvers.get_solver(str(filename))
    return _BY_TYPE[core.TYPE].wrap(core)


__all__ = ["SGDSolver", "NesterovSolver", "AdaGradSolver", "RMSPropSolver", "AdaDeltaSolver",
           "AdamSolver", "get_solver"]
