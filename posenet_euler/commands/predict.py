"""``posenet-euler predict``: the pose of each image, from a deploy net and its weights."""
from __future__ import annotations

import numpy as np

from ..errors import ConfigError, DataError
from ..pose.conventions import for_dataset


def register(sub):
    p = sub.add_parser("predict", help="print the camera pose of each image",
                       description="Resize each image as the training LMDB was, centre-crop it to "
                                   "the deploy net's input, subtract the mean image and print "
                                   "position (m), Euler angles (yaw pitch roll, °) and quaternion.")
    p.add_argument("images", nargs="+", help="image files (PNG/JPEG)")
    p.add_argument("--model", required=True, help="deploy prototxt (an Input blob 'data')")
    p.add_argument("--weights", required=True, help=".caffemodel (or .caffemodel.h5)")
    p.add_argument("--lmdb", help="the training LMDB folder: its manifest gives the resize, the "
                                  "mean image and the Euler convention")
    p.add_argument("--mean", help="mean .binaryproto (default: the LMDB folder's)")
    p.add_argument("--resize", help="WIDTHxHEIGHT or shorter side (default: the manifest's, else "
                                    "455x256)")
    p.add_argument("--gpu", help="GPU id (default: CPU)")
    p.set_defaults(func=run, _parser=p)


def _mean_crop(mean: np.ndarray, c: int, h: int, w: int, where: str) -> np.ndarray:
    m = mean.reshape(mean.shape[-3:])
    if m.shape[0] != c or m.shape[1] < h or m.shape[2] < w:
        raise DataError(f"{where}: mean image is {m.shape[2]}x{m.shape[1]}x{m.shape[0]} (WxHxC), "
                        f"smaller than the net input {w}x{h}x{c}")
    y, x = (m.shape[1] - h) // 2, (m.shape[2] - w) // 2
    return m[:, y:y + h, x:x + w]


def run(args) -> int:
    import cv2
    import torch

    from ..caffe.io import read_binaryproto
    from ..data.labels import POSE_FRAME, quat_of_rotation
    from ..data.lmdb_writer import resize_image
    from ..data.manifest import Manifest, parse_resize
    from ..devices import select_device
    from ..paper.eval_net import detect_head_blobs, input_shape, load_net, prepare_net_param
    from ..pose import geometry

    manifest = None
    if args.lmdb:
        manifest = Manifest.find(args.lmdb)
        if manifest is None:
            raise ConfigError(f"--lmdb {args.lmdb}: no manifest.json there")
    dataset = manifest.dataset if manifest else "7scenes"
    conv = manifest.euler_convention() if manifest else for_dataset(dataset)
    resize = parse_resize(args.resize or (manifest and manifest.resize) or "455x256")
    mean_path = args.mean or (manifest.mean_path() if manifest else None)
    net_param, _ = prepare_net_param(args.model)
    c, h, w = input_shape(net_param)
    xyz_blob, rot_blob = detect_head_blobs(net_param)
    mean = _mean_crop(read_binaryproto(mean_path), c, h, w, mean_path) if mean_path else 0.0
    net = load_net(net_param, args.weights, select_device(args.gpu, quiet=True),
                   (xyz_blob, rot_blob))
    for path in args.images:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: cannot read this image")
        img = resize_image(img, resize).transpose(2, 0, 1).astype(np.float32)
        if img.shape[1] < h or img.shape[2] < w:
            raise DataError(f"{path}: resized to {img.shape[2]}x{img.shape[1]}, smaller than the "
                            f"net input {w}x{h}")
        y, x = (img.shape[1] - h) // 2, (img.shape[2] - w) // 2
        x_in = (img[:, y:y + h, x:x + w] - mean)[None]
        with torch.no_grad():
            net.forward(data=torch.from_numpy(np.ascontiguousarray(x_in)))
        pos = net.blobs[xyz_blob][0].cpu().numpy().astype(np.float64)
        rot = net.blobs[rot_blob][0].cpu().numpy().astype(np.float64)
        q = quat_of_rotation(rot, conv, dataset, f"blob '{rot_blob}'")
        # Angles of the LMDB's convention, as eval's per_frame.csv gives them.
        ang = (geometry.wrap_degrees(rot) if rot.shape[-1] == 3
               else conv.label_from_matrix(geometry.quat_to_matrix(q), tol=None))
        print(f"{path}: position {pos[0]:.4f} {pos[1]:.4f} {pos[2]:.4f} m; "
              + " ".join(f"{n} {a:.2f}" for n, a in zip(conv.angle_names(), ang))
              + f" deg; quaternion wxyz ({POSE_FRAME}) {q[0]:.5f} {q[1]:.5f} {q[2]:.5f} {q[3]:.5f}")
    return 0
