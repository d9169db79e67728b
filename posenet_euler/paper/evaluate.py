"""Evaluation: run a TEST net once over every frame of a test LMDB and measure its pose errors.

Frames are read with one cursor in key order (the test sequence order), transformed as the TEST
Data layer does (centre crop to the net's input size, mean image subtracted at the crop offset; the
data helper's :class:`~posenet_euler.data.transform.DataTransformer`), and pushed through the net
in batches. Orientation errors are quaternion angles (paper §3.2, eqs. 2-3): Euler outputs and
labels are turned into quaternions first, under the Euler convention the LMDB's manifest records
(an explicitly requested one must match it), quaternion outputs are normalised. The quaternions
kept are of the dataset's own rotation (7-Scenes camera-to-world, Cambridge the file's
world-to-camera), whatever the convention. The results go to ``per_frame.csv`` (Euler columns
named and computed by the convention) and ``summary.json``, each written to a temporary name and
``os.replace``d.
"""
from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import log
from ..pose import geometry
from ..pose.conventions import DEFAULT, EulerConvention, check_compatible, for_dataset, from_manifest
from ..errors import ConfigError, DataError, ModelFileError, NetError
from ..files import OutputError, atomic_group, atomic_write, describe_os_error
from ..inputs import read_input
from ..pose.metrics import summarize_errors

ROT_TOKENS = ("rot", "euler", "wpqr", "quat")
SUMMARY_KEYS = ("frames", "median_position_m", "mean_position_m", "median_orientation_deg",
                "mean_orientation_deg")


def csv_columns(convention: EulerConvention = DEFAULT) -> list[str]:
    """per_frame.csv's header; the Euler columns are named by the convention's angle names."""
    names = convention.angle_names()
    return (["frame", "key", "image"]
            + [f"true_{c}" for c in "xyz"] + [f"pred_{c}" for c in "xyz"]
            + [f"true_q{c}" for c in "wxyz"] + [f"pred_q{c}" for c in "wxyz"]
            + [f"true_{c}" for c in names] + [f"pred_{c}" for c in names]
            + ["position_error_m", "orientation_error_deg"])


CSV_COLUMNS = csv_columns(DEFAULT)


# -- small helpers ---------------------------------------------------------------------------

def read_manifest(lmdb_path) -> tuple[dict | None, Path | None]:
    """The scene's manifest.json (beside the LMDB folder), or (None, None)."""
    p = Path(lmdb_path).resolve().parent / "manifest.json"
    if not p.is_file():
        return None, None
    try:
        return json.loads(read_input(p, "manifest", 64 << 20, DataError)), p
    except ValueError as exc:
        raise DataError(f"{p}: cannot read the manifest ({exc})") from None


def _layout_name(name: str) -> str:
    from ..data.labels import canonical_layout
    return canonical_layout(name)


def resolve_layout(label: str | None, manifest: dict | None, manifest_path, lmdb) -> str | None:
    """--label against the manifest's label_layout; a disagreement is an error."""
    ours = _layout_name(label) if label else None
    if manifest and manifest.get("label_layout"):
        theirs = _layout_name(manifest["label_layout"])
        if ours and ours != theirs:
            raise ConfigError(f"--label {label} but {manifest_path} says the labels of {lmdb} are "
                              f"'{manifest['label_layout']}'")
        return theirs
    return ours


def resolve_convention(manifest: dict | None, manifest_path, euler_seq: str | None = None,
                       rotation: str | None = None) -> tuple[EulerConvention, str]:
    """(Euler convention, dataset kind) of an LMDB: the manifest's, checked against
    --euler-seq / --rotation when either is given (a mismatch is a ConfigError: the angles would
    be read as other rotations); without a manifest entry, the requested or the paper's one.

    The request is completed as the LMDB build completes it: ``rotation`` None is the dataset's
    own (:func:`conventions.for_dataset` of the manifest's ``dataset``)."""
    kind = str((manifest or {}).get("dataset") or "7scenes")
    theirs = from_manifest(manifest, where=str(manifest_path)) if manifest else None
    requested = None
    if euler_seq is not None or rotation is not None:
        requested = for_dataset(kind, seq=euler_seq or "ZYX", rotation=rotation)
    if theirs is not None and requested is not None:
        check_compatible(theirs, requested, where=str(manifest_path))
    return theirs or requested or for_dataset(kind), kind


