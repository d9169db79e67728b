"""The solver's part in a multi-process job (``Solver(dist=Group)``): the per-iteration
all-reduce, tests on rank 0 only, and a check that every rank restored the same snapshot.

Each method is a collective (see :class:`posenet_euler.distributed.Group`): every rank calls it at
the same point of the loop.  Only :class:`~posenet_euler.solver.base.Solver` uses this mixin.
"""
from __future__ import annotations

from ..errors import SolverError
from .signals import SolverAction


class RanksMixin:
    """Needs the Solver's ``dist``, ``params``, ``history``, ``iter`` and request machinery."""

    def _reduce_iteration(self, loss: float):
        """Distributed: average the diffs, share the loss and the requests (one all-reduce)."""
        local = self.requested_action()
        r = self.dist.reduce_iteration(self.params, loss, bad=self._bad_loss is not None,
                                       stop=local is SolverAction.STOP,
                                       snapshot=local is SolverAction.SNAPSHOT)
        if r.bad_ranks:
            if self._bad_loss is not None:
                self._non_finite(self._bad_loss)
            kept = (f"the last snapshot, {self.last_snapshot}, is untouched" if self.last_snapshot
                    else "no snapshot was written in this run")
            raise SolverError(f"Iteration {self.iter}: the loss is not finite on rank(s) "
                              f"{', '.join(map(str, r.bad_ranks))} of {self.world_size} (see "
                              f"that rank's error); training stopped before this update, {kept}")
        action = (SolverAction.STOP if r.stop else
                  SolverAction.SNAPSHOT if r.snapshot else SolverAction.NONE)
        return r.loss, action

    def _test_all_ranks(self) -> None:
        """test_all; distributed, on rank 0 only (Caffe's root solver), after which the ranks
        agree on a stop or a snapshot asked for during the test."""
        if self.dist is None:
            self.test_all()
            return
        if self.is_root:
            self.test_all()
        stop, snap = self.dist.sum(self.requested_early_exit, self._deferred_snapshot)
        self._deferred_snapshot = False
        self.requested_early_exit = stop > 0
        if snap > 0:
            self.snapshot()

    def _check_same_restore(self, state_file) -> None:
        """Distributed: every rank must have restored the same state; rank 0's weights win."""
        root_iter = self.dist.broadcast_int(self.iter)
        (differ,) = self.dist.sum(root_iter != self.iter)
        if differ:
            raise SolverError(f"{state_file}: the ranks restored different iterations (rank 0: "
                              f"{root_iter}, rank {self.rank}: {self.iter}); every rank must read "
                              f"the same snapshot (a shared folder or identical copies)")
        self.dist.broadcast_([*self.params, *self.history])
