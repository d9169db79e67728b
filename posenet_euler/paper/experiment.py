"""One experiment of the paper: scene → LMDB → train a model of caffe_models/ → evaluate.

:func:`run_experiment` is ``posenet-euler run`` / ``make train``: :func:`prepare` writes the run
folder (:mod:`.run_folder`; an earlier run's files are set aside first) whose solver and net point
at the scene's LMDB (:func:`ensure_lmdb`), :func:`train` runs :func:`posenet_euler.training.train`
on it with the log in ``train.log``, :func:`evaluate_run` evaluates the last snapshot into the
folder. A run stopped by Ctrl-C raises :class:`~posenet_euler.errors.TrainingStopped` naming the
snapshot and the command that resumes; ``resume=True`` continues from the latest snapshot exactly
(``train --snapshot``) and then evaluates as a finished run does. Each model folder of
caffe_models/ may carry a ``model.json`` naming the label layout and image size its LMDB needs.
"""
from __future__ import annotations

import datetime as _dt
import difflib
import json
import math
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from google.protobuf import text_format

from .. import log
from ..caffe.io import read_net_param, read_solver_param
from ..errors import ConfigError, TrainingStopped, UsageError
from ..files import atomic_write
from ..results import run_by_make
from .run_folder import Run, data_kind, git_commit, record_resume, set_aside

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
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ConfigError(f"model '{name}': no {folder}/train_val.prototxt ({hint}models: "
                          f"{', '.join(known)})")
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
    from ..data.manifest import FILENAME, Manifest
    from ..data.scenes import load_scene
    from ..pose.conventions import for_dataset

    out = lmdb_dir(data_root, scene_name(scene), spec, euler_seq)
    if (out / FILENAME).is_file():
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


def prepare(scene: str, model: str, *, runs="runs", data="data", tag: str | None = None,
            iterations: int | None = None, position_weight: float = 1.0,
            orientation_weight: float | None = None, seed: int | None = None,
            workers: int | None = None, euler_seq: str = "ZYX", euler_loss: bool = False,
            weights: str | None = None, resume: bool = False) -> Run:
    """Write a run folder whose solver and net point at the scene's LMDB, after setting an
    earlier run's files aside (:func:`.run_folder.set_aside`; ``resume`` keeps its snapshots)."""
    from ..data.lmdb_reader import LmdbReader
    from ..data.manifest import Manifest
    from .net_edits import set_loss_weights, retarget_data

    spec = model_spec(model)
    db = ensure_lmdb(scene, spec, data, workers, euler_seq)
    scene = scene_name(scene)
    folder = Path(runs) / scene / (model + (f"-{tag}" if tag else ""))
    if resume and not (folder / "run.json").is_file():
        raise ConfigError(f"{folder}: no run to resume (no run.json); start it without --resume")
    if resume:          # checked before anything in the folder moves
        run = _resumed(folder, scene, spec, iterations, orientation_weight, db)
        set_aside(folder, resume=True)
        return run
    set_aside(folder, resume=resume)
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
    # The run's device is its --gpu flag (none: the CPU, or CUDA's device 0 where there is
    # one), not the shipped solver's solver_mode: GPU, which refuses a CPU-only machine.
    solver.ClearField("solver_mode")
    solver.ClearField("device_id")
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
    run = Run(scene, spec, folder, db, solver.max_iter)
    source = Manifest.read(db).extra.get("source")
    info = {"scene": scene, "model": model, "data": data_kind(source) if source else "unknown",
            "lmdb": str(db), "label_layout": spec.layout, "resize": spec.resize,
            "max_iter": solver.max_iter, "base_lr": solver.base_lr, "solver_type": solver.type,
            "weights": weights, "position_weight": position_weight,
            "orientation_weight": orientation_weight, "euler_seq": euler_seq,
            "orientation_loss": "EulerLoss" if euler_loss else "EuclideanLoss",
            "git_commit": git_commit(),
            "command": " ".join(sys.argv), "created": _dt.datetime.now().isoformat(timespec="seconds")}
    atomic_write(folder / "run.json", json.dumps(info, indent=2) + "\n")
    return run


def _resumed(folder: Path, scene: str, spec, iterations: int | None,
             orientation_weight: float | None, db: Path) -> Run:
    """The run to resume, from its own resolved ``solver.prototxt`` and ``train_val.prototxt``
    (not rebuilt from caffe_models/ and the flags), so every setting it started with persists:
    ``--beta 7777`` stays loss_weight 7777, whatever the resume command says.  ``--iterations``
    may move max_iter (to train on); a ``--beta`` other than the run's is refused."""
    try:
        info = json.loads((folder / "run.json").read_text())
        solver = read_solver_param(folder / "solver.prototxt")
    except RecursionError:
        raise ConfigError(f"{folder / 'run.json'}: cannot read the run being resumed (nested too "
                          f"deeply)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder}: cannot read the run being resumed ({exc})") from None
    if not isinstance(info, dict):
        raise ConfigError(f"{folder / 'run.json'}: not a run description (a JSON object)")
    if not (folder / "train_val.prototxt").is_file():
        raise ConfigError(f"{folder / 'train_val.prototxt'}: missing; the run cannot be resumed "
                          f"with its own net (start it again without --resume)")
    started = info.get("orientation_weight")
    if orientation_weight is not None and orientation_weight != started:
        raise ConfigError(f"{folder}: the run was started with --beta {started}; a resume "
                          f"continues with the run's own net and solver: leave --beta out (or "
                          f"start a new run with --tag)")
    if iterations is not None and int(iterations) != solver.max_iter:
        solver.max_iter = int(iterations)
        atomic_write(folder / "solver.prototxt", text_format.MessageToString(solver))
    return Run(scene, spec, folder, Path(info.get("lmdb") or db), solver.max_iter)


