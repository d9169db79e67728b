"""posenet_euler.malloc: the posenet-euler process keeps freed memory, so a blob-sized buffer
allocated again touches no new pages; POSENET_EULER_MALLOC=system leaves glibc alone."""
import json
import os
import platform
import subprocess
import sys

import pytest

_CHILD = r"""
import ctypes, json, resource, sys
from posenet_euler import malloc
state = malloc.keep_freed_memory() if sys.argv[1] == "keep" else "untouched"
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
print(json.dumps({"state": state, "faults": faults}))
"""


def _run(mode, **env):
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True,
                         env=dict(os.environ, **env), timeout=60, check=True)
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
