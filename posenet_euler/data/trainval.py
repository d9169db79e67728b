"""PoseNet's 7-Scenes split files as a label source: ``<scene>_train.txt`` / ``<scene>_val.txt``.

alexgkendall/caffe-posenet ships, in ``posenet/7Scenes_PoseNet_TrainVal/``, the labels PoseNet
trained and tested its 7-Scenes models on, in the Cambridge Landmarks layout: three header lines,
then ``/seq-01/frame-000000.color.png X Y Z W P Q R`` per frame. Their frame counts are those of
the Euler paper's Table 1 ("val" is the test split). :func:`load_trainval_scene` turns them into a
:class:`~posenet_euler.data.scenes.Scene` of dataset kind ``7scenes`` whose images come from the
7-Scenes scene folder, so the LMDB writer, the pose report and the evaluation treat the labels
exactly as labels read from the scene's ``pose.txt`` files.

How the numbers relate to 7-Scenes' ``frame-*.pose.txt`` (the camera-to-world 4x4 ``[R | t]``) is
not written down by PoseNet, and no script of caffe-posenet produces these files (its
``create_posenet_lmdb_dataset.py`` only copies the 7 numbers into ``Datum.float_data``). This
module assumes (:data:`ASSUMPTION`, recorded in every manifest built from these files)::

    X Y Z   = t, the camera centre in 7-Scenes' world frame, metres
    W P Q R = the unit quaternion (w, x, y, z; scalar first, Hamilton) of R itself, the
              camera-to-world rotation (it turns camera axes into world axes), signed so that
              its largest-magnitude component is positive (Shepperd's method, no w >= 0 rule)

It cannot be checked here (7-Scenes' pose files are not on this machine). What the split files
themselves say (``posenet-euler real-baselines`` measures it per scene, README "Real 7-Scenes
poses"): every one of the 43,000 quaternions has its largest-magnitude component positive while
806 have w < 0, the signature of a matrix-to-quaternion conversion by Shepperd's method; read as
camera-to-world with X Y Z the camera centre, the optical axes of the object-centred scenes chess
and fire all point at one region 1.1 m in front of the cameras (read as world-to-camera, 76-82 %
point away from it); and the centre track is smoother and less tied to the camera's turning than
that of the inverted reading (X Y Z and W P Q R both world-to-camera) in all seven scenes. Where
the pose files are present beside the images, :func:`check_pose_files` compares the two and the
manifest records the largest difference, so the assumption is checked whenever it can be.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import log
from ..errors import ConfigError, DataError
from ..pose import geometry
from ..inputs import check_input, read_input
from .scenes import SPLIT_LIMIT, Frame, Scene, data_root, posenet_pose_lines, read_pose_matrix

SOURCE = "posenet-trainval"
# Our split names -> PoseNet's file suffixes ("val" is PoseNet's test split).
SPLIT_SUFFIX = {"train": "train", "test": "val"}
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
ASSUMPTION = ("X Y Z = t of 7-Scenes' pose.txt camera-to-world [R | t] (the camera centre, world "
              "frame, metres); W P Q R = unit quaternion (w, x, y, z; scalar first, Hamilton) of "
              "its R (camera-to-world: turns camera axes into world axes), sign: largest-magnitude "
              "component positive (Shepperd's method). Assumed, not published by PoseNet.")
LAYOUT = """\
  <trainval>/<scene>_train.txt, <scene>_val.txt   3 header lines, then
      '/seq-01/frame-000000.color.png X Y Z W P Q R' (image relative to the scene folder)"""
# The split files hold 6 decimals (1e-6 m; ~1e-4 deg of rotation) and pose.txt 7 digits: 100 times
# that is rounding's ceiling, while another convention is off by centimetres and degrees.
POSE_CHECK_TOL_M, POSE_CHECK_TOL_DEG = 1e-4, 0.01


def split_path(trainval, scene: str, split: str) -> Path:
    """``<trainval>/<scene>_train.txt`` (split "train") or ``<scene>_val.txt`` (split "test")."""
    if split not in SPLIT_SUFFIX:
        raise DataError(f"unknown split '{split}' (train or test)")
    return Path(trainval) / f"{scene.lower()}_{SPLIT_SUFFIX[split]}.txt"


def read_split_file(path) -> list[tuple[str, np.ndarray, np.ndarray, int]]:
    """(image name without the leading '/', position (3,), quaternion (4,) w x y z as written,
    line number) per frame of one split file; DataError names the file and line."""
    path = Path(path)
    if not os.path.lexists(path):
        raise DataError(f"{path}: PoseNet split file missing. Expected:\n{LAYOUT}")
    try:     # bounded and regular-only, as the 7-Scenes and Cambridge split files are read
        text = read_input(path, "split", SPLIT_LIMIT, DataError).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: cannot read the split file ({exc})") from None
    out = []
    for line in posenet_pose_lines(text, path):
        if abs(np.linalg.norm(line.quat) - 1.0) > 1e-2:
            raise DataError(f"{line.where}: quaternion W P Q R has norm "
                            f"{np.linalg.norm(line.quat):.6g}, not 1 (is this a PoseNet split file?)")
        out.append((line.fields[0].lstrip("/"), line.position, line.quat, line.lineno))
    if not out:
        raise DataError(f"{path}: no frames listed after the 3 header lines")
    return out


# -- the assumed conversion, both ways ---------------------------------------------------------

def posenet_sign(q) -> np.ndarray:
    """Convention: quaternions (..., 4) (w, x, y, z) -> the same rotations, unit, signed as the
    split files are: the largest-magnitude component positive."""
    q = geometry.normalize_quat(q, canonical=False)
    big = np.take_along_axis(q, np.argmax(np.abs(q), axis=-1)[..., None], axis=-1)
    return np.where(big < 0, -q, q)


def trainval_from_pose(T) -> tuple[np.ndarray, np.ndarray]:
    """Convention: 7-Scenes pose.txt T_world_cam (..., 4, 4) -> (X Y Z (..., 3) metres, W P Q R
    (..., 4)) as :data:`ASSUMPTION` says PoseNet's split files hold them."""
    pos, q = geometry.pose_from_7scenes(T)
    return pos, posenet_sign(q)


