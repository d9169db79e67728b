"""Results files: where every published number comes from.

A results file is JSON with the figures of one command's run and a ``meta`` block that says how
to make them again::

    {"meta": {"command": ["posenet-euler", "table1-proxy", "DIR", "--iterations", "1500"],
              "make": {"target": "table1-proxy", "vars": {"TRAINVAL": "DIR"}},   # or null
              "commit": "2147b10…", "dirty": false,
              "settings": {...},                # what the run was asked to do
              "date": "2026-12-21T15:02:11Z", "machine": {...},
              "wall_s": 2529.4, "load": {"start": 0.31, "end": 1.05, "cpus": 2}},
     ... the figures ...}

``Provenance`` is started before the work and finished after it (wall time and the 1-minute load
at both ends); ``write_results`` writes atomically. ``tools/docs.py`` renders the tables of
README.md and docs/ from these files (``make docs``), and ``tests/test_docs.py`` fails when a
document or a results file's command disagrees with what the repository does today.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import time
from pathlib import Path

from .errors import ConfigError
from .files import atomic_write

REPO = Path(__file__).resolve().parents[1]


def git_state(cwd: str | os.PathLike = REPO, exclude=()) -> tuple[str | None, bool]:
    """(HEAD's commit, whether tracked files differ from it); (None, False) outside a checkout.
    ``exclude``: paths that do not count (the results file being written, which a run that
    rewrites it part by part has changed by then)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, cwd=cwd).stdout.strip() or None
        if not head:
            return None, False
        top = Path(subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True,
                                  text=True, timeout=10, cwd=cwd).stdout.strip())
        skip = {Path(os.path.abspath(p)) for p in exclude}
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=30,
                                 cwd=cwd).stdout.splitlines()
        dirty = any(Path(os.path.abspath(top / line[3:].split(" -> ")[-1])) not in skip
                    for line in changed if line.strip())
        return head, dirty
    except (OSError, subprocess.SubprocessError):
        return None, False


def machine() -> dict:
    """What the figures were measured on: CPU model, logical CPUs, memory, Python, torch."""
    info = {"cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["memory_gib"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        info["torch"] = version("torch")
    except Exception:  # noqa: BLE001 - torch not installed: the record says so
        info["torch"] = None
    return info


def load_now() -> float:
    """The 1-minute load average (what ``uptime`` prints first)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return float("nan")


class Provenance:
    """Start before the work, ``meta()`` after it: the ``meta`` block of a results file."""

    def __init__(self, command: list[str], settings: dict, make: dict | None = None):
        self.command = [str(c) for c in command]
        self.settings = dict(settings)
        self.make = make
        self.started = time.monotonic()
        self.date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        self.load_start = load_now()

    def meta(self, wall_s: float | None = None, written=None) -> dict:
        commit, dirty = git_state(exclude=[written] if written else ())
        return {"command": self.command, "make": self.make, "commit": commit, "dirty": dirty,
                "settings": self.settings, "date": self.date, "machine": machine(),
                "wall_s": round(time.monotonic() - self.started if wall_s is None else wall_s, 1),
                "load": {"start": self.load_start, "end": load_now(), "cpus": os.cpu_count()}}


def run_by_make(target: str) -> bool:
    """This process is a recipe of ``make TARGET``: its parent (or the shell make started for
    the recipe, then its parent) is make, and make's command line names the target.  MAKELEVEL
    alone is not enough: ``make test`` passes it to every test that calls a command in-process."""
    pid = os.getppid()
    for _ in range(2):
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            if comm in ("make", "gmake"):
                args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
                return target in args.split("\0")[1:]
            stat = Path(f"/proc/{pid}/stat").read_text()
            pid = int(stat.rsplit(")", 1)[1].split()[1])     # the parent's parent
        except (OSError, ValueError, IndexError):
            return False
    return False


def make_invocation(target: str) -> dict | None:
    """``{"target": target, "vars": {...}}`` when make runs this command (MAKELEVEL is set): the
    variables given on make's command line, which GNU make passes on in MAKEFLAGS after ``--``."""
    if not os.environ.get("MAKELEVEL") or not run_by_make(target):
        return None
    flags = os.environ.get("MAKEFLAGS", "")
    assigned = flags.split(" -- ", 1)[1] if " -- " in flags else ""
    try:
        words = shlex.split(assigned.replace("\\ ", "\x00"))
    except ValueError:
        words = assigned.split()
    pairs = (w.replace("\x00", " ").split("=", 1) for w in words if "=" in w)
    return {"target": target, "vars": {k: v for k, v in pairs}}


def command_line(prog: str = "posenet-euler", argv: list[str] | None = None) -> list[str]:
    """This process's command as a user types it: ``posenet-euler`` and its arguments."""
    import sys
    return [prog, *(sys.argv[1:] if argv is None else argv)]


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 60} min {s % 60} s" if s >= 60 else f"{s} s"


def provenance_line(meta: dict) -> str:
    """One sentence for a document: what ran, at which commit, when, on what, how long, at
    which load (rendered under every table by the render functions)."""
    make = meta.get("make")
    if make:
        cmd = " ".join(["make", make["target"], *(f"{k}={v}" for k, v in make["vars"].items())])
    else:
        cmd = shlex.join(meta["command"])
    m = meta.get("machine") or {}
    load = meta.get("load") or {}
    when = (meta.get("date") or "")[:10]
    commit = (meta.get("commit") or "unknown")[:7] + ("+" if meta.get("dirty") else "")
    wall = f", {_duration(meta['wall_s'])}" if meta.get("wall_s") is not None else ""
    at = (f" at load {load['start']}–{load['end']}" if load.get("start") is not None
          and load.get("end") is not None else "")
    note = ", meta reconstructed from the file's own record" if meta.get("note") else ""
    return (f"`{cmd}` (commit {commit}, {when}, {m.get('cpus', '?')} CPUs{wall}{at}{note}; "
            f"`meta` of the results file)")


META_KEYS = ("command", "make", "commit", "settings", "date", "machine", "wall_s", "load")


def write_results(path: str | os.PathLike, figures: dict, provenance: Provenance | dict,
                  *, wall_s: float | None = None) -> Path:
    """``figures`` with its ``meta`` block into ``path`` (JSON, atomically)."""
    meta = (provenance.meta(wall_s, written=path) if isinstance(provenance, Provenance)
            else dict(provenance))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    body = {"meta": meta, **{k: v for k, v in figures.items() if k != "meta"}}
    return atomic_write(path, json.dumps(body, indent=1, sort_keys=False, allow_nan=False) + "\n",
                        what="results file")


def read_results(path: str | os.PathLike) -> dict:
    """A results file, its ``meta`` block checked for every key ``META_KEYS`` names."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the results file ({exc})") from None
    meta = data.get("meta") if isinstance(data, dict) else None
    missing = [k for k in META_KEYS if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise ConfigError(f"{path}: results file without meta {', '.join(missing)}; "
                          "every published number needs its command, commit and settings")
    return data
