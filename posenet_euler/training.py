"""Training as a library call: what ``posenet-euler train`` does, for the command and for the
experiment driver (:mod:`posenet_euler.paper.experiment`) alike.

:func:`train` reads the solver prototxt once, applies the overrides (weights, level, stages,
``iterations``), picks the device as ``caffe train`` does (``--gpu``, else the solver's
``solver_mode`` / ``device_id`` when CUDA is there, else the CPU), starts one process per GPU or
``cpu_procs`` processes through :func:`posenet_euler.distributed.launch` (the children are started
as ``posenet-euler train`` with the same flags, :func:`child_argv`), or joins a ``torchrun`` job,
installs Caffe's signal handling (SIGINT/SIGTERM stop after a snapshot, SIGHUP snapshots), logs a
progress line between display lines, and resumes from a ``.solverstate`` exactly. It returns a
:class:`TrainResult`; a run stopped by a signal says where it stopped and how to go on.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

from . import fastpath as _fastpath
from . import log, threads
from .errors import ConfigError, UsageError

SIGNAL_EFFECTS = ("stop", "snapshot", "none")
# A GoogLeNet trunk under bvlc_googlenet's names (ours) or Places205-GoogLeNet's (PoseNet's).
_TRUNKS = {"inception_3a/1x1": "bvlc", "icp1_out0": "places"}
PRETRAINED = {
    "bvlc": "bvlc_googlenet.caffemodel (BVLC model zoo, "
            "http://dl.caffe.berkeleyvision.org/bvlc_googlenet.caffemodel) fills its 57 trunk "
            "convolutions as it is; Places205-GoogLeNet "
            "(http://places.csail.mit.edu/model/googlenet_places205.tar.gz, what PoseNet started "
            "from) after `python converters/posenet_names.py to-ours`",
    "places": "Places205-GoogLeNet (http://places.csail.mit.edu/model/googlenet_places205.tar.gz, "
              "what PoseNet started from) fits its layer names as it is",
}


@dataclass
class TrainResult:
    iterations: int            # the solver's iteration count at the end
    max_iter: int
    stopped_early: bool        # a signal (SIGINT / SIGTERM) stopped it before max_iter
    snapshot: str | None       # the last .solverstate written, what a resume starts from
    prefix: str                # the snapshot prefix

    @property
    def weights(self) -> str | None:
        """The .caffemodel beside :attr:`snapshot`."""
        if self.snapshot is None:
            return None
        return re.sub(r"\.solverstate(\.h5)?$", lambda m: ".caffemodel" + (m.group(1) or ""),
                      self.snapshot)


class Progress:
    """A log line at most every ``seconds`` of wall time: iteration, loss, lr, speed, time left."""

    def __init__(self, seconds: float, max_iter: int):
        self.seconds, self.max_iter = seconds, max_iter
        self.start = None   # (wall time, iteration) at the first completed iteration

    def __call__(self, solver) -> None:
        now = time.perf_counter()
        if self.start is None:
            self.start = self.last = now, solver.iter
            return
        if self.seconds <= 0 or now - self.last[0] < self.seconds:
            return
        self.last = now, solver.iter
        speed = (solver.iter - self.start[1]) / max(now - self.start[0], 1e-9)
        left = max(self.max_iter - solver.iter, 0) / speed if speed > 0 else None
        pct = 100.0 * solver.iter / self.max_iter if self.max_iter else 100.0
        eta = time.strftime("%H:%M:%S", time.gmtime(left)) if left is not None else "?"
        # No "name = value" pairs: Caffe's parse_log.py would read them as the log's lr / loss.
        log.info(f"Progress: iteration {solver.iter}/{self.max_iter} ({pct:.1f}%), loss "
                 f"{log.fmt(solver.smoothed_loss)}, lr {log.fmt(solver.learning_rate)}, "
                 f"{speed:.3g} iter/s, about {eta} left")


def read_solver(solver, *, weights=None, snapshot=None, iterations=None, level: int = 0,
                stages=("",)):
    """(SolverParameter, source) with the command's overrides applied, as ``caffe train``."""
    from .solver.nets import read_param
    if snapshot and weights:
        raise UsageError("give a snapshot to resume training or weights to finetune, but not "
                         "both (--snapshot and --weights)")
    if isinstance(solver, (str, os.PathLike)):       # missing, a FIFO, a folder: named
        from .inputs import check_input
        check_input(solver, "solver", None, ConfigError)
    param, source = read_param(solver)
    param.train_state.level = int(level)
    for s in stages:   # Caffe adds the empty stage too; it matches no rule
        param.train_state.stage.append(s)
    if snapshot or weights:
        param.ClearField("weights")
        if weights:
            param.weights.append(str(weights))
    if iterations is not None:
        if iterations < 0:
            raise UsageError(f"--iterations must be >= 0, got {iterations}")
        param.max_iter = int(iterations)
    return param, source


