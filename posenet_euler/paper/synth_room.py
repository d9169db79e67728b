"""The synthetic hall's room (walls and boxes with procedural textures, a fixed key light) and the
ray caster that renders it from a camera pose (:func:`render_frame`), with the 7-Scenes Kinect's
intrinsics scaled to the image size. Frames and units: :mod:`posenet_euler.paper.synth_poses`."""
from __future__ import annotations

import math

import cv2
import numpy as np

from .synth_poses import _ROOM_HI, _ROOM_LO, ROOM_MAX, ROOM_MIN, SCALE

KINECT = dict(fx=585.0, fy=585.0, cx=320.0, cy=240.0, width=640, height=480)

# ----------------------------------------------------------------------------- room and textures

_NOISE = np.random.default_rng(20240607).random((256, 256)).astype(np.float32)
_NOISE_FLAT = np.pad(_NOISE, ((0, 1), (0, 1)), mode="wrap").ravel()   # 257 x 257, wrapped


def _noise(a, b, scale, off):
    """Smooth value noise in [0, 1] at surface coordinates (a, b) metres, features ~scale metres."""
    u = np.asarray(a, np.float32) * np.float32(1 / scale) + np.float32(off)
    v = np.asarray(b, np.float32) * np.float32(1 / scale) + np.float32(2.7 * off)
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    k = (iu.astype(np.int32) & 255) * 257 + (iv.astype(np.int32) & 255)
    n = _NOISE_FLAT
    n00, n10, n01, n11 = n[k], n[k + 257], n[k + 1], n[k + 258]
    top = n00 + (n10 - n00) * fu
    bot = n01 + (n11 - n01) * fu
    return top + (bot - top) * fv


def _pattern(kind, a, b, p):
    if kind == "checker":
        return ((np.floor(a / p) + np.floor(b / p)) % 2).astype(np.float32)
    if kind == "stripes":                       # p = (period, angle in degrees)
        c, s = math.cos(math.radians(p[1])), math.sin(math.radians(p[1]))
        return ((a * c + b * s) / p[0] % 1.0 < 0.5).astype(np.float32)
    if kind == "blobs":                         # p = (feature size, offset)
        return (_noise(a, b, p[0], p[1]) > 0.55).astype(np.float32)
    if kind == "dots":                          # p = (spacing, radius)
        da, db = (a / p[0]) % 1.0 - 0.5, (b / p[0]) % 1.0 - 0.5
        return ((da * da + db * db) * p[0] ** 2 < p[1] ** 2).astype(np.float32)
    if kind == "grid":                          # p = (spacing, line width)
        return (((a % p[0]) < p[1]) | ((b % p[0]) < p[1])).astype(np.float32)
    raise ValueError(kind)


class _Texture:
    """c0/c1 mixed by a pattern, blended with a hue gradient along a (an absolute position cue),
    modulated by value noise, with fixed coloured rectangles ("posters") pasted on top."""

    def __init__(self, c0, c1, pattern, param, grad=None, noise=(0.6, 0.35, 0.0), rects=()):
        self.c0, self.c1 = np.array(c0, np.float32) / 255, np.array(c1, np.float32) / 255
        self.pattern, self.param, self.grad = pattern, param, grad
        self.noise, self.rects = noise, rects

    def __call__(self, a, b):
        m = _pattern(self.pattern, a, b, self.param)[:, None]
        col = self.c0 * (1 - m) + self.c1 * m
        if self.grad is not None:
            lo, hi, g0, g1 = self.grad
            w = np.clip((a - lo) / (hi - lo), 0, 1)[:, None]
            col = 0.55 * col + 0.45 * ((1 - w) * (np.array(g0, np.float32) / 255)
                                       + w * (np.array(g1, np.float32) / 255))
        scale, strength, off = self.noise
        col = col * (1 - strength + strength * _noise(a, b, scale, off + 11.3))[:, None]
        for a0, a1, b0, b1, c in self.rects:
            inside = (a >= a0) & (a < a1) & (b >= b0) & (b < b1)
            col[inside] = np.array(c, np.float32) / 255
        return col


