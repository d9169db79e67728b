"""geometry.py's dataset readers (7-Scenes pose matrices, Cambridge rows) against hand-built
poses and scipy.spatial.transform.Rotation; the rest of geometry.py is tests/test_geometry.py."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posenet_euler.pose import geometry as g

C45 = np.sqrt(0.5)


def _wxyz(q_xyzw):
    return np.asarray(q_xyzw)[..., [3, 0, 1, 2]]


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def rots():
    return Rotation.random(500, random_state=1234)


# --- dataset poses -----------------------------------------------------------------------------

SEVEN_SCENES_TEXT = """\
 0.0000000e+000\t-1.0000000e+000\t 0.0000000e+000\t 1.2500000e-001
 1.0000000e+000\t 0.0000000e+000\t 0.0000000e+000\t-2.5000000e-001
 0.0000000e+000\t 0.0000000e+000\t 1.0000000e+000\t 1.5000000e+000
 0.0000000e+000\t 0.0000000e+000\t 0.0000000e+000\t 1.0000000e+000
"""


def test_7scenes_identity_and_known_rotation():
    pos, q = g.pose_from_7scenes(np.eye(4))
    np.testing.assert_array_equal(pos, [0, 0, 0])
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-15)
    # A frame-*.pose.txt: camera-to-world, yaw +90 about world z, camera centre in metres.
    import io
    T = np.loadtxt(io.StringIO(SEVEN_SCENES_TEXT))
    pos, q = g.pose_from_7scenes(T)
    np.testing.assert_allclose(pos, [0.125, -0.25, 1.5])
    np.testing.assert_allclose(q, [C45, 0, 0, C45], atol=1e-15)
    np.testing.assert_allclose(g.quat_to_euler(q), [90, 0, 0], atol=1e-12)
    # The camera's x axis points along world +y, as a camera-to-world matrix says.
    np.testing.assert_allclose(g.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_7scenes_round_trip_and_batch(rots):
    rng = np.random.default_rng(4)
    t = rng.normal(size=(20, 3))
    T = g.pose_to_matrix(t, _wxyz(rots.as_quat()[:20]))
    assert T.shape == (20, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    pos, q = g.pose_from_7scenes(T)
    assert pos.shape == (20, 3) and q.shape == (20, 4)
    np.testing.assert_allclose(pos, t)
    np.testing.assert_allclose(g.pose_to_matrix(pos, q), T, atol=1e-14)
    # Files carry ~8 significant digits: rounding must not trip the rotation check.
    pos1, q1 = g.pose_from_7scenes(np.round(T[0], 7))
    assert g.orientation_error_deg(q1, q[0]) < 1e-4


def test_7scenes_rejects_non_poses():
    T = np.eye(4)
    T[3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        g.pose_from_7scenes(T)
    with pytest.raises(ValueError, match="rotation"):
        g.pose_from_7scenes(np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError):
        g.pose_from_7scenes(np.eye(3))


def test_cambridge_row():
    pos, q = g.pose_from_cambridge([1.0, 2, 3, 1, 0, 0, 0])
    np.testing.assert_array_equal(pos, [1, 2, 3])
    np.testing.assert_array_equal(q, [1, 0, 0, 0])
    # W P Q R is w, x, y, z; negative w is canonicalised, scale is removed; strings parse.
    pos, q = g.pose_from_cambridge(["-0.5", "10.25", "3", f"{-2 * C45}", "0", "0", f"{-2 * C45}"])
    np.testing.assert_allclose(pos, [-0.5, 10.25, 3])
    np.testing.assert_allclose(q, [C45, 0, 0, C45], atol=1e-15)
    np.testing.assert_allclose(g.quat_to_matrix(q), _rz(np.pi / 2), atol=1e-15)
    rows = np.array([[0.0, 0, 0, 0.9, 0.1, -0.2, 0.3], [5.0, 6, 7, -0.1, 0.7, 0.1, 0.0]])
    pos, q = g.pose_from_cambridge(rows)
    assert pos.shape == (2, 3) and q.shape == (2, 4)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
