"""Rotations and camera poses (numpy only).

Convention: quaternions scalar-first (w, x, y, z), unit, canonical w >= 0; Euler angles intrinsic
Z-Y'-X'' (R = Rz(yaw) @ Ry(pitch) @ Rx(roll)) in degrees, yaw/roll in (-180, 180], pitch in
[-90, 90]; poses are T_world_cam (camera-to-world), positions in metres.

Every function takes a single item or a stack (..., n) / (..., 3, 3) and returns the same leading
shape, always as float64. Non-finite input raises ValueError. This module must not import anything
from the rest of the package: the data readers and the evaluation both sit on top of it.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "GIMBAL_EPS",
    "wrap_degrees",
    "normalize_quat",
    "quat_to_matrix",
    "matrix_to_quat",
    "euler_seq_to_matrix",
    "matrix_to_euler_seq",
    "euler_to_matrix",
    "matrix_to_euler",
    "euler_to_quat",
    "quat_to_euler",
    "orientation_error_deg",
    "position_error",
    "is_rotation_matrix",
    "pose_to_matrix",
    "pose_from_7scenes",
    "pose_from_cambridge",
]

# |cos(middle angle)| (Tait-Bryan) or |sin(middle angle)| (proper Euler) below which the first and
# third axes are treated as aligned (third angle set to 0). The two-step extraction is accurate to
# ~1e-15 as a rotation on either side, and forcing 0 costs at most ~2*GIMBAL_EPS rad, so this only
# has to sit above float64 rounding of an exactly locked matrix (~1e-16).
GIMBAL_EPS = 1e-11

# Loose on purpose: dataset files store 7-8 significant digits; this only catches matrices that are
# not rotations at all (scaled, transposed 4x4 blocks, intrinsics mixed in).
_DATASET_ROTATION_TOL = 1e-3
_CYCLIC = {(0, 1, 2), (1, 2, 0), (2, 0, 1)}


def _as_float(x, tail: tuple, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < len(tail) or a.shape[a.ndim - len(tail):] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite values in input of shape {a.shape}")
    return a


def wrap_degrees(angles):
    """Convention: degrees in, degrees out, wrapped to (-180, 180] (180 stays 180, -180 -> 180).

    Accepts a scalar or any array; a scalar comes back as a numpy float64 scalar.
    """
    a = np.asarray(angles, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"wrap_degrees: non-finite angle(s) in input of shape {a.shape}")
    return 180.0 - np.mod(180.0 - a, 360.0)


def _wrap_radians(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _canonical(q: np.ndarray) -> np.ndarray:
    # q and -q are the same rotation; w >= 0 picks one. At w == 0 exactly (180-degree turns) the
    # first nonzero of x, y, z is made positive so the canonical form is still unique.
    w, v = q[..., 0], q[..., 1:]
    first = np.take_along_axis(v, np.argmax(v != 0, axis=-1)[..., None], axis=-1)[..., 0]
    flip = (w < 0) | ((w == 0) & (first < 0))
    return np.where(flip[..., None], -q, q)


def normalize_quat(q, canonical: bool = True):
    """Convention: quaternion (w, x, y, z), returned unit-norm and, by default, canonical (w >= 0).

    Raises ValueError on a (near-)zero quaternion, which has no rotation.
    """
    q = _as_float(q, (4,), "normalize_quat")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError(f"normalize_quat: zero-norm quaternion in input of shape {q.shape}")
    q = q / n
    return _canonical(q) if canonical else q


def quat_to_matrix(q):
    """Convention: quaternion (w, x, y, z) (normalised first) -> active 3x3 rotation matrix.

    Shape (..., 4) -> (..., 3, 3); q and -q give the same matrix.
    """
    q = normalize_quat(q, canonical=False)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _check_rotation(R: np.ndarray, tol, name: str) -> None:
    if tol is not None and not np.all(is_rotation_matrix(R, tol)):
        raise ValueError(f"{name}: input is not a rotation matrix within tol={tol}")


def matrix_to_quat(R, tol=_DATASET_ROTATION_TOL):
    """Convention: 3x3 rotation matrix -> unit quaternion (w, x, y, z), canonical w >= 0.

    Shepperd's method: the largest of (w, x, y, z) is solved from the diagonal, the rest from
    off-diagonal sums/differences, so there is no cancellation near 180-degree turns.
    Raises ValueError unless R is a rotation within ``tol`` (``tol=None`` skips the check).
    """
    R = _as_float(R, (3, 3), "matrix_to_quat")
    _check_rotation(R, tol, "matrix_to_quat")
    r = lambda i, j: R[..., i, j]  # noqa: E731
    tr = r(0, 0) + r(1, 1) + r(2, 2)
    # 4*q_c^2 for each component; argmax of (tr, R00, R11, R22) picks the same one.
    big = np.stack([1 + tr, 1 + 2 * r(0, 0) - tr, 1 + 2 * r(1, 1) - tr, 1 + 2 * r(2, 2) - tr], -1)
    s = 2.0 * np.sqrt(np.maximum(big, 1e-300))  # s = 4 * q_c for the chosen c (>= 2)
    d21, d02, d10 = r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)
    s01, s02, s12 = r(0, 1) + r(1, 0), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1)
    s0, s1, s2, s3 = np.moveaxis(s, -1, 0)
    cands = np.stack([
        np.stack([s0 / 4, d21 / s0, d02 / s0, d10 / s0], -1),
        np.stack([d21 / s1, s1 / 4, s01 / s1, s02 / s1], -1),
        np.stack([d02 / s2, s01 / s2, s2 / 4, s12 / s2], -1),
        np.stack([d10 / s3, s02 / s3, s12 / s3, s3 / 4], -1),
    ], -2)
    pick = np.argmax(big, axis=-1)[..., None, None]
    q = np.take_along_axis(cands, pick, axis=-2)[..., 0, :]
    return normalize_quat(q)


def rot6d_to_matrix(v):
    """Convention: 6-D rotation (..., 6) = first two columns (a1, a2) -> (..., 3, 3) by Gram-Schmidt.

    Zhou et al. 2019: b1 = a1/|a1|, b2 = a2 - (b1.a2) b1 normalised, b3 = b1 x b2, R = [b1 b2 b3]
    (columns); the same map as the ``Rotation6D`` layer. Raises ValueError for a degenerate pair
    (|a1| or the part of a2 orthogonal to a1 below 1e-12).
    """
    v = _as_float(v, (6,), "rot6d_to_matrix")
    a1, a2 = v[..., 0:3], v[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < 1e-12):
        raise ValueError("rot6d_to_matrix: first column of zero length")
    b1 = a1 / n1
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if np.any(n2 < 1e-12):
        raise ValueError("rot6d_to_matrix: second column parallel to the first")
    b2 = u2 / n2
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def rot6d_to_quat(v):
    """Convention: 6-D rotation (..., 6) (first two columns) -> unit quaternion (w, x, y, z), w >= 0."""
    return matrix_to_quat(rot6d_to_matrix(v), tol=1e-6)


def _parse_seq(seq: str) -> tuple[list[int], bool]:
    if not isinstance(seq, str) or len(seq) != 3 or not (
        set(seq) <= set("XYZ") or set(seq) <= set("xyz")
    ):
        raise ValueError(f"Euler sequence must be 3 axes, all of XYZ (intrinsic) or all of xyz "
                         f"(extrinsic), got {seq!r}")
    axes = ["xyz".index(c) for c in seq.lower()]
    if axes[0] == axes[1] or axes[1] == axes[2]:
        raise ValueError(f"Euler sequence {seq!r}: consecutive axes must differ")
    return axes, seq.isupper()


def _axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    R = np.zeros(angle.shape + (3, 3))
    R[..., axis, axis] = 1.0
    R[..., j, j], R[..., j, k] = c, -s
    R[..., k, j], R[..., k, k] = s, c
    return R


def euler_seq_to_matrix(angles, seq: str = "ZYX", degrees: bool = True):
    """Convention: angles (..., 3) in seq order, uppercase seq intrinsic / lowercase extrinsic
    (scipy's naming), degrees by default -> (..., 3, 3).

    Intrinsic "ABC": R = R_A(a1) @ R_B(a2) @ R_C(a3); extrinsic "abc": R = R_c(a3) @ R_b(a2) @ R_a(a1).
    """
    axes, intrinsic = _parse_seq(seq)
    a = _as_float(angles, (3,), "euler_seq_to_matrix")
    if degrees:
        a = np.radians(a)
    Rs = [_axis_rotation(ax, a[..., n]) for n, ax in enumerate(axes)]
    if not intrinsic:
        Rs = Rs[::-1]
    return Rs[0] @ Rs[1] @ Rs[2]


def _intrinsic_angles(R: np.ndarray, axes: list[int], zero_first: bool) -> np.ndarray:
    """Angles (radians) of R = R_i(a) R_j(b) R_l(c) for intrinsic axes (i, j, l).

    Two steps: a is read from one column, then b and c from M = R_i(-a) R, which is R_j(b) R_l(c)
    to rounding whatever error a has; so the result reproduces R even next to gimbal lock.
    At lock, c = 0 (or a = 0 when ``zero_first``, which is scipy's choice for extrinsic sequences).
    """
    i, j, l = axes
    proper = i == l
    k = 3 - i - j  # the axis not named in the middle
    s = 1.0 if (i, j, k) in _CYCLIC else -1.0
    at = lambda A, r, c: A[..., r, c]  # noqa: E731
    if proper:
        off = np.hypot(at(R, j, i), at(R, k, i))  # |sin b|
        a_gen = np.arctan2(at(R, j, i), -s * at(R, k, i))
    else:
        off = np.hypot(at(R, j, k), at(R, k, k))  # |cos b|
        a_gen = np.arctan2(-s * at(R, j, k), at(R, k, k))
    lock = off < GIMBAL_EPS
    if zero_first:
        a = np.where(lock, 0.0, a_gen)
    else:
        # Column j is R_i(a) e_j when c = 0, for both families.
        a = np.where(lock, np.arctan2(s * at(R, k, j), at(R, j, j)), a_gen)
    M = np.swapaxes(_axis_rotation(i, a), -1, -2) @ R
    if proper:
        b = np.arctan2(np.abs(at(M, k, i)), at(M, i, i))
        c = np.arctan2(-s * at(M, j, k), at(M, j, j))
    else:
        b = np.arctan2(s * at(M, i, k), np.abs(at(M, k, k)))
        c = np.arctan2(s * at(M, j, i), at(M, j, j))
    if not zero_first:
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], -1)


def matrix_to_euler_seq(R, seq: str = "ZYX", degrees: bool = True, tol=_DATASET_ROTATION_TOL):
    """Convention: (..., 3, 3) rotation -> angles (..., 3) in seq order (uppercase intrinsic,
    lowercase extrinsic, as scipy), degrees by default; first/third in (-180, 180], middle in
    [-90, 90] (Tait-Bryan) or [0, 180] (proper Euler).

    At gimbal lock the third angle of seq is 0, matching scipy. Raises ValueError unless R is a
    rotation within ``tol`` (``tol=None`` skips the check).
    """
    axes, intrinsic = _parse_seq(seq)
    R = _as_float(R, (3, 3), "matrix_to_euler_seq")
    _check_rotation(R, tol, "matrix_to_euler_seq")
    if intrinsic:
        ang = _intrinsic_angles(R, axes, zero_first=False)
    else:
        # Extrinsic "abc" with (a1, a2, a3) is intrinsic "CBA" with (a3, a2, a1).
        ang = _intrinsic_angles(R, axes[::-1], zero_first=True)[..., ::-1]
    ang = _wrap_radians(ang)
    return wrap_degrees(np.degrees(ang)) if degrees else ang


def euler_to_matrix(angles, degrees: bool = True):
    """Convention: (yaw, pitch, roll) intrinsic Z-Y'-X'', degrees by default ->
    R = Rz(yaw) @ Ry(pitch) @ Rx(roll), shape (..., 3) -> (..., 3, 3)."""
    return euler_seq_to_matrix(angles, "ZYX", degrees=degrees)


def matrix_to_euler(R, degrees: bool = True, tol=_DATASET_ROTATION_TOL):
    """Convention: rotation (..., 3, 3) -> (yaw, pitch, roll) intrinsic Z-Y'-X'', degrees by
    default, yaw/roll in (-180, 180], pitch in [-90, 90]; at gimbal lock roll = 0."""
    return matrix_to_euler_seq(R, "ZYX", degrees=degrees, tol=tol)


def euler_to_quat(angles, degrees: bool = True):
    """Convention: (yaw, pitch, roll) intrinsic Z-Y'-X'', degrees by default -> quaternion
    (w, x, y, z), canonical w >= 0; q = q_z(yaw) * q_y(pitch) * q_x(roll)."""
    a = _as_float(angles, (3,), "euler_to_quat")
    if degrees:
        a = np.radians(a)
    half = a / 2
    cy, cp, cr = np.moveaxis(np.cos(half), -1, 0)
    sy, sp, sr = np.moveaxis(np.sin(half), -1, 0)
    q = np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], -1)
    return normalize_quat(q)


def quat_to_euler(q, degrees: bool = True):
    """Convention: quaternion (w, x, y, z) -> (yaw, pitch, roll) intrinsic Z-Y'-X'', degrees by
    default, yaw/roll in (-180, 180], pitch in [-90, 90]; at gimbal lock roll = 0."""
    return matrix_to_euler(quat_to_matrix(q), degrees=degrees, tol=None)


def orientation_error_deg(q_pred, q_true):
    """Convention: quaternions (w, x, y, z), each normalised -> angle of the relative rotation in
    degrees, [0, 180]; equals 2*arccos(clip(|<q_pred, q_true>|, 0, 1)) (PoseNet's metric).

    Computed as 4*atan2(|a - b|, |a + b|) with b sign-aligned to a, which is the same angle but
    stays accurate near 0 where arccos loses half the digits (~1e-6 degrees).
    """
    a = normalize_quat(q_pred, canonical=False)
    b = normalize_quat(q_true, canonical=False)
    a, b = np.broadcast_arrays(a, b)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    half = 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return np.degrees(2.0 * half)


def position_error(x_pred, x_true):
    """Convention: positions (..., 3) in metres -> Euclidean distance (...) in metres."""
    a = _as_float(x_pred, (3,), "position_error")
    b = _as_float(x_true, (3,), "position_error")
    return np.linalg.norm(a - b, axis=-1)


def is_rotation_matrix(R, tol: float = 1e-6):
    """Convention: (..., 3, 3) -> bool (or bool array): R^T R = I and det R = +1 within tol
    (max abs deviation). Non-finite matrices are not rotations (False); bad shapes raise."""
    a = np.asarray(R, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise ValueError(f"is_rotation_matrix: expected shape (..., 3, 3), got {a.shape}")
    finite = np.all(np.isfinite(a), axis=(-2, -1))
    a = np.where(finite[..., None, None], a, 0.0)
    ortho = np.max(np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)), axis=(-2, -1)) <= tol
    ok = finite & ortho & (np.abs(np.linalg.det(a) - 1.0) <= tol)
    return bool(ok) if ok.ndim == 0 else ok


def pose_to_matrix(position, quat):
    """Convention: T_world_cam from camera position (..., 3) in metres and quaternion (..., 4)
    (w, x, y, z) -> (..., 4, 4) homogeneous matrix [[R, t], [0, 0, 0, 1]]."""
    t = _as_float(position, (3,), "pose_to_matrix position")
    R = quat_to_matrix(quat)
    shape = np.broadcast_shapes(t.shape[:-1], R.shape[:-2])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_7scenes(T, tol: float = _DATASET_ROTATION_TOL):
    """Convention: 7-Scenes frame-*.pose.txt, a 4x4 T_world_cam (camera-to-world) in metres ->
    (position (..., 3) metres, quaternion (..., 4) (w, x, y, z) canonical w >= 0).

    Raises ValueError if the last row is not [0, 0, 0, 1] or the 3x3 block is not a rotation
    within ``tol``.
    """
    T = _as_float(T, (4, 4), "pose_from_7scenes")
    if np.max(np.abs(T[..., 3, :] - [0.0, 0.0, 0.0, 1.0]), initial=0.0) > tol:
        raise ValueError("pose_from_7scenes: last row of the pose matrix is not [0, 0, 0, 1]")
    if not np.all(is_rotation_matrix(T[..., :3, :3], tol)):
        raise ValueError(f"pose_from_7scenes: rotation block is not a rotation within tol={tol}")
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3], tol=None)


def pose_from_cambridge(row):
    """Convention: Cambridge dataset_*.txt values X Y Z W P Q R (camera centre in metres, then the
    quaternion w, x, y, z exactly as the file gives it) -> (position (..., 3), quaternion (..., 4)
    normalised, canonical w >= 0).

    The quaternion is not inverted: PoseNet trains on it as given. Its source (VisualSFM NVM) is
    commonly documented as world-to-camera, i.e. not the rotation of T_world_cam; callers that
    need T_world_cam must handle that themselves. Accepts a row of 7 numbers (or numeric strings)
    or an (N, 7) array; the image-name column must already be stripped.
    """
    v = _as_float(row, (7,), "pose_from_cambridge")
    return v[..., :3].copy(), normalize_quat(v[..., 3:])