# Walls in order -x, +x, -y, +y, -z (floor), +z (ceiling); a is the first remaining world axis
# (x before y before z) and b the second, so walls get (a, b) = (y or x, z), floor/ceiling (x, y).
_T = _Texture
_WALLS = [
    _T((40, 60, 160), (220, 225, 240), "stripes", (0.35, 0.0),
       (-3.5, 3.5, (0, 0, 90), (90, 200, 255)),
       rects=[(-2.0, -0.8, 1.0, 2.0, (255, 150, 0)), (1.0, 1.6, 0.5, 2.4, (250, 250, 250))]),
    _T((200, 30, 30), (250, 220, 60), "checker", 0.5, (-3.5, 3.5, (255, 60, 0), (255, 255, 120)),
       rects=[(-2.6, -1.6, 1.2, 2.2, (20, 20, 20)), (-0.4, 0.6, 1.6, 2.4, (0, 160, 220)),
              (1.4, 2.8, 0.9, 1.7, (250, 250, 250)), (0.2, 0.9, 0.4, 0.9, (120, 0, 160))]),
    _T((150, 20, 120), (60, 220, 210), "blobs", (0.45, 3.1),
       (-3.5, 4.0, (90, 0, 60), (255, 140, 220)),
       rects=[(-1.0, 0.2, 1.4, 2.3, (255, 255, 0)), (1.6, 2.4, 0.6, 2.0, (0, 0, 0))]),
    _T((20, 120, 40), (200, 250, 170), "stripes", (0.4, 45.0),
       (-3.5, 4.0, (0, 60, 30), (160, 255, 60)),
       rects=[(0.5, 1.7, 1.3, 2.1, (230, 90, 0)), (-2.2, -1.4, 0.5, 1.5, (255, 255, 255))]),
    _T((120, 80, 50), (210, 180, 140), "checker", 0.6, (-3.5, 4.0, (90, 40, 20), (240, 210, 160)),
       rects=[(-1.8, 0.2, -0.7, 0.7, (150, 20, 40))]),
    _T((235, 235, 225), (110, 110, 120), "grid", (1.0, 0.06), None, (1.5, 0.25, 5.0),
       rects=[(0.5, 1.3, -0.4, 0.4, (255, 255, 200)), (-2.2, -1.4, 1.6, 2.4, (255, 255, 200))]),
]
# Axis-aligned boxes (min, max, texture) at different depths: parallax carries position.
_OBJECTS = [
    ((0.8, -1.8, 0.0), (1.2, -1.4, 3.0), _T((230, 120, 0), (40, 20, 0), "stripes", (0.25, 90.0))),
    ((2.2, 0.6, 0.0), (3.0, 1.6, 1.2), _T((30, 60, 200), (250, 250, 250), "checker", 0.2)),
    ((1.0, 0.2, 0.0), (1.8, 1.0, 0.75), _T((250, 230, 0), (60, 60, 60), "dots", (0.2, 0.06))),
    ((2.8, -0.6, 0.0), (3.2, -0.2, 3.0), _T((120, 30, 170), (255, 200, 255), "stripes", (0.3, 0))),
    ((-1.2, 2.2, 0.0), (-0.4, 3.0, 1.6), _T((0, 150, 90), (255, 255, 255), "grid", (0.25, 0.05))),
    ((-0.6, -3.0, 0.0), (0.2, -2.4, 1.0), _T((210, 20, 40), (255, 240, 200), "checker", 0.25)),
    ((1.5, -0.8, 2.3), (2.1, 0.2, 3.0), _T((0, 200, 230), (0, 50, 80), "stripes", (0.15, 30.0))),
    ((3.4, -2.6, 0.0), (4.0, -1.6, 2.0), _T((255, 255, 255), (0, 0, 0), "blobs", (0.2, 7.7))),
    ((-3.0, -0.9, 0.0), (-2.4, 0.3, 1.4), _T((240, 90, 140), (30, 30, 90), "dots", (0.3, 0.1))),
]
# Brightness of a face by (normal axis, min/max side), the same for walls and objects: a fixed
# "key light" so that the faces of a box differ, without shadows.
_FACE_LIGHT = np.array([0.80, 0.95, 0.88, 0.72, 1.0, 0.85])
_FACE_AXES = [(1, 2), (0, 2), (0, 1)]   # (a, b) world axes of a face by its normal axis


def scene_description() -> dict:
    """The room's geometry, for scene.json."""
    return {"room_min": ROOM_MIN.tolist(), "room_max": ROOM_MAX.tolist(),
            "objects": [{"min": [SCALE * v for v in lo], "max": [SCALE * v for v in hi]}
                        for lo, hi, _ in _OBJECTS]}


# ----------------------------------------------------------------------------- rendering

