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


def _prepared(path, size, c, h, w, mean_arr) -> np.ndarray:
    """One image as the net's input (1, C, H, W): resized as the LMDB, centre crop, minus the
    mean."""
    import cv2

    from ..data.lmdb_writer import resize_image
    from ..inputs import check_input
    check_input(path, "image", None, DataError)     # a FIFO would block cv2.imread
    check_image_pixels(path, DataError)             # a 40,000² PNG header: refused before decoding
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: cannot read this image")
    img = resize_image(img, size).transpose(2, 0, 1).astype(np.float32)
    if img.shape[0] != c or img.shape[1] < h or img.shape[2] < w:
        raise DataError(f"{path}: resized to {img.shape[2]}x{img.shape[1]}x{img.shape[0]}, "
                        f"smaller than the net input {w}x{h}x{c}")
    y, x = (img.shape[1] - h) // 2, (img.shape[2] - w) // 2
    return np.ascontiguousarray((img[:, y:y + h, x:x + w] - mean_arr)[None])


def _prediction(path, pos, rot, conv, dataset, rot_blob) -> Prediction:
    from ..data.labels import quat_of_rotation
    from ..pose import geometry
    pos, rot = np.asarray(pos, dtype=np.float64), np.asarray(rot, dtype=np.float64)
    q = quat_of_rotation(rot, conv, dataset, f"blob '{rot_blob}'")
    # Angles of the LMDB's convention, as eval's per_frame.csv gives them.
    ang = (geometry.wrap_degrees(rot) if rot.shape[-1] == 3
           else conv.label_from_matrix(geometry.quat_to_matrix(q), tol=None))
    return Prediction(str(path), pos, np.asarray(ang), q, conv)


def _settings(lmdb, mean, resize):
    """(manifest or None, dataset, convention, resize, mean path) from --lmdb/--mean/--resize."""
    from ..data.manifest import Manifest, parse_resize
    manifest = None
    if lmdb:
        manifest = Manifest.find(lmdb)
        if manifest is None:
            raise ConfigError(f"--lmdb {lmdb}: no manifest.json there")
    dataset = manifest.dataset if manifest else "7scenes"
    conv = manifest.euler_convention() if manifest else for_dataset(dataset)
    size = parse_resize(resize or (manifest and manifest.resize) or "455x256")
    mean_path = mean or (manifest.mean_path() if manifest else None)
    return manifest, dataset, conv, size, mean_path


def predict(images, model, weights, *, lmdb=None, mean=None, resize=None, gpu=None
            ) -> list[Prediction]:
    """One :class:`Prediction` per image file."""
    import torch

    from ..caffe.io import read_binaryproto
    from ..devices import select_device
    from .eval_net import detect_head_blobs, input_shape, load_net, prepare_net_param

    _, dataset, conv, size, mean_path = _settings(lmdb, mean, resize)
    net_param, _ = prepare_net_param(model)
    c, h, w = input_shape(net_param)
    xyz_blob, rot_blob = detect_head_blobs(net_param)
    mean_arr = _mean_crop(read_binaryproto(mean_path), c, h, w, mean_path) if mean_path else 0.0
    net = load_net(net_param, weights, select_device(gpu, quiet=True), (xyz_blob, rot_blob))
    out = []
    for path in images:
        x_in = _prepared(path, size, c, h, w, mean_arr)
        with torch.no_grad():
            net.forward(data=torch.from_numpy(x_in))
        out.append(_prediction(path, net.blobs[xyz_blob][0].cpu().numpy(),
                               net.blobs[rot_blob][0].cpu().numpy(), conv, dataset, rot_blob))
    return out


def predict_onnx(images, onnx_path, *, lmdb=None, mean=None, resize=None) -> list[Prediction]:
    """:func:`predict` from an exported ONNX file alone, in onnxruntime (CPU), without torch: the
    file's metadata gives the mean image, the resize, the label layout and convention, and the
    head's blobs; ``lmdb`` / ``mean`` / ``resize`` override them as in :func:`predict`."""
    import onnx
    import onnxruntime as ort

    from ..caffe.io import read_binaryproto
    from ..data.manifest import parse_resize
    from ..export import metadata
    from ..inputs import check_input
    from ..pose.conventions import EulerConvention

    check_input(onnx_path, "ONNX file", None, DataError)
    try:
        proto = onnx.load(str(onnx_path), load_external_data=False)
    except Exception as exc:        # onnx raises DecodeError / ValueError variants
        raise DataError(f"{onnx_path}: not an ONNX file ({exc})") from None
    doc = metadata.read(proto, str(onnx_path))
    _, dataset, conv, size, mean_path = _settings(lmdb, mean, resize)
    if not lmdb:
        dataset = doc.get("dataset", dataset)
        conv = EulerConvention.from_dict(doc["euler_convention"], where=str(onnx_path))
        size = parse_resize(resize or doc.get("resize") or "455x256")
    (in_name, shape), = list(doc["inputs"].items())[:1]
    c, h, w = shape[1:]
    if mean_path:
        mean_arr = _mean_crop(read_binaryproto(mean_path), c, h, w, mean_path)
    else:
        full = metadata.mean_image(doc, str(onnx_path))
        mean_arr = _mean_crop(full, c, h, w, f"{onnx_path} (metadata)") if full is not None else 0.0
    sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    xyz_blob, rot_blob = doc["xyz_blob"], doc["rot_blob"]
    if not (xyz_blob and rot_blob):
        raise DataError(f"{onnx_path}: its metadata records no pose head (no xyz and rot "
                        f"outputs), so there is no pose to print")
    for b in (xyz_blob, rot_blob):
        if b not in names:
            raise DataError(f"{onnx_path}: metadata names output '{b}', the graph has "
                            f"{', '.join(names)}")
    out = []
    for path in images:
        pos, rot = sess.run([xyz_blob, rot_blob], {in_name: _prepared(path, size, c, h, w,
                                                                      mean_arr)})
        out.append(_prediction(path, pos[0], rot[0], conv, dataset, rot_blob))
    return out
