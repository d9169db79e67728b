"""The mean-pose baseline: always predict the training set's mean position and mean rotation.

A regressor that does not beat it has learnt nothing about the image.  The mean rotation is the
quaternion average of Markley et al. (2007): the principal eigenvector of Σ q qᵀ, which is
insensitive to the q / −q double cover.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..pose import geometry
from ..data.labels import POSE_FRAME, label_pose
from ..data.lmdb_reader import LmdbReader
from ..data.manifest import Manifest
from ..errors import DataError
from ..files import atomic_write
from ..pose.metrics import summarize_errors
from .run_folder import data_kind


def read_labels(lmdb) -> np.ndarray:
    """Every Datum's float_data, (N, F), in cursor order."""
    rows = []
    with LmdbReader(lmdb) as r:
        for key, d in r.iter_datums():
            rows.append(np.asarray(d.float_data, dtype=np.float64))
    if not rows:
        raise DataError(f"{lmdb}: empty database")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise DataError(f"{lmdb}: label widths differ between records ({sorted(widths)})")
    return np.stack(rows)


def poses_of(labels: np.ndarray, layout: str, manifest: Manifest | None
             ) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3), camera-to-world unit quaternions (N, 4)) of labels in ``layout``
    (:func:`posenet_euler.data.labels.label_pose`, the manifest's convention and dataset)."""
    conv = manifest.euler_convention() if manifest else None
    return label_pose(labels, layout, conv, manifest.dataset if manifest else "7scenes")


def mean_quaternion(q: np.ndarray) -> np.ndarray:
    q = geometry.normalize_quat(q)
    w, v = np.linalg.eigh(q.T @ q)
    return geometry.normalize_quat(v[:, np.argmax(w)])


def mean_pose_errors(train_pos, train_q, test_pos, test_q) -> tuple[dict, np.ndarray, np.ndarray]:
    """(summary of the test errors, mean position, mean quaternion) of always predicting the
    arithmetic mean of the training positions and the chordal L2 mean of the training rotations."""
    mean_pos = np.asarray(train_pos, dtype=np.float64).mean(axis=0)
    mean_q = mean_quaternion(np.asarray(train_q, dtype=np.float64))
    test_pos, test_q = np.asarray(test_pos, dtype=np.float64), np.asarray(test_q, dtype=np.float64)
    pos_err = geometry.position_error(np.broadcast_to(mean_pos, test_pos.shape), test_pos)
    ori_err = geometry.orientation_error_deg(np.broadcast_to(mean_q, test_q.shape), test_q)
    return summarize_errors(pos_err, ori_err), mean_pos, mean_q


def mean_pose_baseline(lmdb_dir, out=None) -> dict:
    """Errors on ``test_lmdb`` of always predicting the mean pose of ``train_lmdb``."""
    lmdb_dir = Path(lmdb_dir)
    manifest = Manifest.find(lmdb_dir)
    layout = (manifest and manifest.label_layout) or ("euler" if read_labels(
        lmdb_dir / "train_lmdb").shape[1] == 6 else "quaternion")
    train_pos, train_q = poses_of(read_labels(lmdb_dir / "train_lmdb"), layout, manifest)
    test_pos, test_q = poses_of(read_labels(lmdb_dir / "test_lmdb"), layout, manifest)
    summary, mean_pos, mean_q = mean_pose_errors(train_pos, train_q, test_pos, test_q)
    source = manifest.extra.get("source") if manifest else None
    summary.update({"model": "mean_pose_baseline", "lmdb": str(lmdb_dir / "test_lmdb"),
                    "run": {"model": "mean_pose_baseline", "iterations": None,
                            "data": data_kind(source) if source else "unknown"},
                    "label_layout": layout, "mean_position": mean_pos.tolist(),
                    "mean_quaternion_wxyz": mean_q.tolist(), "quaternion_rotation": POSE_FRAME})
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def scene_baseline(scene: str, model: str = "posenet_euler", runs="runs", data="data") -> dict:
    """``posenet-euler baseline``: the mean-pose baseline on the scene's LMDB for ``model``
    (built if missing), written to ``runs/<scene>/mean_pose_baseline/summary.json``."""
    from . import experiment
    spec = experiment.model_spec(model)
    db = experiment.ensure_lmdb(scene, spec, data)
    return mean_pose_baseline(db, Path(runs) / experiment.scene_name(scene) / "mean_pose_baseline")
