"""``posenet-euler sweep``: β (quaternion) and w2 (Euler) sensitivity; the work is
:func:`posenet_euler.paper.sweep.run_sweep`."""
from __future__ import annotations

from ..fastpath import FastPath
from .run import add_run_arguments


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split(",") if t.strip()]


def register(sub):
    p = sub.add_parser("sweep", help="train over a range of β (quaternion) and w2 (Euler)",
                       description="Train the quaternion net over a range of β and the Euler "
                                   "net over a range of w2 (same iterations each), then the "
                                   "Euler net with other label sequences and the wrapped "
                                   "EulerLoss; write runs/<scene>/sweep.{md,json,png}.")
    p.add_argument("scene", nargs="?", default="synthetic")
    p.add_argument("--betas", default="1,10,100,500,2000", help="β values of the quaternion loss")
    p.add_argument("--w2", default="0.3,1,3", help="w2 values of the Euler loss")
    p.add_argument("--euler-seqs", default="ZYX,YXZ",
                   help="Euler sequences to compare with w2 = 1 (the first is the default; give one "
                        "whose first axis is the world's vertical: Z for z-up scenes such as the "
                        "synthetic one, Y for 7-Scenes' y-down world)")
    p.add_argument("--no-euler-loss", action="store_true",
                   help="skip the EuclideanLoss vs EulerLoss (wrapped difference) comparison")
    p.add_argument("--euler-model", default="posenet_euler_small")
    p.add_argument("--quaternion-model", default="posenet_quaternion_small")
    p.add_argument("--results", metavar="PATH",
                   help="also write the table's figures with their provenance to PATH "
                        "(make sweep: experiments/sweep/results.json)")
    add_run_arguments(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..paper.sweep import run_sweep
    from ..results import Provenance, command_line, make_invocation
    prov = Provenance(command_line(argv=args._argv), {k: v for k, v in vars(args).items()
                                       if not k.startswith("_") and k != "func"},
                      make_invocation("sweep"))
    table, files = run_sweep(
        args.scene, runs=args.runs, data=args.data, betas=_floats(args.betas), w2=_floats(args.w2),
        euler_seqs=args.euler_seqs.split(","), euler_loss=not args.no_euler_loss,
        euler_model=args.euler_model, quaternion_model=args.quaternion_model,
        iterations=args.iterations, workers=args.workers, gpu=args.gpu,
        fastpath=FastPath.from_args(args), results_path=args.results, provenance=prov)
    print(table)
    print(f"wrote {', '.join(map(str, files[:-1]))} and {files[-1]}")
    return 0
