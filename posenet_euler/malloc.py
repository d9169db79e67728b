"""Keep freed memory in the process for reuse (glibc malloc), as Caffe keeps its blobs.

A training iteration of the full GoogLeNet at batch 64 allocates and frees the same few GB of
blobs, diffs and oneDNN reorder buffers every time. glibc hands every allocation above its mmap
threshold (at most 32 MiB, most blobs at this batch) to a fresh ``mmap`` and returns it to the
kernel on ``free``, so each iteration touched ~1.9 million new pages: a page fault and the
kernel's zeroing for each, about a quarter of the CPU time (measured figures:
docs/benchmarks.md). With ``M_MMAP_MAX = 0`` every allocation comes from the heap and with a
large ``M_TRIM_THRESHOLD`` freed memory stays mapped, so the next iteration reuses warm pages;
the peak resident set is then the high-water mark of what the iterations hold at once.

``posenet-euler`` (every subcommand) calls :func:`keep_freed_memory` at start for its own
process; a Python program using the library may call it once, early. ``POSENET_EULER_MALLOC=
system`` leaves glibc's defaults. Other C libraries (musl, macOS) are left alone.
"""
from __future__ import annotations

import ctypes
import os
import platform

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4       # glibc's malloc.h parameter numbers
_INT_MAX = 2 ** 31 - 1
_state: str | None = None


def keep_freed_memory() -> str:
    """Set glibc's malloc to keep and reuse freed memory for the rest of this process (once).
    Returns what was done, for a log line."""
    global _state
    if _state is not None:
        return _state
    if os.environ.get("POSENET_EULER_MALLOC", "").lower() in ("system", "off", "0"):
        _state = "malloc: glibc defaults (POSENET_EULER_MALLOC=system)"
    elif platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        _state = f"malloc: defaults ({platform.system()} {platform.libc_ver()[0] or 'libc'})"
    else:
        try:
            mallopt = ctypes.CDLL("libc.so.6").mallopt
        except (OSError, AttributeError) as exc:
            _state = f"malloc: defaults (no mallopt: {exc})"
        else:
            ok = mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, _INT_MAX) == 1
            _state = ("malloc: freed memory kept for reuse (glibc M_MMAP_MAX=0, M_TRIM_THRESHOLD="
                      "2 GiB)" if ok else "malloc: defaults (mallopt refused)")
    return _state
