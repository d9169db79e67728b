"""The synthetic hall's frames and camera trajectories (:mod:`posenet_euler.paper.synth` writes
them as a 7-Scenes scene).

Frames: world frame is **z-up**, metres: the hall spans ``ROOM_MIN``..``ROOM_MAX`` (30 x 28 x 12 m)
with the floor at z = 0.  The room model (walls, boxes, textures) is written in model units of
``SCALE`` metres; poses and scene.json are in metres.  Camera frame is 7-Scenes/OpenCV: x right,
y down, z forward (optical axis).  Each ``frame-NNNNNN.pose.txt`` is the 4x4 camera-to-world matrix
``[R | t]`` with R's columns the camera axes in world coordinates and t the camera centre.  Heading
is the azimuth of the optical axis, ``atan2(f_y, f_x)`` (0 = looking along world +x,
counter-clockwise positive); pitch is its elevation (positive up); roll turns right-handedly about
the optical axis (image x towards image y).  Intrinsics are the 7-Scenes Kinect's (fx = fy = 585,
cx = 320, cy = 240 at 640x480), scaled per axis for other sizes.  Each frame is rendered from its
pose exactly as the pose.txt text reads.

Scale.  The paper weighs metres and degrees alike (w1 = w2 = 1), which presumes scenes where the
two errors are comparable, like Cambridge Landmarks.  In a 7.5 m room with +-1.4 m of camera
motion the degree term outweighed position ~80-fold and the small Euler net learnt orientation
only (0.65 m median of a 1.10 m baseline); the same images with every length times ``SCALE`` = 4
gave about 15 % and 18 % of the mean-pose baseline in position and orientation (`make demo`,
with the output scaling of caffe_models/README.md).  The price is an eye
height of ~5 m (a gallery over the hall's floor): the images are those of the room.

Poses.  A small CNN trained on a few separate trajectories did not beat the mean pose on a distinct
test trajectory, so training views here cover the test region densely.  Training sequences are
fast bouncing Lissajous paths (a smoothed triangle wave per coordinate: near-uniform density, no
clumping at the box faces) filling the region ``REGION_CENTER +- REGION_HALF`` in (x, y), heading
``+-HEADING_HALF`` deg around +x, pitch ``+-PITCH_HALF``, roll ``+-ROLL_HALF``; they move ~1.1 m
and ~3 deg per frame (like a video kept every ~10th frame).  Camera height follows a smooth
function of the floor position (``camera_height``, spanning ~1.8 m) plus a +-16 cm wobble, so the
(x, y, z, heading) region is effectively 3-D and 1200 frames fill it: for 40 seeds, every test
frame has a training frame within 1.3 m and 12 deg (about a tenth of the region's 11 x 14 m).
Test sequences are slower (~0.3 m, ~1 deg per frame), distinct paths inside 80 % of the same
ranges, passing between the training paths.  Cycles per sequence are fixed, so ``n`` only sets how
densely a sequence samples its path.  The optional ``spin`` sequence turns the heading through one
full 360 deg from a random start (crossing +-180 deg once).

World frame of the pose files.  ``world="z-up"`` (default) writes the room frame above.
``world="y-down"`` writes every pose as ``W @ T`` with the fixed rotation :data:`Y_DOWN` (world
x = -room y, y = -room z, z = room x: the frame of a camera at heading, pitch and roll 0, vertical
axis y pointing down), as 7-Scenes' world is its first camera frame; the images are the same.  In
that frame the heading is a turn about world y, so the paper's Z-Y'-X'' labels put it into pitch,
which locks at +-90 deg, as on real handheld 7-Scenes data; in z-up it is the yaw, which wraps.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError

# Metres per unit of the room model below (walls, boxes, textures and the region are written in
# model units; poses and scene.json are in metres).  The paper's w1 = w2 = 1 presumes that a metre
# of position error and a degree of orientation error are comparable, as on Cambridge Landmarks;
# at SCALE 1 (a 7.5 m room, cameras within +-1.4 m) the degree term outweighed position ~80-fold
# and the small Euler net learnt orientation only, while at 4 the same images give both.
SCALE = 4.0
_ROOM_LO = np.array([-3.5, -3.5, 0.0])
_ROOM_HI = np.array([4.0, 3.5, 3.0])
ROOM_MIN, ROOM_MAX = SCALE * _ROOM_LO, SCALE * _ROOM_HI
REGION_CENTER = SCALE * np.array([-0.9, 0.0, 1.3])
REGION_HALF = SCALE * np.array([1.4, 1.8])
HEADING_HALF, PITCH_HALF, ROLL_HALF = 20.0, 5.0, 2.0      # degrees
DEFAULT_FRAMES = {"train": 300, "test": 200, "spin": 360}
_KIND_CODE = {"train": 1, "test": 2, "spin": 3}
WORLDS = ("z-up", "y-down")
# Room coordinates -> y-down world coordinates; entries 0/+-1 so W.T @ (W @ T) is exact.
Y_DOWN = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
_WORLD_TEXT = {
    "z-up": "z-up, metres; floor at z=0; heading 0 looks along +x",
    "y-down": ("y-down, metres: the room's z-up frame rotated by world_rotation (world x = -room y, "
               "y = -room z (down), z = room x), i.e. the frame of a camera at heading 0; floor at "
               "y=0, heading 0 looks along +z"),
}
# Cycles per sequence of (x, y, heading, z-wobble, pitch, roll); incommensurate so each path fills
# its box; further sequences reuse a row at a scaled rate.
_TRAIN_CYCLES = 1.2 * np.array([[5.23, 7.41, 8.87, 1.31, 2.71, 3.37],
                                [7.83, 5.59, 6.29, 1.77, 3.13, 2.29],
                                [6.61, 8.53, 5.17, 1.13, 2.41, 3.79],
                                [8.27, 6.13, 7.67, 1.53, 3.59, 2.83]])
_TEST_CYCLES = np.array([[1.37, 1.91, 2.23, 0.61, 1.19, 0.83],
                         [1.73, 1.29, 1.61, 0.79, 0.97, 1.43]])

# ----------------------------------------------------------------------------- trajectories

def _softtri(x, k=0.97):
    """Triangle wave in [-1, 1] with rounded corners: near-uniform dwell across the range."""
    return np.arcsin(k * np.sin(x)) / math.asin(k)


def camera_height(x, y):
    """Camera height (m) over floor position (x, y): a smooth field spanning about 0.5 m."""
    dx, dy = (x - REGION_CENTER[0]) / SCALE, (y - REGION_CENTER[1]) / SCALE
    return REGION_CENTER[2] + SCALE * 0.22 * np.sin(1.4 * dx + 0.5) * np.cos(1.2 * dy - 0.4)


def world_rotation(world: str = "z-up") -> np.ndarray:
    """The 3x3 rotation taking room (z-up) coordinates to those of the pose files' world frame."""
    if world not in WORLDS:
        raise ConfigError(f"synth: world must be one of {', '.join(WORLDS)} (got {world!r})")
    return Y_DOWN.copy() if world == "y-down" else np.eye(3)


