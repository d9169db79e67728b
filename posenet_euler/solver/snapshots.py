"""The solver's snapshots: Caffe's model + solverstate files (binary or HDF5) and our resume file
beside them (iteration, forwards per net, random generators), so a resumed run continues bit for
bit.  Only :class:`~posenet_euler.solver.base.Solver` uses this mixin; see
:mod:`posenet_euler.solver.snapshot_files` for the file helpers.
"""
from __future__ import annotations

import torch

from .. import log
from ..caffe import caffe_pb2
from ..caffe.io import read_solverstate, write_solverstate, array_to_blob, blob_to_array
from ..errors import SolverError
from . import snapshot_files as _snap


class SnapshotMixin:
    """Needs the Solver's ``param``, ``prefix``, ``net``, ``test_nets``, ``history``, ``params``,
    ``iter``, ``current_step``, ``_forwards`` and the rank attributes."""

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
        if h5:
            log.info(f"Snapshotting to HDF5 file {model}")
            self.net.save(model, fmt="h5")
        else:
            log.info(f"Snapshotting to binary proto file {model}")
            self.net.save(model, fmt="binary")
        state = caffe_pb2.SolverState(iter=self.iter, learned_net=model,
                                      current_step=self.current_step)
        for h in self.history:
            state.history.append(array_to_blob(h.detach().cpu().numpy()))
        # The resume file first: a solverstate on disk then always has its companion.
        _snap.write_resume(_snap.resume_path(path), info)
        kind = "HDF5 file" if h5 else "binary proto file"
        log.info(f"Snapshotting solver state to {kind} {path}")
        write_solverstate(path, state, format="h5" if h5 else "binary")
        self.last_snapshot = path
        return path

    def restore(self, state_file) -> None:
        """Caffe's Restore (binary or ``.h5`` by suffix), then our resume file if there is one."""
        state_file = str(state_file)
        state = read_solverstate(state_file)
        self.iter = int(state.iter)
        if state.learned_net:
            model = _snap.resolve_near(state.learned_net, state_file, "learned_net")
            self.net.copy_from(model)
        self.current_step = int(state.current_step)
        if len(state.history) != len(self.history):
            raise SolverError(
                f"{state_file}: incorrect length of history blobs: the file has "
                f"{len(state.history)}, a {self.TYPE} solver keeps {len(self.history)} for this "
                f"net "
                f"({len(self.params)} learnable parameters x {self.HISTORY_COPIES})")
        log.info(f"{self.TYPE}Solver: restoring history")
        with torch.no_grad():
            for i, (h, blob) in enumerate(zip(self.history, state.history)):
                a = blob_to_array(blob, name=f"{state_file}: history {i}")
                if a.size != h.numel():
                    raise SolverError(f"{state_file}: history blob {i} has {a.size} values, the "
                                      f"parameter it belongs to has shape {tuple(h.shape)}")
                h.copy_(torch.from_numpy(a.reshape(tuple(h.shape))))
        if self.dist is not None:
            self._check_same_restore(state_file)
        info = _snap.read_resume(_snap.resume_path(state_file))
        if info is None:
            log.info("No resume file next to the solver state: data layers start from their "
                     "first batch, as Caffe does")
            return
        if int(info.get("iter", -1)) != self.iter:
            raise SolverError(f"{_snap.resume_path(state_file)} is for iteration {info.get('iter')}"
                              f" but {state_file} for {self.iter}")
        forwards = [int(n) for n in info.get("forwards", [])]
        written_by = int(info.get("world_size", 1))
        if written_by != self.world_size:
            log.warning(f"{state_file} was written by a run of {written_by} process(es), this one "
                        f"has {self.world_size}: each rank's data layers go on from batch "
                        f"{forwards[0] if forwards else 0} of its own share, so the data order "
                        f"differs from the original run's")
        rng = info.get("rng")
        ranks = info.get("rank_rng")
        if self.rank and isinstance(ranks, list) and len(ranks) == self.world_size:
            rng = ranks[self.rank]
        nets = [self.net, *self.test_nets]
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
