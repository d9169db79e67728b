"""``posenet-euler proxy-study DIR``: the Table 1 proxy as a study (seeds, two solvers, newer losses).

Cells = scene x method x solver x seed (posenet_euler.paper.proxy.study): the synthetic room
rendered along each scene's real trajectories from PoseNet's split files in DIR, each cell a
training of a small net (or, with --model paper, of the paper's GoogLeNet nets) evaluated on the
scene's test frames. The ledger (--out, one record per cell) is resumed: complete cells are
skipped, renders and LMDBs already built are kept. Prints a banner with the number of cells and
the expected time, and progress per stage with the time left; writes the table and the figure
beside the ledger.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t != "")


def add_common(p, *, out: str, jobs: int = 1) -> None:
    """The options proxy-study and table1-proxy share."""
    p.add_argument("trainval", metavar="DIR",
                   help="folder of PoseNet's <scene>_train.txt / <scene>_val.txt")
    p.add_argument("--every", type=int, default=2, help="keep every n-th frame of each split file")
    p.add_argument("--iterations", type=int, default=1500, help="training iterations a cell")
    p.add_argument("--data", default="data/proxy", help="where the renders and LMDBs go")
    p.add_argument("--runs", default="runs/proxy_study", help="where the cells' run folders go")
    p.add_argument("--out", default=out, help="the ledger (results file) to write and resume")
    p.add_argument("--workers", type=int, default=2, help="render and LMDB processes")
    p.add_argument("--threads", type=int, default=1, help="torch threads per training")
    p.add_argument("--jobs", type=int, default=jobs,
                   help=f"cells trained at a time, each in its own process (default {jobs})")
    p.add_argument("--make", default=None, help=argparse.SUPPRESS)


def register(sub):
    from ..paper.proxy.study import METHODS, SCENES, SOLVERS
    p = sub.add_parser("proxy-study", help="the Table 1 proxy over seeds, AdaGrad and newer "
                                           "losses (resumable ledger)", description=__doc__)
    add_common(p, out="experiments/proxy_study/results.json")
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scenes")
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated methods (default all: {', '.join(METHODS)})")
    p.add_argument("--solvers", default=None,
                   help=f"comma-separated solvers (default: {','.join(SOLVERS)} for the small "
                        f"nets, adagrad as shipped for --model paper; adagrad-lrX[-wdY] is AdaGrad "
                        f"at another base_lr / weight_decay)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    p.add_argument("--model", default="small", choices=("small", "paper"),
                   help="small: the CPU nets of caffe_models/*_small; paper: the GoogLeNet nets "
                        "caffe_models/posenet_euler and posenet_quaternion (AdaGrad as shipped)")
    p.add_argument("--adagrad-lr", type=float, default=None,
                   help="base_lr of the adagrad cells (default: the paper solver's, 1e-3)")
    p.add_argument("--adagrad-wd", type=float, default=None,
                   help="weight_decay of the adagrad cells (default: the paper solver's, 0.5)")
    p.add_argument("--report", action="store_true",
                   help="train nothing: render the ledger's table and figure as they stand")
    p.add_argument("--loss-curves", metavar="PNG", default=None,
                   help="with --report: also plot the training loss of every cell of the "
                        "ledger (from its run folder's train.log) into PNG")
    p.add_argument("--with", dest="also", action="append", default=[], metavar="LEDGER",
                   help="with --loss-curves: also the cells of this ledger (repeatable)")
    p.set_defaults(func=run, _parser=p)
    return p


def make_info(args, target: str) -> dict | None:
    """How make ran this command (its command-line variables, so ``make -n`` with them gives the
    same command back: tools/docs.py), or None outside make."""
    if not args.make:
        return None
    from ..results import make_invocation
    return make_invocation(args.make) or {"target": args.make, "vars": {"TRAINVAL": args.trainval}}


def run(args) -> int:
    from ..paper.proxy import study as proxy_study, study_report as report

    if args.report:
        if args.loss_curves:
            from ..paper.proxy.train import loss_curves
            from ..results import read_results
            recs = [r for f in [args.out, *args.also] for r in read_results(f).get("records", [])]
            png = loss_curves(recs, args.loss_curves)
            print(f"wrote {png}" if png else f"no train.log beside the cells of {args.out}")
        return finish(args.out, report.study_md, ledger_written=False)
    solvers = (args.solvers.split(",") if args.solvers else
               (["adagrad"] if args.model == "paper" else list(proxy_study.SOLVERS)))
    seeds = _ints(args.seeds)
    doc = proxy_study.study(
        args.trainval, scenes=tuple(args.scenes.split(",")), methods=tuple(args.methods.split(",")),
        solvers=tuple(solvers), seeds=seeds, study_seeds=max(3, len(seeds)),
        iterations=args.iterations, every=args.every, family=args.model, data=args.data,
        runs=args.runs, out=args.out, adagrad_lr=args.adagrad_lr, adagrad_wd=args.adagrad_wd,
        workers=args.workers, threads=args.threads, jobs=args.jobs, command=["posenet-euler", *sys.argv[1:]],
        make=make_info(args, "proxy-study"))
    return finish(args.out, report.study_md)


def finish(out, render, ledger_written: bool = True) -> int:
    """Render the ledger's table (printed and written beside it) and the figure."""
    from ..files import atomic_write
    from ..paper.proxy import study_report as report
    from ..results import read_results

    full = read_results(out)
    text = render(full)
    folder = Path(out).parent
    atomic_write(folder / "table.md", text)
    png = report.plot(full, folder / "proxy_study.png")
    print(text)
    print(f"wrote {out + ', ' if ledger_written else ''}{folder / 'table.md'}"
          + (f" and {png}" if png else ""))
    return 0