def device_flag(gpu, param, cpu: bool = False, source=None) -> str | None:
    """The ``--gpu`` that ``caffe train`` would use.  Caffe (tools/caffe.cpp): with no --gpu, a
    solver that sets ``solver_mode: GPU`` trains on its ``device_id`` (0 when unset), and a
    machine without that GPU is a fatal error.  Here the same, one line, unless ``cpu`` (the
    user's explicit ``--cpu-procs``) says CPU; a solver that leaves solver_mode unset (Caffe's
    default, GPU) uses its device when CUDA has it and the CPU otherwise, as before."""
    import torch
    if param.HasField("device_id") and param.device_id < 0 and gpu in (None, "") and not cpu:
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}device_id: {param.device_id} is not a device (ids are 0, 1, "
                          f"...); leave it out, or give --cpu-procs 1 to train on the CPU")
    if gpu not in (None, "") or cpu or param.solver_mode != param.GPU:
        return gpu
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if param.device_id < count:
        return str(param.device_id) if count else gpu
    if param.HasField("solver_mode") or param.HasField("device_id"):
        have = (f"only {count} CUDA device(s) are visible" if count
                else "CUDA is not available on this machine")
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}solver_mode: GPU, device_id: {param.device_id}, but {have} "
                          f"(Caffe refuses it too); give --cpu-procs 1 to train on the CPU, or "
                          f"--gpu with a visible device")
    return gpu


def processes(gpu, cpu_procs, param, source=None) -> tuple[int, str]:
    """How many processes a top-level run starts (1: this one trains alone) and on what."""
    import torch
    from .devices import parse_gpus
    if cpu_procs is not None:
        if cpu_procs < 1:
            raise UsageError(f"--cpu-procs must be >= 1, got {cpu_procs}")
        if gpu not in (None, ""):
            raise UsageError("--cpu-procs trains on the CPU; give either it or --gpu")
        return cpu_procs, "CPU, gloo"
    gpus = parse_gpus(device_flag(gpu, param, cpu_procs is not None, source))
    if len(gpus) <= 1:
        return 1, ""
    if not torch.cuda.is_available():
        raise ConfigError(f"--gpu {gpu}: training on {len(gpus)} GPUs needs CUDA, which is "
                          f"not available on this machine; use --cpu-procs {len(gpus)} for "
                          f"multi-process training on the CPU")
    count = torch.cuda.device_count()
    if max(gpus) >= count:
        raise ConfigError(f"--gpu {gpu}: only {count} CUDA device(s) visible")
    return len(gpus), f"GPUs {','.join(map(str, gpus))}, NCCL"


def child_argv(solver, *, weights=None, snapshot=None, gpu=None, iterations=None,
               cpu_procs=None, sigint_effect="stop", sighup_effect="snapshot", level=0,
               stages=("",), progress_seconds=60.0, fastpath=None) -> list[str]:
    """``posenet-euler train`` flags that make a child process train as :func:`train` was asked."""
    out = [f"--solver={solver}"]
    for name, value in (("weights", weights), ("snapshot", snapshot), ("gpu", gpu),
                        ("iterations", iterations), ("cpu_procs", cpu_procs)):
        if value is not None:
            out.append(f"--{name}={value}")
    out += [f"--sigint_effect={sigint_effect}", f"--sighup_effect={sighup_effect}",
            f"--level={level}", f"--stage={','.join(stages)}",
            f"--progress_seconds={progress_seconds!r}"]
    return out + (_fastpath.to_argv(fastpath) if fastpath is not None else [])