def find_mean(lmdb, manifest: dict | None, explicit=None) -> Path | None:
    if explicit:
        p = Path(explicit)
        if not p.is_file():
            raise ConfigError(f"--mean {explicit}: no such file")
        return p
    parent = Path(lmdb).resolve().parent
    names = [manifest.get("mean_file")] if manifest and manifest.get("mean_file") else []
    for name in names + ["mean.binaryproto"]:
        if (parent / name).is_file():
            return parent / name
    return None


def find_frames(lmdb, manifest: dict | None) -> tuple[dict[str, str], Path | None]:
    """key -> image path (relative to the scene) from the split's frames file, when there is one."""
    from ..data.lmdb_writer import read_frames_txt
    lmdb = Path(lmdb).resolve()
    cands = []
    for split in (manifest or {}).get("splits", {}).values():
        if split.get("lmdb") == lmdb.name and split.get("frames"):
            cands.append(lmdb.parent / split["frames"])
    stem = lmdb.name[:-5] if lmdb.name.endswith("_lmdb") else lmdb.name
    cands += [lmdb.parent / f"{stem}_frames.txt", lmdb.parent / "frames.txt", lmdb / "frames.txt"]
    for p in cands:
        if p.is_file():
            try:
                return dict(read_frames_txt(p)), p
            except ValueError as exc:
                raise DataError(f"{p}: not a '<key> <image>' list ({exc})") from None
    return {}, None


# -- the net ---------------------------------------------------------------------------------

def prepare_net_param(model):
    """The net to run: a deploy net as is; a train_val net with its Data layers made Inputs."""
    from ..caffe import caffe_pb2
    from ..caffe.io import read_net_param
    from .net_edits import replace_data_with_inputs
    net_param = read_net_param(model)
    inputs = [t for lp in net_param.layer if lp.type == "Input" for t in lp.top]
    mean_file = None
    if "data" not in inputs:
        data = [lp for lp in net_param.layer if lp.type == "Data"]
        if not data:
            raise NetError(f"{model}: no Input or Data layer gives a 'data' blob")
        test = [lp for lp in data if any(r.phase == caffe_pb2.TEST for r in lp.include)] or data
        mean_file = test[0].transform_param.mean_file or None
        replace_data_with_inputs(net_param)
        log.info(f"{model}: Data layers replaced by an Input layer (crop "
                 f"{test[0].transform_param.crop_size})")
    return net_param, mean_file


def input_shape(net_param, blob: str = "data") -> tuple[int, int, int]:
    for lp in net_param.layer:
        if lp.type == "Input" and blob in lp.top:
            shapes = list(lp.input_param.shape)
            s = shapes[list(lp.top).index(blob)] if len(shapes) > 1 else shapes[0]
            if len(s.dim) != 4:
                raise NetError(f"Input layer '{lp.name}': '{blob}' has shape {list(s.dim)}, "
                               f"expected N x C x H x W")
            return int(s.dim[1]), int(s.dim[2]), int(s.dim[3])
    raise NetError(f"net '{net_param.name}': no Input layer gives '{blob}'")


def detect_head_blobs(net_param, xyz_blob=None, rot_blob=None) -> tuple[str, str]:
    """The final head's position and orientation blobs: the last InnerProduct tops naming "xyz"
    and one of rot/euler/wpqr/quat, preferring the cls3/loss3 head."""
    tops = [t for lp in net_param.layer if lp.type == "InnerProduct" for t in lp.top]

    def pick(tokens, what):
        hits = [t for t in tops if any(k in t.lower() for k in tokens)]
        final = [t for t in hits if t.lower().startswith(("cls3", "loss3"))]
        if not (final or hits):
            raise NetError(f"net '{net_param.name}': no InnerProduct top names {'/'.join(tokens)} "
                           f"(tops: {', '.join(tops) or 'none'}); pass --{what}-blob")
        return (final or hits)[-1]

    xyz = xyz_blob or pick(("xyz",), "xyz")
    rot = rot_blob or pick(ROT_TOKENS, "rot")
    return xyz, rot


# -- reading the LMDB ------------------------------------------------------------------------

