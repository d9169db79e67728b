"""Worker processes that never outlive the process that started them."""
from __future__ import annotations

import ctypes
import os
import signal
import threading
import time


def die_with_parent() -> None:
    """In a worker, first thing: SIGKILL when its parent dies (Linux ``PR_SET_PDEATHSIG``), and a
    watcher thread that exits when the parent changes (other systems, or a parent that died
    before the call). Whatever ends the parent (SIGKILL, SIGTERM's default action, a crash), no
    worker goes on computing for nobody: an LMDB build's decode pool, a proxy-study cell."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True).start()


def importing_main_in_worker() -> bool:
    """True while this process is a spawn / forkserver worker re-importing the main program
    (multiprocessing's ``_inheriting`` phase): a script that calls the library at its top level,
    without ``if __name__ == "__main__":``, is running again inside its own worker."""
    import multiprocessing
    return bool(getattr(multiprocessing.current_process(), "_inheriting", False))


def run_in_fresh_process(fn, *args):
    """``fn(*args)`` in a freshly spawned interpreter (no torch or OpenMP state of this one, its
    memory returned when it ends) that dies with this process (:func:`die_with_parent`); its
    result or its exception comes back here, and a worker that dies (the OOM killer, a
    ``kill -9``, an import that fails) raises ``BrokenProcessPool`` instead of waiting forever
    (``multiprocessing.Pool`` waits forever for a task whose worker died)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                             initializer=die_with_parent) as pool:
        return pool.submit(fn, *args).result()
