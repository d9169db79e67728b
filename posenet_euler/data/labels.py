"""Label layouts: how a pose is laid out in ``Datum.float_data``.

``euler``      x y z yaw pitch roll  (metres, degrees; intrinsic Z-Y'-X'', wrapped to (-180, 180])
``quaternion`` x y z w p q r         (PoseNet's own 7-float layout, what its prototxts slice 3 + 4)

``posenet7`` is accepted as another name for ``quaternion``.
"""
from __future__ import annotations

import numpy as np

from .. import geometry
from ..errors import ConfigError

LAYOUTS: dict[str, tuple[str, ...]] = {
    "euler": ("x", "y", "z", "yaw", "pitch", "roll"),
    "quaternion": ("x", "y", "z", "w", "p", "q", "r"),
}
ALIASES = {"posenet7": "quaternion", "quat": "quaternion"}

EULER_CONVENTION = "ZYX intrinsic, degrees, camera-to-world, wrapped (-180,180]"
QUATERNION_CONVENTION = "w x y z (scalar first)"


def canonical_layout(name: str) -> str:
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in LAYOUTS:
        raise ConfigError(f"unknown label layout '{name}' (use one of: euler, quaternion, posenet7)")
    return key


def label_size(layout: str) -> int:
    return len(LAYOUTS[canonical_layout(layout)])


def label_vector(position, quat, layout: str) -> np.ndarray:
    """The float32 label of one pose. ``quat`` is (w, x, y, z); the quaternion layout stores it as
    given (PoseNet stores the dataset's numbers untouched), the Euler layout normalises it first."""
    layout = canonical_layout(layout)
    pos = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quat, dtype=np.float64).reshape(4)
    if layout == "quaternion":
        return np.concatenate([pos, q]).astype(np.float32)
    ang = geometry.wrap_degrees(geometry.quat_to_euler(geometry.normalize_quat(q)))
    return np.concatenate([pos, np.asarray(ang, dtype=np.float64)]).astype(np.float32)


def split_label(vec, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """(position (..., 3), rotation part (..., 3) Euler degrees or (..., 4) quaternion)."""
    v = np.asarray(vec, dtype=np.float64)
    n = label_size(layout)
    if v.shape[-1] != n:
        raise ConfigError(f"label layout '{layout}' has {n} values, got {v.shape[-1]}")
    return v[..., :3], v[..., 3:]