def pose_from_trainval(position, quat) -> np.ndarray:
    """Convention: split-file X Y Z (..., 3) metres and W P Q R (..., 4) -> the pose.txt
    T_world_cam (..., 4, 4) they stand for under :data:`ASSUMPTION` (inverse of
    :func:`trainval_from_pose`)."""
    return geometry.pose_to_matrix(position, quat)


# -- scenes -------------------------------------------------------------------------------------

def scene_folder(scene: str, data=None) -> Path:
    """The 7-Scenes folder of the images: ``scene`` itself if it is a folder, else
    ``<data>/7scenes/<scene>``."""
    p = Path(scene)
    return p if p.is_dir() else data_root(data) / "7scenes" / str(scene)


def load_trainval_scene(scene: str, trainval, data=None, splits=("train", "test"),
                        images: bool = True, every: int = 1) -> Scene:
    """A :class:`Scene` (kind ``7scenes``) whose poses are PoseNet's split files for ``scene``
    (``<trainval>/<name>_{train,val}.txt``) and whose images are ``<folder>/<image name>``.

    ``images=False`` reads the poses only (baselines, reports); with ``images=True`` a missing
    folder or image is a DataError naming the split file's line. ``every`` keeps every n-th
    line of each file (a subsample in trajectory order). ``scene.label_source`` records the
    files, the subsample and :data:`ASSUMPTION`."""
    if int(every) < 1:
        raise DataError(f"every={every}: keep every n-th frame needs n >= 1")
    folder = scene_folder(scene, data)
    name = folder.name if Path(scene).is_dir() else str(scene)
    if images and not folder.is_dir():
        raise DataError(f"{folder}: 7-Scenes scene folder (the images of {name}) not found; "
                        f"--labels {SOURCE} takes the poses from the split files and the images "
                        f"from there (seq-NN/frame-NNNNNN.color.png)")
    out = Scene(name=name, kind="7scenes", root=folder)
    files = {}
    for split in splits:
        path = split_path(trainval, name, split)
        frames = []
        for image_name, pos, q, lineno in read_split_file(path)[::int(every)]:
            image = folder / image_name
            if images and not image.is_file():
                if not os.path.lexists(image):
                    raise DataError(f"{path}:{lineno}: image {image} not found")
                check_input(image, "image", None, DataError)       # a FIFO, a folder: named
            frames.append(Frame(image=image, name=image_name, position=pos, quat=q,
                                source=f"{path}:{lineno}"))
        out.frames[split] = frames
        out.split_files[split] = path
        files[split] = str(path.resolve())
    out.label_source = {"name": SOURCE, "files": files, "assumption": ASSUMPTION,
                        "rotation": "camera-to-world (assumed)", "quaternion": "w x y z",
                        "every": int(every)}
    if images:
        out.label_source["pose_txt_check"] = check_pose_files(out)
    return out


