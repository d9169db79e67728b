"""Multi-process training on torch.distributed: Caffe's multi-GPU rules, one process per GPU.

Caffe (``caffe train --gpu 0,1``; P2PSync in 1.0-rc3, NCCL in 1.0) runs one solver per GPU: each
reads its own part of the training data with the prototxt's batch_size (so the effective batch is
N × batch_size), the solvers' diffs are summed and scaled by 1/N before every update (the loss
layers normalise by the per-GPU batch, so this is the gradient of the whole N × batch_size batch),
the learning-rate schedule counts iterations as one solver does, and only the root solver tests,
logs and snapshots.  Here the solvers are processes:

- ``posenet-euler train --gpu all`` (or ``--gpu 0,1``, or ``--cpu-procs N`` on the CPU) starts them
  with :func:`launch`, a local torchrun: the same command again per process, with torchrun's
  environment (RANK, WORLD_SIZE, LOCAL_RANK, ...);
- under ``torchrun`` (one node or several) that environment is already there and the command joins
  the job (:func:`env_from_os`, :func:`worker_device`);
- :class:`Group` wraps the process group (NCCL on GPUs, gloo on the CPU): one all-reduce per
  iteration carries the gradients, the loss and the ranks' stop / snapshot requests.
"""
from __future__ import annotations

import datetime
import io
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import log
from .errors import ConfigError

TIMEOUT_ENV = "POSENET_EULER_DIST_TIMEOUT"   # seconds a rank waits in a collective (default 1800)
DEFAULT_TIMEOUT_S = 1800                     # rank 0 tests while the others wait: be generous


@dataclass(frozen=True)
class Env:
    """torchrun's description of this process."""
    rank: int
    world_size: int
    local_rank: int
    local_world_size: int


def env_from_os(environ=None) -> Env | None:
    """This process's place in a torchrun-style job, or None when RANK / WORLD_SIZE are not set."""
    environ = os.environ if environ is None else environ
    if "RANK" not in environ or "WORLD_SIZE" not in environ:
        return None
    try:
        rank, world = int(environ["RANK"]), int(environ["WORLD_SIZE"])
        local = int(environ.get("LOCAL_RANK", rank))
        local_world = int(environ.get("LOCAL_WORLD_SIZE", world))
    except ValueError:
        raise ConfigError("RANK, WORLD_SIZE, LOCAL_RANK and LOCAL_WORLD_SIZE must be integers "
                          f"(got RANK={environ.get('RANK')!r}, WORLD_SIZE="
                          f"{environ.get('WORLD_SIZE')!r})") from None
    if world < 1 or not 0 <= rank < world or not 0 <= local < local_world:
        raise ConfigError(f"inconsistent torchrun environment: RANK={rank} WORLD_SIZE={world} "
                          f"LOCAL_RANK={local} LOCAL_WORLD_SIZE={local_world}")
    return Env(rank, world, local, local_world)


def worker_device(env: Env, gpus: list[int], cpu: bool, solver_wants_gpu: bool) -> torch.device:
    """The device of one rank: ``gpus[LOCAL_RANK]`` when --gpu names GPUs, the CPU with
    --cpu-procs, else (Caffe's solver_mode GPU with CUDA present) GPU LOCAL_RANK, else the CPU."""
    if cpu:
        if gpus:
            raise ConfigError("--cpu-procs trains on the CPU: leave --gpu out")
        return torch.device("cpu")
    if not gpus:
        if not (solver_wants_gpu and torch.cuda.is_available()):
            return torch.device("cpu")
        gpus = list(range(torch.cuda.device_count()))
        flag = f"CUDA_VISIBLE_DEVICES ({len(gpus)} visible)"
    else:
        flag = f"--gpu {','.join(map(str, gpus))}"
    if not torch.cuda.is_available():
        raise ConfigError(f"{flag}: CUDA is not available on this machine (use --cpu-procs to "
                          f"train on the CPU)")
    if len(gpus) < env.local_world_size:
        raise ConfigError(f"{flag} gives {len(gpus)} GPU(s) for the {env.local_world_size} "
                          f"processes on this node: give one GPU per process (--gpu all or a "
                          f"list of {env.local_world_size} ids)")
    dev = gpus[env.local_rank]
    if dev >= torch.cuda.device_count():
        raise ConfigError(f"{flag}: local rank {env.local_rank} would use GPU {dev}, but only "
                          f"{torch.cuda.device_count()} CUDA device(s) are visible")
    return torch.device("cuda", dev)


class _RankLog(io.TextIOBase):
    """Ranks other than 0 keep their warnings and errors (marked with the rank), drop the rest."""

    def __init__(self, rank: int, stream=None):
        self.rank, self.stream = rank, stream

    def write(self, s: str) -> int:
        if s[:1] in ("W", "E"):
            (self.stream or sys.stderr).write(s.replace("] ", f"] rank {self.rank}: ", 1))
        return len(s)

    def flush(self) -> None:
        (self.stream or sys.stderr).flush()