def latest_snapshot(prefix) -> str | None:
    """The ``<prefix>_iter_<N>.solverstate(.h5)`` of the largest N, or None."""
    prefix = Path(prefix)
    best = None
    pat = re.compile(re.escape(prefix.name) + r"_iter_(\d+)\.solverstate(\.h5)?$")
    if prefix.parent.is_dir():
        for p in prefix.parent.iterdir():
            m = pat.match(p.name)
            if m and (best is None or int(m.group(1)) > best[0]):
                best = (int(m.group(1)), str(p))
    return best[1] if best else None


def _pretrained_hint(solver) -> None:
    """One line when a GoogLeNet net starts from its fillers: the paper fine-tuned one."""
    names = {lp.name for lp in solver.net.net_param.layer}
    trunk = next((kind for layer, kind in _TRUNKS.items() if layer in names), None)
    if trunk:
        log.info(f"No --weights: the GoogLeNet trunk of '{solver.net.name}' starts from its "
                 f"fillers; the paper (like PoseNet) fine-tuned a pretrained GoogLeNet: "
                 f"{PRETRAINED[trunk]}")


def train(solver, *, weights=None, snapshot=None, gpu=None, cpu_procs=None, iterations=None,
          sigint_effect: str = "stop", sighup_effect: str = "snapshot", level: int = 0,
          stages=("",), progress_seconds: float = 60.0, fastpath=None,
          resume_hint: str | None = None) -> TrainResult:
    """Train from a solver prototxt (a path, or a SolverParameter) as ``caffe train`` does.

    ``snapshot`` resumes (bitwise, with our ``.resume.json``); ``weights`` finetunes (','
    separated); ``iterations`` overrides max_iter; ``fastpath`` is a
    :class:`~posenet_euler.fastpath.FastPath` (default: none). ``resume_hint``: the command a stopped
    run tells its user to resume with (default: ``posenet-euler train ... --snapshot``)."""
    from . import distributed
    from .devices import parse_gpus, select_device
    from .solver import SignalHandler, solver_class

    param, source = read_solver(solver, weights=weights, snapshot=snapshot,
                                iterations=iterations, level=level, stages=stages)
    fast = fastpath or _fastpath.FastPath()
    env = distributed.env_from_os()
    group = None
    if env is None:
        nprocs, what = processes(gpu, cpu_procs, param, source)
        if nprocs > 1:
            if not isinstance(solver, (str, os.PathLike)):
                raise ConfigError("multi-process training starts its processes from a solver "
                                  "file; give its path")
            argv = child_argv(solver, weights=weights, snapshot=snapshot, gpu=gpu,
                              iterations=iterations, cpu_procs=cpu_procs,
                              sigint_effect=sigint_effect, sighup_effect=sighup_effect,
                              level=level, stages=stages, progress_seconds=progress_seconds,
                              fastpath=fast)
            rc = distributed.launch(argv, nprocs, what)
            if rc:
                raise ConfigError(f"training in {nprocs} processes failed (exit {rc})")
            from .solver.nets import snapshot_prefix
            prefix = snapshot_prefix(param, source)
            last = latest_snapshot(prefix)
            done = int(re.search(r"_iter_(\d+)\.", last).group(1)) if last else 0
            return TrainResult(done, int(param.max_iter), done < param.max_iter, last, prefix)
        device = select_device(device_flag(gpu, param, cpu_procs is not None, source))
    else:
        device = distributed.worker_device(env, parse_gpus(gpu), cpu_procs is not None,
                                           param.solver_mode == param.GPU)
        group = distributed.Group(env, device)
        log.info("Use CPU." if device.type == "cpu" else f"Use GPU with device ID {device.index}")
    try:
        with SignalHandler(sigint_effect, sighup_effect) as handler:
            s = solver_class(param.type)(param, device=device, source=source, dist=group,
                                         fastpath=fast)
            governor = threads.governor_for(threads.configure_for_net(s.net))
            if governor:                        # the command's threads, before any batch
                s.callbacks.append(governor)
            s.set_action_function(handler.requested_action)
            s.progress_seconds = progress_seconds
            s.callbacks.append(Progress(progress_seconds, param.max_iter))
            if snapshot:
                log.info(f"Resuming from {snapshot}")
                s.restore(snapshot)
            elif not param.weights:
                _pretrained_hint(s)
            log.info("Starting Optimization")
            s.solve()
        log.info("Optimization Done.")     # caffe.cpp's line after Solve(), stopped or not
    except BaseException:
        if group is not None:
            group.close(wait=False)
        raise
    if group is not None:
        group.close()
    result = TrainResult(int(s.iter), int(param.max_iter), bool(s.requested_early_exit),
                         s.last_snapshot, s.prefix)
    if result.stopped_early and s.is_root:
        log.info(stopped_message(result, resume_hint or (
            f"posenet-euler train --solver {solver} --snapshot {result.snapshot}"
            if isinstance(solver, (str, os.PathLike)) else None)))
    return result


