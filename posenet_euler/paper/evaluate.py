"""Evaluation: run a TEST net once over every frame of a test LMDB and measure its pose errors.

The walk: the LMDB's :class:`~posenet_euler.data.manifest.Manifest` says the label layout, the
Euler convention and where the mean image and the frame list are (:func:`evaluate` checks a
requested layout or convention against it); :mod:`.eval_net` prepares the net and finds its final
head's blobs; :mod:`.eval_batches` reads the frames as Caffe's TEST Data layer would; here every
label and prediction becomes a camera-to-world quaternion
(:func:`posenet_euler.data.labels.quat_of_rotation`, whatever the dataset stores) and the errors
are measured (orientation: the quaternion angle of paper §3.2, eqs. 2-3); :mod:`.eval_results`
writes ``per_frame.csv``, ``summary.json`` and the plots.
"""
from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import log
from ..data.labels import POSE_FRAME, canonical_layout, quat_of_rotation
from ..data.manifest import Manifest, read_frames_file
from ..errors import ConfigError, DataError, NetError
from ..files import check_output_folder
from ..inputs import PROTO_LIMIT, check_input
from ..pose import geometry
from ..pose.conventions import DEFAULT, EulerConvention, check_compatible, for_dataset
from ..pose.metrics import summarize_errors
from .eval_batches import count_frames, iter_batches
from .eval_net import detect_head_blobs, input_shape, load_net, prepare_net_param
from .eval_results import summary_lines, write_results

__all__ = ["EvalResult", "evaluate", "write_results", "summary_lines", "resolve_layout",
           "resolve_convention", "find_mean"]


@dataclass
class EvalResult:
    keys: list[str]
    images: list[str]
    true_pos: np.ndarray
    pred_pos: np.ndarray
    true_quat: np.ndarray                   # camera-to-world (data.labels.POSE_FRAME)
    pred_quat: np.ndarray
    position_errors: np.ndarray
    orientation_errors: np.ndarray
    summary: dict = field(default_factory=dict)
    convention: EulerConvention = DEFAULT   # of the labels; names and computes the CSV angles
    dataset: str = "7scenes"


def resolve_layout(label: str | None, manifest: Manifest | None, lmdb) -> str | None:
    """--label against the manifest's label_layout; a disagreement is an error."""
    ours = canonical_layout(label) if label else None
    if manifest and manifest.label_layout:
        if ours and ours != manifest.label_layout:
            raise ConfigError(f"--label {label} but {manifest.path} says the labels of {lmdb} are "
                              f"'{manifest.label_layout}'")
        return manifest.label_layout
    return ours


def resolve_convention(manifest: Manifest | None, euler_seq: str | None = None,
                       rotation: str | None = None) -> tuple[EulerConvention, str]:
    """(Euler convention, dataset kind) of an LMDB: the manifest's, checked against
    --euler-seq / --rotation when either is given (a mismatch is a ConfigError: the angles would
    be read as other rotations); without a manifest entry, the requested or the paper's one.

    The request is completed as the LMDB build completes it: ``rotation`` None is the dataset's
    own (:func:`conventions.for_dataset` of the manifest's ``dataset``)."""
    kind = manifest.dataset if manifest else "7scenes"
    theirs = manifest.convention if manifest else None
    requested = None
    if euler_seq is not None or rotation is not None:
        requested = for_dataset(kind, seq=euler_seq or "ZYX", rotation=rotation)
    if theirs is not None and requested is not None:
        check_compatible(theirs, requested, where=str(manifest.path))
    return theirs or requested or for_dataset(kind), kind


def find_mean(lmdb, manifest: Manifest | None, explicit=None) -> Path | None:
    """--mean, else the manifest's mean image, else a mean.binaryproto beside the LMDB."""
    if explicit:
        p = Path(explicit)
        check_input(p, "mean", PROTO_LIMIT, ConfigError)   # a device, a folder: named as such
        return p
    if manifest is not None:
        return manifest.mean_path()
    p = Path(lmdb).resolve().parent / "mean.binaryproto"
    return p if p.is_file() else None


