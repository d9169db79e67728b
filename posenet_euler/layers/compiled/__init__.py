"""Compiled CPU loops for the two layer families whose ATen kernels cost most at batch 64: MAX
pooling and ACROSS_CHANNELS LRN, written as Caffe's own loops (pooling_layer.cpp, lrn_layer.cpp)
so that the arithmetic is Caffe's, and run on NCHW float32 / float64 blobs.

Why (``posenet-euler time``, batch 64, 2 cores): ATen's NCHW max pooling is a scalar loop with a
data-dependent branch per window element, and its autograd node keeps an int64 index per output
(692 MiB at batch 64, more than the pooled blobs themselves); the LRN built from torch ops made
six passes over a 147 MiB blob and kept two blob-sized tensors for backward. Here:

* MAX pooling scans each window in Caffe's order (rows, then columns; a later value wins only
  when strictly greater, so ties take the first, and NaN never wins). Each plane is copied into
  a scratch plane padded with -FLT_MAX and split into stride phases, so that one window
  element of every output lies at one fixed offset: the inner loop is long, contiguous and
  branch-free, and LLVM vectorises it, as long as the winner's offset rides in a scratch of the
  values' own width (a byte select in that loop kept it scalar: 4.2x the CPU time on an AMD
  EPYC). The offset is then stored as one byte (int32 beyond 255 window elements). Backward adds each top diff to its winner so that
  every bottom element receives its diffs in Caffe's order: the sums are Caffe's.
* LRN keeps Caffe's running sum over channels of ``alpha / size * x^2`` (head added, tail
  subtracted), ``y = x * scale^-beta``, and backward's running sum of ``dy * y / scale``; only
  ``scale`` is kept for backward (as Caffe keeps ``scale_``), ``y`` is recomputed. ``beta`` 0.75
  (every Caffe LRN net) uses ``1 / sqrt(s * sqrt(s))`` (vectorised, within 3 ulp of ``pow``).

numba compiles each loop on first use per dtype (about a second; cached beside this file when
writable). The work is split over ``torch.get_num_threads()`` threads (the loops release the
GIL). Without numba, or with ``POSENET_EULER_LAYER_KERNELS=torch``, the layers use their torch
formulations (the tests compare both).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

_lock = threading.Lock()
_kernels = None            # dict of dispatchers; False once numba turned out to be unusable
_why_not = ""
_executor = None
_MIN_SPLIT = 1 << 15        # fewer elements than this run on the calling thread alone


def _reset_after_fork() -> None:
    global _executor
    _executor = None        # the pool's threads do not exist in a forked child


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def _load():
    from . import loops

    return {name: getattr(loops, name) for name in
            ("pool_geometry", "max_pool_fwd", "max_pool_bwd", "lrn_fwd", "lrn_bwd")}


def kernels():
    """The compiled loops, or None (numba missing or disabled; :func:`why_not` says which)."""
    global _kernels, _why_not
    if _kernels is None:
        with _lock:
            if _kernels is None:
                if os.environ.get("POSENET_EULER_LAYER_KERNELS", "").lower() == "torch":
                    _kernels, _why_not = False, "POSENET_EULER_LAYER_KERNELS=torch"
                else:
                    try:
                        _kernels = _load()
                    except ImportError as exc:
                        _kernels, _why_not = False, f"numba is not importable ({exc})"
                    except Exception as exc:          # a numba/llvmlite that cannot build them
                        _kernels, _why_not = False, f"numba failed ({type(exc).__name__}: {exc})"
                    if _kernels is False and not _why_not.startswith("POSENET"):
                        from ... import log
                        log.warning(f"Pooling and LRN run their torch formulations (slower at "
                                    f"large batches): {_why_not}")
    return _kernels or None


def why_not() -> str:
    kernels()
    return _why_not


def usable(x: torch.Tensor) -> bool:
    """Whether the compiled loops take ``x``: a CPU NCHW-contiguous float32/float64 4-D tensor,
    outside torch.compile tracing."""
    return (x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and x.dim() == 4
            and x.is_contiguous() and not torch.compiler.is_compiling()
            and kernels() is not None)


def split(fn, items: int, work: int, *args) -> None:
    """``fn(*args, i0, i1)`` over ``range(items)`` in ``torch.get_num_threads()`` contiguous parts,
    the calling thread taking the first; ``work`` (elements touched) below ~32k runs unsplit."""
    global _executor
    nt = min(torch.get_num_threads(), items)
    if nt <= 1 or work < _MIN_SPLIT:
        fn(*args, 0, items)
        return
    if _executor is None:
        with _lock:
            if _executor is None:
                _executor = ThreadPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) - 1),
                                               thread_name_prefix="posenet-kernel")
    bounds = [items * i // nt for i in range(nt + 1)]
    futures = [_executor.submit(fn, *args, bounds[i], bounds[i + 1]) for i in range(1, nt)]
    fn(*args, bounds[0], bounds[1])
    for f in futures:
        f.result()


def typed(x: torch.Tensor, value: float):
    """``value`` as a NumPy scalar of ``x``'s dtype, so the loops compute in that precision."""
    return np.float32(value) if x.dtype == torch.float32 else np.float64(value)
