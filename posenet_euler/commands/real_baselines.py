"""``posenet-euler real-baselines DIR``: baselines, oracle and Euler statistics of the seven
7-Scenes scenes from PoseNet's split files alone -> ``<out>/real_baselines.{json,md}``."""
from __future__ import annotations

import shlex
import sys
import time


def register(sub):
    p = sub.add_parser(
        "real-baselines", help="mean-pose baseline, nearest-pose oracle and Euler statistics of "
                               "the 7-Scenes split files (poses only)",
        description=__doc__)
    p.add_argument("trainval", metavar="DIR",
                   help="folder of PoseNet's <scene>_train.txt / <scene>_val.txt")
    p.add_argument("--scenes", default=None,
                   help="comma-separated scenes (default: all seven)")
    p.add_argument("--out", default="runs", help="output folder (default: runs)")
    p.add_argument("--results", metavar="PATH",
                   help="also write the figures with their provenance (command, commit, machine, "
                        "wall time, load) to PATH (make baselines: "
                        "experiments/real_baselines/results.json)")
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..paper import real_baselines as rb
    from ..paper.real_baselines_md import baseline_table, euler_table

    from ..results import Provenance, command_line, make_invocation, write_results

    t0 = time.perf_counter()
    prov = Provenance(command_line(argv=args._argv),
                      {"trainval": args.trainval, "scenes": args.scenes},
                      make_invocation("baselines"))
    scenes = args.scenes.split(",") if args.scenes else rb.SCENES
    doc = rb.build(args.trainval, scenes)
    command = "posenet-euler " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    js, md = rb.write(doc, args.out, command)
    print("\n".join(baseline_table(doc)) + "\n")
    print("\n".join(euler_table(doc)) + "\n")
    wrote = f"{js} and {md}"
    if args.results:
        write_results(args.results, {"scenes": doc}, prov)
        wrote = f"{js}, {md} and {args.results}"
    print(f"wrote {wrote} ({time.perf_counter() - t0:.1f} s)")
    return 0
