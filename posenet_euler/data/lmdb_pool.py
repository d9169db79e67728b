"""The LMDB build's decode pool: worker processes that never outlive the build.

:func:`make_pool` starts them from a forkserver (a clean single-threaded process, never one that
holds OpenCV / torch thread pools) that preloads :mod:`posenet_euler.data.lmdb_writer`, whose
``_process_chunk`` they run; each worker uses one OpenCV thread and dies with its parent.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import cv2

from ..errors import DataError
from ..processes import die_with_parent

WRITER = "posenet_euler.data.lmdb_writer"


def _worker_init() -> None:
    cv2.setNumThreads(1)
    die_with_parent()


def _main_program() -> str | None:
    """The file of the main program, which spawned / forkserver workers import (None: none)."""
    return getattr(sys.modules.get("__main__"), "__file__", None)


def make_pool(workers: int):
    """A process pool for decode/resize, or None for ``workers <= 1`` (work in this process).

    forkserver: children are forked from a clean single-threaded server, never from a process that
    may hold OpenCV / torch thread pools; the server preloads the writer once.
    """
    if workers <= 1:
        return None
    main = _main_program()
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
    # concurrent.futures, not multiprocessing.Pool: a worker that dies (a script without a
    # __main__ guard re-running the build in it, the OOM killer) breaks the pool, and the build
    # stops with one error; Pool restarted such workers forever (measured: 1,218 tracebacks in
    # 60 s, no progress).
    return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init)


def dead_workers_error(exc: BaseException) -> DataError:
    """The build's error when the pool broke: what most likely did it, and the way out."""
    main = _main_program()
    return DataError(
        f"LMDB build: the decode worker processes died ({exc}); if {main or 'your program'} "
        f"calls the build at its top level, put the call under `if __name__ == \"__main__\":` "
        f"(the workers import the main program), or pass workers=1")


def close_pool(pool) -> None:
    """Stop the workers now (a Ctrl-C mid-build does not wait for their chunks)."""
    if pool is not None:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            p.terminate()
        for p in procs:
            p.join()
        pool.shutdown(wait=True)     # its thread and queues (else: "leaked semaphore" warnings)
