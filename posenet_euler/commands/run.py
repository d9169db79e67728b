"""``posenet-euler run``: LMDB (if missing) → train → evaluate one model on one scene."""
from __future__ import annotations

from .. import fastpath


def add_run_arguments(p) -> None:
    p.add_argument("--runs", default="runs", help="runs folder (default runs/)")
    p.add_argument("--data", default="data", help="data folder (default data/)")
    p.add_argument("--gpu", help="GPU id (default: CPU)")
    p.add_argument("--iterations", type=int, help="override the solver's max_iter")
    p.add_argument("--workers", type=int, help="LMDB build processes (default: all cores)")
    fastpath.add_arguments(p)   # passed on to each `posenet-euler train`


def register(sub):
    p = sub.add_parser("run", help="train and evaluate one model on one scene (make train)",
                       description="Build the scene's LMDB if missing, train a model of "
                                   "caffe_models/ into runs/<scene>/<model>/, evaluate the last "
                                   "snapshot on the test split. An earlier run's files in that "
                                   "folder move to its previous/ first; Ctrl-C stops with a "
                                   "snapshot and prints the command that resumes.")
    p.add_argument("scene", help="scene name (data/7scenes/<scene> or data/cambridge/<scene>) or folder")
    p.add_argument("--model", default="posenet_euler", help="a folder of caffe_models/ "
                                                            "(default posenet_euler)")
    p.add_argument("--weights", help="initial weights, e.g. a GoogLeNet .caffemodel for the trunk")
    p.add_argument("--beta", type=float, help="orientation loss weight (β of PoseNet's loss, w2 of "
                                              "the Euler loss); default: the prototxt's")
    p.add_argument("--tag", help="suffix of the run folder (runs/<scene>/<model>-<tag>)")
    p.add_argument("--no-eval", action="store_true", help="train only")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in runs/<scene>/<model> from its latest snapshot "
                        "(exactly, as train --snapshot), then evaluate (make train RESUME=1)")
    add_run_arguments(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..paper import experiment

    r, weights, summary = experiment.run_experiment(
        args.scene, args.model, runs=args.runs, data=args.data, tag=args.tag,
        iterations=args.iterations, orientation_weight=args.beta, workers=args.workers,
        weights=args.weights, gpu=args.gpu, fastpath=fastpath.FastPath.from_args(args),
        resume=args.resume, evaluate=not args.no_eval)
    print(f"{r.folder}: trained {r.max_iter} iterations -> {weights}")
    return 0
