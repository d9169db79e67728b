"""``posenet-euler eval``: every test frame once → median / mean errors, per_frame.csv, plots."""
from __future__ import annotations

from pathlib import Path

from ..pose.conventions import ROTATIONS, SEQUENCES
from ..errors import UsageError
from . import add_python_path


def register(sub):
    p = sub.add_parser(
        "eval", help="pose errors of a trained model over every frame of a test LMDB",
        description="Run a TEST net over every frame of a test LMDB once (centre crop, mean "
                    "subtraction), print the median and mean position and orientation errors, and "
                    "write per_frame.csv, summary.json and plots.")
    p.add_argument("--model", required=True,
                   help="deploy prototxt (Input 'data'); a train_val net also works")
    p.add_argument("--weights", required=True, help="trained .caffemodel (or .caffemodel.h5)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--lmdb", help="the test LMDB folder")
    src.add_argument("--scene", help="scene name: <data>/lmdb/<scene>/test_lmdb and its mean")
    p.add_argument("--data", default=None,
                   help="data folder for --scene (default: $POSENET_EULER_DATA or ./data)")
    p.add_argument("--label", choices=("euler", "quaternion", "posenet7"), default=None,
                   help="label layout (default: the manifest's; inferred from the label size "
                        "without one)")
    p.add_argument("--euler-seq", default=None, choices=SEQUENCES, metavar="SEQ",
                   help="Euler axis sequence of the net's angles (scipy's naming); must be the "
                        "one the LMDB's manifest records (default: the manifest's)")
    p.add_argument("--rotation", default=None, choices=ROTATIONS,
                   help="rotation the net's Euler angles decompose; must be the manifest's "
                        "(default: the manifest's; with --euler-seq alone, the dataset's own)")
    p.add_argument("--mean", default=None,
                   help="mean image .binaryproto (default: the one beside the LMDB)")
    p.add_argument("--no-mean", action="store_true", help="subtract no mean image")
    p.add_argument("--out", default=None, help="output folder (default: the weights' folder)")
    p.add_argument("--batch", type=int, default=32, help="frames per forward pass (default 32)")
    p.add_argument("--gpu", nargs="?", const="0", default=None,
                   help="run on a GPU (optionally its id; default: CPU)")
    p.add_argument("--xyz-blob", default=None,
                   help="position output blob (default: the last head's InnerProduct '*xyz*')")
    p.add_argument("--rot-blob", default=None,
                   help="orientation output blob (default: the last head's '*rot*', '*euler*', "
                        "'*wpqr*' or '*quat*')")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--mc-samples", type=int, default=0, metavar="N",
                   help="Bayesian PoseNet: N forwards per frame with dropout sampled; the mean is "
                        "the prediction, the trace of the samples' covariance the uncertainty "
                        "(uncertainty.csv, uncertainty.png)")
    add_python_path(p)
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..devices import select_device
    from ..paper.evaluate import evaluate_to, summary_lines

    if args.mean and args.no_mean:
        raise UsageError("give --mean or --no-mean, not both")
    if args.scene:
        from ..data.scenes import data_root
        lmdb = data_root(args.data) / "lmdb" / args.scene / "test_lmdb"
    else:
        lmdb = Path(args.lmdb)
    s = evaluate_to(args.out, args.model, args.weights, lmdb, plots=not args.no_plots,
                    label=args.label, mean=args.mean, no_mean=args.no_mean, batch=args.batch,
                    device=select_device(args.gpu), xyz_blob=args.xyz_blob,
                    rot_blob=args.rot_blob, euler_seq=args.euler_seq, rotation=args.rotation,
                    mc_samples=args.mc_samples)
    if s.get("mc_dropout"):
        from ..paper.bayesian import summary_line
        print(summary_line(s["mc_dropout"]))
    for line in summary_lines(s):
        print(line)
    out = Path(s["out"])
    print(f"{s['frames']} frames; wrote {out / 'per_frame.csv'}, {out / 'summary.json'}"
          + ("" if args.no_plots else " and plots"))
    return 0
