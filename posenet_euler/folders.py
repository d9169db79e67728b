"""Folders built whole (LMDB builds, renders), and the marker that proves the project made one.

A folder is built as ``<target>.tmp-<pid>`` and renamed onto its target when complete
(:func:`replace_folder`); a run killed part-way leaves the ``.tmp-<pid>`` (or, between the two
renames of a swap, ``.old-<pid>``) that the next build removes (:func:`clean_stale_folders`).

The project deletes or renames a folder only when it can prove it made it.  :func:`make_folder`
creates the folder and, in it, :data:`MARKER`: a random token, the folder's kind and the folder's
own ``(st_dev, st_ino)``.  A rename keeps the inode, so a build renamed onto its target or aside
to ``.old-<pid>`` is still recognised; a ``cp -r`` backup (which copies the marker), a folder moved
in from another file system, or a symbolic link to one of ours has another inode (or is a link)
and is never touched.  The marker guards against accidents, not against someone who can write
the folder (who could delete it anyway).  A folder without a valid marker is refused with one
:class:`NotOursError` naming it and saying what to do.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
import secrets
import shutil
import stat
from pathlib import Path

from .files import OutputError, _fsync_dir, pid_alive

MARKER = ".posenet-euler-folder"
_TOKEN = re.compile(r"^[0-9a-f]{32}$")
_FOLDER_TAG = re.compile(r"^(?P<name>.+)\.(?P<tag>tmp|old)-(?P<pid>\d+)$")


class NotOursError(OutputError):
    """A folder the project was asked to replace or remove but cannot prove it made."""


def make_folder(path: str | os.PathLike, kind: str) -> str:
    """Create the folder ``path`` (it must not exist) with its marker; returns the token (which a
    build may also record, e.g. in its manifest)."""
    path = Path(path)
    os.mkdir(path)
    st = os.lstat(path)
    token = secrets.token_hex(16)
    text = json.dumps({"made_by": "posenet-euler", "kind": kind, "token": token,
                       "dev": st.st_dev, "ino": st.st_ino, "pid": os.getpid(),
                       "created": _dt.datetime.now().isoformat(timespec="seconds")})
    fd = os.open(path / MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)
    with os.fdopen(fd, "w") as fh:
        fh.write(text + "\n")
    return token


def folder_marker(path: str | os.PathLike, kind: str | None = None) -> dict | None:
    """The marker of ``path`` when it proves the project made this very folder (a real folder,
    not a link; a regular marker file naming this folder's device and inode, a well-formed token
    and, with ``kind``, that kind); else None."""
    path = Path(path)
    try:
        st = os.lstat(path)
        if not stat.S_ISDIR(st.st_mode):
            return None
        fd = os.open(path / MARKER, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        mst = os.fstat(fd)
        if not stat.S_ISREG(mst.st_mode) or mst.st_size > 4096:
            return None
        m = json.loads(os.read(fd, 4096).decode("utf-8"))
    except (OSError, ValueError):
        return None
    finally:
        os.close(fd)
    if not isinstance(m, dict) or m.get("made_by") != "posenet-euler" \
            or not _TOKEN.match(str(m.get("token", ""))) \
            or m.get("dev") != st.st_dev or m.get("ino") != st.st_ino \
            or (kind is not None and m.get("kind") != kind):
        return None
    return m


def is_ours(path: str | os.PathLike, kind: str | None = None) -> bool:
    return folder_marker(path, kind) is not None


def foreign_entries(folder: str | os.PathLike, patterns) -> list[str]:
    """Names in ``folder`` that none of the regular expressions ``patterns`` (what the project
    writes there) match: a user's file inside one of our folders, which a rebuild would delete."""
    regs = [re.compile(p) for p in patterns]
    try:
        names = sorted(p.name for p in Path(folder).iterdir())
    except OSError:
        return []
    return [n for n in names if n != MARKER and not any(r.fullmatch(n) for r in regs)]


def temp_folder(target: str | os.PathLike) -> Path:
    """``<target>.tmp-<pid>``: where a folder is built before :func:`replace_folder`."""
    target = Path(target)
    return target.with_name(f"{target.name}.tmp-{os.getpid()}")


