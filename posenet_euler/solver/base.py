"""The solver loop, shared by every solver type: Caffe's ``Solver`` (solver.cpp).

``Solver(path_or_text_or_SolverParameter, device=None)`` builds the train net and the test nets,
then ``step(n)`` / ``solve()`` run Caffe's loop: clear the diffs, test when due, accumulate
``iter_size`` forward/backward passes, smooth the loss over ``average_loss`` iterations, log in
Caffe's form every ``display`` iterations, ``apply_update()`` (the solver type's job), count the
iteration, then snapshot / stop as due or as a signal asked.  A non-finite loss raises SolverError
before its update, so the weights and the snapshots already written stay good.

With ``dist`` (a :class:`posenet_euler.distributed.Group`) the solver is one rank of a
multi-process job, run the way Caffe's multi-GPU solvers run: each rank's data layers read their
share of the data; after the ``iter_size`` passes one all-reduce averages the diffs over the ranks
(before clipping and the update, like Caffe's ``on_gradients_ready``) and carries the loss (the
ranks' mean is what is smoothed and logged) and every rank's stop / snapshot request, so all ranks
act on a signal at the same iteration; rank 0 alone tests, logs and writes snapshots, which hold
every rank's random generators.  Without ``dist`` none of this runs.

``fastpath`` (a :class:`posenet_euler.fastpath.FastPath`) opts into channels_last, torch.compile
of the train net, AMP autocast and cudnn.benchmark; with fp16 an iteration whose diffs overflow
skips its update (logged) and the loop goes on.  The default, all off, is the Caffe-faithful path.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from google.protobuf import text_format

from .. import log
from ..caffe import caffe_pb2
from ..errors import SolverError
from ..fastpath import FastPath
from . import nets as _nets
from .ranks import RanksMixin
from .snapshots import SnapshotMixin
from .signals import SolverAction


class Solver(SnapshotMixin, RanksMixin):
    """The loop and the snapshots; subclasses implement :meth:`apply_update`."""

    TYPE = "?"
    HISTORY_COPIES = 1   # AdaDelta and Adam keep a second history, after the first, as Caffe

    def __init__(self, solver, *, device=None, source=None, dist=None, fastpath=None):
        if isinstance(solver, caffe_pb2.SolverParameter) and not solver.HasField("solver_type"):
            # Already read (get_solver, training.train): used as given, not parsed or copied again.
            param, source = solver, (str(source) if source else None)
        else:
            param, source = _nets.read_param(solver, source)
        self.param, self.source = param, source
        self.dist = dist
        self.rank, self.world_size = (dist.rank, dist.world_size) if dist else (0, 1)
        self.is_root = self.rank == 0
        log.info("Initializing solver from parameters: \n" + text_format.MessageToString(param))
        if param.type and self.TYPE != "?" and param.type != self.TYPE:
            log.warning(f"solver type '{param.type}' in the parameters, building a {self.TYPE} "
                        f"solver as asked")
        if param.average_loss < 1:
            raise SolverError(f"average_loss should be >= 1, got {param.average_loss}")
        if param.iter_size < 1:
            raise SolverError(f"iter_size should be >= 1, got {param.iter_size}")
        self.check_param()
        # Weights and Adam/AdaGrad histories drift into subnormal floats late in training, which
        # x86 CPUs compute 30x slower (measured: 1.57 s vs 0.052 s per iteration of the small net
        # at iteration 1560). Values below 1.2e-38 change no result this project measures.
        torch.set_flush_denormal(True)
        self.prefix = _nets.snapshot_prefix(param, source)
        # Before iteration 0: the after-train snapshot needs the folder as much as snapshot: N.
        if (param.snapshot > 0 or param.snapshot_after_train) and self.is_root:
            _nets.check_prefix_writable(self.prefix, source)
        seed = int(param.random_seed)
        if seed < 0:
            seed = int.from_bytes(os.urandom(4), "little")
        if dist is not None:
            seed = dist.broadcast_int(seed)
        self.seed = seed
        # Caffe seeds solver r with random_seed + r; the nets get the same seed on every rank.
        torch.manual_seed(seed + self.rank)
        np.random.seed((seed + self.rank) % 2 ** 32)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        root = Path(source).resolve().parent if source else Path.cwd()
        shard = {"rank": self.rank, "world_size": self.world_size, "parsed": {}}
        self.net = _nets.train_net(param, source, seed, root, log.info, **shard).to(self.device)
        self.test_nets = [n.to(self.device) for n in _nets.test_nets(param, source, seed, root,
                                                                     log.info, **shard)]
        for t in self.test_nets:
            _nets.share_trained_layers(t, self.net)
        for spec in param.weights:
            self.load_weights(spec)
        if dist is not None:
            dist.broadcast_(self.net.learnable_params())   # Caffe's NCCL Broadcast from root
            log.info(dist.describe(self.net))
        # Before the histories: channels_last changes the parameters' memory format, and
        # zeros_like gives each history its parameter's.  Test nets are not compiled (a second
        # graph for a forward run every test_interval) but need the same memory format.
        self.fastpath = fastpath or FastPath()
        self._run = self.fastpath.apply(self.net)
        if self.fastpath.channels_last:
            for t in self.test_nets:
                t.to(memory_format=torch.channels_last)
        log.info("Solver scaffolding done.")
        self.iter = 0
        self.current_step = 0
        self.losses: list[float] = []
        self.smoothed_loss = 0.0
        self.learning_rate = 0.0
        self.test_scores: list[list[float]] = [[] for _ in self.test_nets]
        self.requested_early_exit = False
        self.last_snapshot: str | None = None
        self.callbacks: list = []      # called as f(solver) after every iteration
        self.progress_seconds = 60.0   # a long TEST phase logs its progress this often (0: never)
        self._action_function = None
        self._iterations_last = 0
        self._forwards = [0] * (1 + len(self.test_nets))   # per net, for exact resume
        self._bad_loss: float | None = None      # distributed: a non-finite loss, raised later
        self._deferred_snapshot = False          # distributed: a snapshot asked for in a test
        self._skip_update = False                # fp16: the diffs overflowed in this iteration
        self.skipped_updates = 0
        self.params = self.net.learnable_params()
        self.history = [torch.zeros_like(p.detach()) for _ in range(self.HISTORY_COPIES)
                        for p in self.params]
        self.pre_solve()

    # -- hooks for the solver types ---------------------------------------------------------------
    def check_param(self) -> None:
        """Checks a solver type makes on its parameters (Caffe's constructor CHECKs)."""

    def pre_solve(self) -> None:
        """Anything a solver type sets up after the nets and the history exist."""

    def apply_update(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- pycaffe-shaped API -----------------------------------------------------------------------
    def set_action_function(self, func) -> None:
        """``func()`` returns a SolverAction; asked after each iteration and each test batch."""
        self._action_function = func

    def requested_action(self) -> SolverAction:
        return self._action_function() if self._action_function else SolverAction.NONE

    def load_weights(self, spec: str) -> None:
        """Caffe's LoadNetWeights: comma-separated caffemodels into the train and test nets."""
        for w in str(spec).split(","):
            log.info(f"Finetuning from {w}")
            path = _nets.resolve(w, self.source, "weights file")
            self.net.copy_from(path)
            for t in self.test_nets:
                t.copy_from(path)

    def step(self, iters: int) -> None:
        p = self.param
        self.hold_prefix()      # refuse to run while another process snapshots to this prefix
        start_iter, stop_iter = self.iter, self.iter + int(iters)
        self.losses, self.smoothed_loss, self.learning_rate = [], 0.0, 0.0
        self._timer, self._iterations_last = time.perf_counter(), self.iter
        while self.iter < stop_iter:
            self._clear_diffs()
            if (p.test_interval and self.iter % p.test_interval == 0
                    and (self.iter > 0 or p.test_initialization)):
                self._test_all_ranks()
                if self.requested_early_exit:
                    break
            display = bool(p.display) and self.iter % p.display == 0
            loss = np.float32(0.0)
            for _ in range(p.iter_size):
                loss += np.float32(self._forward_backward())
                if self._bad_loss is not None:
                    break
            loss = float(loss / np.float32(p.iter_size))
            request = None
            if self.dist is not None:
                loss, request = self._reduce_iteration(loss)
                if self.fastpath.amp_dtype == torch.float16:   # one rank's overflow skips all
                    self._skip_update = self.dist.sum(float(self._skip_update))[0] > 0
            self._update_smoothed_loss(loss, start_iter, p.average_loss)
            if display:
                self._display()
            if self._skip_update:
                self._skipped_update()
            else:
                self.apply_update()
                self.check_params_finite()
            self.iter += 1
            if request is None:
                request = self.requested_action()
            if (p.snapshot and self.iter % p.snapshot == 0) or request is SolverAction.SNAPSHOT:
                self.snapshot()
            for cb in self.callbacks:
                cb(self)
            if request is SolverAction.STOP:
                self.requested_early_exit = True
                break

    def solve(self, resume_file=None) -> None:
        p = self.param
        log.info(f"Solving {self.net.name}")
        log.info(f"Learning Rate Policy: {p.lr_policy}")
        self.requested_early_exit = False
        if resume_file:
            log.info(f"Restoring previous solver status from {resume_file}")
            self.restore(resume_file)
        start_iter = self.iter
        self.step(p.max_iter - self.iter)
        if p.snapshot_after_train and (not p.snapshot or self.iter % p.snapshot != 0):
            self.snapshot()
        if self.requested_early_exit:
            self.release_prefix()
            log.info("Optimization stopped early.")
            return
        if p.display and self.iter % p.display == 0:
            with torch.no_grad(), self.fastpath.autocast():
                self.net.forward()   # eager: a compiled forward would recompile for no_grad
            self._forwards[0] += 1
            loss = float(self.net.loss) if self.net.loss is not None else 0.0
            if self.dist is not None:
                loss = float(self.dist.sum(loss)[0]) / self.world_size
            self._update_smoothed_loss(loss, start_iter, p.average_loss)
            log.info(f"Iteration {self.iter}, loss = {log.fmt(self.smoothed_loss)}")
        if p.test_interval and self.iter % p.test_interval == 0:
            self._test_all_ranks()
        self.release_prefix()
        log.info("Optimization Done.")

    # -- one iteration ----------------------------------------------------------------------------
    def _clear_diffs(self) -> None:
        for q in self.params:
            q.grad = None
        self._bad_loss = None
        self._skip_update = False

    def _forward_backward(self) -> float:
        with self.fastpath.autocast():
            self._run()
        self._forwards[0] += 1
        loss = self.net.loss
        if loss is None:
            return 0.0
        value = float(loss.detach())
        if not math.isfinite(value):
            if self.dist is None:
                self._non_finite(value)
            self._bad_loss = value   # every rank stops at the all-reduce, none updates
            return value
        if loss.requires_grad and not self.fastpath.backward(loss, self.params):
            self._skip_update = True
        return value

    def _skipped_update(self) -> None:
        """No update this iteration (GradScaler's skipped step); the lr schedule still advances
        as it would have, so a skip moves no later learning rate."""
        self.skipped_updates += 1
        log.warning(f"Iteration {self.iter}, fp16 diffs overflowed: update skipped "
                    f"({self.skipped_updates} skipped so far)")
        if hasattr(self, "get_learning_rate"):
            self.learning_rate = self.get_learning_rate()

    def _non_finite(self, value: float) -> None:
        bad = []
        for name in self.net.outputs:
            t = self.net.blobs[name]
            if not bool(torch.isfinite(t.detach()).all()):
                bad.append(f"'{name}' = {log.fmt(float(t.detach().float().flatten()[0]))}")
        kept = (f"the last snapshot, {self.last_snapshot}, is untouched" if self.last_snapshot
                else "no snapshot was written in this run")
        raise SolverError(f"Iteration {self.iter}: the loss is {value} (loss blob "
                          f"{', '.join(bad) or '?'}); training stopped before this update, "
                          f"{kept}")

    def check_params_finite(self) -> None:
        """Stop the moment an update leaves a NaN or infinity in a parameter (a finite loss and
        an lr schedule that overflows, a diverging net), naming the iteration, the layer and the
        blob, before any snapshot can hold it.  One sum (NaN and infinity propagate through it) and
        one device sync per iteration: 6-12 ms on this project's 2-core CPU (load 2.9) for 6.8M
        parameters (GoogLeNet's count), against seconds per CPU iteration."""
        if not self.params:
            return
        if math.isfinite(float(sum(q.detach().sum(dtype=torch.float64) for q in self.params))):
            return
        for lname, blobs in self.net.params.items():
            for j, q in enumerate(blobs):
                bad = int(q.numel() - torch.isfinite(q.detach()).sum())
                if bad:
                    kept = (f"the last snapshot, {self.last_snapshot}, is untouched"
                            if self.last_snapshot else "no snapshot was written in this run")
                    raise SolverError(
                        f"Iteration {self.iter}: layer '{lname}' blob {j} holds {bad} non-finite "
                        f"value(s) of {q.numel()} after the update (learning rate "
                        f"{log.fmt(self.learning_rate)}); training stopped, {kept}")

    def _update_smoothed_loss(self, loss: float, start_iter: int, average_loss: int) -> None:
        if len(self.losses) < average_loss:
            self.losses.append(loss)
            n = len(self.losses)
            self.smoothed_loss = (self.smoothed_loss * (n - 1) + loss) / n
        else:
            idx = (self.iter - start_iter) % average_loss
            self.smoothed_loss += (loss - self.losses[idx]) / average_loss
            self.losses[idx] = loss

    def _display(self) -> None:
        now = time.perf_counter()
        lapse = now - self._timer
        per_s = (self.iter - self._iterations_last) / (lapse if lapse else 1.0)
        log.info(f"Iteration {self.iter} ({log.fmt(per_s)} iter/s, {log.fmt(lapse)}s/"
                 f"{self.param.display} iters), loss = {log.fmt(self.smoothed_loss)}")
        self._timer, self._iterations_last = now, self.iter
        values = [self.net.blobs[o].detach().float() for o in self.net.outputs]   # amp: bf16
        if self.dist is not None:
            values = self.dist.mean(values)
        self._log_outputs(self.net, values, "Train")

    @staticmethod
    def _log_outputs(net, values, kind: str) -> None:
        weights = {name: w for name, (_, w) in net.loss_outputs().items()}
        idx = 0
        for name, v in zip(net.outputs, values):
            w = weights.get(name, 0.0)
            for x in np.asarray(v.cpu() if torch.is_tensor(v) else v, np.float32).ravel():
                extra = f" (* {log.fmt(w)} = {log.fmt(np.float32(w) * x)} loss)" if w else ""
                log.info(f"    {kind} net output #{idx}: {name} = {log.fmt(x)}{extra}")
                idx += 1

    # -- testing ----------------------------------------------------------------------------------
    def test_all(self) -> None:
        for i in range(len(self.test_nets)):
            if self.requested_early_exit:
                break
            self.test(i)

    def test(self, test_net_id: int = 0) -> list[float]:
        log.info(f"Iteration {self.iter}, Testing net (#{test_net_id})")
        net = self.test_nets[test_net_id]
        _nets.share_trained_layers(net, self.net)
        n_iter = self.param.test_iter[test_net_id]
        scores, loss = None, np.float32(0.0)
        t0 = last = time.perf_counter()
        for i in range(n_iter):
            request = self.requested_action()
            while request is not SolverAction.NONE:
                if request is SolverAction.SNAPSHOT:
                    if self.dist is not None:
                        self._deferred_snapshot = True   # a collective: after the test
                    else:
                        self.snapshot()
                elif request is SolverAction.STOP:
                    self.requested_early_exit = True
                request = self.requested_action()
            if self.requested_early_exit:
                break
            with torch.no_grad(), self.fastpath.autocast():
                outs = net.forward()
            self._forwards[1 + test_net_id] += 1
            if self.param.test_compute_loss and net.loss is not None:
                loss += np.float32(float(net.loss))
            flat = [np.asarray(t.detach().float().cpu(), np.float32).ravel()
                    for t in outs.values()]
            if scores is None:
                scores = [f.copy() for f in flat]
            else:
                for s, f in zip(scores, flat):
                    s += f
            now = time.perf_counter()
            if self.progress_seconds > 0 and now - last >= self.progress_seconds and i + 1 < n_iter:
                last, rate = now, (i + 1) / (now - t0)
                # No "name = value": Caffe's parse_log.py would read it as a test output.
                log.info(f"Testing net (#{test_net_id}): batch {i + 1}/{n_iter}, {rate:.3g} "
                         f"batches/s, about {time.strftime('%H:%M:%S', time.gmtime((n_iter - i - 1) / rate))} left")
        if self.requested_early_exit:
            log.info("Test interrupted.")
            return []
        if self.param.test_compute_loss:
            log.info(f"Test loss: {log.fmt(loss / np.float32(n_iter))}")
        means = [s / np.float32(n_iter) for s in (scores or [])]
        self._log_outputs(net, means, "Test")
        self.test_scores[test_net_id] = [float(x) for m in means for x in m]
        return self.test_scores[test_net_id]
