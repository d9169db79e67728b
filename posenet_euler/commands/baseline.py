"""``posenet-euler baseline``: the error of always predicting the mean training pose."""
from __future__ import annotations


def register(sub):
    p = sub.add_parser("baseline", help="errors of always predicting the mean training pose",
                       description="Evaluate the mean-pose baseline on a scene's test split and "
                                   "write runs/<scene>/mean_pose_baseline/summary.json.")
    p.add_argument("scene", help="scene name")
    p.add_argument("--model", default="posenet_euler",
                   help="whose LMDB to read (its size and label layout; default posenet_euler)")
    p.add_argument("--runs", default="runs")
    p.add_argument("--data", default="data")
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..paper.baseline import scene_baseline
    from ..paper.eval_results import summary_lines
    for line in summary_lines(scene_baseline(args.scene, args.model, args.runs, args.data)):
        print(f"mean pose baseline: {line}")
    return 0