@dataclass
class Reduced:
    """What one iteration's all-reduce tells every rank."""
    loss: float                  # the mean of the ranks' losses
    stop: bool                   # some rank asked to stop
    snapshot: bool               # some rank asked for a snapshot
    bad_ranks: list[int]         # ranks whose loss was not finite


class Group:
    """The process group of a training job, with the few collectives the solver needs.

    Every method is a collective: all ranks call it, in the same order.
    """

    def __init__(self, env: Env, device: torch.device, timeout_s: float | None = None):
        import torch.distributed as dist
        self.env = env
        self.rank, self.world_size = env.rank, env.world_size
        self.is_root = self.rank == 0
        self.device = torch.device(device)
        self.backend = "nccl" if self.device.type == "cuda" else "gloo"
        if timeout_s is None:
            try:
                timeout_s = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
            except ValueError:
                raise ConfigError(f"{TIMEOUT_ENV} must be a number of seconds, got "
                                  f"{os.environ.get(TIMEOUT_ENV)!r}") from None
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)   # NCCL and the object collectives use it
        self._owns_group = not dist.is_initialized()
        if self._owns_group:
            extra = {"device_id": self.device} if self.device.type == "cuda" else {}
            dist.init_process_group(self.backend, init_method="env://", rank=self.rank,
                                    world_size=self.world_size,
                                    timeout=datetime.timedelta(seconds=timeout_s), **extra)
        self._dist = dist
        # Caffe scales the summed diffs by (Dtype) 1 / solver_count.
        self.scale = float(np.float32(1.0 / self.world_size))
        self._log_stream = None
        if not self.is_root:
            self._log_stream = _RankLog(self.rank)
            log.set_stream(self._log_stream)

    @classmethod
    def from_env(cls, device, environ=None) -> "Group":
        env = env_from_os(environ)
        if env is None:
            raise ConfigError("not started by torchrun or posenet-euler's launcher (RANK and "
                              "WORLD_SIZE are not set)")
        return cls(env, device)

    # -- collectives ------------------------------------------------------------------------
    def _vec(self, values) -> torch.Tensor:
        return torch.tensor([float(v) for v in values], dtype=torch.float32, device=self.device)

    def sum(self, *values: float) -> list[float]:
        """Each value summed over the ranks."""
        t = self._vec(values)
        self._dist.all_reduce(t)
        return t.tolist()

    def broadcast_int(self, value: int) -> int:
        """Rank 0's ``value`` (an integer of up to 62 bits) on every rank."""
        t = torch.tensor([int(value)], dtype=torch.int64, device=self.device)
        self._dist.broadcast(t, 0)
        return int(t.item())

    def broadcast_(self, tensors) -> None:
        """Overwrite ``tensors`` (same shapes on every rank) with rank 0's values."""
        tensors = [t for t in tensors if t.numel()]
        if not tensors:
            return
        with torch.no_grad():
            flat = torch.cat([t.detach().reshape(-1).to(self.device, torch.float32)
                              for t in tensors])
            self._dist.broadcast(flat, 0)
            offset = 0
            for t in tensors:
                n = t.numel()
                t.copy_(flat[offset:offset + n].view(t.shape))
                offset += n

    def mean(self, tensors) -> list[torch.Tensor]:
        """The ranks' mean of each tensor (same shapes on every rank)."""
        tensors = [t.detach() for t in tensors]
        if not tensors:
            return []
        flat = torch.cat([t.reshape(-1).to(self.device, torch.float32) for t in tensors])
        self._dist.all_reduce(flat)
        flat.mul_(self.scale)
        out, offset = [], 0
        for t in tensors:
            out.append(flat[offset:offset + t.numel()].view(t.shape))
            offset += t.numel()
        return out

    def reduce_iteration(self, params, loss: float, bad: bool, stop: bool,
                         snapshot: bool) -> Reduced:
        """Average the gradients of ``params`` over the ranks (in place: each ``.grad`` becomes a
        view of one all-reduced buffer), and share the loss and the requests, in one all-reduce."""
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flags = [0.0 if bad else float(loss), float(stop), float(snapshot)]
        flags += [float(bad and r == self.rank) for r in range(self.world_size)]
        extra = self._vec(flags).to(grads[0].dtype if grads else torch.float32)
        flat = torch.cat([g.detach().reshape(-1) for g in grads] + [extra])
        self._dist.all_reduce(flat)
        n = flat.numel() - len(flags)
        with torch.no_grad():
            if self.world_size > 1:
                flat[:n].mul_(self.scale)
            offset = 0
            for p in params:
                k = p.numel()
                p.grad = flat[offset:offset + k].view(p.shape)
                offset += k
        extra = flat[n:].tolist()
        return Reduced(loss=extra[0] / self.world_size, stop=extra[1] > 0,
                       snapshot=extra[2] > 0, bad_ranks=[r for r, b in enumerate(extra[3:]) if b])

    def gather(self, obj) -> list | None:
        """Every rank's ``obj`` (small, picklable) as a list on rank 0; None elsewhere."""
        out = [None] * self.world_size
        self._dist.all_gather_object(out, obj)   # all_gather: the NCCL path everyone uses
        return out if self.is_root else None

    def barrier(self) -> None:
        self._dist.barrier()

    def close(self, wait: bool = True) -> None:
        """Leave the group (after a barrier when ``wait``, so that no rank leaves while rank 0
        is still writing the last snapshot)."""
        if self._owns_group and self._dist.is_initialized():
            if wait:
                self.barrier()
            self._dist.destroy_process_group()
        if self._log_stream is not None:
            log.set_stream(None)
            self._log_stream = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(wait=exc_type is None)
        return False

    def describe(self, net) -> str:
        from .solver.snapshot_files import data_layers
        sizes = sorted({int(l.batch_size) for _, l in data_layers(net)
                        if getattr(l, "batch_size", None)})
        batch = (f"each rank runs the data layers' batch_size ({', '.join(map(str, sizes))}), "
                 f"the effective batch is {self.world_size} x that" if sizes else
                 f"each rank runs its own batches, the effective batch is {self.world_size} x one")
        return (f"Distributed training: {self.world_size} processes ({self.backend}); {batch}; "
                f"gradients are averaged over the ranks before every update; rank 0 tests, logs "
                f"and snapshots")


