"""posenet_euler/allocator.py: the rule, and what it does to a fresh process's page faults."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from posenet_euler.allocator import ENV, SETTINGS, decide, is_glibc

REPO = Path(__file__).resolve().parent.parent


def test_the_rule_keeps_what_the_user_chose():
    assert decide({}, glibc=True) == "ours"
    assert decide({ENV: "system"}, glibc=True) == "system"
    assert decide({ENV: " System "}, glibc=True) == "system"
    assert decide({"MALLOC_ARENA_MAX": "2"}, glibc=True) == "user"
    assert decide({"GLIBC_TUNABLES": "glibc.malloc.mmap_max=7"}, glibc=True) == "user"
    assert decide({"LD_PRELOAD": "libjemalloc.so"}, glibc=True) == "user"
    assert decide({"MALLOC_MMAP_MAX_": "5"}, glibc=True) == "user"
    # What a posenet-euler parent set is inherited as its own, not taken for the user's ...
    assert decide(dict(SETTINGS), glibc=True) == "ours"
    # ... unless the user added one of theirs beside it.
    assert decide({**SETTINGS, "MALLOC_TOP_PAD_": "0"}, glibc=True) == "user"
    assert decide({}, glibc=False) == "other"


PROBE = r"""
import hashlib, json, resource, sys
from posenet_euler import allocator
how = allocator.prepare()
import torch
torch.manual_seed(0)
x = torch.randn(8, 16, 64, 64, requires_grad=True)
w = torch.randn(32, 16, 3, 3, requires_grad=True)
def step():
    y = torch.nn.functional.conv2d(x, w, padding=1)      # 8 MiB tops and diffs
    big = torch.empty(12 * 2 ** 20).fill_(1.0)            # 48 MiB: above any mmap threshold
    (y.square().sum() + big.sum()).backward()
step()
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 5
digest = hashlib.sha256(w.grad.numpy().tobytes() + x.grad.numpy().tobytes()).hexdigest()
print(json.dumps({"how": how, "line": allocator.line(), "faults": faults, "digest": digest,
                  "env": {k: v for k, v in __import__("os").environ.items() if k.startswith("MALLOC")}}))
"""


def _probe(extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("MALLOC") and k not in (ENV, "GLIBC_TUNABLES")}
    env.update(extra, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not is_glibc(), reason="the settings are glibc's")
def test_freed_blocks_stay_with_the_process_and_change_no_bits():
    ours, system = _probe({}), _probe({ENV: "system"})
    assert ours["line"].startswith("Memory: freed blocks stay with the process (glibc malloc")
    assert system["line"] == f"Memory: glibc's malloc defaults ({ENV}=system)"
    # glibc maps the 48 MiB block anew each step and faults it in page by page (12,288 pages);
    # with mmap off and no trimming the heap's pages are reused.
    assert system["faults"] > 10_000, system
    assert ours["faults"] < 1_000, ours
    assert ours["digest"] == system["digest"]
    # Children inherit the settings through glibc's own variables ...
    assert ours["env"] == SETTINGS and system["env"] == {}
    # ... and a child started with them counts them as ours, not the user's.
    assert _probe(dict(SETTINGS))["line"] == ours["line"]


@pytest.mark.skipif(not is_glibc(), reason="the settings are glibc's")
def test_a_users_own_malloc_settings_are_left_alone():
    got = _probe({"MALLOC_ARENA_MAX": "2"})
    assert got["line"] == "Memory: malloc as the environment sets it (MALLOC_ARENA_MAX)"
    assert got["env"] == {"MALLOC_ARENA_MAX": "2"}
    assert got["faults"] > 10_000
