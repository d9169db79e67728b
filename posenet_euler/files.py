"""Files written whole or not at all, and paths named relative to a prototxt.

Every file the project writes goes through :func:`atomic_path` (or :func:`atomic_write`): the
bytes go to ``.<name>.tmp-<pid>-<n>`` in the target's folder, are flushed to disk, and only then
``os.replace`` the target, so a reader (or a run killed at any instant, even by SIGKILL) sees the
old file or the new one, never a part.  The temporary name carries the writer's pid so that the
next writer of the same target removes what a dead process left (:func:`clean_stale_temps`).
Files are created with mode 0666 minus the umask, as Caffe's ``std::ofstream`` creates them
(``tempfile.mkstemp`` would make them 0600).  A failed write (disk full, read-only folder) is one
:class:`OutputError` naming the target and saying that the file there was left as it was.
"""
from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from .errors import PosenetEulerError

_counter = itertools.count()


class OutputError(PosenetEulerError):
    """An output that could not be written; what was at the target before is still there.
    ``path``, ``what`` and ``reason`` are kept so a caller writing several files (a snapshot set)
    can name the file the user asked for rather than a temporary."""

    def __init__(self, message: str, path=None, what: str = "file", reason: str = ""):
        super().__init__(message)
        self.path, self.what, self.reason = path, what, reason


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_process(pid: int) -> str:
    """``4242 (posenet-euler train --solver s.prototxt)``: a pid and, where /proc shows it, its
    command line, for messages that name who holds a lock."""
    try:
        with open(f"/proc/{int(pid)}/cmdline", "rb") as fh:
            argv = fh.read(4096).split(b"\0")
    except OSError:
        return str(pid)
    words = [a.decode("utf-8", "replace") for a in argv if a]
    if len(words) > 1 and os.path.basename(words[0]).startswith("python"):
        if words[1:3] == ["-m", "posenet_euler"]:        # reads as the tool
            words = ["posenet-euler"] + words[3:]
        elif not words[1].startswith("-"):               # a script
            words = words[1:]
    if words:
        words[0] = os.path.basename(words[0])
    text = " ".join(" ".join(words).split())             # one line, whatever the arguments hold
    text = text if len(text) <= 120 else text[:119] + "…"
    return f"{pid} ({text})" if text else str(pid)


def temp_name(path: str | os.PathLike) -> Path:
    """``.<name>.tmp-<pid>-<n>`` beside ``path``: unique in this process, recognisable later."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{next(_counter)}")


def _temp_pattern(name: str) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(name)}\.tmp-(?P<pid>\d+)(?:-\d+)?$")


def clean_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of ``path`` whose writing process is gone (a kill -9 leaves
    them); another live process's temporaries are left alone.  Returns what was removed."""
    path = Path(path)
    return clean_stale_matching(path.parent, _temp_pattern(path.name))


def describe_os_error(exc: OSError) -> str:
    """The reason of an OSError in a few words.  h5py's errors carry no errno but name it inside
    HDF5's own text ("... errno = 28, error message = 'No space left on device' ...")."""
    if exc.strerror:
        return exc.strerror
    m = re.search(r"errno = (\d+)", str(exc))
    if m and int(m.group(1)):
        return os.strerror(int(m.group(1)))
    return str(exc)


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX: the directory entry lives in the folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike, *, what: str = "file") -> Iterator[Path]:
    """Yield a temporary name beside ``path``; the caller writes it (and closes it).  On success
    it is synced and renamed over ``path``; on any failure it is removed and ``path`` is left as
    it was.  OSErrors become one :class:`OutputError` naming ``path``."""
    path = Path(path)
    clean_stale_temps(path)
    tmp = temp_name(path)
    try:
        # Created here, so that a read-only or full folder fails in one place with errno's words
        # whichever library writes the bytes (h5py's own message would name the temporary).
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, PosenetEulerError):
            kept = "the earlier file there is unchanged" if path.exists() else "nothing was written"
            raise OutputError(f"{path}: cannot write {what}: {describe_os_error(exc)}; "
                              f"{kept}", path, what, describe_os_error(exc)) from None
        raise
    _fsync_dir(path.parent)


def atomic_write(path: str | os.PathLike, data: bytes | str, *, what: str = "file") -> Path:
    """``data`` (bytes, or str written as UTF-8 with newlines as given) into ``path``, atomically."""
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_path(path, what=what) as tmp:
        # atomic_path created it (O_EXCL, 0o666 minus the umask): a name is never reused.
        fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
    return Path(path)


