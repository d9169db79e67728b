"""One experiment of the paper: scene → LMDB → train a model of caffe_models/ → evaluate.

A run lives in ``runs/<scene>/<model>[-<tag>]/``: the resolved ``train_val.prototxt`` and
``solver.prototxt`` that were trained, ``deploy.prototxt``, ``train.log`` (Caffe's format),
``snapshots/``, ``run.json`` (what ran: scene, model, LMDB, weights, git commit, command) and the
evaluation's ``summary.json`` / ``per_frame.csv`` / plots.  Each model folder may carry a
``model.json`` naming the label layout and image size its LMDB needs.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from google.protobuf import text_format

from .. import log
from ..caffe.io import read_net_param, read_solver_param
from ..errors import ConfigError
from ..files import atomic_write

DEFAULT_RESIZE = "455x256"


def models_root() -> Path:
    """``caffe_models/``: $POSENET_EULER_MODELS, else ./caffe_models, else the source checkout's."""
    env = os.environ.get("POSENET_EULER_MODELS")
    for cand in ([Path(env)] if env else []) + [Path("caffe_models"),
                                                 Path(__file__).resolve().parents[2] / "caffe_models"]:
        if cand.is_dir():
            return cand
    raise ConfigError("no caffe_models/ folder found (set POSENET_EULER_MODELS)")


@dataclass
class ModelSpec:
    name: str
    folder: Path
    layout: str = "euler"
    resize: str = DEFAULT_RESIZE

    @property
    def train_val(self) -> Path:
        return self.folder / "train_val.prototxt"

    @property
    def deploy(self) -> Path:
        return self.folder / "deploy.prototxt"

    @property
    def solver(self) -> Path:
        return self.folder / "solver.prototxt"


def model_spec(name: str) -> ModelSpec:
    folder = models_root() / name
    if not (folder / "train_val.prototxt").is_file():
        known = sorted(p.name for p in models_root().iterdir() if (p / "train_val.prototxt").is_file())
        raise ConfigError(f"model '{name}': no {folder}/train_val.prototxt (models: {', '.join(known)})")
    spec = ModelSpec(name, folder)
    meta = folder / "model.json"
    if meta.is_file():
        d = json.loads(meta.read_text())
        spec.layout = d.get("label_layout", spec.layout)
        spec.resize = d.get("resize", spec.resize)
    return spec


def lmdb_dir(data_root, scene: str, spec: ModelSpec, euler_seq: str = "ZYX") -> Path:
    """The scene's LMDB folder for this model (:func:`posenet_euler.data.manifest.lmdb_dir`:
    ``data/lmdb/<scene>`` for the paper's 455×256 Euler labels, a suffix for anything else)."""
    from ..data.manifest import lmdb_dir as _lmdb_dir
    return _lmdb_dir(data_root, scene, spec.layout, spec.resize, euler_seq)


def ensure_lmdb(scene: str, spec: ModelSpec, data_root="data", workers: int | None = None,
                euler_seq: str = "ZYX") -> Path:
    """The scene's LMDB for this model: an existing build whose manifest has the model's label
    layout, size and Euler convention (another is an error naming both), else a new one. An
    existing build needs no scene folder."""
    from ..data.builds import check_build, ensure_builds
    from ..data.lmdb_writer import BuildOptions
    from ..data.manifest import Manifest
    from ..data.scenes import load_scene
    from ..pose.conventions import for_dataset

    out = lmdb_dir(data_root, scene_name(scene), spec, euler_seq)
    if (out / "manifest.json").is_file():
        check_build(out, spec.layout, spec.resize,
                    for_dataset(Manifest.read(out).dataset, seq=euler_seq), f"model '{spec.name}'")
        return out
    opts = BuildOptions(layout=spec.layout, resize=spec.resize, workers=workers,
                        euler_seq=euler_seq)
    ensure_builds(load_scene(scene, data_root), data_root, [spec.layout], opts, out=out,
                  needed_by=f"model '{spec.name}'",
                  command=f"posenet-euler lmdb {scene} --resize {spec.resize} --layout "
                          f"{spec.layout} --euler-seq {euler_seq} --out {out}")
    return out


def scene_name(scene) -> str:
    """A scene given by name or by folder, as its runs/ and data/lmdb/ entries name it."""
    return Path(scene).name if os.sep in str(scene) else str(scene)


def use_euler_loss(net_param) -> int:
    """Swap the orientation EuclideanLosses for our wrapped ``EulerLoss``; returns how many."""
    from .net_edits import pose_loss_layers

    n = 0
    for lp, _head, kind in pose_loss_layers(net_param):
        if kind == "orientation":
            lp.type = "EulerLoss"
            n += 1
    return n


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parents[2])
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


@dataclass
class Run:
    scene: str
    spec: ModelSpec
    folder: Path
    lmdb: Path
    max_iter: int

    @property
    def solver(self) -> Path:
        return self.folder / "solver.prototxt"

    @property
    def final_weights(self) -> Path:
        return self.folder / "snapshots" / f"{self.spec.name}_iter_{self.max_iter}.caffemodel"


