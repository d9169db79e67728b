"""The thread policy (posenet_euler/threads.py): given cores, affinity, cgroup quota, load and
the environment, the threads and wait policy it chooses; no timing here (make bench measures)."""
from __future__ import annotations

import pytest

from posenet_euler import threads
from posenet_euler.threads import available_cores, cgroup_cores, choose, environment_defaults


def test_cgroup_quota_rounds_up_and_max_means_none():
    assert cgroup_cores("200000 100000") == 2
    assert cgroup_cores("150000 100000") == 2
    assert cgroup_cores("50000 100000") == 1
    assert cgroup_cores("max 100000") is None
    assert cgroup_cores(None) is None
    assert cgroup_cores("garbage") is None


def test_available_cores_is_the_affinity_capped_by_the_quota():
    assert available_cores(affinity=8) == 8
    assert available_cores(affinity=8, cpu_max="300000 100000") == 3
    assert available_cores(affinity=2, cpu_max="800000 100000") == 2
    assert available_cores(affinity=4, cpu_max="max 100000") == 4


def test_large_nets_use_every_core_idle_or_loaded_and_sleep_when_waiting():
    for load in (0.0, 2.0, 7.5):
        p = choose(2, load, {}, "large")
        assert (p.threads, p.prefetch, p.wait_policy, p.source) == (2, 2, "PASSIVE", "default")
    assert choose(16, 3.0, {}, "unknown").threads == 16


def test_small_nets_take_the_cores_the_others_leave_at_least_one():
    assert choose(2, 0.0, {}, "small").threads == 2
    assert choose(2, 0.4, {}, "small").threads == 2
    assert choose(2, 1.0, {}, "small").threads == 1
    assert choose(2, 2.0, {}, "small").threads == 1
    assert choose(2, 9.0, {}, "small").threads == 1
    assert choose(8, 3.0, {}, "small").threads == 5
    assert choose(2, 2.0, {}, "small").prefetch == 1


def test_the_user_always_wins():
    assert choose(2, 0.0, {"OMP_NUM_THREADS": "1"}, "large").threads == 1
    p = choose(2, 0.0, {"OMP_NUM_THREADS": "6"}, "small")
    assert (p.threads, p.source, p.prefetch) == (6, "OMP_NUM_THREADS", 2)
    p = choose(2, 0.0, {"OMP_NUM_THREADS": "1", threads.ENV_THREADS: "3"}, "large")
    assert (p.threads, p.source) == (3, "--threads")
    assert choose(2, 0.0, {"OMP_NUM_THREADS": "1"}, "large", flag=4).threads == 4
    assert choose(2, 0.0, {"OMP_WAIT_POLICY": "active"}, "large").wait_policy == "ACTIVE"
    # Not a count: ignored, the default rule applies.
    assert choose(2, 0.0, {"OMP_NUM_THREADS": "zero"}, "large").source == "default"


def test_ranks_on_one_machine_share_its_cores():
    assert choose(8, 0.0, {"LOCAL_WORLD_SIZE": "4"}, "large").threads == 2
    assert choose(2, 0.0, {"LOCAL_WORLD_SIZE": "4"}, "large").threads == 1


def test_torch_opt_out_changes_nothing():
    env = {threads.ENV_THREADS: "torch"}
    assert environment_defaults(env) == {}
    p = choose(2, 2.0, env, "small")
    assert p.source == "torch" and "torch's defaults" in p.line()


def test_environment_defaults_keep_what_the_user_set():
    assert environment_defaults({}) == {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "10000",
                                        "KMP_BLOCKTIME": "0"}
    assert environment_defaults({"OMP_WAIT_POLICY": "ACTIVE", "KMP_BLOCKTIME": "200"}) == {}
    assert environment_defaults({"GOMP_SPINCOUNT": "0"}) == {"OMP_WAIT_POLICY": "PASSIVE",
                                                             "KMP_BLOCKTIME": "0"}


