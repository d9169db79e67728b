"""geometry.py against scipy.spatial.transform.Rotation (the oracle) and hand-built matrices.

scipy quaternions are (x, y, z, w); ours are (w, x, y, z). `_wxyz` / `_xyzw` are the only places
the two orders meet.
"""

import inspect
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from posenet_euler.pose import geometry as g

TAIT_BRYAN = ["".join(p) for p in itertools.permutations("XYZ")]
PROPER = [a + b + a for a in "XYZ" for b in "XYZ" if a != b]
SEQS = TAIT_BRYAN + PROPER + [s.lower() for s in TAIT_BRYAN + PROPER]
C45 = np.sqrt(0.5)


def _wxyz(q_xyzw):
    return np.asarray(q_xyzw)[..., [3, 0, 1, 2]]


def _canon(q):
    q = np.array(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _quadrant_angles(seed=0, per_cell=3):
    """(yaw, pitch, roll) degrees covering every quadrant of yaw and roll and both pitch signs."""
    rng = np.random.default_rng(seed)
    out = []
    for yq, pq, rq in itertools.product(range(4), range(2), range(4)):
        for _ in range(per_cell):
            out.append([-180 + 90 * yq + rng.uniform(1, 89), -90 + 90 * pq + rng.uniform(1, 89),
                        -180 + 90 * rq + rng.uniform(1, 89)])
    return np.array(out)


@pytest.fixture(scope="module")
def rots():
    return Rotation.random(500, random_state=1234)


# --- conventions -------------------------------------------------------------------------------

def test_every_public_function_states_its_convention():
    for name in g.__all__:
        obj = getattr(g, name)
        if callable(obj):
            doc = inspect.getdoc(obj) or ""
            assert doc.startswith("Convention:"), name
            assert doc.splitlines()[0].count("Convention:") == 1, name


def test_quaternions_are_scalar_first_not_scipy_order():
    # Identity is (1, 0, 0, 0) here; read as xyzw it would be a 180-degree turn about x.
    np.testing.assert_allclose(g.quat_to_matrix([1.0, 0, 0, 0]), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(g.matrix_to_quat(np.eye(3)), [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(g.matrix_to_quat(_rz(np.pi / 2)), [C45, 0, 0, C45], atol=1e-15)
    # A scipy quaternion passed unconverted must NOT give scipy's matrix.
    r = Rotation.from_euler("ZYX", [30, 20, 10], degrees=True)
    np.testing.assert_allclose(g.quat_to_matrix(_wxyz(r.as_quat())), r.as_matrix(), atol=1e-14)
    assert np.abs(g.quat_to_matrix(r.as_quat()) - r.as_matrix()).max() > 0.1


def test_euler_order_is_intrinsic_zyx_yaw_pitch_roll():
    y, p, r = np.radians([40.0, -25.0, 70.0])
    expected = _rz(y) @ _ry(p) @ _rx(r)
    np.testing.assert_allclose(g.euler_to_matrix([40.0, -25.0, 70.0]), expected, atol=1e-15)
    np.testing.assert_allclose(g.matrix_to_euler(expected), [40.0, -25.0, 70.0], atol=1e-12)
    # Degrees at the boundary: a radians caller must opt in.
    np.testing.assert_allclose(g.euler_to_matrix([y, p, r], degrees=False), expected, atol=1e-15)
    # Each angle alone is the plain axis rotation.
    np.testing.assert_allclose(g.euler_to_matrix([30, 0, 0]), _rz(np.radians(30)), atol=1e-15)
    np.testing.assert_allclose(g.euler_to_matrix([0, 30, 0]), _ry(np.radians(30)), atol=1e-15)
    np.testing.assert_allclose(g.euler_to_matrix([0, 0, 30]), _rx(np.radians(30)), atol=1e-15)


# --- quaternion <-> matrix ---------------------------------------------------------------------

def test_quat_matrix_round_trip_vs_scipy(rots):
    q = _wxyz(rots.as_quat())
    R = g.quat_to_matrix(q)
    np.testing.assert_allclose(R, rots.as_matrix(), atol=1e-14)
    q2 = g.matrix_to_quat(R)
    assert np.all(q2[:, 0] >= 0)
    np.testing.assert_allclose(q2, _canon(q), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(q2, axis=-1), 1.0, atol=1e-15)


@pytest.mark.parametrize("angle_deg", [180.0, 179.9999, 179.0, 120.0, 1e-7, 0.0])
def test_matrix_to_quat_every_shepperd_branch(angle_deg):
    # Near 180 degrees the trace is ~-1 and the x, y or z branch must take over.
    rng = np.random.default_rng(7)
    axes = np.vstack([np.eye(3), rng.normal(size=(20, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    r = Rotation.from_rotvec(axes * np.radians(angle_deg))
    q = g.matrix_to_quat(r.as_matrix())
    np.testing.assert_allclose(q, _canon(_wxyz(r.as_quat())), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(q), r.as_matrix(), atol=1e-14)


def test_canonical_quaternion_at_w_zero():
    # 180-degree turns have w = 0: the first nonzero vector component is made positive.
    np.testing.assert_allclose(g.matrix_to_quat(_rx(np.pi)), [0, 1, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(g.normalize_quat([0.0, -1, 0, 0]), [0, 1, 0, 0])
    np.testing.assert_array_equal(g.normalize_quat([0.0, 0, -2, 0]), [0, 0, 1, 0])
    np.testing.assert_array_equal(g.normalize_quat([-2.0, 0, 0, 0]), [1, 0, 0, 0])
    np.testing.assert_array_equal(g.normalize_quat([-2.0, 0, 0, 0], canonical=False), [-1, 0, 0, 0])


def test_double_cover(rots):
    q = _wxyz(rots.as_quat())
    np.testing.assert_allclose(g.quat_to_matrix(q), g.quat_to_matrix(-q), atol=1e-15)
    np.testing.assert_array_equal(g.orientation_error_deg(q, -q), 0.0)
    np.testing.assert_allclose(g.quat_to_euler(q), g.quat_to_euler(-q), atol=1e-12)
    np.testing.assert_array_equal(g.normalize_quat(q), g.normalize_quat(-q))


# --- Euler ZYX ---------------------------------------------------------------------------------

def test_euler_all_quadrants_vs_scipy():
    e = _quadrant_angles()
    R = g.euler_to_matrix(e)
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", e, degrees=True).as_matrix(),
                               atol=1e-14)
    np.testing.assert_allclose(g.matrix_to_euler(R), e, atol=1e-10)
    q = g.euler_to_quat(e)
    np.testing.assert_allclose(q, _canon(_wxyz(Rotation.from_euler("ZYX", e, degrees=True)
                                                .as_quat())), atol=1e-14)
    np.testing.assert_allclose(g.quat_to_euler(q), e, atol=1e-10)
    np.testing.assert_allclose(g.matrix_to_quat(R), q, atol=1e-14)


def test_euler_output_ranges_and_wrapping():
    e = g.quat_to_euler(_wxyz(Rotation.random(2000, random_state=5).as_quat()))
    assert np.all((e[:, [0, 2]] > -180) & (e[:, [0, 2]] <= 180))
    assert np.all(np.abs(e[:, 1]) <= 90)
    # Inputs outside the range are accepted and come back wrapped.
    np.testing.assert_allclose(g.quat_to_euler(g.euler_to_quat([370.0, 10, -200])),
                               [10, 10, 160], atol=1e-10)
    np.testing.assert_allclose(g.matrix_to_euler(g.euler_to_matrix([-180.0, 0, 180])),
                               [180, 0, 180], atol=1e-12)


@pytest.mark.parametrize("pitch", [90.0, -90.0])
def test_gimbal_lock_is_a_valid_decomposition_with_zero_roll(pitch):
    rng = np.random.default_rng(11)
    e = np.column_stack([rng.uniform(-180, 180, 50), np.full(50, pitch), rng.uniform(-180, 180, 50)])
    for R in (g.euler_to_matrix(e), g.quat_to_matrix(g.euler_to_quat(e))):
        out = g.matrix_to_euler(R)
        np.testing.assert_array_equal(out[:, 2], 0.0)
        np.testing.assert_allclose(out[:, 1], pitch, atol=1e-6)
        np.testing.assert_allclose(g.euler_to_matrix(out), R, atol=1e-13)
        # At lock only yaw -/+ roll is determined (yaw - roll for +90, yaw + roll for -90).
        combo = e[:, 0] - np.sign(pitch) * e[:, 2]
        np.testing.assert_allclose(g.wrap_degrees(out[:, 0] - combo + 1e-9) - 1e-9, 0, atol=1e-8)
        assert np.all(g.orientation_error_deg(g.euler_to_quat(out), g.euler_to_quat(e)) < 1e-6)


@pytest.mark.parametrize("pitch", [89.999, -89.999, 90 - 1e-6, -(90 - 1e-6)])
def test_near_gimbal_lock_keeps_every_angle(pitch):
    rng = np.random.default_rng(3)
    e = np.column_stack([rng.uniform(-179, 179, 50), np.full(50, pitch), rng.uniform(-179, 179, 50)])
    R = g.euler_to_matrix(e)
    out = g.matrix_to_euler(R)
    np.testing.assert_allclose(g.euler_to_matrix(out), R, atol=1e-14)
    # Conditioning of yaw/roll is ~1e-16 / cos(pitch); at 89.999 that is still ~1e-9 degrees.
    tol = 1e-7 if abs(pitch) == 89.999 else 1e-3
    np.testing.assert_allclose(out, e, atol=tol)


# --- general sequences -------------------------------------------------------------------------

@pytest.mark.parametrize("seq", SEQS)
def test_sequence_round_trip_vs_scipy(seq, rots):
    R = rots.as_matrix()
    ours = g.matrix_to_euler_seq(R, seq)
    np.testing.assert_allclose(g.euler_seq_to_matrix(ours, seq), R, atol=1e-14)
    np.testing.assert_allclose(Rotation.from_euler(seq, ours, degrees=True).as_matrix(), R,
                               atol=1e-14)
    theirs = rots.as_euler(seq, degrees=True)
    np.testing.assert_allclose(g.wrap_degrees(ours - theirs + 1e-9) - 1e-9, 0.0, atol=1e-9)
    lo, hi = (0, 180) if seq[0].lower() == seq[2].lower() else (-90, 90)
    assert np.all((ours[:, 1] >= lo) & (ours[:, 1] <= hi))
    rad = g.matrix_to_euler_seq(R, seq, degrees=False)
    np.testing.assert_allclose(g.euler_seq_to_matrix(rad, seq, degrees=False), R, atol=1e-14)
    np.testing.assert_allclose(
        g.euler_seq_to_matrix(theirs, seq), R, atol=1e-14)


@pytest.mark.parametrize("seq", SEQS)
def test_sequence_gimbal_lock_matches_scipy(seq):
    proper = seq[0].lower() == seq[2].lower()
    rng = np.random.default_rng(21)
    for mid in ([0.0, 180.0] if proper else [90.0, -90.0]):
        e = np.column_stack([rng.uniform(-180, 180, 20), np.full(20, mid),
                             rng.uniform(-180, 180, 20)])
        R = g.euler_seq_to_matrix(e, seq)
        ours = g.matrix_to_euler_seq(R, seq)
        np.testing.assert_array_equal(ours[:, 2], 0.0)  # scipy's choice: third angle zero
        np.testing.assert_allclose(g.euler_seq_to_matrix(ours, seq), R, atol=1e-13)
        with pytest.warns(UserWarning, match="Gimbal lock"):
            theirs = Rotation.from_matrix(R).as_euler(seq, degrees=True)
        np.testing.assert_allclose(g.wrap_degrees(ours - theirs + 1e-9) - 1e-9, 0, atol=1e-7)


def test_zyx_helpers_are_the_zyx_sequence(rots):
    R = rots.as_matrix()
    np.testing.assert_array_equal(g.matrix_to_euler(R), g.matrix_to_euler_seq(R, "ZYX"))
    e = g.matrix_to_euler(R)
    np.testing.assert_array_equal(g.euler_to_matrix(e), g.euler_seq_to_matrix(e, "ZYX"))
    # Extrinsic xyz with reversed angles is the same rotation as intrinsic ZYX.
    np.testing.assert_allclose(g.matrix_to_euler_seq(R, "xyz")[:, ::-1], e, atol=1e-10)


@pytest.mark.parametrize("seq", ["XXY", "XYY", "XyZ", "XY", "XYZX", "ABC", "", 3])
def test_bad_sequence_raises(seq):
    with pytest.raises(ValueError):
        g.euler_seq_to_matrix([1.0, 2, 3], seq)
    with pytest.raises(ValueError):
        g.matrix_to_euler_seq(np.eye(3), seq)


# --- errors ------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-4, 0.01, 1.0, 45.0, 90.0, 135.0, 179.9, 180.0])
def test_orientation_error_of_known_rotation(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    axis = rng.normal(size=(30, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    r_true = Rotation.random(30, random_state=2)
    r_pred = Rotation.from_rotvec(axis * np.radians(angle)) * r_true
    q_true, q_pred = _wxyz(r_true.as_quat()), _wxyz(r_pred.as_quat())
    np.testing.assert_allclose(g.orientation_error_deg(q_pred, q_true), angle, atol=1e-6)
    # Unnormalised, sign-flipped inputs give the same answer.
    np.testing.assert_allclose(g.orientation_error_deg(-3.0 * q_pred, 0.5 * q_true), angle, atol=1e-6)


def test_orientation_error_equals_posenet_arccos_formula(rots):
    a = _wxyz(rots.as_quat())
    b = _wxyz(Rotation.random(500, random_state=99).as_quat())
    ref = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0, 1)))
    np.testing.assert_allclose(g.orientation_error_deg(a, b), ref, atol=1e-6)
    assert g.orientation_error_deg(a[0], b[0]).shape == ()
    assert g.orientation_error_deg(a, b[0]).shape == (500,)  # broadcasts one truth over many


def test_position_error():
    assert g.position_error([3.0, 4, 0], [0.0, 0, 0]) == 5.0
    np.testing.assert_allclose(g.position_error(np.zeros((4, 3)), np.ones((4, 3))), np.sqrt(3))


# --- wrap, validation, shapes ------------------------------------------------------------------

@pytest.mark.parametrize("x, expected", [
    (180.0, 180.0), (-180.0, 180.0), (0.0, 0.0), (360.0, 0.0), (-360.0, 0.0), (540.0, 180.0),
    (-540.0, 180.0), (181.0, -179.0), (-181.0, 179.0), (179.5, 179.5), (-179.5, -179.5),
    (720.25, 0.25), (-0.25, -0.25), (1e-12, 1e-12),
])
def test_wrap_degrees_edges(x, expected):
    assert g.wrap_degrees(x) == pytest.approx(expected, abs=1e-12)


def test_wrap_degrees_arrays_and_nonfinite():
    out = g.wrap_degrees(np.array([[180.0, -180.0], [190.0, -190.0]]))
    np.testing.assert_allclose(out, [[180, 180], [-170, 170]])
    for bad in (np.nan, np.inf, [1.0, -np.inf]):
        with pytest.raises(ValueError):
            g.wrap_degrees(bad)


def test_is_rotation_matrix():
    assert g.is_rotation_matrix(np.eye(3)) is True
    assert g.is_rotation_matrix(np.diag([1.0, 1, -1])) is False  # reflection, det -1
    assert g.is_rotation_matrix(2 * np.eye(3)) is False
    assert g.is_rotation_matrix(np.full((3, 3), np.nan)) is False
    assert g.is_rotation_matrix(np.eye(3) + 1e-4) is False
    assert g.is_rotation_matrix(np.eye(3) + 1e-4, tol=1e-3) is True
    out = g.is_rotation_matrix(np.stack([np.eye(3), -np.eye(3)]))
    np.testing.assert_array_equal(out, [True, False])
    with pytest.raises(ValueError):
        g.is_rotation_matrix(np.eye(4))


@pytest.mark.parametrize("call", [
    lambda: g.quat_to_matrix([np.nan, 0, 0, 1]),
    lambda: g.quat_to_matrix([0.0, 0, 0, 0]),
    lambda: g.quat_to_matrix([1.0, 0, 0]),
    lambda: g.normalize_quat([np.inf, 0, 0, 0]),
    lambda: g.matrix_to_quat(np.full((3, 3), np.inf)),
    lambda: g.matrix_to_quat(2 * np.eye(3)),
    lambda: g.matrix_to_euler(np.diag([1.0, 1, -1])),
    lambda: g.euler_to_quat([0.0, np.nan, 0]),
    lambda: g.euler_to_matrix([0.0, 0]),
    lambda: g.orientation_error_deg([1.0, 0, 0, 0], [np.nan, 0, 0, 0]),
    lambda: g.position_error([0.0, 0, np.inf], [0.0, 0, 0]),
    lambda: g.pose_from_7scenes(np.full((4, 4), np.nan)),
    lambda: g.pose_from_cambridge([0.0, 0, 0, 1, 0, 0]),
])
def test_invalid_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_rotation_check_can_be_disabled():
    q = g.matrix_to_quat(1.01 * np.eye(3), tol=None)  # slightly scaled; trusted caller
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-12)


def test_single_and_batched_shapes(rots):
    q = _wxyz(rots.as_quat())[:6]
    e = g.quat_to_euler(q)
    R = g.quat_to_matrix(q)
    cases = [
        (g.quat_to_matrix, q, (3, 3)), (g.matrix_to_quat, R, (4,)), (g.quat_to_euler, q, (3,)),
        (g.euler_to_quat, e, (4,)), (g.euler_to_matrix, e, (3, 3)), (g.matrix_to_euler, R, (3,)),
        (g.normalize_quat, q, (4,)), (lambda x: g.matrix_to_euler_seq(x, "zxz"), R, (3,)),
        (lambda x: g.euler_seq_to_matrix(x, "YXY"), e, (3, 3)),
    ]
    for fn, x, tail in cases:
        batched = fn(x)
        assert batched.shape == (6,) + tail
        single = fn(x[2])
        assert single.shape == tail
        np.testing.assert_allclose(single, batched[2], atol=1e-15)
        grid = fn(x.reshape((2, 3) + x.shape[1:]))
        assert grid.shape == (2, 3) + tail
        np.testing.assert_allclose(grid.reshape(batched.shape), batched, atol=1e-15)
    assert g.orientation_error_deg(q, q[::-1]).shape == (6,)
    assert g.position_error(np.zeros(3), np.ones(3)).shape == ()


# --- properties --------------------------------------------------------------------------------

angles = st.floats(-1e4, 1e4, allow_nan=False)
quat_parts = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=200, deadline=None)
@given(angles)
def test_wrap_degrees_property(x):
    w = float(g.wrap_degrees(x))
    assert -180 < w <= 180
    assert abs((w - x) / 360 - round((w - x) / 360)) < 1e-9
    assert float(g.wrap_degrees(w)) == w


@settings(max_examples=200, deadline=None)
@given(st.tuples(angles, angles, angles))
def test_euler_quat_euler_is_same_rotation(e):
    q = g.euler_to_quat(e)
    e2 = g.quat_to_euler(q)
    assert g.orientation_error_deg(g.euler_to_quat(e2), q) < 1e-6
    np.testing.assert_allclose(g.euler_to_matrix(e2), g.euler_to_matrix(e), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quat_parts, quat_parts, quat_parts)
def test_orientation_error_is_a_metric(a, b, c):
    ab, ba = g.orientation_error_deg(a, b), g.orientation_error_deg(b, a)
    assert ab == pytest.approx(ba, abs=1e-9)
    assert 0 <= ab <= 180
    assert ab <= g.orientation_error_deg(a, c) + g.orientation_error_deg(c, b) + 1e-7