def intrinsics(width: int = 640, height: int = 480) -> dict:
    """7-Scenes Kinect intrinsics scaled to width x height."""
    sx, sy = width / KINECT["width"], height / KINECT["height"]
    return dict(fx=KINECT["fx"] * sx, fy=KINECT["fy"] * sy,
                cx=KINECT["cx"] * sx, cy=KINECT["cy"] * sy)


_RAY_CACHE: dict = {}


def _camera_rays(width, height, k, w, h):
    """Camera-frame ray directions (x, y; z = 1) through the pixel centres of a w x h internal
    image that cv2.resize(INTER_LINEAR) maps onto width x height."""
    key = (width, height, tuple(sorted(k.items())), w, h)
    if key not in _RAY_CACHE:
        u = (np.arange(w) + 0.5) * (width / w) - 0.5
        v = (np.arange(h) + 0.5) * (height / h) - 0.5
        uu, vv = np.meshgrid((u - k["cx"]) / k["fx"], (v - k["cy"]) / k["fy"])
        _RAY_CACHE[key] = uu.ravel().astype(np.float32), vv.ravel().astype(np.float32)
    return _RAY_CACHE[key]


def render_frame(pose, width: int = 640, height: int = 480, k: dict | None = None,
                 scale: float = 0.5) -> np.ndarray:
    """Ray-cast the room from camera-to-world ``pose`` (4x4): an height x width x 3 uint8 RGB image.

    Rendered at ``scale`` times the size, then upsampled bilinearly (the CNN sees far less)."""
    pose = np.asarray(pose, float)
    k = k or intrinsics(width, height)
    w, h = max(1, round(width * scale)), max(1, round(height * scale))
    ru, rv = _camera_rays(width, height, k, w, h)
    # Per-axis float32 columns, no BLAS: numpy reductions over a length-3 last axis are several
    # times slower, and a threaded BLAS would contend with the other render processes.
    R = pose[:3, :3].astype(np.float32)
    d = [ru * R[a, 0] + rv * R[a, 1] + R[a, 2] for a in range(3)]
    d = [np.where(np.abs(c) < 1e-12, np.float32(1e-12), c) for c in d]
    inv = [np.float32(1.0) / c for c in d]
    pos = [c > 0 for c in d]
    o = [np.float32(c) for c in pose[:3, 3] / SCALE]       # the ray caster works in model units
    # Room: the camera is inside, so each ray leaves through the nearest exit plane.
    t_ex = [(np.where(pos[a], np.float32(_ROOM_HI[a] - o[a]), np.float32(_ROOM_LO[a] - o[a]))
             * inv[a]) for a in range(3)]
    best = np.minimum(np.minimum(t_ex[0], t_ex[1]), t_ex[2])
    axis = np.where(best == t_ex[0], 0, np.where(best == t_ex[1], 1, 2))
    surf = axis * 2 + np.choose(axis, pos)            # wall ids 0..5 as _WALLS
    for i, (lo, hi, _) in enumerate(_OBJECTS):
        tn, tf = [], []
        for a in range(3):
            t1, t2 = np.float32(lo[a] - o[a]) * inv[a], np.float32(hi[a] - o[a]) * inv[a]
            tn.append(np.where(pos[a], t1, t2))
            tf.append(np.where(pos[a], t2, t1))
        tnear = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
        tfar = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
        hit = (tnear <= tfar) & (tnear > 1e-6) & (tnear < best)
        if hit.any():
            tnh = tnear[hit]
            ax = np.where(tnh == tn[0][hit], 0, np.where(tnh == tn[1][hit], 1, 2))
            best[hit] = tnh
            side = ~np.choose(ax, [q[hit] for q in pos])    # a ray going +axis meets the min face
            surf[hit] = 6 + 6 * i + ax * 2 + side
    p = [o[a] + best * d[a] for a in range(3)]
    col = np.empty((len(best), 3), np.float32)
    for s in np.unique(surf):
        idx = np.nonzero(surf == s)[0]
        ax = (s % 6) // 2
        tex = _WALLS[s] if s < 6 else _OBJECTS[(s - 6) // 6][2]
        ia, ib = _FACE_AXES[ax]
        col[idx] = tex(p[ia][idx], p[ib][idx])
    dist = best * np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    shade = _FACE_LIGHT[surf % 6] / (1.0 + 0.05 * dist)
    img = np.clip(col * (shade * (1.08 * 255.0)).astype(np.float32)[:, None] + 0.5, 0, 255)
    img = img.astype(np.uint8).reshape(h, w, 3)
    if (w, h) != (width, height):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
    return img

