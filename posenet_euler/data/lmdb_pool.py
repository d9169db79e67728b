"""The LMDB build's decode pool: worker processes that never outlive the build.

:func:`make_pool` starts them from a forkserver (a clean single-threaded process, never one that
holds OpenCV / torch thread pools) that preloads :mod:`posenet_euler.data.lmdb_writer`, whose
``_process_chunk`` they run; each worker uses one OpenCV thread and dies with its parent.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys

import cv2

from ..processes import die_with_parent

WRITER = "posenet_euler.data.lmdb_writer"


def _worker_init() -> None:
    cv2.setNumThreads(1)
    die_with_parent()


def make_pool(workers: int):
    """A process pool for decode/resize, or None for ``workers <= 1`` (work in this process).

    forkserver: children are forked from a clean single-threaded server, never from a process that
    may hold OpenCV / torch thread pools; the server preloads the writer once.
    """
    if workers <= 1:
        return None
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    if main is not None and not os.path.isfile(main):
        # A program read from stdin (`python - <<EOF`): every worker would fail to re-import it
        # and the pool would restart them forever (seen: 100k lines of tracebacks, no progress).
        from .. import log
        log.warning(f"LMDB build: the main program ({main}) is no file the decode workers can "
                    f"import; decoding in this process")
        return None
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([WRITER])
    else:
        ctx = mp.get_context("spawn")
    return ctx.Pool(workers, initializer=_worker_init)


def close_pool(pool) -> None:
    if pool is not None:
        pool.terminate()
        pool.join()
