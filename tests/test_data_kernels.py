"""The compiled crop/mean/scale loop: bit-identical to the NumPy reference (itself Caffe's float32
arithmetic, checked against Caffe's data_layer.h5 in test_data_layer), for every mean mode,
mirror, scale, pixel type and crop; the fallbacks when it cannot run."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from posenet_euler.data import kernels

needs_compiled = pytest.mark.skipif(
    kernels.compiled() is None or not kernels.can_stream(kernels.aligned_empty((1, 8, 8))),
    reason=f"compiled loop unavailable here: {kernels.unavailable_reason() or 'not x86-64'}")


def _closed_form(img, mean, mode, ho, wo, h, w, mirror, scale):
    """Caffe's DataTransformer element by element: (float(pixel) - mean) * scale, in float32."""
    c = img.shape[0]
    out = np.empty((c, h, w), np.float32)
    for ch in range(c):
        for y in range(h):
            for x in range(w):
                xo = w - 1 - x if mirror else x
                p = np.float32(img[ch, ho + y, wo + x])
                m = (mean[ch, ho + y, wo + x] if mode == kernels.MEAN_IMAGE
                     else mean[ch] if mode == kernels.MEAN_VALUES else np.float32(0))
                out[ch, y, xo] = (p - np.float32(m)) * np.float32(scale)
    return out


def test_reference_is_caffes_arithmetic():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (3, 9, 13), dtype=np.uint8)
    mean = rng.uniform(0, 255, (3, 9, 13)).astype(np.float32)
    values = np.array([104.0, 117.0, 123.0], np.float32)
    for mode, m in ((kernels.MEAN_IMAGE, mean), (kernels.MEAN_VALUES, values),
                    (kernels.MEAN_NONE, None)):
        for mirror in (False, True):
            out = np.empty((3, 5, 8), np.float32)
            kernels.crop_into_numpy(out, img, m, mode, 2, 3, mirror, np.float32(0.017))
            want = _closed_form(img, m, mode, 2, 3, 5, 8, mirror, 0.017)
            np.testing.assert_array_equal(out, want)


@needs_compiled
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("mode", [kernels.MEAN_IMAGE, kernels.MEAN_VALUES, kernels.MEAN_NONE])
@pytest.mark.parametrize("mirror", [False, True])
@pytest.mark.parametrize("scale", [1.0, 0.00390625, 0.017])
def test_compiled_equals_reference_bitwise(dtype, mode, mirror, scale):
    rng = np.random.default_rng([mode, mirror, int(scale * 1e4)])
    c, hh, ww, h, w = 3, 40, 61, 24, 32
    img = rng.integers(0, 256, (c, hh, ww)).astype(dtype)
    if dtype == np.float32:
        img += rng.uniform(0, 1, img.shape).astype(np.float32)   # float_data pixels: not integers
    mean = {kernels.MEAN_IMAGE: rng.uniform(0, 255, (c, hh, ww)).astype(np.float32),
            kernels.MEAN_VALUES: rng.uniform(0, 255, c).astype(np.float32),
            kernels.MEAN_NONE: None}[mode]
    for ho, wo in ((0, 0), (hh - h, ww - w), (7, 13), (3, 28)):
        got = kernels.aligned_empty((c, h, w))
        want = np.empty((c, h, w), np.float32)
        assert kernels.can_stream(got)
        kernels.crop_into(got, img, mean, mode, ho, wo, mirror, scale)
        kernels.crop_into(want, img, mean, mode, ho, wo, mirror, scale, use_compiled=False)
        np.testing.assert_array_equal(got, want, err_msg=f"offset {ho},{wo}")


