"""Caffe's DataTransformer, vectorised over a batch.

For every item: mirror = mirror && Rand(2); crop offsets Rand(H - crop + 1) / Rand(W - crop + 1) in
TRAIN, (H - crop) / 2 and (W - crop) / 2 (integer division) in TEST; then
``out = (pixel - mean) * scale`` in float32, the mean file read at the same (unmirrored) crop offset
of the full-size mean image, or one mean value per channel. The per-item loop is
:func:`posenet_euler.data.kernels.crop_into` (one pass, GIL released), a batch in one call
(:func:`~posenet_euler.data.kernels.crop_batch`).
"""
from __future__ import annotations

import numpy as np

from ..errors import DataError
from . import kernels


def _fmt(shape) -> str:
    return "x".join(str(int(s)) for s in shape)


class DataTransformer:
    """``param`` is a TransformationParameter; ``mean`` the mean file's array (or None)."""

    use_compiled = True   # False: the NumPy reference loop (same bits, ~2x slower)

    def __init__(self, param, phase: str, mean: np.ndarray | None = None,
                 mean_source: str | None = None):
        self.phase = phase
        self.crop = int(param.crop_size)
        self.scale = np.float32(param.scale)
        self.mirror = bool(param.mirror)
        self.force_color = bool(param.force_color)
        self.force_gray = bool(param.force_gray)
        if self.force_color and self.force_gray:
            raise DataError("transform_param: cannot set both force_color and force_gray")
        self.mean_source = mean_source or "mean_file"
        self.mean_values = np.asarray(list(param.mean_value), dtype=np.float32)
        if mean is not None and self.mean_values.size:
            raise DataError("transform_param: cannot specify mean_file and mean_value at the "
                            "same time")
        self.mean = None
        if mean is not None:
            m = np.asarray(mean, dtype=np.float32)
            if m.ndim == 4:
                if m.shape[0] != 1:
                    raise DataError(f"{self.mean_source}: mean blob has num {m.shape[0]}, expected 1")
                m = m[0]
            if m.ndim != 3:
                raise DataError(f"{self.mean_source}: mean blob has shape {m.shape}, expected "
                                f"1xCxHxW")
            self.mean = np.ascontiguousarray(m)
        self._mv = None   # per-channel mean values, (C, 1, 1), set by check()

    # -- shapes --------------------------------------------------------------------------------
    def check(self, shape, where: str) -> tuple[int, int, int]:
        """Validate an image shape (C, H, W) against crop and mean; returns the output shape."""
        c, h, w = (int(s) for s in shape)
        if self.crop and (h < self.crop or w < self.crop):
            raise DataError(f"{where}: crop_size {self.crop} is larger than the image "
                            f"({_fmt(shape)}, CxHxW)")
        if self.mean is not None and tuple(self.mean.shape) != (c, h, w):
            raise DataError(
                f"mean file {self.mean_source} is {_fmt(self.mean.shape)} (CxHxW) but the images "
                f"of {where} are {_fmt((c, h, w))}: the mean must be computed from images of the "
                f"same size (e.g. both 455x256 or both 256x256)")
        if self.mean_values.size:
            if self.mean_values.size not in (1, c):
                raise DataError(f"transform_param: specify either 1 mean_value or as many as "
                                f"channels: {c} (got {self.mean_values.size})")
            mv = self.mean_values if self.mean_values.size == c else np.repeat(self.mean_values, c)
            self._mv = mv.reshape(c, 1, 1)
        return (c, self.crop, self.crop) if self.crop else (c, h, w)

    def output_shape(self, shape) -> tuple[int, int, int]:
        c, h, w = (int(s) for s in shape)
        return (c, self.crop, self.crop) if self.crop else (c, h, w)

    def offsets(self, n: int, shape, rng: np.random.Generator | None):
        """(mirror flags, h offsets, w offsets) for ``n`` items, in Caffe's draw order.

        Per item: Rand(2) for the mirror, then Rand(H - crop + 1), Rand(W - crop + 1) in TRAIN.
        One ``rng.integers`` call over the array of those bounds, item after item, draws exactly
        what one call per bound draws (tested), in 1.5 instead of 6.2 us an image; three vector
        draws (all mirrors, then all h, then all w) would change every seeded run's crops."""
        _, h, w = shape
        mir = np.zeros(n, bool)
        ho = np.zeros(n, np.int64)
        wo = np.zeros(n, np.int64)
        random_crop = bool(self.crop) and self.phase == "TRAIN"
        bounds = ([2] if self.mirror else []) + ([h - self.crop + 1, w - self.crop + 1]
                                                  if random_crop else [])
        if bounds and n:
            draws = rng.integers(np.tile(np.asarray(bounds, np.int64), n)).reshape(n, len(bounds))
            if self.mirror:
                mir[:] = draws[:, 0].astype(bool)
            if random_crop:
                ho[:], wo[:] = draws[:, -2], draws[:, -1]
        if self.crop and self.phase != "TRAIN":
            ho[:], wo[:] = (h - self.crop) // 2, (w - self.crop) // 2
        return mir, ho, wo

    # -- the transform -------------------------------------------------------------------------
    def _mean_args(self):
        if self.mean is not None:
            return self.mean, kernels.MEAN_IMAGE
        if self._mv is not None:
            return self._mv, kernels.MEAN_VALUES
        return None, kernels.MEAN_NONE

    def transform_into(self, out: np.ndarray, img: np.ndarray, mirror: bool, h_off: int,
                       w_off: int) -> None:
        """One item: ``out`` (C, h, w) float32 ← transformed ``img`` (C, H, W) uint8 or float32,
        in one pass (:mod:`~posenet_euler.data.kernels`); ``use_compiled = False`` runs the NumPy
        reference instead."""
        mean, mode = self._mean_args()
        kernels.crop_into(out, img, mean, mode, h_off, w_off, mirror, self.scale,
                          self.use_compiled)

    def transform_batch(self, images, rng: np.random.Generator | None = None,
                        out: np.ndarray | None = None) -> np.ndarray:
        """A list of (C, H, W) arrays of one size → float32 (N, C, h, w)."""
        n = len(images)
        shape = images[0].shape
        if out is None:
            out = np.empty((n,) + self.output_shape(shape), np.float32)
        mir, ho, wo = self.offsets(n, shape, rng)
        mean, mode = self._mean_args()
        kernels.crop_batch(out, images, mean, mode, ho, wo, mir, self.scale, self.use_compiled)
        return out
