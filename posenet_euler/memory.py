"""What a net's blobs and parameters need, added up while it is built, against the machine.

Caffe checks each blob against INT_MAX values and nothing else: ten 46,340 x 46,340
InnerProducts pass one by one and together need 86 GB, which ends in an allocator traceback or
the OOM killer.  Here every parameter and every new top blob is charged (float32, data only: a
lower bound; training adds gradients and solver history) before it is allocated; once the sum
passes the machine's available memory the remaining parameters are made on torch's ``meta``
device (no storage, no filler) so the build can still add up the whole net, and the net is then
refused with one line naming the total, the memory and the largest layers.  The parameters that
fitted were allocated (and filled) before the refusal: the fillers draw from one generator in
build order, so a dry pass first would change every initial weight.  Measured: ten 46,340^2
InnerProducts, MemAvailable 18.7 GiB, refused after allocating two of them (88 s under load 3
on 2 cores); with POSENET_EULER_MEMORY_LIMIT below one layer, at once.
"""
from __future__ import annotations

import os
from collections import Counter

from .inputs import human_size


LIMIT_ENV = "POSENET_EULER_MEMORY_LIMIT"


def machine_memory() -> tuple[int, str]:
    """(bytes, what they are): ``$POSENET_EULER_MEMORY_LIMIT`` (bytes; a lower bound for a
    shared machine, and for the tests), else /proc/meminfo's MemAvailable, else MemTotal, else
    sysconf."""
    env = os.environ.get(LIMIT_ENV, "").strip()
    if env:
        try:
            return int(float(env)), f"${LIMIT_ENV}"
        except ValueError:
            pass
    try:
        with open("/proc/meminfo") as f:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in f if ":" in line}
        for key in ("MemAvailable", "MemTotal"):
            if key in info:
                return info[key], f"{key} in /proc/meminfo"
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory"
    except (ValueError, OSError, AttributeError):
        return 1 << 62, "unknown"


class NetMemory:
    """The running total of one net's build (``limit``: bytes allowed, default the machine's)."""

    def __init__(self, limit: int | None = None):
        if limit is None:
            self.limit, self.what = machine_memory()
        else:
            self.limit, self.what = int(limit), "the limit given"
        self.total = 0
        self.by_layer: Counter = Counter()

    @property
    def over(self) -> bool:
        return self.total > self.limit

    def charge(self, layer: str, values: int, itemsize: int = 4) -> bool:
        """Add ``values`` float32 values of ``layer``; True while the total still fits."""
        n = int(values) * itemsize
        self.total += n
        self.by_layer[layer] += n
        return not self.over

    def message(self, source: str | None) -> str:
        where = f"{source}: " if source else ""
        top = ", ".join(f"'{name}' {human_size(n)}" for name, n in self.by_layer.most_common(3))
        return (f"{where}the net needs at least {human_size(self.total)} for its blobs and "
                f"parameters (float32, before gradients), more than the "
                f"{human_size(self.limit)} this machine has ({self.what}); largest layers: {top}")
