"""Label layouts: how a pose is laid out in ``Datum.float_data``.

``euler``      x y z a1 a2 a3        (metres; three Euler angles under an
                                     :class:`~posenet_euler.pose.conventions.EulerConvention`, by
                                     default the paper's yaw pitch roll: intrinsic Z-Y'-X'' of the
                                     dataset's own rotation, degrees, wrapped to (-180, 180])
``quaternion`` x y z w p q r         (PoseNet's own 7-float layout, what its prototxts slice 3 + 4)

``posenet7`` is accepted as another name for ``quaternion``.

:func:`label_pose` / :func:`quat_of_rotation` are the one place a label (or a net's orientation
output) becomes a quaternion: always of the camera-to-world rotation (:data:`POSE_FRAME`, the
camera's orientation in the world, the frame its position is given in), whatever the dataset
stores. 7-Scenes pose files are camera-to-world already; a Cambridge quaternion (world-to-camera,
as PoseNet stores it) is conjugated.
"""
from __future__ import annotations

import numpy as np

from ..pose import geometry
from ..pose.conventions import EulerConvention, for_dataset
from ..errors import ConfigError, DataError
from .scenes import rotation_world_cam

LAYOUTS: dict[str, tuple[str, ...]] = {
    "euler": ("x", "y", "z", "yaw", "pitch", "roll"),
    "quaternion": ("x", "y", "z", "w", "p", "q", "r"),
}
ALIASES = {"posenet7": "quaternion", "quat": "quaternion"}

QUATERNION_CONVENTION = "w x y z (scalar first)"
POSE_FRAME = "camera-to-world"     # the rotation every quaternion this package outputs is of


def canonical_layout(name: str) -> str:
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in LAYOUTS:
        raise ConfigError(f"unknown label layout '{name}' (use one of: euler, quaternion, posenet7)")
    return key


def label_size(layout: str) -> int:
    return len(LAYOUTS[canonical_layout(layout)])


def label_fields(layout: str, convention: EulerConvention | None = None) -> list[str]:
    """Names of the label's floats; the Euler angles are named by the convention."""
    layout = canonical_layout(layout)
    if layout == "euler" and convention is not None:
        return ["x", "y", "z", *convention.angle_names()]
    return list(LAYOUTS[layout])


def label_vector(position, quat, layout: str, convention: EulerConvention | None = None,
                 kind: str = "7scenes") -> np.ndarray:
    """The float32 label of one pose. ``quat`` is (w, x, y, z) as the scene reader gives it for a
    dataset ``kind`` (Cambridge: the file's, world-to-camera). The quaternion layout stores it as
    given (PoseNet stores the dataset's numbers untouched); the Euler layout normalises it and
    stores the angles of ``convention`` (default: :func:`conventions.for_dataset` of ``kind``,
    the paper's labels)."""
    layout = canonical_layout(layout)
    pos = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quat, dtype=np.float64).reshape(4)
    if layout == "quaternion":
        return np.concatenate([pos, q]).astype(np.float32)
    conv = convention or for_dataset(kind)
    ang = conv.label_from_matrix(rotation_world_cam(q, kind))
    return np.concatenate([pos, np.asarray(ang, dtype=np.float64)]).astype(np.float32)


def split_label(vec, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """(position (..., 3), rotation part (..., 3) Euler angles or (..., 4) quaternion)."""
    v = np.asarray(vec, dtype=np.float64)
    n = label_size(layout)
    if v.shape[-1] != n:
        raise ConfigError(f"label layout '{layout}' has {n} values, got {v.shape[-1]}")
    return v[..., :3], v[..., 3:]


def quat_of_rotation(rot, convention: EulerConvention | None = None, dataset: str = "7scenes",
                     where: str = "labels") -> np.ndarray:
    """(..., 3) Euler angles under ``convention`` (default: :func:`conventions.for_dataset`),
    (..., 4) quaternions as the quaternion layout stores them (the dataset's own: Cambridge
    world-to-camera) or (..., 6) 6-D rotations of those quaternions' rotation (a net trained with
    ``Rotation6DLoss`` on the quaternion layout; :func:`geometry.rot6d_to_quat`) -> (..., 4) unit
    quaternions (w, x, y, z), w >= 0, of the camera-to-world
    rotation. DataError naming ``where`` for any other width or a zero quaternion."""
    r = np.asarray(rot, dtype=np.float64)
    try:
        if r.shape[-1] == 3:
            return (convention or for_dataset(dataset)).quat_from_label(r)
        if r.shape[-1] in (4, 6):
            q = geometry.normalize_quat(r) if r.shape[-1] == 4 else geometry.rot6d_to_quat(r)
            if dataset == "cambridge":
                q = geometry.normalize_quat(q * np.array([1.0, -1.0, -1.0, -1.0]))
            return q
    except ValueError as exc:
        raise DataError(f"{where}: {exc}") from None
    raise DataError(f"{where}: {r.shape[-1]} orientation values; expected 3 (Euler angles), 4 "
                    f"(a quaternion) or 6 (a 6-D rotation)")


def label_pose(vec, layout: str, convention: EulerConvention | None = None,
               dataset: str = "7scenes", where: str = "labels") -> tuple[np.ndarray, np.ndarray]:
    """(positions (..., 3) metres, camera-to-world unit quaternions (..., 4)) of labels in
    ``layout``."""
    pos, rot = split_label(vec, layout)
    return pos, quat_of_rotation(rot, convention, dataset, where)