@needs_compiled
@pytest.mark.parametrize("mode", [kernels.MEAN_IMAGE, kernels.MEAN_VALUES, kernels.MEAN_NONE])
def test_batch_call_equals_image_by_image(mode):
    """crop_batch (one compiled call over the images' data pointers) writes the bits of the
    reference image by image, from read-only LMDB-like buffers, with per-item offsets/mirrors."""
    rng = np.random.default_rng([9, mode])
    c, hh, ww, h, w, n = 3, 30, 45, 16, 24, 7
    images = [np.frombuffer(rng.integers(0, 256, (c, hh, ww), np.uint8).tobytes(),
                            np.uint8).reshape(c, hh, ww) for _ in range(n)]
    mean = {kernels.MEAN_IMAGE: rng.uniform(0, 255, (c, hh, ww)).astype(np.float32),
            kernels.MEAN_VALUES: rng.uniform(0, 255, c).astype(np.float32),
            kernels.MEAN_NONE: None}[mode]
    ho, wo = rng.integers(0, hh - h + 1, n), rng.integers(0, ww - w + 1, n)
    mirror = rng.integers(0, 2, n).astype(bool)
    got = kernels.aligned_empty((n, c, h, w))
    want = np.empty((n, c, h, w), np.float32)
    kernels.crop_batch(got, images, mean, mode, ho, wo, mirror, 0.017)
    for i in range(n):
        kernels.crop_into_numpy(want[i], images[i], mean if mode != kernels.MEAN_VALUES
                                else mean.reshape(-1, 1, 1), mode, int(ho[i]), int(wo[i]),
                                bool(mirror[i]), np.float32(0.017))
    np.testing.assert_array_equal(got, want)


def test_batch_call_falls_back_image_by_image():
    """Float pixels, strided (decoded) images, or an output the streaming stores cannot take:
    crop_batch runs crop_into per image, with the same bits."""
    rng = np.random.default_rng(10)
    u8 = rng.integers(0, 256, (3, 12, 20), np.uint8)
    cases = {"float32 pixels": ([u8.astype(np.float32)] * 2, kernels.aligned_empty((2, 3, 8, 8))),
             "strided": ([np.ascontiguousarray(u8.transpose(1, 2, 0)).transpose(2, 0, 1)] * 2,
                         kernels.aligned_empty((2, 3, 8, 8))),
             "unaligned out": ([u8] * 2, np.empty((2, 3, 8, 12), np.float32))}
    for what, (images, out) in cases.items():
        kernels.crop_batch(out, images, None, kernels.MEAN_NONE, [1, 2], [3, 4], [False, True], 2)
        for i in range(2):
            want = np.empty(out.shape[1:], np.float32)
            kernels.crop_into_numpy(want, images[i], None, kernels.MEAN_NONE, (1, 2)[i], (3, 4)[i],
                                    (False, True)[i], np.float32(2))
            np.testing.assert_array_equal(out[i], want, err_msg=what)


@needs_compiled
def test_read_only_pixels_gray_and_strided_sources():
    """LMDB pixels are read-only views; decoded images are transposed (strided) views."""
    rng = np.random.default_rng(3)
    hwc = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    chw = hwc.transpose(2, 0, 1)                         # what cv2.imdecode gives, transposed
    ro = np.frombuffer(np.ascontiguousarray(chw).tobytes(), np.uint8).reshape(3, 20, 30)
    gray = rng.integers(0, 256, (1, 20, 30), dtype=np.uint8)
    mean = rng.uniform(0, 255, (3, 20, 30)).astype(np.float32)
    for img, m in ((chw, mean), (ro, mean), (gray, mean[:1].copy())):
        got = kernels.aligned_empty((img.shape[0], 16, 16))
        want = np.empty_like(got)
        kernels.crop_into(got, img, m, kernels.MEAN_IMAGE, 2, 5, True, 1.0)
        kernels.crop_into_numpy(want, img, m, kernels.MEAN_IMAGE, 2, 5, True, np.float32(1))
        np.testing.assert_array_equal(got, want)


