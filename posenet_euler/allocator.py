"""Freed memory stays with the process: glibc's malloc is told not to hand large blocks back.

torch takes its CPU tensors from malloc. glibc serves a block above its mmap threshold (128 KiB at
first, rising with use to at most 32 MiB) with a fresh ``mmap`` and unmaps it on ``free``, and it
trims the heap's top once more than 128 KiB is free there; so every training iteration faults its
large activations and gradients in again, page by page, and the kernel zeroes each page. Measured
on this 2-core machine beside another training, one torch thread, forward + backward, per
iteration (``resource.getrusage`` around 30 iterations, 4 for the GoogLeNet, 2026-12-21):

=========================  ==================  ====================  =====================
net                        glibc's defaults    this module           what else changed
=========================  ==================  ====================  =====================
small net, batch 64        5,764 faults,       52 faults,            nothing: the same
                           152 ms CPU (19 sys) 124 ms CPU (0 sys)    gradients bit for bit,
GoogLeNet, batch 8         28,168 faults,      393 faults,           the same peak RSS
                           2,264 ms CPU        1,737 ms CPU          (1,079 / 1,073 MB)
=========================  ==================  ====================  =====================

So, where the command starts (cli.py, like the thread policy): ``M_MMAP_MAX`` 0 (no block is
served by mmap, so none is unmapped on free) and ``M_TRIM_THRESHOLD`` 1 GiB (the heap keeps what
it grew to), in this process through ``mallopt`` and in its children (a study's trainings, a
bench's parts) through glibc's own environment variables, read when a process starts. The cost:
the process keeps its peak heap until it ends, which a training does anyway. A user who set any
of glibc's malloc variables keeps them; ``POSENET_EULER_MALLOC=system`` keeps glibc's defaults.
Off glibc (musl, macOS) nothing is changed. Allocation addresses do not enter a result: torch
aligns every CPU tensor to 64 bytes itself, mmap or heap alike.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = "POSENET_EULER_MALLOC"
TRIM_THRESHOLD = 1 << 30
# glibc's environment names for the two settings (its tunables glibc.malloc.mmap_max and
# glibc.malloc.trim_threshold), read once when a process starts.
SETTINGS = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD)}
# Any of these set by the user means the user chose the allocator's behaviour.
USER_KEYS = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_",
             "MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX", "GLIBC_TUNABLES", "LD_PRELOAD")
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4          # malloc.h


def is_glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def decide(env: dict, glibc: bool) -> str:
    """"ours" (apply :data:`SETTINGS`), "system" (``POSENET_EULER_MALLOC=system``), "user" (the
    user set one of :data:`USER_KEYS`; what a posenet-euler parent set counts as ours) or
    "other" (not glibc): the pure rule :func:`prepare` follows."""
    if not glibc:
        return "other"
    if str(env.get(ENV, "")).strip().lower() == "system":
        return "system"
    inherited = all(env.get(k) == v for k, v in SETTINGS.items())
    if any(k in env for k in USER_KEYS if not (inherited and k in SETTINGS)):
        return "user"
    return "ours"


_applied: str | None = None


def prepare() -> str:
    """Apply :data:`SETTINGS` to this process (``mallopt``) and set them in ``os.environ`` for
    its children, unless :func:`decide` says otherwise; returns (and keeps, for :func:`line`)
    what this process's allocator does."""
    global _applied
    how = decide(dict(os.environ), is_glibc())
    if how == "other":
        _applied = "the C library's allocator as it is (not glibc)"
    elif how == "system":
        _applied = f"glibc's malloc defaults ({ENV}=system)"
    elif how == "user":
        _applied = ("malloc as the environment sets it ("
                    + ", ".join(k for k in USER_KEYS if k in os.environ) + ")")
    else:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        if libc.mallopt(M_MMAP_MAX, 0) != 1 or libc.mallopt(M_TRIM_THRESHOLD,
                                                            TRIM_THRESHOLD) != 1:
            _applied = "glibc's malloc defaults (mallopt refused the settings)"
        else:
            os.environ.update(SETTINGS)
            _applied = (f"freed blocks stay with the process (glibc malloc: M_MMAP_MAX 0, "
                        f"M_TRIM_THRESHOLD 1 GiB; {ENV}=system keeps glibc's defaults)")
    return _applied


def line() -> str | None:
    """The log line (``Memory: …``) once :func:`prepare` ran in this process, else None."""
    return f"Memory: {_applied}" if _applied else None
