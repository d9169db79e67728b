"""``posenet-euler lmdb SCENE|PATH``: a scene folder → train/test LMDBs, mean image, manifest."""
from __future__ import annotations

import argparse
import shlex
import sys

from ..pose.conventions import ROTATIONS, SEQUENCES
from ..data import lmdb_writer, scenes

HELP = "build the train/test LMDBs and the mean image of a 7-Scenes or Cambridge scene"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", metavar="SCENE|PATH",
                   help="a scene name (looked up in <data>/7scenes/ and <data>/cambridge/) or a folder")
    p.add_argument("--data", default=None,
                   help="data folder (default: $POSENET_EULER_DATA or ./data)")
    p.add_argument("--out", default=None,
                   help="output folder of a single layout (default: <data>/lmdb/<scene> for the "
                        "paper's 455x256 Euler labels, with a suffix for anything else: "
                        "<scene>_quaternion, <scene>_85x64, <scene>_YXZ)")
    p.add_argument("--resize", default="455x256",
                   help="WIDTHxHEIGHT (PoseNet: 455x256), the shorter side (256), or none")
    p.add_argument("--encoded", choices=("png", "jpg"), default=None,
                   help="store encoded images (Datum.encoded) instead of raw pixels")
    p.add_argument("--workers", type=int, default=None,
                   help="decode/resize processes (default: all cores; 1: no pool)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training-order shuffle")
    p.add_argument("--layout", default="euler", type=_layouts, metavar="LAYOUT[,LAYOUT]",
                   help="label layout(s) in float_data: euler = x y z yaw pitch roll (degrees), "
                        "quaternion/posenet7 = x y z w p q r (PoseNet's); 'euler,quaternion' "
                        "builds both from one decode of each image (make lmdb)")
    p.add_argument("--missing", action="store_true",
                   help="keep each existing build whose manifest matches (an existing one that "
                        "does not is an error); build only the missing layouts")
    p.add_argument("--euler-seq", default="ZYX", choices=SEQUENCES, metavar="SEQ",
                   help="Euler axis sequence of the labels, uppercase intrinsic / lowercase "
                        "extrinsic (scipy's naming, e.g. ZYX, YXZ, zxz); default ZYX = Z-Y'-X'' "
                        "(yaw, pitch, roll), the paper's")
    p.add_argument("--rotation", default=None, choices=ROTATIONS,
                   help="rotation the Euler labels decompose (default: the paper's, the "
                        "dataset's own: 7-Scenes camera-to-world, Cambridge world-to-camera i.e. "
                        "its quaternion as given)")
    p.add_argument("--labels", nargs="+", metavar=("SOURCE", "DIR"), default=None,
                   help="where the poses come from: pose.txt (default: the scene's own files) or "
                        "'posenet-trainval DIR': PoseNet's DIR/<scene>_{train,val}.txt, images "
                        "from the scene folder (the manifest records the assumed convention)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def _layouts(text: str) -> list[str]:
    from ..data.labels import canonical_layout
    try:
        out = [canonical_layout(t) for t in text.split(",") if t.strip()]
    except Exception as exc:   # argparse turns this into a usage error
        raise argparse.ArgumentTypeError(str(exc)) from None
    twice = sorted({k for k in out if out.count(k) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"'{text}' names {', '.join(twice)} more than once; "
                                         f"give each label layout once")
    if not out:
        raise argparse.ArgumentTypeError(f"'{text}' names no label layout")
    return out


def register(sub) -> None:
    p = sub.add_parser("lmdb", help=HELP, description=HELP)
    add_arguments(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..data.builds import ensure_builds
    from ..data.trainval import load_labelled_scene
    scene = load_labelled_scene(args.scene, args.data, args.labels)
    opts = lmdb_writer.BuildOptions(resize=args.resize, encoded=args.encoded,
                                    workers=args.workers, seed=args.seed,
                                    progress=not args.quiet, euler_seq=args.euler_seq,
                                    rotation=args.rotation)
    command = getattr(args, "_command", None) or "posenet-euler lmdb " + " ".join(
        shlex.quote(a) for a in sys.argv[1:] if a != "lmdb")
    for b in ensure_builds(scene, scenes.data_root(args.data), args.layout, opts, out=args.out,
                           rebuild=not args.missing, command=command):
        m = b.manifest
        counts = ", ".join(f"{k} {v['count']}" for k, v in m["splits"].items())
        labels = m["label_layout"]
        if labels == "euler":
            conv = m["euler_convention"]
            labels += f" {' '.join(m['label_fields'][3:])} ({conv['euler_seq']} of the " \
                      f"{conv['rotation']} rotation)"
        print(f"{'wrote' if b.built else 'kept'} {b.folder} ({counts} frames, {m['resize']}, "
              f"labels {labels})")
    return 0


def main(argv=None, prog: str = "scene_to_lmdb.py") -> int:
    """Entry point of converters/scene_to_lmdb.py: same options, same implementation."""
    from ..errors import PosenetEulerError

    p = argparse.ArgumentParser(prog=prog, description=HELP)
    add_arguments(p)
    args = p.parse_args(argv)
    args._command = " ".join(shlex.quote(a) for a in [prog] + list(sys.argv[1:] if argv is None
                                                                   else argv))
    try:
        return run(args)
    except PosenetEulerError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