def stopped_message(result: TrainResult, resume: str | None) -> str:
    """'Stopped at iteration N of M; snapshot X; resume with: ...'."""
    if result.snapshot:
        snap = f"snapshot {result.snapshot}"
    elif result.iterations == 0:
        snap = "no snapshot: nothing was trained yet, start again to resume"
    else:
        snap = "no snapshot written (snapshot_after_train is off and no snapshot was due)"
    return (f"Stopped at iteration {result.iterations} of {result.max_iter}; {snap}"
            + (f"; resume with: {resume}" if resume and result.snapshot else ""))


def test(model, weights, iterations: int = 50, gpu=None, level: int = 0, stages=()) -> dict:
    """Caffe's ``test`` (caffe.cpp): the TEST net of ``model`` with ``weights`` (',' separated)
    over ``iterations`` batches. Logs ``Batch i, <output> = <value>`` for every output element of
    every batch, then ``Loss: X`` and each output's mean (``loss = 0.41 (* 1 = 0.41 loss)``);
    returns {output name: mean values}."""
    import numpy as np
    import torch

    from .devices import parse_gpus, select_device
    from .net import Net

    if iterations < 1:
        raise UsageError(f"--iterations must be at least 1, got {iterations}")
    gpus = parse_gpus(gpu)
    while len(gpus) > 1:
        log.info(f"Not using GPU #{gpus[-1]} for single-GPU function")
        gpus.pop()
    device = select_device(str(gpus[0]) if gpus else None)
    net = Net(model, phase="TEST", stages=[s for s in stages if s], level=level).to(device)
    for w in str(weights).split(","):
        net.copy_from(w)
    log.info(f"Running for {iterations} iterations.")
    loss_weights = {}
    scores, loss = None, np.float32(0.0)
    for i in range(iterations):
        with torch.no_grad():
            outs = net.forward()
        if net.loss is not None:
            loss += np.float32(float(net.loss))
        flat = [np.asarray(t.detach().cpu(), np.float32).ravel() for t in outs.values()]
        for name, values in zip(outs, flat):
            for v in values:
                log.info(f"Batch {i}, {name} = {log.fmt(v)}")
        if scores is None:
            scores = [f.copy() for f in flat]
            loss_weights = {n: w for n, (_, w) in net.loss_outputs().items()}
        else:
            for s, f in zip(scores, flat):
                s += f
    loss /= np.float32(iterations)
    log.info(f"Loss: {log.fmt(loss)}")
    means = {}
    for name, s in zip(net.outputs, scores or []):
        w = loss_weights.get(name, 0.0)
        means[name] = s / np.float32(iterations)
        for v in means[name]:
            extra = f" (* {log.fmt(w)} = {log.fmt(np.float32(w) * v)} loss)" if w else ""
            log.info(f"{name} = {log.fmt(v)}{extra}")
    return means
