"""``posenet-euler table1-proxy DIR``: the Table 1 proxy, the proxy study's 1-seed Adam subset.

For each 7-Scenes scene: render the synthetic room along the scene's real trajectories from
PoseNet's split files in DIR, build the LMDBs, train the small Euler (ZYX) and quaternion (β 500)
nets with seed 0 under their Adam solver, and the Euler net with YZX labels on Office; the cells
go into the proxy study's ledger (``posenet-euler proxy-study``, the same settings), which a
re-run resumes (complete cells, renders and LMDBs are skipped), and the table is rendered from it.
"""
from __future__ import annotations

import sys

from .proxy_study import add_common, finish, make_info


def register(sub):
    p = sub.add_parser("table1-proxy", help="Table 1 proxy: the synthetic room along the real "
                                            "7-Scenes trajectories, both small nets, seed 0",
                       description=__doc__)
    # two cells at a time, one torch thread each: 15 cells in about 30 min on 2 cores
    add_common(p, out="experiments/proxy_study/results.json", jobs=2)
    p.add_argument("--scenes", default=None, help="comma-separated scenes (default: all seven)")
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..paper.proxy import study as proxy_study, study_report as report

    scenes = tuple(args.scenes.split(",")) if args.scenes else proxy_study.SCENES
    proxy_study.study(args.trainval, scenes=scenes, methods=("euler", "euler_yzx", "quaternion"),
                      solvers=("adam",), seeds=(0,), iterations=args.iterations, every=args.every,
                      data=args.data, runs=args.runs, out=args.out, workers=args.workers,
                      threads=args.threads, jobs=args.jobs, command=["posenet-euler", *sys.argv[1:]],
                      make=make_info(args, "table1-proxy"))
    return finish(args.out, report.table1_md)