def _rmtree(p: Path, kind: str) -> bool:
    """Remove ``p`` only when its marker proves it ours; rmtree never follows links inside."""
    if not is_ours(p, kind):
        return False
    shutil.rmtree(p, ignore_errors=True)
    return True


def clean_stale_folders(target: str | os.PathLike, kind: str) -> list[Path]:
    """Remove the ``<name>.tmp-<pid>`` / ``.old-<pid>`` folders of ``kind`` beside ``target`` whose
    process is gone and whose marker proves the project made them (any other folder of that name,
    a user's ``fire.old-2024`` backup, is left alone).  A build killed between the two renames of
    :func:`replace_folder` left no target but a complete ``.tmp-<pid>`` (``.old-<pid>`` the
    previous one): the swap is finished instead, so nothing complete is lost."""
    target = Path(target)
    removed: list[Path] = []
    if not target.parent.is_dir():
        return removed
    stale = []
    for p in target.parent.iterdir():
        m = _FOLDER_TAG.match(p.name)
        if not m:
            continue
        pid = int(m.group("pid"))
        if (pid != os.getpid() and pid_alive(pid)) or not is_ours(p, kind):
            continue
        stale.append((m.group("name"), m.group("tag"), pid, p))
    stale.sort(key=lambda e: e[1] != "tmp")       # a complete new folder first, then the old
    for name, tag, pid, p in stale:
        goal = target.parent / name
        old = target.parent / f"{name}.old-{pid}"
        new = target.parent / f"{name}.tmp-{pid}"
        if tag == "old" and not os.path.lexists(goal) and not is_ours(new, kind):
            os.rename(p, goal)          # killed after moving the old folder away, before the new
            continue
        if tag == "tmp" and not os.path.lexists(goal) and is_ours(old, kind):
            os.rename(p, goal)          # killed between the renames: the new folder is complete
            if _rmtree(old, kind):
                removed.append(old)
            continue
        if _rmtree(p, kind):
            removed.append(p)
    return removed


def check_replaceable(target: str | os.PathLike, kind: str, what: str, remedy: str) -> None:
    """Refuse (:class:`NotOursError`, one line naming ``target`` and ``remedy``) unless
    ``target`` is absent, an empty folder, or a folder of ``kind`` the project made."""
    target = Path(target)
    if not os.path.lexists(target):
        return
    if os.path.islink(target):
        raise NotOursError(f"{target}: is a symbolic link (to {os.readlink(target)}); refusing to "
                           f"replace it or what it points to; {remedy}", target, what)
    if target.is_dir() and not any(target.iterdir()):
        return
    if is_ours(target, kind):
        return
    if not target.is_dir():
        why = "exists and is not a folder"
    elif (target / MARKER).exists() or os.path.islink(target / MARKER):
        why = ("carries a marker that is not this folder's (a copy or a move of a folder "
               "posenet-euler made, or a forged one)")
    else:
        why = "was not made by posenet-euler (it has no folder marker)"
    raise NotOursError(f"{target}: {why}; the project replaces only the {what} it made, so it "
                       f"was left as it is; {remedy}", target, what)


def replace_folder(tmp: str | os.PathLike, target: str | os.PathLike, kind: str) -> None:
    """Move a complete ``tmp`` folder onto ``target``: an existing target (one of ours, checked
    again here) is swapped out by two renames (target -> ``.old-<pid>``, tmp -> target), so no
    reader sees half a folder there; an empty one is removed with rmdir (never recursive)."""
    tmp, target = Path(tmp), Path(target)
    check_replaceable(target, kind, "folders", "choose another output folder")
    if os.path.lexists(target) and not is_ours(target, kind):
        os.rmdir(target)                # empty (checked): rmdir fails if a file appeared since
    if os.path.lexists(target):
        old = target.with_name(f"{target.name}.old-{os.getpid()}")
        os.rename(target, old)
        os.rename(tmp, target)
        _rmtree(old, kind)
    else:
        os.rename(tmp, target)
    _fsync_dir(target.parent)


__all__ = ["MARKER", "NotOursError", "make_folder", "folder_marker", "is_ours", "foreign_entries",
           "temp_folder", "clean_stale_folders", "check_replaceable", "replace_folder"]