def prepare(scene: str, model: str, *, runs="runs", data="data", tag: str | None = None,
            iterations: int | None = None, position_weight: float = 1.0,
            orientation_weight: float | None = None, seed: int | None = None,
            workers: int | None = None, euler_seq: str = "ZYX", euler_loss: bool = False) -> Run:
    """Write a run folder whose solver and net point at the scene's LMDB."""
    from ..data.lmdb_reader import LmdbReader
    from .net_edits import set_loss_weights, retarget_data

    spec = model_spec(model)
    db = ensure_lmdb(scene, spec, data, workers, euler_seq)
    scene = scene_name(scene)
    folder = Path(runs) / scene / (model + (f"-{tag}" if tag else ""))
    (folder / "snapshots").mkdir(parents=True, exist_ok=True)
    net = read_net_param(spec.train_val)
    retarget_data(net, str(db / "train_lmdb"), str(db / "test_lmdb"), str(db / "mean.binaryproto"))
    if orientation_weight is not None or position_weight != 1.0:
        set_loss_weights(net, position=position_weight,
                         orientation=1.0 if orientation_weight is None else orientation_weight)
    if euler_loss and not use_euler_loss(net):
        raise ConfigError(f"model '{model}': no orientation loss to make an EulerLoss")
    atomic_write(folder / "train_val.prototxt", text_format.MessageToString(net))
    atomic_write(folder / "deploy.prototxt", spec.deploy.read_text())
    solver = read_solver_param(spec.solver)
    solver.ClearField("train_net")
    solver.ClearField("train_net_param")
    solver.ClearField("net_param")
    solver.net = str(folder / "train_val.prototxt")
    solver.snapshot_prefix = str(folder / "snapshots" / spec.name)
    if iterations is not None:
        solver.max_iter = int(iterations)
    if seed is not None:
        solver.random_seed = int(seed)
    test_batch = [lp.data_param.batch_size for lp in net.layer
                  if lp.type == "Data" and any(r.phase == 1 for r in lp.include)]
    if test_batch and len(solver.test_iter):
        with LmdbReader(db / "test_lmdb") as r:
            n_test = len(r)
        del solver.test_iter[:]
        solver.test_iter.append(max(1, math.ceil(n_test / test_batch[0])))
    atomic_write(folder / "solver.prototxt", text_format.MessageToString(solver))
    info = {"scene": scene, "model": model, "lmdb": str(db), "label_layout": spec.layout,
            "resize": spec.resize, "max_iter": solver.max_iter, "base_lr": solver.base_lr,
            "solver_type": solver.type, "position_weight": position_weight,
            "orientation_weight": orientation_weight, "euler_seq": euler_seq,
            "orientation_loss": "EulerLoss" if euler_loss else "EuclideanLoss",
            "git_commit": git_commit(),
            "command": " ".join(sys.argv), "created": _dt.datetime.now().isoformat(timespec="seconds")}
    atomic_write(folder / "run.json", json.dumps(info, indent=2) + "\n")
    return Run(scene, spec, folder, db, solver.max_iter)


def train(run: Run, weights: str | None = None, gpu: str | None = None,
          extra: list[str] | tuple = ()) -> Path:
    """``posenet-euler train`` on the run's solver, logging to ``train.log`` too; ``extra``: more
    train flags (the fast paths, :func:`posenet_euler.fastpath.to_argv`)."""
    from ..cli import main as cli_main

    argv = ["train", "--solver", str(run.solver), "--progress_seconds", "30", *extra]
    if weights:
        argv += ["--weights", weights]
    if gpu is not None and gpu != "":
        argv += ["--gpu", str(gpu)]
    logf = log.add_file(run.folder / "train.log")
    try:
        rc = cli_main(argv)
    finally:
        log.remove_file(logf)
    if rc != 0:
        raise ConfigError(f"training {run.folder} failed (exit {rc}); see {run.folder / 'train.log'}")
    if not run.final_weights.is_file():
        raise ConfigError(f"training {run.folder} ended without {run.final_weights}")
    return run.final_weights


def evaluate_run(run: Run, weights: Path | None = None, gpu: str | None = None,
                 plots: bool = True) -> dict:
    from ..devices import select_device
    from .evaluate import evaluate, summary_lines, write_results

    res = evaluate(run.folder / "deploy.prototxt", str(weights or run.final_weights),
                   run.lmdb / "test_lmdb", label=run.spec.layout,
                   device=select_device(gpu, quiet=True))
    summary = write_results(res, run.folder, plots=plots)
    for line in summary_lines(summary):
        log.info(f"{run.scene}/{run.folder.name}: {line}")
    return summary


def comparison_table(rows: list[tuple[str, dict]], baseline: dict | None = None) -> str:
    """Markdown: median and mean errors per method, and each median as a share of the baseline's."""
    head = "| method | median position | median orientation | mean position | mean orientation |"
    lines = [head, "|---|---|---|---|---|"]
    for name, s in rows + ([("mean training pose", baseline)] if baseline else []):
        cells = [f"{s['median_position_m']:.3f} m", f"{s['median_orientation_deg']:.2f}°",
                 f"{s['mean_position_m']:.3f} m", f"{s['mean_orientation_deg']:.2f}°"]
        if baseline and s is not baseline:
            cells[0] += f" ({100 * s['median_position_m'] / baseline['median_position_m']:.0f} %)"
            cells[1] += f" ({100 * s['median_orientation_deg'] / baseline['median_orientation_deg']:.0f} %)"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