# -- several files that belong together (a snapshot set) ----------------------------------------
@contextmanager
def atomic_group(paths: Sequence, *, kept: str | None = None,
                 what: Sequence[str] | None = None) -> Iterator[list[Path]]:
    """Temporaries for files that only make sense together (a snapshot: model, resume file, solver
    state).  The caller writes each temporary (any writer, atomic or not); then all are renamed
    onto their targets.  A failed write removes every temporary and touches no target, so the
    earlier files stay as they were; a rename failing part-way also removes the targets this call
    renamed, so no set is left half-new.  The :class:`OutputError` names the target, not the
    temporary (the first one not yet written when the error does not say), calls it ``what[i]``,
    and ends with ``kept`` (what is still there)."""
    paths = [Path(p) for p in paths]
    for p in paths:
        clean_stale_temps(p)
    tmps = [temp_name(p) for p in paths]
    done: list[Path] = []
    try:
        yield tmps
        for t, p in zip(tmps, paths):
            os.replace(t, p)
            done.append(p)
    except BaseException as exc:
        where = str(getattr(exc, "path", None) or getattr(exc, "filename", None) or "")
        i = next((i for i, t in enumerate(tmps) if str(t) in where), None)
        if i is None:                                       # a rename onto the target failed
            i = next((i for i, p in enumerate(paths) if where and str(p) == where), None)
        if i is None:
            i = next((i for i, t in enumerate(tmps) if not os.path.lexists(t)), 0)
        for q in (*tmps, *done):
            try:
                os.unlink(q)
            except OSError:
                pass
        if isinstance(exc, OutputError) or (isinstance(exc, OSError)
                                             and not isinstance(exc, PosenetEulerError)):
            target = paths[i]
            what = (what[i] if what else None) or getattr(exc, "what", "file")
            reason = getattr(exc, "reason", "") or describe_os_error(exc)
            tail = kept or "none of " + ", ".join(p.name for p in paths) + " was written"
            raise OutputError(f"{target}: cannot write {what}: {reason}; {tail}", target, what,
                              reason) from None
        raise
    _fsync_dir(paths[0].parent)


def clean_stale_matching(folder: str | os.PathLike, pattern: re.Pattern) -> list[Path]:
    """Remove the files of ``folder`` whose name matches ``pattern`` (its group ``pid`` the writer)
    and whose writer is gone: what a kill -9 left of writes to names this run will not write again
    (a snapshot of another iteration)."""
    removed: list[Path] = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for p in entries:
        m = pattern.match(p.name)
        if m and not pid_alive(int(m.group("pid"))) and not p.is_dir():
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def can_create_in(folder) -> bool:
    """A file can be made in ``folder`` (os.access says yes to root on a read-only mount); the
    probe is an unnamed temporary file, gone when closed."""
    import tempfile
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def check_output_folder(folder, what: str = "output folder") -> None:
    """Before the work: ``folder`` exists and takes files, or its nearest existing parent does
    (the folder is then made when the results are written).  OutputError naming it otherwise."""
    folder = Path(folder)
    probe = folder
    while not os.path.lexists(probe) and probe != probe.parent:
        probe = probe.parent
    if not os.path.isdir(probe):
        raise OutputError(f"{folder}: cannot create the {what}: {probe} is not a folder; "
                          "nothing was written")
    if not can_create_in(probe):
        raise OutputError(f"{folder}: cannot create the {what}: {probe} is not writable; "
                          "nothing was written")


def near_candidates(path: str | os.PathLike, source: str | os.PathLike | None,
                    root: str | os.PathLike | None = None) -> list[tuple[Path, str]]:
    """Where a relative path inside a prototxt may be, in the order they are tried, each with a
    few words on why: the working directory (Caffe's rule), ``root`` (a net built for another
    folder), then the folder of the file ``source`` that names it."""
    p = Path(path)
    if p.is_absolute():
        return [(p, "absolute")]
    out = [(p, "the working directory, as Caffe")]
    if root is not None and Path(root).resolve() != Path.cwd().resolve():
        out.append((Path(root) / p, "the net's root folder"))
    if source:
        out.append((Path(source).resolve().parent / p, f"the folder of {source}"))
    return out


def resolve_near(path: str | os.PathLike, source: str | os.PathLike | None,
                 root: str | os.PathLike | None = None, *, what: str | None = None,
                 error: type[PosenetEulerError] | None = None) -> Path:
    """The first of :func:`near_candidates` that exists, so a model folder works from anywhere.
    When none exists: with ``what``, ``error`` (default
    :class:`PosenetEulerError`) names the path and every place tried; without it, the first candidate
    comes back and the reader's own error names it."""
    cands = near_candidates(path, source, root)
    for c, _why in cands:
        if c.exists():
            return c
    if what is None:
        return cands[0][0]
    tried = " and ".join(f"{c if c.is_absolute() else Path.cwd() / c} ({why})" for c, why in cands)
    raise (error or PosenetEulerError)(f"{what} '{path}' not found; tried {tried}")


__all__ = ["OutputError", "atomic_path", "atomic_write", "atomic_group", "clean_stale_temps",
           "clean_stale_matching", "temp_name", "pid_alive", "resolve_near", "near_candidates",
           "fsync_file",
           "describe_os_error", "describe_process"]
