"""One training per snapshot prefix: ``<prefix>.lock`` holds the pid of the run writing
``<prefix>_iter_N.*``, so a second run on the same prefix refuses to start instead of replacing
the first one's snapshots (Caffe has no such guard).

The lock is an ``flock`` on that file, which the kernel drops when the process ends however it
ends, so a lock left by a run killed with SIGKILL is stale by construction: the next run takes
it and logs whose it was.  The file's text (pid, command, start time) is only for the message.
Within one process the lock is counted, so a script that builds several solvers on one prefix
(a test, a resume) is not refused by itself.  Self-contained: it needs the prefix and nothing of
the solver.
"""
from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import re
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

from .. import log
from ..errors import SolverError
from ..files import clean_stale_matching, describe_process, pid_alive

_HELD: dict[str, list] = {}          # lock file (real folder + name) -> [fd, count]


def lock_path(prefix: str) -> Path:
    """``<prefix>.lock`` beside the snapshots (``snapshots/.lock`` for the prefix ``snapshots/``)."""
    return Path(f"{prefix}.lock")


def _holder(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return json.loads(os.read(fd, 4096).decode("utf-8") or "{}")
    except (OSError, ValueError):
        return {}


@dataclass(frozen=True)
class Purpose:
    """What a lock guards, for its messages: the snapshot prefix of a training (:func:`acquire`)
    or a study's ledger (:func:`acquire_ledger`)."""
    what: str               # "snapshot prefix 'snaps/s'"
    clash: str              # why two holders at once are refused
    other: str              # what the refused run can do instead


def _snapshot_purpose(prefix: str) -> Purpose:
    return Purpose(f"snapshot prefix '{prefix}'",
                   "Two runs on one prefix would overwrite each other's snapshots",
                   "give this run another snapshot_prefix")


def _refuse(path: Path, why: str, purpose: Purpose) -> SolverError:
    return SolverError(f"{path}: {why}; refusing to use it as the lock of {purpose.what} "
                       f"(nothing was written); move it away or {purpose.other}")


def _open_lock(path: Path, purpose: Purpose) -> tuple[int, bool]:
    """(fd, created): a new lock file (O_EXCL) or an existing one of ours, never through a link."""
    flags = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    if os.path.islink(path):
        raise _refuse(path, f"is a symbolic link (to {os.readlink(path)})", purpose)
    try:
        return os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666), True
    except FileExistsError:
        pass
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if os.path.islink(path):        # a link put there since the check above (ELOOP)
            raise _refuse(path, "is a symbolic link", purpose) from None
        if exc.errno in (errno.ENOENT,):
            return -1, False            # removed by its last holder meanwhile: try again
        if exc.errno == errno.EISDIR:
            raise _refuse(path, "is a folder, not a lock file", purpose) from None
        raise _refuse(path, f"cannot be opened ({exc.strerror})", purpose) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1 or st.st_uid != os.getuid():
        os.close(fd)
        why = ("is not a regular file" if not stat.S_ISREG(st.st_mode) else
               f"has {st.st_nlink} hard links (another file's name)" if st.st_nlink != 1 else
               "belongs to another user")
        raise _refuse(path, why, purpose)
    return fd, False


def _is_lock_text(fd: int) -> bool:
    """An existing file is taken over only when it holds a lock's JSON (what a run killed with
    SIGKILL leaves): anything else, an empty file included, is a user's file that happens to have
    the lock's name."""
    try:
        raw = os.pread(fd, 4097, 0)
    except OSError:
        return False
    try:
        doc = json.loads(raw.decode("utf-8"))
    except ValueError:
        return False
    return (len(raw) <= 4096 and isinstance(doc, dict) and set(doc) <= {"pid", "command", "started"}
            and "pid" in doc)


def acquire(prefix: str) -> str | None:
    """Take the lock of ``prefix``; returns its key for :func:`release`, or None when the prefix's
    folder does not exist or cannot be written (nothing can be snapshotted there, and the
    snapshot's own error says so).  Another live process holding it is a :class:`SolverError`
    naming that process.  The lock is created with O_EXCL and never opened through a symbolic
    link; an existing file is taken over only when it is a lock's (see :func:`_is_lock_text`)."""
    key = _acquire(lock_path(prefix), _snapshot_purpose(prefix))
    if key is not None and _HELD[key][1] == 1:
        clean_killed_snapshots(prefix)
    return key