def iter_batches(lmdb, batch: int, shape_chw, mean: np.ndarray | None, mean_source, layout):
    """(keys, images float32 (n, C, h, w), labels float64 (n, L)) in key order."""
    from ..caffe import caffe_pb2
    from ..data.lmdb_reader import LmdbReader, datum_to_array, has_pixel_bytes
    from ..data.kernels import aligned_empty
    from ..data.transform import DataTransformer
    from ..data.labels import label_size

    c, h, w = shape_chw
    tf = DataTransformer(caffe_pb2.TransformationParameter(), "TEST", mean=mean,
                         mean_source=str(mean_source) if mean_source else None)
    checked = set()
    want = label_size(layout) if layout else None
    keys, imgs, labels = [], [], []
    with LmdbReader(lmdb) as reader:
        for key, d in reader.iter_datums():
            where = reader.where(key)
            if not has_pixel_bytes(d):
                raise DataError(f"{where}: pixels are in float_data, so the Datum has no pose label")
            lab = np.asarray(d.float_data, dtype=np.float64)
            if lab.size == 0:
                raise DataError(f"{where}: no pose in float_data (a stock Caffe LMDB with class "
                                f"labels?)")
            if want is None:
                want = lab.size
            if lab.size != want:
                raise DataError(f"{where}: label has {lab.size} floats, expected {want}"
                                + (f" (layout {layout})" if layout else " (as the first frame)"))
            img = datum_to_array(d, where)
            if img.shape not in checked:
                tf.check(img.shape, where)        # validates the mean against the full image
                if img.shape[0] != c or img.shape[1] < h or img.shape[2] < w:
                    raise DataError(f"{where}: image is {'x'.join(map(str, img.shape))} (CxHxW) "
                                    f"but the net takes {c}x{h}x{w} crops")
                checked.add(img.shape)
            out = aligned_empty((c, h, w))          # the transform's fast path needs it
            # Caffe's TEST crop: integer-division centre offsets, the mean cut at the same place.
            tf.transform_into(out, img, False, (img.shape[1] - h) // 2, (img.shape[2] - w) // 2)
            keys.append(key.decode("ascii", "replace"))
            imgs.append(out)
            labels.append(lab)
            if len(keys) == batch:
                yield keys, np.stack(imgs), np.stack(labels)
                keys, imgs, labels = [], [], []
    if keys:
        yield keys, np.stack(imgs), np.stack(labels)


# -- the evaluation --------------------------------------------------------------------------

@dataclass
class EvalResult:
    keys: list[str]
    images: list[str]
    true_pos: np.ndarray
    pred_pos: np.ndarray
    true_quat: np.ndarray
    pred_quat: np.ndarray
    position_errors: np.ndarray
    orientation_errors: np.ndarray
    summary: dict = field(default_factory=dict)
    convention: EulerConvention = DEFAULT   # of the labels; names and computes the CSV angles
    dataset: str = "7scenes"                # whose own rotation the quaternions are


def rotations_to_quat(rot: np.ndarray, kind: str, where: str,
                      convention: EulerConvention = DEFAULT, dataset: str = "7scenes"
                      ) -> np.ndarray:
    """(n, 3) Euler angles of ``convention`` or (n, 4) quaternions -> unit quaternions (n, 4) of
    the dataset's own rotation (the one a quaternion label holds: Cambridge world-to-camera)."""
    try:
        if kind != "euler":
            return geometry.normalize_quat(rot)
        q = convention.quat_from_label(rot)          # camera-to-world
        if dataset == "cambridge":
            q = q * np.array([1.0, -1.0, -1.0, -1.0])
        return geometry.normalize_quat(q)
    except ValueError as exc:
        raise DataError(f"{where}: {exc}") from None


def euler_columns(quat: np.ndarray, convention: EulerConvention, dataset: str) -> np.ndarray:
    """(n, 3) angles under ``convention`` of quaternions of the dataset's own rotation."""
    from ..data.scenes import rotation_world_cam
    return convention.label_from_matrix(rotation_world_cam(quat, dataset), tol=None)


def _rot_kind(n: int, what: str) -> str:
    if n == 3:
        return "euler"
    if n == 4:
        return "quaternion"
    raise NetError(f"{what} has {n} values per frame; expected 3 (Euler) or 4 (quaternion)")


def evaluate(model, weights, lmdb, *, label: str | None = None, mean=None, no_mean: bool = False,
             batch: int = 32, device="cpu", xyz_blob: str | None = None,
             rot_blob: str | None = None, euler_seq: str | None = None,
             rotation: str | None = None, predict=None) -> EvalResult:
    """Errors of ``model`` with ``weights`` over every frame of ``lmdb``. ``euler_seq`` /
    ``rotation``: the Euler convention the net's angles are in, which must be the LMDB's
    (default: the manifest's). ``predict(net, feed, xyz, rot, n)`` -> (positions, rotations)
    replaces the single forward (paper/bayesian.py's MC dropout)."""
    import torch

    from ..caffe.io import read_binaryproto
    from ..net import Net

    if batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {batch}")
    lmdb = Path(lmdb)
    if not (lmdb / "data.mdb").is_file():
        raise DataError(f"{lmdb}: no LMDB here (expected the folder holding data.mdb)")
    manifest, manifest_path = read_manifest(lmdb)
    layout = resolve_layout(label, manifest, manifest_path, lmdb)
    conv, dataset = resolve_convention(manifest, manifest_path, euler_seq, rotation)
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

    net = Net(net_param, phase="TEST")
    for w in str(weights).split(","):
        res = net.copy_from(w)
        if res["missing"]:
            raise ModelFileError(f"{w}: has no weights for layer(s) {', '.join(res['missing'])} of "
                                 f"net '{net.name}'; is it the right model?")
    net = net.to(device).eval()
    all_tops = {t for ts in net.top_names.values() for t in ts}
    for b in (xyz_name, rot_name):
        if b not in all_tops:
            raise NetError(f"net '{net.name}' has no blob '{b}'")
    frames_map, frames_path = find_frames(lmdb, manifest)
    log.info(f"Evaluating {model} with {weights} on {lmdb} (labels "
             f"{layout or 'inferred'}, outputs {xyz_name} / {rot_name}, input {'x'.join(map(str, shape))})")
    log.info(f"Euler angles: {conv.describe()}")

    keys, labels, pos, rots = [], [], [], []
    with torch.no_grad():
        for bkeys, imgs, labs in iter_batches(lmdb, batch, shape, mean_arr, mean_path, layout):
            feed = {"data": torch.from_numpy(imgs)}
            if "label" in net.inputs:
                feed["label"] = torch.from_numpy(labs.astype(np.float32))
            if predict is not None:
                p, r = predict(net, feed, xyz_name, rot_name, len(bkeys))
            else:
                net.forward(**feed)
                p = net.blobs[xyz_name].detach().to("cpu", torch.float64).numpy().reshape(len(bkeys), -1)
                r = net.blobs[rot_name].detach().to("cpu", torch.float64).numpy().reshape(len(bkeys), -1)
            if p.shape[1] != 3:
                raise NetError(f"blob '{xyz_name}' has {p.shape[1]} values per frame, expected 3")
            keys += bkeys
            labels.append(labs)
            pos.append(p)
            rots.append(r)
    if not keys:
        raise DataError(f"{lmdb}: empty LMDB, nothing to evaluate")
    labels, pos, rots = np.concatenate(labels), np.concatenate(pos), np.concatenate(rots)
    if layout is None:
        layout = {6: "euler", 7: "quaternion"}.get(labels.shape[1])
        if layout is None:
            raise DataError(f"{lmdb}: labels have {labels.shape[1]} floats; give --label")
    pred_kind = _rot_kind(rots.shape[1], f"blob '{rot_name}'")
    bad = ~np.all(np.isfinite(np.concatenate([pos, rots], 1)), axis=1)
    if bad.any():
        raise DataError(f"net output is not finite for {int(bad.sum())} frame(s), first key "
                        f"{keys[int(np.argmax(bad))]}")
    true_pos, true_rot = labels[:, :3], labels[:, 3:]
    true_q = rotations_to_quat(true_rot, layout, f"{lmdb} labels", conv, dataset)
    pred_q = rotations_to_quat(rots, pred_kind, f"blob '{rot_name}'", conv, dataset)
    pos_err = geometry.position_error(pos, true_pos)
    ori_err = geometry.orientation_error_deg(pred_q, true_q)
    summary = summarize_errors(pos_err, ori_err)
    summary.update({
        "max_position_m": float(pos_err.max()), "max_orientation_deg": float(ori_err.max()),
        "label_layout": layout, "prediction": pred_kind,
        "orientation_metric": "2*acos(|<q_pred, q_true>|) in degrees (paper eq. 2-3)",
        "euler_convention": conv.to_dict(), "euler_angles": list(conv.angle_names()),
        "dataset": dataset,
        "quaternion_rotation": ("world-to-camera (the dataset quaternion as given)"
                                if dataset == "cambridge" else "camera-to-world"),
        "model": os.path.abspath(model), "weights": ",".join(os.path.abspath(w) for w in
                                                             str(weights).split(",")),
        "lmdb": str(lmdb.resolve()), "mean_file": str(Path(mean_path).resolve()) if mean_path else None,
        "frames_file": str(frames_path) if frames_path else None,
        "scene": (manifest or {}).get("scene"), "xyz_blob": xyz_name, "rot_blob": rot_name,
        "input_shape_chw": list(shape), "batch": batch, "device": str(device),
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
    })
    return EvalResult(keys=keys, images=[frames_map.get(k, "") for k in keys], true_pos=true_pos,
                      pred_pos=pos, true_quat=true_q, pred_quat=pred_q, position_errors=pos_err,
                      orientation_errors=ori_err, summary=summary, convention=conv,
                      dataset=dataset)


# -- writing ---------------------------------------------------------------------------------

def per_frame_csv(res: EvalResult) -> str:
    te = euler_columns(res.true_quat, res.convention, res.dataset)
    pe = euler_columns(res.pred_quat, res.convention, res.dataset)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_columns(res.convention))
    for i, key in enumerate(res.keys):
        nums = np.concatenate([res.true_pos[i], res.pred_pos[i], res.true_quat[i], res.pred_quat[i],
                               te[i], pe[i], [res.position_errors[i], res.orientation_errors[i]]])
        w.writerow([i, key, res.images[i]] + [repr(float(v)) for v in nums])
    return buf.getvalue()


