"""The pose of single images from a deploy net and its weights (``posenet-euler predict``).

Each image is resized as the training LMDB was (its :class:`~posenet_euler.data.manifest.Manifest`
says how), centre-cropped to the net's input, the mean image subtracted at the crop, and pushed
through the net; the orientation output becomes a camera-to-world quaternion the way ``eval``
turns it into one (:func:`posenet_euler.data.labels.quat_of_rotation`), so both state the same
pose, and the Euler angles are those of the LMDB's convention.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, DataError
from ..image_size import check_image_pixels
from ..pose.conventions import EulerConvention, for_dataset


@dataclass
class Prediction:
    image: str
    position: np.ndarray        # (3,) metres
    angles: np.ndarray          # (3,) degrees, of ``convention``
    quaternion: np.ndarray      # (4,) w x y z of the camera-to-world rotation
    convention: EulerConvention

    def line(self) -> str:
        from ..data.labels import POSE_FRAME
        p, q = self.position, self.quaternion
        return (f"{self.image}: position {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m; "
                + " ".join(f"{n} {a:.2f}" for n, a in zip(self.convention.angle_names(),
                                                           self.angles))
                + f" deg; quaternion wxyz ({POSE_FRAME}) {q[0]:.5f} {q[1]:.5f} {q[2]:.5f} "
                  f"{q[3]:.5f}")


def _mean_crop(mean: np.ndarray, c: int, h: int, w: int, where: str) -> np.ndarray:
    m = mean.reshape(mean.shape[-3:])
    if m.shape[0] != c or m.shape[1] < h or m.shape[2] < w:
        raise DataError(f"{where}: mean image is {m.shape[2]}x{m.shape[1]}x{m.shape[0]} (WxHxC), "
                        f"smaller than the net input {w}x{h}x{c}")
    y, x = (m.shape[1] - h) // 2, (m.shape[2] - w) // 2
    return m[:, y:y + h, x:x + w]


def predict(images, model, weights, *, lmdb=None, mean=None, resize=None, gpu=None
            ) -> list[Prediction]:
    """One :class:`Prediction` per image file."""
    import cv2
    import torch

    from ..caffe.io import read_binaryproto
    from ..data.labels import quat_of_rotation
    from ..data.lmdb_writer import resize_image
    from ..data.manifest import Manifest, parse_resize
    from ..devices import select_device
    from ..inputs import check_input
    from ..pose import geometry
    from .eval_net import detect_head_blobs, input_shape, load_net, prepare_net_param

    manifest = None
    if lmdb:
        manifest = Manifest.find(lmdb)
        if manifest is None:
            raise ConfigError(f"--lmdb {lmdb}: no manifest.json there")
    dataset = manifest.dataset if manifest else "7scenes"
    conv = manifest.euler_convention() if manifest else for_dataset(dataset)
    size = parse_resize(resize or (manifest and manifest.resize) or "455x256")
    mean_path = mean or (manifest.mean_path() if manifest else None)
    net_param, _ = prepare_net_param(model)
    c, h, w = input_shape(net_param)
    xyz_blob, rot_blob = detect_head_blobs(net_param)
    mean_arr = _mean_crop(read_binaryproto(mean_path), c, h, w, mean_path) if mean_path else 0.0
    net = load_net(net_param, weights, select_device(gpu, quiet=True), (xyz_blob, rot_blob))
    out = []
    for path in images:
        check_input(path, "image", None, DataError)     # a FIFO would block cv2.imread
        check_image_pixels(path, DataError)
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: cannot read this image")
        img = resize_image(img, size).transpose(2, 0, 1).astype(np.float32)
        if img.shape[1] < h or img.shape[2] < w:
            raise DataError(f"{path}: resized to {img.shape[2]}x{img.shape[1]}, smaller than the "
                            f"net input {w}x{h}")
        y, x = (img.shape[1] - h) // 2, (img.shape[2] - w) // 2
        x_in = (img[:, y:y + h, x:x + w] - mean_arr)[None]
        with torch.no_grad():
            net.forward(data=torch.from_numpy(np.ascontiguousarray(x_in)))
        pos = net.blobs[xyz_blob][0].cpu().numpy().astype(np.float64)
        rot = net.blobs[rot_blob][0].cpu().numpy().astype(np.float64)
        q = quat_of_rotation(rot, conv, dataset, f"blob '{rot_blob}'")
        # Angles of the LMDB's convention, as eval's per_frame.csv gives them.
        ang = (geometry.wrap_degrees(rot) if rot.shape[-1] == 3
               else conv.label_from_matrix(geometry.quat_to_matrix(q), tol=None))
        out.append(Prediction(str(path), pos, np.asarray(ang), q, conv))
    return out
