"""``posenet-euler poses SCENE``: how the scene's rotations look as Euler labels, per split
(:func:`posenet_euler.paper.poses.scene_poses`)."""
from __future__ import annotations

from ..pose.conventions import ROTATIONS, SEQUENCES


def register(sub):
    p = sub.add_parser(
        "poses", help="Euler label ranges, wrap jumps and gimbal lock of a scene's poses",
        description="Read a 7-Scenes or Cambridge scene's poses and report, per split and under "
                    "an Euler convention, each angle's range, the share of consecutive frame pairs "
                    "whose angle jumps across the +-180 deg wrap, and the share of frames within "
                    "--gimbal-deg of gimbal lock; write a histogram of the three angles.")
    p.add_argument("scene", metavar="SCENE|PATH",
                   help="a scene name (looked up in <data>/7scenes/ and <data>/cambridge/) or a folder")
    p.add_argument("--data", default=None,
                   help="data folder (default: $POSENET_EULER_DATA or ./data)")
    p.add_argument("--euler-seq", default="ZYX", choices=SEQUENCES, metavar="SEQ",
                   help="axis sequence, uppercase intrinsic / lowercase extrinsic (scipy's naming); "
                        "default ZYX = Z-Y'-X'' (yaw, pitch, roll), the paper's")
    p.add_argument("--rotation", default=None, choices=ROTATIONS,
                   help="rotation decomposed (default: the one the paper's labels use: 7-Scenes "
                        "camera-to-world, Cambridge world-to-camera i.e. its quaternion as given)")
    p.add_argument("--gimbal-deg", type=float, default=15.0,
                   help="a frame counts as near gimbal lock within this many degrees (default 15)")
    p.add_argument("--png", default=None,
                   help="histogram PNG (default: beside the data, "
                        "<scene folder>/poses_<SEQ>_<rotation>.png)")
    p.add_argument("--json", default=None, help="also write the reports as JSON here")
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..paper.poses import scene_poses
    rep = scene_poses(args.scene, args.data, euler_seq=args.euler_seq, rotation=args.rotation,
                      gimbal_deg=args.gimbal_deg, png=args.png, json_path=args.json)
    for line in rep.lines:
        print(line)
    for path in rep.written:
        print(f"wrote {path}")
    return 0
