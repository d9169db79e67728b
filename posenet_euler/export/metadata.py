"""What an exported ONNX file says about its inputs and outputs (``metadata_props``).

One key, ``posenet_euler``, holds JSON that ``predict --onnx`` reads back (:func:`read`); the other
keys say the same in words for a person opening the file in Netron or ``onnx.load``:

- ``input_layout``: NCHW, BGR (OpenCV's channel order, as the LMDB's Datums), pixel values 0-255,
  no scale, the resize of the training LMDB, then a centre crop to the net's input size;
- ``mean``: the mean image subtracted before the net (its file, its per-channel means; the whole
  image is in the JSON, base64 float32, so the file alone is enough to predict);
- ``label_convention`` and ``outputs``: which output is the position (metres, the camera centre in
  world coordinates) and which the orientation (yaw pitch roll in degrees of the camera-to-world
  rotation, intrinsic Z-Y'-X'', or the quaternion w x y z of that rotation).

This module imports no torch: ``predict --onnx`` runs without it.
"""
from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError, NetError
from ..pose.conventions import EulerConvention, for_dataset

KEY = "posenet_euler"
FORMAT = 1


def model_card(model) -> dict:
    """The ``model.json`` beside a shipped deploy prototxt (label layout, resize), or {}."""
    path = Path(model).parent / "model.json"
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: not JSON ({exc})") from None
    return doc if isinstance(doc, dict) else {}


def describe(net_param, inputs: dict, outputs: list[str], *, model, lmdb=None, mean=None
             ) -> dict:
    """The metadata dict of an export: the training LMDB's manifest (``lmdb``) when given, else the
    model folder's ``model.json``; the mean from ``mean``, else the manifest's mean file."""
    from ..caffe.io import read_binaryproto
    from ..data.manifest import Manifest
    from ..paper.eval_net import detect_head_blobs

    card, manifest = model_card(model), None
    if lmdb:
        manifest = Manifest.find(lmdb)
        if manifest is None:
            raise ConfigError(f"--lmdb {lmdb}: no manifest.json there")
    try:
        xyz, rot = detect_head_blobs(net_param)
    except NetError:                # not a pose net: the graph is exported all the same
        xyz = rot = None
    dataset = manifest.dataset if manifest else "7scenes"
    layout = (manifest.label_layout if manifest and manifest.label_layout
              else card.get("label_layout"))
    conv = manifest.euler_convention() if manifest else for_dataset(dataset)
    source = (f"manifest {manifest.path}" if manifest else
              f"{Path(model).parent / 'model.json'}" if card else "the defaults (no --lmdb, no "
              "model.json beside the prototxt)")
    mean_path = mean or (manifest.mean_path() if manifest else None)
    mean_doc = None
    if mean_path:
        arr = read_binaryproto(mean_path).astype(np.float32)
        arr = arr.reshape(arr.shape[-3:])
        mean_doc = {"file": str(mean_path), "shape": list(arr.shape),
                    "channel_means": [round(float(v), 4) for v in arr.mean(axis=(1, 2))],
                    "float32_base64": base64.b64encode(arr.tobytes()).decode("ascii")}
    return {"format": FORMAT, "inputs": inputs, "outputs": outputs,
            "xyz_blob": xyz, "rot_blob": rot, "label_layout": layout, "dataset": dataset,
            "euler_convention": conv.to_dict(), "resize": (manifest.resize if manifest and
                                                           manifest.resize else
                                                           card.get("resize", "455x256")),
            "channels": "BGR", "scale": 1.0, "mean": mean_doc, "source": source}


def props(doc: dict) -> dict[str, str]:
    """metadata_props: the JSON and the same in words."""
    conv = EulerConvention.from_dict(doc["euler_convention"])
    (name, shape), = list(doc["inputs"].items())[:1] or [("data", [])]
    crop = f"{shape[-1]}x{shape[-2]}" if len(shape) == 4 else "?"
    mean = doc["mean"]
    if doc["rot_blob"] is None:
        rot_words = "no pose head (no InnerProduct top naming xyz and rot/euler/wpqr/quat)"
    elif doc["label_layout"] == "quaternion":
        rot_words = (f"{doc['rot_blob']}: quaternion w x y z of the {conv.rotation} rotation "
                     f"(PoseNet's layout, not normalised)")
    else:
        rot_words = f"{doc['rot_blob']}: {conv.describe()}"
    return {
        KEY: json.dumps(doc, separators=(",", ":")),
        "input_layout": (f"{name}: N x C x H x W float32, channels {doc['channels']}, pixels 0-255 "
                         f"times {doc['scale']:g}, image resized to {doc['resize']} then "
                         f"centre-cropped to {crop}, minus the mean image"),
        "mean": (f"{mean['file']}: {'x'.join(map(str, mean['shape']))} (C x H x W), channel "
                 f"means B G R {' '.join(f'{v:g}' for v in mean['channel_means'])}; the whole "
                 f"image is in key {KEY}, mean.float32_base64" if mean else
                 "none recorded (export with --lmdb or --mean to record it)"),
        "label_convention": (f"layout {doc['label_layout'] or 'unknown'}; {rot_words}; "
                             + (f"{doc['xyz_blob']}: position x y z in metres (camera centre, "
                                f"world coordinates); " if doc["xyz_blob"] else "")
                             + f"from {doc['source']}"),
        "outputs": ", ".join(doc["outputs"]),
    }


def read(model_proto, where: str) -> dict:
    """The JSON metadata of an exported file (DataError naming the file when it has none)."""
    found = {p.key: p.value for p in model_proto.metadata_props}
    if KEY not in found:
        raise DataError(f"{where}: no '{KEY}' metadata (not written by posenet-euler export)")
    try:
        doc = json.loads(found[KEY])
    except ValueError as exc:
        raise DataError(f"{where}: metadata '{KEY}' is not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DataError(f"{where}: metadata '{KEY}' has format {doc.get('format')!r}, expected "
                        f"{FORMAT}")
    return doc


def mean_image(doc: dict, where: str) -> np.ndarray | None:
    """The mean image (C, H, W) stored in the metadata, or None."""
    m = doc.get("mean")
    if not m:
        return None
    try:
        arr = np.frombuffer(base64.b64decode(m["float32_base64"]), dtype=np.float32)
        return arr.reshape(m["shape"])
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(f"{where}: metadata mean image is damaged ({exc})") from None
