"""posenet_euler.malloc: the posenet-euler process keeps freed memory, so a blob-sized buffer
allocated again touches no new pages; POSENET_EULER_MALLOC=system leaves glibc alone."""
import json
import os
import platform
import subprocess
import sys

import pytest

from posenet_euler import malloc

_CHILD = r"""
import ctypes, json, resource, sys
from posenet_euler import malloc
state = malloc.keep_freed_memory() if sys.argv[1] == "keep" else "untouched"
exported = {k: v for k, v in __import__("os").environ.items() if k.startswith("MALLOC")}
assert sys.argv[1] != "keep" or malloc.keep_freed_memory() == state   # set once, then reported
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 64 * 2 ** 20                        # a blob-sized buffer, above glibc's largest mmap threshold
faults = []
for _ in range(3):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)              # touch every page, as a layer writing its top does
    libc.free(p)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(json.dumps({"state": state, "faults": faults, "exported": exported}))
"""


def _run(mode, **env):
    base = {k: v for k, v in os.environ.items()
            if k not in malloc.USER_KEYS and k != malloc.ENV}   # a test process's own exports
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True,
                         env=dict(base, **env), timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="the setting is glibc's")
def test_freed_memory_is_reused_without_new_page_faults():
    pages = 64 * 2 ** 20 // os.sysconf("SC_PAGE_SIZE")
    kept = _run("keep")
    assert "kept for reuse" in kept["state"]
    assert kept["faults"][0] > pages // 2            # the first buffer is new memory
    assert max(kept["faults"][1:]) < pages // 20     # the next ones reuse it
    default = _run("default")
    assert min(default["faults"]) > pages // 2       # glibc's mmap: new pages every time
    # The children of the process that called it inherit the setting through glibc's variables
    # (a proxy study's spawned cells run no main) ...
    assert kept["exported"] == malloc.SETTINGS and default["exported"] == {}
    child = _run("default", **malloc.SETTINGS)
    assert max(child["faults"][1:]) < pages // 20
    # ... and a child that calls it too counts them as its own, not the user's.
    assert _run("keep", **malloc.SETTINGS)["state"] == kept["state"]


def test_the_rule_keeps_what_the_user_chose():
    d = malloc.decide
    assert d({}, glibc=True) == "keep" and d({}, glibc=False) == "other"
    assert d({"POSENET_EULER_MALLOC": " System "}, glibc=True) == "system"
    for k in ("MALLOC_ARENA_MAX", "GLIBC_TUNABLES", "LD_PRELOAD", "MALLOC_MMAP_MAX_"):
        assert d({k: "5"}, glibc=True) == "user", k
    assert d(dict(malloc.SETTINGS), glibc=True) == "keep"           # a posenet-euler parent's
    assert d({**malloc.SETTINGS, "MALLOC_TOP_PAD_": "0"}, glibc=True) == "user"


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="the setting is glibc's")
def test_a_users_own_malloc_variable_is_left_alone():
    res = _run("keep", MALLOC_ARENA_MAX="2")
    assert res["state"] == "malloc: as the environment sets it (MALLOC_ARENA_MAX)"
    assert res["exported"] == {"MALLOC_ARENA_MAX": "2"}
    assert min(res["faults"]) > 64 * 2 ** 20 // os.sysconf("SC_PAGE_SIZE") // 2


BITS = r"""
import hashlib, sys, torch
from posenet_euler import malloc
if sys.argv[1] == "keep":
    malloc.keep_freed_memory()
torch.manual_seed(0)
torch.set_num_threads(1)
x = torch.randn(8, 16, 64, 64, requires_grad=True)
w = torch.randn(32, 16, 3, 3, requires_grad=True)
for _ in range(3):
    y = torch.nn.functional.conv2d(x, w, padding=1)
    (y.square().sum() + torch.empty(12 * 2 ** 20).fill_(1.0).sum()).backward()
print(hashlib.sha256(w.grad.numpy().tobytes() + x.grad.numpy().tobytes()).hexdigest())
"""


def test_the_setting_changes_no_bits():
    outs = [subprocess.run([sys.executable, "-c", BITS, m], capture_output=True, text=True,
                           timeout=120, check=True).stdout.strip() for m in ("keep", "default")]
    assert outs[0] == outs[1] and len(outs[0]) == 64


def test_system_setting_leaves_glibc_alone():
    res = _run("keep", POSENET_EULER_MALLOC="system")
    assert "defaults" in res["state"] and "POSENET_EULER_MALLOC=system" in res["state"]


def test_the_command_sets_it_for_its_own_process_and_in_process_calls_do_not():
    code = ("import sys\nfrom posenet_euler import cli, malloc\nsys.argv = ['posenet-euler', "
            "'--help']\ntry:\n    cli.main()\nexcept SystemExit:\n    pass\nprint(malloc._state)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         check=True).stdout.strip().splitlines()[-1]
    assert out.startswith("malloc:")
    from posenet_euler import cli, malloc
    before = malloc._state
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert malloc._state == before       # tests (argv given) keep their process's defaults