def _world4(world: str) -> np.ndarray:
    """The 4×4 form of :func:`world_rotation` (which also validates ``world``)."""
    W = np.eye(4)
    W[:3, :3] = world_rotation(world)
    return W


def to_world(T, world: str = "z-up") -> np.ndarray:
    """Room-frame camera-to-world poses (..., 4, 4) as written in ``world``: ``W @ T``."""
    return _world4(world) @ np.asarray(T, float)


def from_world(T, world: str = "z-up") -> np.ndarray:
    """Inverse of :func:`to_world`: pose files' poses back in the room frame the renderer uses."""
    return _world4(world).T @ np.asarray(T, float)


def pose_matrix(position, heading, pitch, roll):
    """Camera-to-world 4x4 matrices from centres (N,3) and heading/pitch/roll (N,) in radians."""
    heading, pitch, roll = (np.asarray(a, float) for a in (heading, pitch, roll))
    ch, sh, cp, sp = np.cos(heading), np.sin(heading), np.cos(pitch), np.sin(pitch)
    fwd = np.stack([ch * cp, sh * cp, sp], -1)
    right0 = np.stack([sh, -ch, np.zeros_like(ch)], -1)   # level right vector
    down0 = np.cross(fwd, right0)
    cr, sr = np.cos(roll)[..., None], np.sin(roll)[..., None]
    right, down = cr * right0 + sr * down0, -sr * right0 + cr * down0
    T = np.zeros(heading.shape + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = right, down, fwd
    T[..., :3, 3] = position
    T[..., 3, 3] = 1.0
    return T


def pose_angles(T):
    """(heading, pitch, roll) in radians of camera-to-world matrices (inverse of pose_matrix)."""
    T = np.asarray(T, float)
    fwd, right = T[..., :3, 2], T[..., :3, 0]
    heading = np.arctan2(fwd[..., 1], fwd[..., 0])
    pitch = np.arcsin(np.clip(fwd[..., 2], -1, 1))
    right0 = np.stack([np.sin(heading), -np.cos(heading), np.zeros_like(heading)], -1)
    down0 = np.cross(fwd, right0)
    roll = np.arctan2((right * down0).sum(-1), (right * right0).sum(-1))
    return heading, pitch, roll


def trajectory(kind: str, n: int, seed: int = 0, index: int = 0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses of sequence ``index`` of a kind: train, test or spin."""
    if kind not in _KIND_CODE:
        raise ConfigError(f"synth: unknown trajectory kind {kind!r} (train, test or spin)")
    if n < 1 or seed < 0 or index < 0:
        raise ConfigError(f"synth: need n >= 1, seed >= 0, index >= 0 (got {n}, {seed}, {index})")
    rng = np.random.default_rng([seed, _KIND_CODE[kind], index])
    t = np.arange(n) / n
    if kind == "spin":
        cycles, amp = np.array([0.53, 0.71, 0.0, 0.67, 1.13, 1.29]), 0.5
    else:
        table = _TRAIN_CYCLES if kind == "train" else _TEST_CYCLES
        cycles = table[index % len(table)] * (1 + 0.13 * (index // len(table)))
        amp = 1.0 if kind == "train" else 0.8
    cycles = cycles * rng.uniform(0.95, 1.05, 6)
    u = amp * _softtri(2 * np.pi * cycles * t[:, None] + rng.uniform(0, 2 * np.pi, 6))
    x, y = REGION_CENTER[:2, None] + REGION_HALF[:, None] * u[:, :2].T
    z = camera_height(x, y) + SCALE * 0.04 * u[:, 3]
    if kind == "spin":
        heading = rng.uniform(-np.pi, np.pi) + 2 * np.pi * t
        heading = (heading + np.pi) % (2 * np.pi) - np.pi
    else:
        heading = np.radians(HEADING_HALF) * u[:, 2]
    pitch, roll = np.radians(PITCH_HALF) * u[:, 4], np.radians(ROLL_HALF) * u[:, 5]
    return pose_matrix(np.stack([x, y, z], -1), heading, pitch, roll)

