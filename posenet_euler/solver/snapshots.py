"""The solver's snapshots: Caffe's model + solverstate files (binary or HDF5) and our resume file
beside them (iteration, forwards per net, random generators), so a resumed run continues bit for
bit.  Only :class:`~posenet_euler.solver.base.Solver` uses this mixin; see
:mod:`posenet_euler.solver.snapshot_files` for the file helpers.
"""
from __future__ import annotations

import weakref

import torch

from .. import log
from ..caffe import caffe_pb2
from ..caffe.io import read_solverstate, write_solverstate, array_to_blob
from ..errors import SolverError
from ..files import atomic_group
from . import lock as _lock
from . import restore_checks as _checks
from . import snapshot_files as _snap


class SnapshotMixin:
    """Needs the Solver's ``param``, ``prefix``, ``net``, ``test_nets``, ``history``, ``params``,
    ``iter``, ``current_step``, ``_forwards`` and the rank attributes."""

    # -- the snapshot prefix: one run at a time (solver/lock.py) ---------------------------------
    def hold_prefix(self) -> None:
        """Lock the snapshot prefix for this solver (rank 0, once; again after a release)."""
        if self.is_root and getattr(self, "_prefix_key", None) is None:
            self._prefix_key = _lock.acquire(self.prefix)
            if self._prefix_key is not None:
                self._prefix_release = weakref.finalize(self, _lock.release, self._prefix_key)

    def release_prefix(self) -> None:
        if getattr(self, "_prefix_key", None) is not None:
            self._prefix_release()
            self._prefix_key = None

    # -- snapshots --------------------------------------------------------------------------------
    def snapshot(self) -> str:
        """Write the model, our resume file, then the solver state; returns the state's path.

        Distributed, every rank calls it (its random generators go into rank 0's resume file) and
        rank 0 alone writes."""
        fmt = self.param.snapshot_format
        h5 = fmt == caffe_pb2.SolverParameter.HDF5
        model = _snap.snapshot_filename(self.prefix, self.iter,
                                        ".caffemodel.h5" if h5 else ".caffemodel")
        path = _snap.snapshot_filename(self.prefix, self.iter,
                                       ".solverstate.h5" if h5 else ".solverstate")
        self.check_params_finite()      # a snapshot never holds NaN or infinite weights
        rng = _snap.capture_rng([self.net, *self.test_nets])
        info = {"iter": self.iter, "forwards": list(self._forwards), "rng": rng}
        if self.dist is not None:
            rngs = self.dist.gather(rng)
            if not self.is_root:
                self.last_snapshot = path
                return path
            info.update(world_size=self.world_size, rank_rng=rngs)
        if self.param.snapshot_diff:
            log.warning("snapshot_diff is not supported: the snapshot holds the weights only")
        self.hold_prefix()
        state = caffe_pb2.SolverState(iter=self.iter, learned_net=model,
                                      current_step=self.current_step)
        for h in self.history:
            state.history.append(array_to_blob(h.detach().cpu().numpy()))
        kind = "HDF5 file" if h5 else "binary proto file"
        kept = (f"no file of the iteration {self.iter} snapshot was kept" +
                (f"; the last snapshot, {self.last_snapshot}, is unchanged" if self.last_snapshot
                 else ""))
        # Written whole or not at all: the three files go to temporaries and are renamed only
        # when all three are complete (model, then the resume file, then the state, so a
        # solverstate on disk always has its companions).
        with atomic_group([model, _snap.resume_path(path), path], kept=kept,
                          what=["caffemodel", "resume file", "solverstate"]) as (tm, tr, ts):
            log.info(f"Snapshotting to {kind} {model}")
            self.net.save(tm, fmt="h5" if h5 else "binary")
            _snap.write_resume(tr, info)
            log.info(f"Snapshotting solver state to {kind} {path}")
            write_solverstate(ts, state, format="h5" if h5 else "binary")
        self.last_snapshot = path
        return path

    def restore(self, state_file) -> None:
        """Caffe's Restore (binary or ``.h5`` by suffix), then our resume file if there is one.
        Both files are checked whole (solver/restore_checks.py) before anything is applied, so a
        refused restore leaves the solver as it was."""
        state_file = str(state_file)
        state = read_solverstate(state_file)
        p = self.param
        history = _checks.check_state(
            state, state_file, [tuple(h.shape) for h in self.history], type_name=self.TYPE,
            copies=self.HISTORY_COPIES, params=len(self.params), policy=p.lr_policy,
            stepvalues=len(p.stepvalue))
        nets = [self.net, *self.test_nets]
        info = _snap.read_resume(_snap.resume_path(state_file))
        if info is not None:
            # At most iter_size forwards per iteration (and one more at the end of a solve);
            # a test net at most one test (test_iter batches) per iteration, plus the last.
            it, p = int(state.iter), self.param
            most = [(it + 1) * max(1, p.iter_size) + 1] + [
                (it + 2) * (p.test_iter[k] if k < len(p.test_iter) else 1)
                for k in range(len(self.test_nets))]
            info = _checks.check_resume(info, _snap.resume_path(state_file),
                                        iteration=it, nets=nets, world_size=self.world_size,
                                        rank=self.rank, max_forwards=most)
        if state.learned_net:
            model = _snap.resolve_near(state.learned_net, state_file, "learned_net")
            self.net.copy_from(model)
        self.iter = int(state.iter)
        self.current_step = int(state.current_step)
        log.info(f"{self.TYPE}Solver: restoring history")
        with torch.no_grad():
            for h, a in zip(self.history, history):
                h.copy_(torch.from_numpy(a))
        if self.dist is not None:
            self._check_same_restore(state_file)
        if info is None:
            log.info("No resume file next to the solver state: data layers start from their "
                     "first batch, as Caffe does")
            return
        forwards = info["forwards"]
        written_by = info["world_size"]
        if written_by != self.world_size:
            log.warning(f"{state_file} was written by a run of {written_by} process(es), this one "
                        f"has {self.world_size}: each rank's data layers go on from batch "
                        f"{forwards[0] if forwards else 0} of its own share, so the data order "
                        f"differs from the original run's")
        rng = info.get("rng")
        ranks = info.get("rank_rng")
        if self.rank and isinstance(ranks, list) and len(ranks) == self.world_size:
            rng = ranks[self.rank]
        for i, (net, n) in enumerate(zip(nets, forwards)):
            if i and not self.is_root:
                continue   # test nets run on rank 0 only; the counts are rank 0's
            if n < self._forwards[i]:
                log.warning(f"net #{i} has already read {self._forwards[i]} batches, more than the "
                            f"{n} of the snapshot: its data layers cannot go back; restore into a "
                            f"fresh solver for an exact resume")
            _snap.skip_batches(net, n - self._forwards[i])
            self._forwards[i] = max(self._forwards[i], n)
        if rng is not None:
            _snap.restore_rng(nets, rng)

    def skip_batches(self, n: int, net_id: int = 0) -> None:
        """Advance the data layers of the train net (``net_id`` 0) or test net ``net_id - 1``."""
        nets = [self.net, *self.test_nets]
        _snap.skip_batches(nets[net_id], n)
        self._forwards[net_id] += int(n)