def check_pose_files(scene: Scene) -> dict | None:
    """Compare each frame's split-file pose with the ``pose.txt`` beside its image, where there is
    one: {frames, max_position_m, max_rotation_deg, agrees}; None when no pose file is there.
    A disagreement is logged (the labels are still the split files'): it means the assumption
    (:data:`ASSUMPTION`) or the files are wrong."""
    pos, quat, true_T, where = [], [], [], []
    for frames in scene.frames.values():
        for f in frames:
            p = Path(os.fspath(f.image).replace(".color.png", ".pose.txt"))
            if p.is_file():
                true_T.append(read_pose_matrix(p))
                pos.append(f.position)
                quat.append(f.quat)
                where.append(f.source)
    if not true_T:
        return None
    T = pose_from_trainval(np.array(pos), np.array(quat))
    t_err = geometry.position_error(T[:, :3, 3], np.array(true_T)[:, :3, 3])
    r_err = geometry.orientation_error_deg(geometry.matrix_to_quat(T[:, :3, :3], tol=None),
                                           geometry.matrix_to_quat(np.array(true_T)[:, :3, :3]))
    worst = int(np.argmax(r_err / POSE_CHECK_TOL_DEG + t_err / POSE_CHECK_TOL_M))
    ok = bool(t_err.max() <= POSE_CHECK_TOL_M and r_err.max() <= POSE_CHECK_TOL_DEG)
    if not ok:
        log.warning(f"{where[worst]}: the split file's pose is {t_err[worst]:.4g} m and "
                    f"{r_err[worst]:.4g} deg from its pose.txt: the assumed relation "
                    f"({ASSUMPTION}) does not hold for these files")
    return {"frames": len(true_T), "max_position_m": float(t_err.max()),
            "max_rotation_deg": float(r_err.max()), "agrees": ok,
            "tolerance": {"position_m": POSE_CHECK_TOL_M, "rotation_deg": POSE_CHECK_TOL_DEG}}


def load_labelled_scene(name: str, data, labels: list[str] | None) -> Scene:
    """The scene with the poses ``lmdb --labels`` names: its own ``pose.txt`` files (the
    default) or ``posenet-trainval DIR`` (PoseNet's split files, this module)."""
    from .scenes import load_scene
    src = labels or ["pose.txt"]
    if src == ["pose.txt"]:
        return load_scene(name, data)
    if src[0] == SOURCE and len(src) == 2:
        return load_trainval_scene(name, src[1], data)
    raise ConfigError(f"--labels {' '.join(src)}: use 'pose.txt' or '{SOURCE} DIR'")