def _frames(lmdb: Path, manifest: Manifest | None) -> tuple[dict[str, str], Path | None]:
    if manifest is not None:
        return manifest.frames(lmdb)
    lmdb = lmdb.resolve()
    stem = lmdb.name[:-5] if lmdb.name.endswith("_lmdb") else lmdb.name
    return read_frames_file([lmdb.parent / f"{stem}_frames.txt", lmdb.parent / "frames.txt",
                             lmdb / "frames.txt"])


def evaluate(model, weights, lmdb, *, label: str | None = None, mean=None, no_mean: bool = False,
             batch: int = 32, device="cpu", xyz_blob: str | None = None,
             rot_blob: str | None = None, euler_seq: str | None = None,
             rotation: str | None = None, progress: bool = True, predict=None) -> EvalResult:
    """Errors of ``model`` with ``weights`` over every frame of ``lmdb``. ``euler_seq`` /
    ``rotation``: the Euler convention the net's angles are in, which must be the LMDB's
    (default: the manifest's). ``progress``: a frames/s and time-left line on stderr.
    ``predict(net, feed, xyz, rot, n)`` -> (positions, rotations) replaces the single forward
    (paper/bayesian.py's MC dropout)."""
    import torch

    from ..caffe.io import read_binaryproto
    from ..data.progress import Progress

    if batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {batch}")
    lmdb = Path(lmdb)
    if not (lmdb / "data.mdb").is_file():
        raise DataError(f"{lmdb}: no LMDB here (expected the folder holding data.mdb)")
    manifest = Manifest.find(lmdb)
    layout = resolve_layout(label, manifest, lmdb)
    conv, dataset = resolve_convention(manifest, euler_seq, rotation)
    net_param, net_mean = prepare_net_param(model)
    mean_path = None if no_mean else find_mean(lmdb, manifest, mean)
    if mean_path is None and not no_mean and net_mean:
        mean_path = Path(net_mean) if Path(net_mean).is_file() else None
    if mean_path is None and not no_mean:
        raise ConfigError(f"no mean image for {lmdb}: none beside it (mean.binaryproto) and none "
                          f"given; pass --mean FILE, or --no-mean for a net trained without one")
    mean_arr = read_binaryproto(mean_path) if mean_path else None
    shape = input_shape(net_param)
    xyz_name, rot_name = detect_head_blobs(net_param, xyz_blob, rot_blob)
    net = load_net(net_param, weights, device, (xyz_name, rot_name))
    frames_map, frames_path = _frames(lmdb, manifest)
    log.info(f"Evaluating {model} with {weights} on {lmdb} (labels "
             f"{layout or 'inferred'}, outputs {xyz_name} / {rot_name}, input {'x'.join(map(str, shape))})")
    log.info(f"Euler angles: {conv.describe()}")

    keys, labels, pos, rots = [], [], [], []
    prog = Progress(count_frames(lmdb), f"Evaluating {lmdb.name}", enabled=progress)
    with torch.no_grad():
        for bkeys, imgs, labs in iter_batches(lmdb, batch, shape, mean_arr, mean_path, layout,
                                              prog):
            feed = {"data": torch.from_numpy(imgs)}
            if "label" in net.inputs:
                feed["label"] = torch.from_numpy(labs.astype(np.float32))
            if predict is not None:
                p, r = predict(net, feed, xyz_name, rot_name, len(bkeys))
            else:
                net.forward(**feed)
                p = net.blobs[xyz_name].detach().to("cpu", torch.float64).numpy()
                r = net.blobs[rot_name].detach().to("cpu", torch.float64).numpy()
                p, r = p.reshape(len(bkeys), -1), r.reshape(len(bkeys), -1)
            if p.shape[1] != 3:
                raise NetError(f"blob '{xyz_name}' has {p.shape[1]} values per frame, expected 3")
            keys += bkeys
            labels.append(labs)
            pos.append(p)
            rots.append(r)
    prog.close()
    if not keys:
        raise DataError(f"{lmdb}: empty LMDB, nothing to evaluate")
    labels, pos, rots = np.concatenate(labels), np.concatenate(pos), np.concatenate(rots)
    if layout is None:
        layout = {6: "euler", 7: "quaternion"}.get(labels.shape[1])
        if layout is None:
            raise DataError(f"{lmdb}: labels have {labels.shape[1]} floats; give --label")
    if rots.shape[1] not in (3, 4, 6):
        raise NetError(f"blob '{rot_name}' has {rots.shape[1]} values per frame; expected 3 "
                       f"(Euler), 4 (quaternion) or 6 (6-D rotation)")
    pred_kind = {3: "euler", 4: "quaternion", 6: "rot6d"}[rots.shape[1]]
    bad = ~np.all(np.isfinite(np.concatenate([pos, rots], 1)), axis=1)
    if bad.any():
        raise DataError(f"net output is not finite for {int(bad.sum())} frame(s), first key "
                        f"{keys[int(np.argmax(bad))]}")
    true_pos = labels[:, :3]
    true_q = quat_of_rotation(labels[:, 3:], conv, dataset, f"{lmdb} labels")
    pred_q = quat_of_rotation(rots, conv, dataset, f"blob '{rot_name}'")
    pos_err = geometry.position_error(pos, true_pos)
    ori_err = geometry.orientation_error_deg(pred_q, true_q)
    summary = summarize_errors(pos_err, ori_err)
    summary.update({
        "max_position_m": float(pos_err.max()), "max_orientation_deg": float(ori_err.max()),
        "label_layout": layout, "prediction": pred_kind,
        "orientation_metric": "2*acos(|<q_pred, q_true>|) in degrees (paper eq. 2-3)",
        "euler_convention": conv.to_dict(), "euler_angles": list(conv.angle_names()),
        "dataset": dataset, "quaternion_rotation": POSE_FRAME,
        "model": os.path.abspath(model), "weights": ",".join(os.path.abspath(w) for w in
                                                             str(weights).split(",")),
        "lmdb": str(lmdb.resolve()), "mean_file": str(Path(mean_path).resolve()) if mean_path else None,
        "frames_file": str(frames_path) if frames_path else None,
        "scene": manifest.scene if manifest else None, "xyz_blob": xyz_name, "rot_blob": rot_name,
        "input_shape_chw": list(shape), "batch": batch, "device": str(device),
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
    })
    return EvalResult(keys=keys, images=[frames_map.get(k, "") for k in keys], true_pos=true_pos,
                      pred_pos=pos, true_quat=true_q, pred_quat=pred_q, position_errors=pos_err,
                      orientation_errors=ori_err, summary=summary, convention=conv,
                      dataset=dataset)


def evaluate_to(out, model, weights, lmdb, *, plots: bool = True, mc_samples: int = 0, **kw
                ) -> dict:
    """``posenet-euler eval``: :func:`evaluate`, then its files into ``out`` (default: the first
    weights file's folder); returns the summary. ``mc_samples``: Bayesian PoseNet's MC dropout
    (:mod:`.bayesian`), its uncertainty.csv/png beside and its entry in the summary."""
    mc = None
    if mc_samples:
        from . import bayesian
        mc = bayesian.MCDropout(mc_samples)
    out = Path(out) if out else Path(str(weights).split(",")[0]).resolve().parent
    check_output_folder(out)    # before every frame, not after
    res = evaluate(model, weights, lmdb, predict=mc, **kw)
    if mc:
        bayesian.write_uncertainty(res, mc, out, plots)
    summary = write_results(res, out, plots=plots)
    summary["out"] = str(out)
    return summary