def train(run: Run, weights: str | None = None, gpu: str | None = None, fastpath=None,
          snapshot: str | None = None, resume_command: str | None = None) -> Path:
    """:func:`posenet_euler.training.train` on the run's solver, its log in ``train.log`` too;
    returns the final weights. Stopped by a signal: :class:`TrainingStopped` (where it stopped,
    the snapshot, ``resume_command``)."""
    from ..training import stopped_message, train as _train

    logf = log.add_file(run.log)
    try:
        res = _train(str(run.solver), weights=weights, snapshot=snapshot, gpu=gpu,
                     progress_seconds=30.0, fastpath=fastpath, resume_hint=resume_command)
    finally:
        log.remove_file(logf)
    if res.stopped_early:
        raise TrainingStopped(stopped_message(res, resume_command) + f" (log: {run.log})")
    if not run.final_weights.is_file():
        raise ConfigError(f"training {run.folder} ended without {run.final_weights}")
    return run.final_weights


def evaluate_run(run: Run, weights: Path | None = None, gpu: str | None = None,
                 plots: bool = True) -> dict:
    """Evaluate the run's weights on its test LMDB into the run folder; the summary names the
    model, the iterations and the data (real or synthetic) it was trained on."""
    from ..devices import select_device
    from .evaluate import evaluate, summary_lines, write_results

    res = evaluate(run.folder / "deploy.prototxt", str(weights or run.final_weights),
                   run.lmdb / "test_lmdb", label=run.spec.layout,
                   device=select_device(gpu, quiet=True))
    try:
        info = json.loads((run.folder / "run.json").read_text())
    except (OSError, ValueError):
        info = {}
    res.summary["run"] = {"model": run.spec.name, "iterations": run.max_iter,
                          "data": info.get("data", "unknown"), "weights": info.get("weights")}
    summary = write_results(res, run.folder, plots=plots)
    for line in summary_lines(summary):
        log.info(f"{run.scene}/{run.folder.name}: {line}")
    return summary


def resume_command(scene: str, model: str, tag: str | None = None, runs="runs",
                   data="data", iterations: int | None = None, gpu: str | None = None) -> str:
    """The command that resumes a run: ``make train ... RESUME=1`` when ``make train`` started
    it, else ``posenet-euler run ... --resume``."""
    q = shlex.quote      # a scene or folder with a space stays one argument when pasted
    if run_by_make("train"):
        extra = "".join(f" {k}={q(str(v))}" for k, v in (("ITERS", iterations), ("GPU", gpu))
                        if v is not None and v != "")
        extra += "".join(f" {k}={q(str(v))}" for k, v, d in (("RUNS", runs, "runs"),
                                                             ("DATA", data, "data"))
                         if str(v) != d)
        return f"make train SCENE={q(scene)} MODEL={q(model)}{extra} RESUME=1"
    flags = [f"--model {q(model)}"] + [f"--{k} {q(str(v))}" for k, v in (
        ("tag", tag), ("runs", runs if str(runs) != "runs" else None),
        ("data", data if str(data) != "data" else None), ("iterations", iterations),
        ("gpu", gpu)) if v is not None and v != ""]
    return f"posenet-euler run {q(scene)} {' '.join(flags)} --resume"


def run_experiment(scene: str, model: str, *, runs="runs", data="data", tag: str | None = None,
                   iterations: int | None = None, orientation_weight: float | None = None,
                   workers: int | None = None, weights: str | None = None,
                   gpu: str | None = None, fastpath=None, resume: bool = False,
                   evaluate: bool = True) -> tuple[Run, Path, dict | None]:
    """``posenet-euler run``: (run, final weights, evaluation summary or None)."""
    if iterations is not None and iterations < 1:
        raise UsageError("--iterations must be at least 1")
    if resume and weights:
        raise UsageError("--resume continues from the run's latest snapshot; --weights starts a "
                         "new run: give one of them")
    r = prepare(scene, model, runs=runs, data=data, tag=tag, iterations=iterations,
                orientation_weight=orientation_weight, workers=workers, weights=weights,
                resume=resume)
    snapshot = None
    if resume:
        snapshot = r.latest_snapshot()
        if snapshot is None:
            raise ConfigError(f"{r.folder}: no snapshot in {r.prefix.parent} to resume from; "
                              f"start the run without --resume")
        record_resume(r, snapshot, " ".join(sys.argv))
    again = resume_command(scene_name(scene), model, tag, runs, data, iterations, gpu)
    final = train(r, weights=weights, gpu=gpu, fastpath=fastpath, snapshot=snapshot,
                  resume_command=again)
    summary = evaluate_run(r, final, gpu=gpu) if evaluate else None
    return r, final, summary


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
