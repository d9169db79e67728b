"""``posenet-euler demo``: the whole pipeline on the synthetic scene, nothing to download
(:func:`posenet_euler.paper.demo.run_demo`)."""
from __future__ import annotations

import os

from ..fastpath import FastPath
from .run import add_run_arguments


def register(sub):
    p = sub.add_parser("demo", help="render the synthetic scene, train both small nets, compare",
                       description="Render the synthetic scene (if missing), build its LMDBs, "
                                   "train the small Euler net and the small quaternion net, "
                                   "evaluate both and the mean-pose baseline, print the "
                                   "comparison.")
    p.add_argument("--scene", default="synthetic", help="scene folder name under data/7scenes/")
    p.add_argument("--seed", type=int, default=0, help="seed of the rendered scene")
    p.add_argument("--beta", type=float, help="β of the quaternion net's loss (default: its "
                   "prototxt's, 2000, chosen for the synthetic hall)")
    p.add_argument("--resume", action="store_true",
                   help="continue a stopped demo: keep finished trainings, resume the "
                        "interrupted one from its snapshot, then compare (make demo RESUME=1)")
    p.add_argument("--results", metavar="PATH",
                   help="also write the table's figures with their provenance (command, commit, "
                        "settings, machine, wall time, load) to PATH (make demo: "
                        "experiments/demo/results.json)")
    add_run_arguments(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..paper.demo import run_demo
    from ..results import Provenance, command_line, make_invocation
    prov = Provenance(command_line(argv=args._argv), {
        "scene": args.scene, "seed": args.seed, "beta": args.beta, "iterations": args.iterations,
        "gpu": args.gpu, "resume": args.resume,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}, make_invocation("demo"))
    print(run_demo(args.scene, runs=args.runs, data=args.data, seed=args.seed, beta=args.beta,
                   iterations=args.iterations, workers=args.workers, gpu=args.gpu,
                   fastpath=FastPath.from_args(args), resume=args.resume,
                   results=args.results, provenance=prov))
    return 0
