"""Keep freed memory in the process for reuse (glibc malloc), as Caffe keeps its blobs.

A training iteration of the full GoogLeNet at batch 64 allocates and frees the same few GB of
blobs, diffs and oneDNN reorder buffers every time. glibc hands every allocation above its mmap
threshold (at most 32 MiB, most blobs at this batch) to a fresh ``mmap`` and returns it to the
kernel on ``free``, so each iteration touched ~1.9 million new pages: a page fault and the
kernel's zeroing for each, about a quarter of the CPU time (measured figures:
docs/benchmarks.md). With ``M_MMAP_MAX = 0`` every allocation comes from the heap and with a
large ``M_TRIM_THRESHOLD`` freed memory stays mapped, so the next iteration reuses warm pages;
the peak resident set is then the high-water mark of what the iterations hold at once.

``posenet-euler`` (every subcommand) calls :func:`keep_freed_memory` at start: ``mallopt`` for
its own process, and glibc's own variables (:data:`SETTINGS`, read when a process starts) for
its children, which run no ``main``: a proxy study's cells (spawned interpreters) faulted 5,764
pages and spent 19 of 152 ms of CPU in the kernel an iteration of the small net until they
inherited them (52 faults, 0 ms; getrusage, 2026-12-21). A Python program using the library may
call it once, early. ``POSENET_EULER_MALLOC=system`` leaves glibc's defaults, and so does any
malloc variable of the user's own (:data:`USER_KEYS`: also ``GLIBC_TUNABLES``, ``LD_PRELOAD`` of
another allocator). Other C libraries (musl, macOS) are left alone. Allocation addresses do not
enter a result: torch aligns every CPU tensor to 64 bytes itself, mmap or heap alike.
"""
from __future__ import annotations

import ctypes
import os
import platform

ENV = "POSENET_EULER_MALLOC"
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4       # glibc's malloc.h parameter numbers
_INT_MAX = 2 ** 31 - 1
# The same two settings as glibc's environment variables (tunables glibc.malloc.mmap_max and
# glibc.malloc.trim_threshold), for the children of a process that called keep_freed_memory.
SETTINGS = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(_INT_MAX)}
# Any of these set by the user means the user chose the allocator's behaviour.
USER_KEYS = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_",
             "MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX", "GLIBC_TUNABLES", "LD_PRELOAD")
_state: str | None = None


def is_glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def decide(env: dict, glibc: bool) -> str:
    """"keep" (set :data:`SETTINGS`), "system" (``POSENET_EULER_MALLOC=system``), "user" (the
    user set one of :data:`USER_KEYS`; exactly what a posenet-euler parent exported counts as
    "keep") or "other" (not glibc): the pure rule :func:`keep_freed_memory` follows."""
    if not glibc:
        return "other"
    if str(env.get(ENV, "")).strip().lower() in ("system", "off", "0"):
        return "system"
    inherited = all(env.get(k) == v for k, v in SETTINGS.items())
    if any(k in env for k in USER_KEYS if not (inherited and k in SETTINGS)):
        return "user"
    return "keep"


def keep_freed_memory() -> str:
    """Set glibc's malloc to keep and reuse freed memory for the rest of this process and its
    children (once). Returns what was done, for a log line."""
    global _state
    if _state is not None:
        return _state
    how = decide(dict(os.environ), is_glibc())
    if how == "system":
        _state = f"malloc: glibc defaults ({ENV}=system)"
    elif how == "other":
        _state = f"malloc: defaults ({platform.system()} {platform.libc_ver()[0] or 'libc'})"
    elif how == "user":
        _state = ("malloc: as the environment sets it ("
                  + ", ".join(k for k in USER_KEYS if k in os.environ) + ")")
    else:
        try:
            mallopt = ctypes.CDLL("libc.so.6").mallopt
        except (OSError, AttributeError) as exc:
            _state = f"malloc: defaults (no mallopt: {exc})"
        else:
            ok = mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, _INT_MAX) == 1
            if ok:
                os.environ.update(SETTINGS)         # the children: glibc reads them at start
            _state = ("malloc: freed memory kept for reuse (glibc M_MMAP_MAX=0, M_TRIM_THRESHOLD="
                      "2 GiB, also in child processes)" if ok else "malloc: defaults (mallopt "
                                                                    "refused)")
    return _state


def state() -> str | None:
    """What :func:`keep_freed_memory` did in this process, None before it ran."""
    return _state