def write_results(res: EvalResult, out, plots: bool = True) -> dict:
    """The plots, then per_frame.csv and summary.json together (files.atomic_group): a full disk
    or a read-only folder is one OutputError and never leaves a new csv beside an old summary."""
    out = Path(out)
    kept = ("the earlier per_frame.csv and summary.json there are unchanged"
            if (out / "summary.json").exists() else "nothing was written")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the output folder: {describe_os_error(exc)}; "
                          f"nothing was written") from None
    res.summary["per_frame"] = "per_frame.csv"
    if plots:
        from .. import plots as _plots
        res.summary["plots"] = _plots.evaluation_plots(res, out)
    with atomic_group([out / "per_frame.csv", out / "summary.json"], kept=kept,
                      what=["per-frame errors", "summary"]) as (csv_, js):
        atomic_write(csv_, per_frame_csv(res))
        atomic_write(js, json.dumps(res.summary, indent=2) + "\n")
    return res.summary


def read_per_frame(path) -> dict[str, np.ndarray]:
    """A per_frame.csv back as columns (numbers as float64, key/image as str arrays), the Euler
    columns under whichever names the file's header gives them."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        header = list(reader.fieldnames or [])
    missing = [c for c in CSV_COLUMNS[:17] + CSV_COLUMNS[-2:] if c not in header]
    if missing or len(header) != len(CSV_COLUMNS):
        raise DataError(f"{path}: not a per_frame.csv (header {header})")
    cols = {}
    for c in header:
        vals = [r[c] for r in rows]
        cols[c] = np.asarray(vals) if c in ("key", "image") else np.asarray(vals, dtype=np.float64)
    return cols


def summary_lines(summary: dict) -> list[str]:
    return [f"Median error: {summary['median_position_m']:.2f} m, "
            f"{summary['median_orientation_deg']:.2f}°",
            f"Mean error: {summary['mean_position_m']:.2f} m, "
            f"{summary['mean_orientation_deg']:.2f}°"]


__all__ = ["EvalResult", "evaluate", "write_results", "read_per_frame", "per_frame_csv",
           "detect_head_blobs", "input_shape", "resolve_layout", "resolve_convention",
           "summary_lines", "csv_columns", "CSV_COLUMNS", "SUMMARY_KEYS"]
