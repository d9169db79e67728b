"""The crop + mean + scale of one image in a single pass over memory (the Data layer's hot loop).

NumPy needs two passes (a cast-copy into the float32 batch, then the subtraction), and on these
machines the batch writes are what costs: a 64-image batch is 38 MB, far out of cache, and every
pass reloads it. One compiled loop reads the pixel and its mean and writes the result once; it
releases the GIL, so several prefetch threads run it side by side.

Convention: ``out[c, y, x] = (img[c, ho + y, wo + x'] - mean[c, ho + y, wo + x']) * scale`` with
``x' = w - 1 - x`` when mirrored, else ``x``; float32 arithmetic in Caffe's order (subtract, then
multiply), so results are bit-identical to :func:`crop_into_numpy` and to Caffe's DataTransformer.

numba compiles the loop on first use (about a second per pixel type; cached beside this file, or
in numba's user cache, when writable). Rows are written with streaming (non-temporal) stores on
x86-64; other machines and outputs the stores cannot take get the NumPy reference, as do runs
without numba (a warning says so) or with ``POSENET_EULER_KERNEL=numpy``.
"""
from __future__ import annotations

import os
import platform
import threading

import numpy as np

MEAN_NONE, MEAN_VALUES, MEAN_IMAGE = 0, 1, 2

_lock = threading.Lock()
_compiled = None            # the numba dispatcher, False once it turned out to be unavailable
_batch = None               # its whole-batch twin (crop_batch), built with it
_why_not = ""
_X86 = platform.machine().lower() in ("x86_64", "amd64")


def crop_into_numpy(out: np.ndarray, img: np.ndarray, mean: np.ndarray, mode: int, ho: int,
                    wo: int, mirror: bool, scale: np.float32) -> None:
    """The reference: the same arithmetic as the compiled loop, in NumPy passes.

    ``mean`` is the full-size (C, H, W) mean image for MEAN_IMAGE, the (C,) values for
    MEAN_VALUES, ignored for MEAN_NONE.
    """
    _, h, w = out.shape
    src = img[:, ho:ho + h, wo:wo + w]
    if mirror:
        src = src[:, :, ::-1]
    out[...] = src
    if mode == MEAN_IMAGE:
        m = mean[:, ho:ho + h, wo:wo + w]
        out -= m[:, :, ::-1] if mirror else m
    elif mode == MEAN_VALUES:
        out -= mean.reshape(-1, 1, 1)
    if scale != 1:
        out *= scale


def _build(cache: bool = True):
    import numba
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic
    def stream8(typingctx, dst, i, src):
        """``dst[i:i + 8] = src[i:i + 8]``, one 32-byte non-temporal store (vmovntps); ``dst + i``
        must be 32-byte aligned."""
        def codegen(context, builder, sig, args):
            d, i, s = args
            vec = ir.VectorType(ir.FloatType(), 8).as_pointer()
            dp = context.make_array(sig.args[0])(context, builder, d).data
            sp = context.make_array(sig.args[2])(context, builder, s).data
            v = builder.load(builder.bitcast(builder.gep(sp, [i]), vec), align=4)
            st = builder.store(v, builder.bitcast(builder.gep(dp, [i]), vec), align=32)
            st.set_metadata("nontemporal",
                            builder.module.add_metadata([ir.Constant(ir.IntType(32), 1)]))
            return context.get_dummy_value()
        return types.void(dst, i, src), codegen

    @intrinsic
    def sfence(typingctx):
        """Non-temporal stores are weakly ordered: fence them before another thread reads."""
        def codegen(context, builder, sig, args):
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []),
                                                "llvm.x86.sse.sfence")
            builder.call(fn, [])
            return context.get_dummy_value()
        return types.void(), codegen

    @intrinsic
    def u8_at(typingctx, addr):
        """The ``uint8*`` at integer address ``addr`` (an image's data pointer)."""
        def codegen(context, builder, sig, args):
            return builder.inttoptr(args[0], context.get_value_type(sig.return_type))
        return types.CPointer(types.uint8)(types.intp), codegen

    # The form LLVM vectorises, measured: row slices indexed from 0 (not img[c, y, wo + x]), and
    # no branch inside the row loop (one around a loop, or a helper function per row, ran 2-3x
    # slower), hence one loop nest per mirror setting.  A per-channel mean is a constant row.
    # Rows are computed into an L1 scratch row and streamed out past the caches: the batch is
    # read much later, by another thread, and skipping the read-for-ownership of 38 MB of output
    # per batch doubled the rate on the development machine.
    @numba.njit(nogil=True, cache=cache, boundscheck=False, fastmath=False)
    def crop_into(out, img, mean, mode, ho, wo, mirror, scale):  # pragma: no cover - compiled
        c_n, h, w = out.shape
        scratch = np.empty(w, np.float32)
        const = np.empty(w, np.float32)
        if mirror:
            fwd = np.empty(w, np.float32)      # reversing in L1 vectorises; reversed reads did not
            for c in range(c_n):
                const[:] = mean[c, 0, 0] if mode == 1 else np.float32(0)
                for y in range(h):
                    s = img[c, ho + y, wo:wo + w]
                    m = mean[c, ho + y, wo:wo + w] if mode == 2 else const
                    for x in range(w):
                        fwd[x] = (np.float32(s[x]) - m[x]) * scale
                    for x in range(w):
                        scratch[x] = fwd[w - 1 - x]
                    o = out[c, y]
                    for x in range(0, w, 8):
                        stream8(o, x, scratch)
        else:
            for c in range(c_n):
                const[:] = mean[c, 0, 0] if mode == 1 else np.float32(0)
                for y in range(h):
                    s = img[c, ho + y, wo:wo + w]
                    m = mean[c, ho + y, wo:wo + w] if mode == 2 else const
                    for x in range(w):
                        scratch[x] = (np.float32(s[x]) - m[x]) * scale
                    o = out[c, y]
                    for x in range(0, w, 8):
                        stream8(o, x, scratch)
        sfence()

    # One call a batch, not an image: the GIL is released for the whole batch (64 images, about
    # 3 ms) instead of re-taken after every 46 us image, so a second prefetch thread's Python part
    # (Datum parsing, crop draws) runs beside it rather than queueing for the lock.
    @numba.njit(nogil=True, cache=cache, boundscheck=False, fastmath=False)
    def crop_batch(out, ptrs, c, hh, ww, mean, mode, ho, wo, mirror, scale):  # pragma: no cover
        for i in range(out.shape[0]):
            img = numba.carray(u8_at(ptrs[i]), (c, hh, ww))
            crop_into(out[i], img, mean, mode, ho[i], wo[i], mirror[i], scale)

    return crop_into, crop_batch