def test_outputs_the_streaming_stores_cannot_take_use_the_reference():
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (3, 12, 20), dtype=np.uint8)
    mean = rng.uniform(0, 255, (3, 12, 20)).astype(np.float32)
    base = kernels.aligned_empty((3 * 8 * 8 + 1,))
    cases = {
        "width 12 (not whole 32-byte lines)": kernels.aligned_empty((3, 8, 12)),
        "misaligned start": base[1:].reshape(3, 8, 8),
        "not contiguous": kernels.aligned_empty((3, 8, 16))[:, :, ::2],
    }
    for what, out in cases.items():
        assert not kernels.can_stream(out), what
        h, w = out.shape[1:]
        kernels.crop_into(out, img, mean, kernels.MEAN_IMAGE, 1, 2, False, 1.0)
        np.testing.assert_array_equal(out, _closed_form(img, mean, 2, 1, 2, h, w, False, 1.0),
                                      err_msg=what)


@pytest.mark.parametrize("align", [32, 64, 4096])
def test_aligned_empty(align):
    for shape in ((3, 224, 224), (64, 3, 8, 8), (5,)):
        a = kernels.aligned_empty(shape, np.float32, align)
        assert a.shape == shape and a.dtype == np.float32 and a.flags.c_contiguous
        assert a.ctypes.data % align == 0 and a.flags.writeable
        a[...] = 1                                      # the whole extent is usable
        assert float(a.sum()) == a.size


@pytest.fixture
def fresh_kernels(monkeypatch):
    """Forget the compiled loop for one test (the module caches its first answer)."""
    monkeypatch.setattr(kernels, "_compiled", None)
    monkeypatch.setattr(kernels, "_why_not", "")
    return monkeypatch


def test_env_selects_the_numpy_reference(fresh_kernels, logbuf):
    fresh_kernels.setenv("POSENET_EULER_KERNEL", "numpy")
    assert kernels.compiled() is None
    assert kernels.unavailable_reason() == "POSENET_EULER_KERNEL=numpy"
    assert logbuf.getvalue() == ""                          # asked for: no warning
    out = kernels.aligned_empty((3, 4, 8))
    img = np.arange(3 * 6 * 10, dtype=np.uint8).reshape(3, 6, 10)
    kernels.crop_into(out, img, None, kernels.MEAN_NONE, 1, 1, False, 2.0)
    np.testing.assert_array_equal(out, img[:, 1:5, 1:9].astype(np.float32) * 2)


def test_without_numba_the_reference_runs_and_says_so(fresh_kernels, logbuf):
    fresh_kernels.delenv("POSENET_EULER_KERNEL", raising=False)
    fresh_kernels.setitem(sys.modules, "numba", None)       # import numba -> ImportError
    assert kernels.compiled() is None
    assert "numba is not importable" in kernels.unavailable_reason()
    assert "the NumPy transform runs (about 2x slower): numba is not importable" in logbuf.getvalue()
    out = kernels.aligned_empty((1, 2, 8))
    img = np.full((1, 3, 9), 7, np.uint8)
    kernels.crop_into(out, img, np.array([2.0], np.float32), kernels.MEAN_VALUES, 0, 0, True, 1)
    assert (out == 5).all()


@needs_compiled
def test_no_writable_cache_still_compiles(fresh_kernels):
    """numba refuses ``cache=True`` when neither the package folder nor its user cache is
    writable (a read-only install): the loop is compiled uncached instead."""
    import numba
    real = numba.njit

    def njit(*args, **kw):
        if kw.get("cache"):
            raise RuntimeError("cannot cache function 'crop_into': no locator available")
        return real(*args, **kw)

    fresh_kernels.delenv("POSENET_EULER_KERNEL", raising=False)
    fresh_kernels.setattr(numba, "njit", njit)
    assert kernels.compiled() is not None and kernels.unavailable_reason() == ""
    out = kernels.aligned_empty((1, 1, 8))
    kernels.crop_into(out, np.arange(8, dtype=np.uint8).reshape(1, 1, 8), None,
                      kernels.MEAN_NONE, 0, 0, True, 1.0)
    np.testing.assert_array_equal(out.ravel(), np.arange(8)[::-1])