def acquire_ledger(ledger) -> str | None:
    """The same lock for a study's ledger (``<ledger>.lock``): two studies writing one ledger
    would each rewrite it from their own records and lose the other's cells. None when the
    ledger's folder does not exist; :func:`release` gives it back."""
    return _acquire(Path(f"{ledger}.lock"), Purpose(
        f"ledger '{ledger}'", "Two studies on one ledger would lose each other's cells",
        "give this run another --out"))


def _acquire(path: Path, purpose: Purpose) -> str | None:
    if not path.parent.is_dir():
        return None
    key = os.path.join(os.path.realpath(path.parent), path.name)
    if key in _HELD:
        _HELD[key][1] += 1
        return key
    for _ in range(10):
        try:
            fd, created = _open_lock(Path(key), purpose)
        except SolverError as exc:
            raise SolverError(str(exc).replace(key, str(path), 1)) from None
        except OSError:
            return None                 # a read-only folder: the snapshot's own error says so
        if fd < 0:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder(fd)
            os.close(fd)
            pid = int(who.get("pid", 0) or 0)
            name = describe_process(pid) if pid and pid_alive(pid) else (pid or "unknown")
            since = f", running since {who['started']}" if who.get("started") else ""
            raise SolverError(
                f"{purpose.what} is in use by process {name}{since}: it holds {path}. "
                f"{purpose.clash}; wait for it to finish or {purpose.other}") from None
        # The file may have been removed (or replaced) between our open and our lock.
        try:
            st, mine = os.lstat(key), os.fstat(fd)
            same = (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)
        except OSError:
            same = False
        if same:
            break
        os.close(fd)
    else:
        return None
    if not created and not _is_lock_text(fd):
        os.close(fd)
        raise _refuse(path, "exists and is not a posenet-euler lock file", purpose)
    previous = _holder(fd)
    if previous.get("pid") and int(previous["pid"]) != os.getpid():
        log.info(f"{path}: taking over the stale lock of process {previous['pid']}, which is no "
                 f"longer running")
    text = json.dumps({"pid": os.getpid(), "command": " ".join(sys.argv)[:500],
                       "started": _dt.datetime.now().isoformat(timespec="seconds")})
    os.ftruncate(fd, 0)
    os.pwrite(fd, text.encode("utf-8"), 0)
    _HELD[key] = [fd, 1]
    return key


def release(key: str | None) -> None:
    """Give back one hold of :func:`acquire`; the last one removes the file and unlocks.  The
    name is removed only while it still is the file this process locked (same device and inode,
    never through a link): whatever else was put there since is left alone."""
    if key is None or key not in _HELD:
        return
    _HELD[key][1] -= 1
    if _HELD[key][1] > 0:
        return
    fd, _ = _HELD.pop(key)
    try:
        st, mine = os.lstat(key), os.fstat(fd)
        if (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino) and stat.S_ISREG(st.st_mode):
            os.unlink(key)    # while still locked: a waiting run then re-creates the file
    except OSError:
        pass
    os.close(fd)


def clean_killed_snapshots(prefix: str) -> list[Path]:
    """Temporaries of snapshot files of this prefix (any iteration) whose writer is dead: what a
    kill -9 in the middle of a snapshot left, which no later snapshot of another iteration
    would otherwise remove.  Called by the run that now holds the prefix."""
    base = os.path.basename(prefix)
    pattern = re.compile(r"^\.+" + re.escape(base) + r"_iter_\d+\.(?:caffemodel|solverstate|"
                         r"resume\.json)(?:\.h5)?(?:\.tmp-\d+-\d+)*\.tmp-(?P<pid>\d+)(?:-\d+)?$")
    removed = clean_stale_matching(os.path.dirname(prefix) or ".", pattern)
    for p in removed:
        log.info(f"Removed {p}, left by an earlier run killed while snapshotting")
    return removed


__all__ = ["acquire", "acquire_ledger", "release", "lock_path", "clean_killed_snapshots"]