# -- the local launcher -----------------------------------------------------------------------------
def launch(train_argv: list[str], nprocs: int, what: str) -> int:
    """Run ``posenet-euler train <train_argv>`` in ``nprocs`` processes on this machine, as
    ``torchrun --standalone --nproc_per_node nprocs`` would, and return the job's exit status.

    SIGINT, SIGTERM and SIGHUP sent to this process go to every rank once (the ranks run in their
    own sessions, so a Ctrl-C in the terminal reaches them only this way).  When a rank fails the
    others are stopped.
    """
    from torch.distributed import TCPStore
    from torch.distributed.elastic.multiprocessing import DefaultLogsSpecs, start_processes

    # The launcher hosts the rendezvous store on a free port (torchrun's agent store), so no port
    # has to be picked and hoped free.
    store = TCPStore("127.0.0.1", 0, is_master=True, wait_for_workers=False)
    package_root = str(Path(__file__).resolve().parent.parent)
    path = os.environ.get("PYTHONPATH", "")
    base = {
        "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(store.port),
        "TORCHELASTIC_USE_AGENT_STORE": "True",
        "WORLD_SIZE": str(nprocs), "LOCAL_WORLD_SIZE": str(nprocs),
        "GROUP_RANK": "0", "GROUP_WORLD_SIZE": "1", "ROLE_WORLD_SIZE": str(nprocs),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")
        or str(max(1, (os.cpu_count() or 1) // nprocs)),
        "PYTHONPATH": package_root + (os.pathsep + path if path else ""),
    }
    envs = {i: dict(base, RANK=str(i), LOCAL_RANK=str(i), ROLE_RANK=str(i))
            for i in range(nprocs)}
    args = {i: ("-u", "-m", "posenet_euler", "train", *train_argv) for i in range(nprocs)}
    log.info(f"Starting {nprocs} training processes ({what}), rendezvous at 127.0.0.1:"
             f"{store.port}")
    relayed = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    # start_processes installs torchelastic's handlers (they raise); ours replace them for the
    # relayed signals, and all are put back afterwards.
    previous = {s: signal.getsignal(s) for s in (*relayed, signal.SIGQUIT)}
    pc = start_processes(name="posenet-euler-train", entrypoint=sys.executable, args=args,
                         envs=envs, logs_specs=DefaultLogsSpecs(log_dir=os.devnull))

    def forward(signum, frame):
        for pid in pc.pids().values():
            try:
                os.kill(pid, signum)
            except ProcessLookupError:
                pass

    try:
        for s in relayed:
            signal.signal(s, forward)
        result = pc.wait(timeout=-1, period=0.1)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        pc.close()
        del store
    if result is None or not result.is_failed():
        return 0
    first = min(result.failures.values(), key=lambda f: f.timestamp)
    code = first.exitcode if first.exitcode >= 0 else 128 - first.exitcode
    log.error(f"rank {first.local_rank} (pid {first.pid}) exited with status {first.exitcode}; "
              f"the other ranks were stopped")
    return code or 1