def compiled():
    """The numba loop, or None (and :func:`unavailable_reason` says why)."""
    global _compiled, _batch, _why_not
    if _compiled is None:
        with _lock:
            if _compiled is None:
                if os.environ.get("POSENET_EULER_KERNEL", "").lower() == "numpy":
                    _why_not, _compiled = "POSENET_EULER_KERNEL=numpy", False
                else:
                    try:
                        try:
                            _compiled, _batch = _build()
                        except RuntimeError:          # no writable cache folder: compile anyway
                            _compiled, _batch = _build(cache=False)
                    except ImportError as exc:
                        _why_not, _compiled = f"numba is not importable ({exc})", False
                    except Exception as exc:          # a numba/llvmlite that cannot build it
                        _why_not, _compiled = f"numba failed ({type(exc).__name__}: {exc})", False
                    if _compiled is False:        # unasked-for fallback: say so once
                        from .. import log
                        log.warning(f"Data layer: the NumPy transform runs (about 2x slower): "
                                    f"{_why_not}")
    return _compiled or None


def unavailable_reason() -> str:
    compiled()
    return _why_not


def crop_into(out: np.ndarray, img: np.ndarray, mean: np.ndarray | None, mode: int, ho: int,
              wo: int, mirror: bool, scale, use_compiled: bool = True) -> None:
    """``out`` (C, h, w) float32 ← the transformed window of ``img`` (C, H, W), uint8 or float32.

    The caller has checked the shapes (crop within the image, mean the image's size).
    """
    scale = np.float32(scale)
    fn = compiled() if use_compiled and can_stream(out) else None
    if fn is None:
        crop_into_numpy(out, img, mean, mode, ho, wo, mirror, scale)
        return
    fn(out, img, _kernel_mean(mean, mode), int(mode), int(ho), int(wo), bool(mirror), scale)


def crop_batch(out: np.ndarray, images, mean: np.ndarray | None, mode: int, ho, wo, mirror,
               scale, use_compiled: bool = True) -> None:
    """``out[i]`` (N, C, h, w) ← :func:`crop_into` of ``images[i]`` with ``ho[i]``, ``wo[i]``,
    ``mirror[i]``: the same bits, in one compiled call when every image is a C-contiguous uint8
    array of one shape (an LMDB's raw pixels), else image by image. The images' buffers must stay
    valid for the call (the Data layer holds its LMDB transaction open around it)."""
    scale = np.float32(scale)
    batch = _batch if use_compiled and compiled() is not None and can_stream(out) else None
    first = images[0] if len(images) else None
    if (batch is None or first is None or first.dtype != np.uint8
            or any(im.dtype != np.uint8 or im.shape != first.shape or not im.flags.c_contiguous
                   for im in images)):
        for i, img in enumerate(images):
            crop_into(out[i], img, mean, mode, int(ho[i]), int(wo[i]), bool(mirror[i]), scale,
                      use_compiled)
        return
    ptrs = np.array([im.__array_interface__["data"][0] for im in images], np.int64)
    c, hh, ww = first.shape
    batch(out, ptrs, c, hh, ww, _kernel_mean(mean, mode), int(mode),
          np.ascontiguousarray(ho, np.int64), np.ascontiguousarray(wo, np.int64),
          np.ascontiguousarray(mirror, np.bool_), scale)


def _kernel_mean(mean, mode) -> np.ndarray:
    """The compiled loop's mean argument: always a float32 (C, H, W) or (C, 1, 1) array."""
    if mode == MEAN_VALUES:
        return np.ascontiguousarray(mean, np.float32).reshape(-1, 1, 1)
    if mode == MEAN_NONE:
        return _NO_MEAN
    return mean


def can_stream(out: np.ndarray) -> bool:
    """Whether the compiled loop can write ``out``: x86-64 (the streaming stores), C-contiguous,
    rows of whole 32-byte lines starting on 32-byte boundaries (:func:`aligned_empty` arrays of
    width 8k). Other outputs take the NumPy reference."""
    return (_X86 and out.flags.c_contiguous and out.shape[-1] % 8 == 0
            and out.ctypes.data % 32 == 0)


def aligned_empty(shape, dtype=np.float32, align: int = 64) -> np.ndarray:
    """``np.empty`` whose data starts on an ``align``-byte boundary (NumPy promises 16)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape))
    raw = np.empty(n * dtype.itemsize + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + n * dtype.itemsize].view(dtype).reshape(shape)


_NO_MEAN = np.zeros((1, 1, 1), np.float32)
