"""How many threads this process computes with, and how they wait: chosen once, at the start.

On a machine with other work, OpenMP's spinning threads compete with each other and with
everything else: the small net's 150 training iterations took 13.1 s idle and 71.2 s beside two
busy processes (``yes > /dev/null`` x2) with torch's defaults (all cores, threads spinning between
parallel regions), 21.0 s with OMP_NUM_THREADS=1 and 23.3 s with OMP_WAIT_POLICY=PASSIVE (issue
26). So, before torch loads its OpenMP runtime:

* the wait policy is PASSIVE (``OMP_WAIT_POLICY``; ``KMP_BLOCKTIME=0`` for Intel's runtime):
  a thread with no work sleeps instead of spinning; a value the user set is kept;
* the intra-op threads are the cores this process may use (``os.sched_getaffinity``, a cgroup
  ``cpu.max`` quota), for the full GoogLeNet always (its convolutions scale with every core it
  gets, and PASSIVE threads give the core back when they wait); for a small net (under
  ``SMALL_NET_GFLOP`` per iteration) only the cores the other processes leave free, at least
  one: a small net's short parallel regions gain little from a second thread and lose most when
  it has to be woken on a busy core;
* the data prefetch threads are counted in the same budget: as many as intra-op threads.

``OMP_NUM_THREADS`` or ``--threads`` (``POSENET_EULER_THREADS``) always win;
``POSENET_EULER_THREADS=torch`` leaves torch's own defaults (all cores, the runtime's spinning).
:func:`choose` is the pure rule (tests/test_threads.py); :func:`prepare_environment` runs where
the command starts (cli.py, before any command imports torch), :func:`configure_for_net` once
the net is known; the log says what was chosen in one line. ``make bench`` measures the policy
idle and beside two busy processes (bench/bench_load.py).
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

# Forward operations per training iteration below which a net counts as small. The shipped small
# nets (64x64 crops, batch 64) are 0.71 GFLOP forward; the GoogLeNet at batch 8, 25.6 GFLOP.
SMALL_NET_GFLOP = 5.0
ENV_THREADS = "POSENET_EULER_THREADS"
# libgomp's spins before a waiting thread sleeps (about 0.1 ms; its default is 300,000, and PASSIVE
# alone is 0). Measured on the small net, 150 iterations idle, median of 3-4 runs each:
# PASSIVE 23.2 s, torch's defaults 19.5 s, PASSIVE + 10,000 spins 20.7 s; beside two busy
# processes with 2 threads (load arriving after the start) 10,000 spins cost far less than
# 100,000 (52 s PASSIVE, 75 s at 30,000, 88 s at 100,000), and the Governor drops to one
# thread within PERIOD_S of such load.
SPINCOUNT = 10_000


@dataclass(frozen=True)
class ThreadPolicy:
    threads: int            # torch intra-op threads
    prefetch: int           # data prefetch threads
    cores: int              # cores available to this process
    load: float             # other processes' runnable threads when it was chosen
    wait_policy: str        # OMP_WAIT_POLICY as torch's runtime sees it
    source: str             # "default", "OMP_NUM_THREADS", "--threads" or "torch" (left alone)
    workload: str           # "large", "small" or "unknown"

    def line(self) -> str:
        if self.source == "torch":
            return (f"Threads: torch's defaults ({self.threads} intra-op; {ENV_THREADS}=torch), "
                    f"OMP wait policy {self.wait_policy}")
        why = {"default": f"{self.cores} cores available, load {self.load:.1f}",
               "OMP_NUM_THREADS": f"OMP_NUM_THREADS; {self.cores} cores available",
               "--threads": f"--threads; {self.cores} cores available"}[self.source]
        return (f"Threads: {self.threads} intra-op ({why}; {self.workload} net), "
                f"{self.prefetch} data prefetch, OMP wait policy {self.wait_policy}")


def cgroup_cores(cpu_max: str | None) -> int | None:
    """The cores a cgroup v2 ``cpu.max`` ("quota period" or "max period") allows, rounded up."""
    if not cpu_max:
        return None
    parts = cpu_max.split()
    if len(parts) != 2 or parts[0] == "max":
        return None
    try:
        quota, period = float(parts[0]), float(parts[1])
    except ValueError:
        return None
    return max(1, math.ceil(quota / period)) if quota > 0 and period > 0 else None


def available_cores(affinity: int | None = None, cpu_max: str | None = None) -> int:
    """The cores this process may run on: its affinity mask, capped by a cgroup quota."""
    if affinity is None:
        try:
            affinity = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            affinity = os.cpu_count() or 1
    quota = cgroup_cores(cpu_max)
    return max(1, min(affinity, quota) if quota else affinity)


def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def runnable_others(samples: int = 10, interval: float = 0.005) -> float:
    """Other processes' runnable threads now: the mean over ``samples`` readings of
    /proc/loadavg's running count, less this (single-threaded, reading) process. The 1-minute
    load average lags a minute behind; this sees two busy processes that started a second ago."""
    vals = []
    for i in range(samples):
        text = _read("/proc/loadavg")
        if text is None:
            break
        try:
            vals.append(max(0, int(text.split()[3].split("/")[0]) - 1))
        except (IndexError, ValueError):
            break
        if i + 1 < samples:
            time.sleep(interval)
    if not vals:
        try:
            return round(os.getloadavg()[0], 2)
        except OSError:
            return 0.0
    return round(sum(vals) / len(vals), 2)


def _positive_int(text: str | None) -> int | None:
    try:
        v = int(str(text).strip())
    except (TypeError, ValueError):
        return None
    return v if v > 0 else None


def choose(cores: int, load: float, env: dict, workload: str = "unknown",
           flag: int | None = None) -> ThreadPolicy:
    """The rule, pure: ``cores`` available, other processes' ``load`` (runnable threads),
    the environment ``env``, the ``workload`` ("large", "small", "unknown"), a ``--threads`` flag."""
    if str(env.get(ENV_THREADS, "")).strip().lower() == "torch":
        return ThreadPolicy(threads=cores, prefetch=cores, cores=cores, load=float(load),
                            wait_policy=(env.get("OMP_WAIT_POLICY") or "runtime default").upper(),
                            source="torch", workload=workload)
    wait = (env.get("OMP_WAIT_POLICY") or "PASSIVE").upper()
    if env.get("GOMP_SPINCOUNT"):
        wait += f" after {env['GOMP_SPINCOUNT']} spins (GOMP_SPINCOUNT)"
    try:    # ranks started on one machine share its cores (torchrun, --cpu-procs)
        local = max(1, int(env.get("LOCAL_WORLD_SIZE") or 1))
    except ValueError:
        local = 1
    cores = max(1, cores // local)
    user = flag or _positive_int(env.get(ENV_THREADS))
    omp = _positive_int((env.get("OMP_NUM_THREADS") or "").split(",")[0])
    if user:
        threads, source = user, "--threads"
    elif omp:
        threads, source = omp, "OMP_NUM_THREADS"
    elif workload == "small":
        threads, source = governed_threads(cores, load), "default"
    else:
        threads, source = cores, "default"
    return ThreadPolicy(threads=threads, prefetch=max(1, min(threads, cores)), cores=cores,
                        load=float(load), wait_policy=wait, source=source,
                        workload=workload)


def environment_defaults(env: dict) -> dict:
    """The variables to set before torch loads OpenMP, where the user set none."""
    out: dict = {}
    if str(env.get(ENV_THREADS, "")).strip().lower() == "torch":
        return out
    if "OMP_WAIT_POLICY" not in env:
        out["OMP_WAIT_POLICY"] = "PASSIVE"
        if "GOMP_SPINCOUNT" not in env:
            out["GOMP_SPINCOUNT"] = str(SPINCOUNT)
    if "KMP_BLOCKTIME" not in env:
        out["KMP_BLOCKTIME"] = "0"
    return out


def prepare_environment() -> bool:
    """Set :func:`environment_defaults` in ``os.environ`` (children inherit them) if torch is not
    loaded yet; False when it is (its runtime has read its settings already)."""
    os.environ.update(environment_defaults(os.environ))
    return "torch" not in sys.modules


_current: ThreadPolicy | None = None


def current() -> ThreadPolicy | None:
    """The policy :func:`configure` applied in this process, if any."""
    return _current


def configure(workload: str = "unknown", flag: int | None = None, log_line: bool = True,
              load: float | None = None) -> ThreadPolicy:
    """Choose (:func:`choose` on this machine now) and apply: torch's intra-op threads, the data
    prefetch threads (:func:`current`), one log line."""
    import torch

    global _current
    cores = available_cores(cpu_max=_read("/sys/fs/cgroup/cpu.max"))
    policy = choose(cores, runnable_others() if load is None else load, dict(os.environ),
                    workload, flag)
    if policy.source == "torch":
        policy = ThreadPolicy(**{**policy.__dict__, "threads": torch.get_num_threads()})
    elif torch.get_num_threads() != policy.threads:
        torch.set_num_threads(policy.threads)
    _current = policy
    if log_line:
        from . import log, malloc
        log.info(policy.line())
        if malloc.state():
            log.info(malloc.state())
    return policy


def workload_of(forward_flops: float | None) -> str:
    """"small" under ``SMALL_NET_GFLOP`` forward operations per iteration, else "large"."""
    if forward_flops is None:
        return "unknown"
    return "small" if forward_flops < SMALL_NET_GFLOP * 1e9 else "large"


_managed: dict | None = None


def manage(flag: int | None = None, off: bool = False) -> None:
    """Called by the ``posenet-euler`` command: let :func:`configure_for_net` choose this
    process's threads (a library caller's process keeps torch's own settings); ``off`` when the
    command ends."""
    global _managed
    _managed = None if off else {"flag": flag}


def configure_for_net(net, batch_scale: float = 1.0) -> ThreadPolicy | None:
    """:func:`configure` for training or timing ``net`` (its forward operations per iteration
    decide small or large), when the command manages threads; None otherwise."""
    if _managed is None:
        return None
    from .flops import net_flops

    try:
        rows = net_flops(net, net.blob_shapes)
        fwd = sum(r["forward_flops"] or 0 for r in rows) * batch_scale
    except Exception:  # noqa: BLE001 - a net we cannot count is "unknown": all cores
        fwd = None
    return configure(workload_of(fwd), _managed["flag"])


def cpu_busy_seconds(stat_text: str | None = None) -> float | None:
    """Seconds all cores have been busy since boot: /proc/stat's first line less idle and iowait."""
    text = _read("/proc/stat") if stat_text is None else stat_text
    try:
        ticks = [int(v) for v in text.splitlines()[0].split()[1:]]
        busy = sum(ticks[:8]) - ticks[3] - (ticks[4] if len(ticks) > 4 else 0)
    except (AttributeError, IndexError, ValueError):
        return None
    return busy / os.sysconf("SC_CLK_TCK")


