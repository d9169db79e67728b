"""A run folder, ``runs/<scene>/<model>[-<tag>]/``, and what happens to it when a run starts.

It holds the resolved ``train_val.prototxt`` / ``solver.prototxt`` / ``deploy.prototxt`` that
were trained, ``train.log`` (this run's, Caffe's format), ``snapshots/``, ``run.json`` (what ran:
scene, model, data, LMDB, weights, iterations, git commit, command) and the evaluation's
``summary.json`` / ``per_frame.csv`` / plots.

A new run never mixes with an earlier one: :func:`set_aside` moves everything an earlier run left
(its log, results, snapshots) into ``previous/<when it started>/`` before anything is written, so
``table1`` never shows an earlier run's numbers as the current one's. A resumed run
(``run --resume``) keeps the snapshots and ``run.json``, renames the log of the part before to
``train.part<K>.log`` and sets the earlier results aside (they describe fewer iterations).
"""
from __future__ import annotations

import datetime as _dt
import json
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

from .. import log
from ..errors import ConfigError
from ..files import atomic_write

# trajectory_xy.png: the trajectory plot's name before its plane was chosen from the data.
RESULTS = ("summary.json", "per_frame.csv", "errors_per_frame.png", "errors_cdf.png",
           "trajectory.png", "trajectory_xy.png")
PREVIOUS = "previous"


@dataclass
class Run:
    scene: str
    spec: "object"              # experiment.ModelSpec
    folder: Path
    lmdb: Path
    max_iter: int

    @property
    def solver(self) -> Path:
        return self.folder / "solver.prototxt"

    @property
    def log(self) -> Path:
        return self.folder / "train.log"

    @property
    def prefix(self) -> Path:
        return self.folder / "snapshots" / self.spec.name

    @property
    def final_weights(self) -> Path:
        return Path(f"{self.prefix}_iter_{self.max_iter}.caffemodel")

    def latest_snapshot(self) -> str | None:
        from ..training import latest_snapshot
        return latest_snapshot(self.prefix)


def _stamp(folder: Path) -> str:
    """When the earlier run started: its run.json's 'created', else its newest file's time."""
    try:
        created = json.loads((folder / "run.json").read_text()).get("created")
    except (OSError, ValueError, RecursionError, AttributeError):
        created = None
    if not created:
        times = [p.stat().st_mtime for p in folder.iterdir() if p.name != PREVIOUS]
        created = _dt.datetime.fromtimestamp(max(times or [0])).isoformat(timespec="seconds")
    stamp = re.sub(r"[^0-9T]", "", str(created))
    out, n = stamp, 1
    while (folder / PREVIOUS / out).exists():
        n += 1
        out = f"{stamp}-{n}"
    return out


def set_aside(folder: Path, resume: bool = False) -> Path | None:
    """Move an earlier run's files out of ``folder`` (see the module docstring); returns the
    folder they went to, or None when there was nothing."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    names = list(RESULTS) + ([] if resume else ["train.log", "run.json", "snapshots"])
    names += [] if resume else [p.name for p in folder.glob("train.part*.log")]
    present = [n for n in names if (folder / n).exists()
               and not (n == "snapshots" and not any((folder / n).iterdir()))]
    if resume and (folder / "train.log").is_file():
        k = 1 + len(list(folder.glob("train.part*.log")))
        (folder / "train.log").rename(folder / f"train.part{k}.log")
        log.info(f"{folder}: the log so far is now train.part{k}.log; train.log is this part's")
    if not present:
        return None
    dest = folder / PREVIOUS / _stamp(folder)
    dest.mkdir(parents=True)
    for n in present:
        (folder / n).rename(dest / n)
    log.info(f"{folder}: the earlier run's {', '.join(present)} moved to {dest}")
    return dest


def data_kind(scene_folder) -> str:
    """What a scene folder's images are, from what made them, never from its name: 'synthetic'
    when ``posenet-euler synth`` rendered it (its scene.json names the generator) or
    ``table1-proxy`` did (its proxy.json); 'real' for a 7-Scenes folder with the dataset's depth
    frames (``seq-*/frame-*.depth.png``, which no renderer here writes) or a Cambridge folder
    (``dataset_train.txt``) without either file; else 'unknown'."""
    folder = Path(scene_folder)
    try:
        meta = json.loads((folder / "scene.json").read_text())
        if str(meta.get("generator", "")).startswith("posenet_euler"):
            return "synthetic"
    except (OSError, ValueError, AttributeError):
        pass
    if (folder / "proxy.json").is_file():
        return "synthetic"
    if (folder / "scene.json").is_file():
        return "unknown"
    if next(folder.glob("seq-*/frame-*.depth.png"), None) is not None:
        return "real"
    if (folder / "dataset_train.txt").is_file():
        return "real"
    return "unknown"


def lmdb_data_kind(lmdb_dir) -> str:
    """:func:`data_kind` of the scene folder an LMDB's manifest names as its source."""
    from ..data.manifest import Manifest
    try:
        source = Manifest.read(Path(lmdb_dir)).extra.get("source")
    except Exception:  # noqa: BLE001 - no or unreadable manifest: the kind cannot be told
        return "unknown"
    return data_kind(source) if source else "unknown"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parents[2])
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def record_resume(run: Run, snapshot: str, command: str) -> None:
    """Add this resume to run.json (the run it continues stays described)."""
    path = run.folder / "run.json"
    try:
        info = json.loads(path.read_text())
    except RecursionError:
        raise ConfigError(f"{path}: cannot read the run being resumed (nested too deeply)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the run being resumed ({exc})") from None
    info.setdefault("resumed", []).append({
        "from": snapshot, "command": command, "max_iter": run.max_iter,
        "at": _dt.datetime.now().isoformat(timespec="seconds")})
    info["max_iter"] = run.max_iter
    atomic_write(path, json.dumps(info, indent=2) + "\n")
