"""``posenet-euler train``: train or finetune from a solver prototxt, like ``caffe train``.

Flags are Caffe's (``--solver``, ``--weights``, ``--snapshot``, ``--gpu``, ``--sigint_effect``,
``--sighup_effect``, ``--level``, ``--stage``; the single-dash spellings work too), plus
``--iterations`` to override max_iter and ``--progress_seconds`` for a progress line between the
display lines of long runs.  ``--channels-last``, ``--compile``, ``--amp bf16|fp16`` and
``--cudnn-benchmark`` opt into the fast paths of :mod:`posenet_euler.fastpath` (not Caffe-faithful;
the log names each one on); float32, NCHW, eager is the default. The work is
:func:`posenet_euler.training.train`.

Several GPUs (``--gpu 0,1`` / ``--gpu all``) or ``--cpu-procs N`` start one process per GPU (or N
on the CPU) through :func:`posenet_euler.distributed.launch`; under ``torchrun`` the command joins
the job instead (docs/distributed.md).
"""
from __future__ import annotations

from .. import fastpath
from ..training import SIGNAL_EFFECTS
from . import add_python_path


def _flag(p, name, **kw):
    p.add_argument(f"--{name}", f"-{name}", dest=name, **kw)


def register(sub):
    p = sub.add_parser(
        "train", help="train or finetune a model from a solver prototxt (caffe train)",
        description="Train or finetune a model (caffe train). Snapshots are Caffe's "
                    "<prefix>_iter_<N>.caffemodel / .solverstate (or .h5) plus a .resume.json "
                    "that makes a resumed run continue exactly.")
    _flag(p, "solver", required=True, help="the solver definition prototxt")
    _flag(p, "weights", help="pretrained weights to finetune from, separated by ','; "
                             "cannot be given together with --snapshot")
    _flag(p, "snapshot", help="a .solverstate (or .solverstate.h5) to resume training from")
    _flag(p, "gpu", help="GPU device id ('0'); several ids ('0,1') or 'all' train with one process "
                         "per GPU (the effective batch is #GPUs x batch_size). Default: the "
                         "solver's solver_mode/device_id when CUDA is available, else the CPU (a "
                         "solver that sets solver_mode: GPU or device_id refuses a machine "
                         "without that GPU, as Caffe does; --cpu-procs 1 trains on the CPU); "
                         "under torchrun, GPU LOCAL_RANK")
    p.add_argument("--cpu-procs", "--cpu_procs", "-cpu_procs", dest="cpu_procs", type=int,
                   metavar="N", help="train with N processes on the CPU (torch.distributed over "
                                     "gloo; the effective batch is N x batch_size); 1: this "
                                     "process, on the CPU whatever the solver's solver_mode")
    _flag(p, "iterations", type=int, help="override the solver's max_iter")
    _flag(p, "sigint_effect", default="stop", choices=SIGNAL_EFFECTS,
          help="action on SIGINT (and SIGTERM): stop (after the snapshot that "
               "snapshot_after_train asks for), snapshot, or none (default stop)")
    _flag(p, "sighup_effect", default="snapshot", choices=SIGNAL_EFFECTS,
          help="action on SIGHUP (default snapshot, then continue)")
    _flag(p, "level", type=int, default=0, help="net state level (default 0)")
    _flag(p, "stage", default="", help="net state stages, separated by ','")
    _flag(p, "progress_seconds", type=float, default=60.0,
          help="log a progress line (iteration, loss, lr, speed, time left) at most this often "
               "between display lines; 0 turns it off (default 60)")
    fastpath.add_arguments(p)
    add_python_path(p)
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..training import train
    train(args.solver, weights=args.weights, snapshot=args.snapshot, gpu=args.gpu,
          cpu_procs=args.cpu_procs, iterations=args.iterations, sigint_effect=args.sigint_effect,
          sighup_effect=args.sighup_effect, level=args.level, stages=args.stage.split(","),
          progress_seconds=args.progress_seconds, fastpath=fastpath.FastPath.from_args(args))
    return 0
