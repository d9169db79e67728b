"""A background queue of ready batches (Caffe's BasePrefetchingDataLayer).

Batch ``b`` is a pure function of ``b`` (its records and its random draws are derived from the
index), so worker threads may finish out of order and the sequence stays reproducible. numpy's
copies/ufuncs, lmdb reads and cv2.imdecode release the GIL, so a few threads keep up with training.
"""
from __future__ import annotations

import collections
import sys
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

from .kernels import aligned_empty


class Prefetcher:
    """``get()`` returns ``make_batch(0)``, ``make_batch(1)``, ... with up to ``depth`` batches being
    prepared ahead. ``depth == 0`` builds each batch on demand in the caller's thread."""

    def __init__(self, make_batch: Callable[[int], object], depth: int = 4, workers: int = 2,
                 start: int = 0):
        self.make_batch = make_batch
        self.depth = max(0, int(depth))
        self.next_index = start          # the index get() returns next
        self.wait_seconds = 0.0          # time get() spent blocked on a batch not yet ready
        self.batches = 0
        self._submitted = start
        self._pending: collections.deque = collections.deque()
        self._pool = None
        if self.depth:
            self._pool = ThreadPoolExecutor(max(1, min(int(workers), self.depth)),
                                            thread_name_prefix="data-prefetch")
            weakref.finalize(self, _shutdown, self._pool)
            self._fill()

    def _fill(self) -> None:
        while len(self._pending) < self.depth:
            self._pending.append(self._pool.submit(self.make_batch, self._submitted))
            self._submitted += 1

    def get(self):
        t0 = time.perf_counter()
        if self._pool is None:
            batch = self.make_batch(self.next_index)
        else:
            fut = self._pending.popleft()
            self._fill()                 # keep the queue full while we (maybe) wait
            batch = fut.result()         # re-raises a worker's exception here
        self.wait_seconds += time.perf_counter() - t0
        self.next_index += 1
        self.batches += 1
        return batch

    def close(self, wait: bool = False) -> None:
        """Cancel the batches not started; ``wait`` also waits for the ones being built."""
        if self._pool is not None:
            for f in self._pending:
                f.cancel()
            self._pending.clear()
            _shutdown(self._pool, wait)
            self._pool = None


def _shutdown(pool: ThreadPoolExecutor, wait: bool = False) -> None:
    pool.shutdown(wait=wait, cancel_futures=True)


class BufferPool:
    """Recycles batch arrays once nobody else holds them.

    A fresh 38 MB batch (64x3x224x224 float32) is a fresh mmap: zeroing its pages costs more than
    the crop and mean subtraction themselves. The consumer gets the array wrapped by
    ``torch.from_numpy`` (the tensor keeps a reference), so an array whose reference count is back
    to the pool's own is no longer used anywhere and can be filled again.
    """

    def __init__(self, limit: int = 8):
        self.limit = limit
        self.allocated = 0             # arrays created so far (the rest of the gets reused one)
        self._arrays: list[np.ndarray] = []
        self._lock = threading.Lock()

    def get(self, shape, dtype=np.float32) -> np.ndarray:
        shape = tuple(int(s) for s in shape)
        dtype = np.dtype(dtype)
        with self._lock:
            for i in range(len(self._arrays)):
                # references: the list, getrefcount's argument
                if (sys.getrefcount(self._arrays[i]) <= 2 and self._arrays[i].shape == shape
                        and self._arrays[i].dtype == dtype):
                    arr = self._arrays[i]
                    return arr
            arr = aligned_empty(shape, dtype)     # the transform's streaming stores need it
            self.allocated += 1
            if len(self._arrays) < self.limit:
                self._arrays.append(arr)
            return arr