def governed_threads(cores: int, others: float) -> int:
    """The small-net rule of :func:`choose` on a measured ``others`` (cores other processes kept
    busy): the free cores, rounded, at least one."""
    return max(1, min(cores, math.floor(cores - others + 0.5)))


class Governor:
    """A training callback (``f(solver)`` after each iteration) for a small net whose threads the
    policy chose: every ``period`` seconds, the cores other processes kept busy (all cores' busy
    time from /proc/stat less this process's CPU time) decide the intra-op threads again, so load
    that arrives after the start no longer meets two threads waking each other on a busy core,
    and load that leaves gives the core back. Down at once, up after two readings agree; each
    change is one log line. Reading costs ~20 µs every ``period``."""

    PERIOD_S = 2.0

    def __init__(self, policy: ThreadPolicy, period: float = PERIOD_S, set_threads=None,
                 clock=time.monotonic, busy=cpu_busy_seconds, ours=None):
        self.policy, self.period, self.clock, self.busy = policy, period, clock, busy
        self.ours = ours or (lambda: sum(os.times()[:2]))
        self.threads = policy.threads
        self._set = set_threads
        self._up = 0
        self._mark = (clock(), busy(), self.ours())

    def _apply(self, n: int, others: float, span: float) -> None:
        if self._set is None:
            import torch
            self._set = torch.set_num_threads
        self._set(n)
        from . import log
        log.info(f"Threads: {n} intra-op now (other processes kept {others:.1f} of "
                 f"{self.policy.cores} cores busy over the last {span:.1f} s)")
        self.threads = n

    def __call__(self, solver=None) -> None:
        now = self.clock()
        t0, b0, o0 = self._mark
        if now - t0 < self.period:
            return
        b1, o1 = self.busy(), self.ours()
        self._mark = (now, b1, o1)
        if b0 is None or b1 is None:
            return
        others = max(0.0, ((b1 - b0) - (o1 - o0)) / (now - t0))
        want = governed_threads(self.policy.cores, others)
        if want < self.threads:
            self._up = 0
            self._apply(want, others, now - t0)
        elif want > self.threads:
            self._up += 1
            if self._up >= 2:
                self._up = 0
                self._apply(want, others, now - t0)
        else:
            self._up = 0


def governor_for(policy: ThreadPolicy | None) -> Governor | None:
    """A :class:`Governor` where the policy chose a small net's threads itself (not the user's
    OMP_NUM_THREADS or --threads, not torch's defaults) on more than one core; else None."""
    if policy is None or policy.source != "default" or policy.workload != "small" or \
            policy.cores < 2:
        return None
    return Governor(policy)
