"""Build-then-rename output folders: ``<target>.tmp-<pid>`` becomes ``<target>`` only when complete.

A build killed at any point (even SIGKILL) leaves its tmp folder, never a partial target; the next
build removes tmp folders whose process is gone. An existing target is swapped out by two renames
(target → ``.old-<pid>``, tmp → target), so no reader ever sees a half-written LMDB at the target.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

OUTPUT_MARKERS = {"manifest.json", "train_lmdb", "test_lmdb"}


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(target: Path) -> list[Path]:
    """Remove ``<target>.tmp-<pid>`` / ``.old-<pid>`` folders left by builds that died."""
    removed = []
    if not target.parent.is_dir():
        return removed
    for p in target.parent.iterdir():
        for tag in (".tmp-", ".old-"):
            prefix = target.name + tag
            if p.name.startswith(prefix) and p.name[len(prefix):].isdigit():
                pid = int(p.name[len(prefix):])
                if pid == os.getpid() or not pid_alive(pid):
                    shutil.rmtree(p, ignore_errors=True)
                    removed.append(p)
    return removed


def looks_like_output(target: Path) -> bool:
    if not target.exists():
        return True
    if not target.is_dir():
        return False
    names = {p.name for p in target.iterdir()}
    return not names or bool(names & OUTPUT_MARKERS)


def commit(tmp: Path, target: Path) -> None:
    if target.exists():
        old = target.with_name(f"{target.name}.old-{os.getpid()}")
        os.rename(target, old)
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, target)