def test_the_log_line_says_threads_cores_load_and_policy():
    assert choose(2, 0.3, {}, "large").line() == (
        "Threads: 2 intra-op (2 cores available, load 0.3; large net), 2 data prefetch, "
        "OMP wait policy PASSIVE")
    assert choose(2, 0.3, {"GOMP_SPINCOUNT": "10000"}, "large").line().endswith(
        "OMP wait policy PASSIVE after 10000 spins (GOMP_SPINCOUNT)")
    assert "OMP_NUM_THREADS" in choose(2, 0.3, {"OMP_NUM_THREADS": "1"}, "small").line()


@pytest.mark.parametrize("gflop,kind", [(None, "unknown"), (1.6, "small"), (25.0, "large")])
def test_workload_from_forward_operations(gflop, kind):
    assert threads.workload_of(None if gflop is None else gflop * 1e9) == kind


def test_configure_for_net_only_when_the_command_manages_threads(monkeypatch):
    import torch

    threads.manage(None, off=True)
    assert threads.configure_for_net(object()) is None
    n = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    threads.manage(None)
    try:
        p = threads.configure_for_net(object(), 1.0)   # not a net: counted as unknown
        assert p.threads == 1 and p.workload == "unknown" and threads.current() is p
        assert torch.get_num_threads() == 1
    finally:
        threads.manage(None, off=True)
        threads._current = None
        torch.set_num_threads(n)


def test_the_command_sets_the_wait_policy_before_torch_loads():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME", "GOMP_SPINCOUNT", threads.ENV_THREADS)}
    code = ("import sys, os; import posenet_euler.cli; print(os.environ['OMP_WAIT_POLICY'], "
            "os.environ['KMP_BLOCKTIME'], os.environ.get('GOMP_SPINCOUNT', '-'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.stdout.split() == ["PASSIVE", "0", "10000"], out.stderr
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.stdout.split() == ["ACTIVE", "0", "-"], out.stderr


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_cpu_busy_seconds_reads_proc_stat_without_idle_and_iowait():
    import os
    hz = os.sysconf("SC_CLK_TCK")
    text = "cpu  100 5 50 1000 40 3 2 0 0 0\ncpu0 1 2 3\n"
    assert threads.cpu_busy_seconds(text) == pytest.approx((100 + 5 + 50 + 3 + 2) / hz)
    assert threads.cpu_busy_seconds("garbage") is None
    assert threads.cpu_busy_seconds() > 0          # this machine's


def test_governor_follows_the_load_down_at_once_and_up_after_two_readings(logbuf):
    """Two cores, a small net at 2 threads: two busy processes arrive (others keep ~1.9 cores
    busy) -> 1 thread at the next reading; they leave -> 2 threads after two quiet readings."""
    clock, busy, ours, applied = _Clock(), [0.0], [0.0], []
    pol = choose(2, 0.0, {}, "small")
    g = threads.Governor(pol, period=2.0, set_threads=applied.append, clock=clock,
                         busy=lambda: busy[0], ours=lambda: ours[0])

    def advance(seconds, others, mine):
        clock.t += seconds
        busy[0] += (others + mine) * seconds
        ours[0] += mine * seconds
        g()

    advance(1.0, 1.9, 1.0)
    assert applied == []                    # under a period: not read
    advance(1.5, 1.9, 1.0)
    assert applied == [1] and g.threads == 1
    assert "Threads: 1 intra-op now (other processes kept 1.9 of 2 cores busy over the last " \
           "2.5 s)" in logbuf.getvalue()
    advance(2.0, 1.3, 0.7)
    assert applied == [1]
    advance(2.0, 0.0, 1.0)                  # quiet once: not yet
    assert applied == [1]
    advance(2.0, 0.0, 1.0)
    assert applied == [1, 2] and g.threads == 2
    advance(2.0, 0.4, 2.0)                  # a little noise keeps 2
    assert applied == [1, 2]


def test_governor_only_where_the_policy_chose_a_small_nets_threads():
    assert threads.governor_for(choose(2, 0.0, {}, "small")) is not None
    assert threads.governor_for(choose(2, 0.0, {}, "large")) is None
    assert threads.governor_for(choose(2, 0.0, {"OMP_NUM_THREADS": "2"}, "small")) is None
    assert threads.governor_for(choose(2, 0.0, {threads.ENV_THREADS: "torch"}, "small")) is None
    assert threads.governor_for(choose(1, 0.0, {}, "small")) is None
    assert threads.governor_for(None) is None
