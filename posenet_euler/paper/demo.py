"""The whole pipeline on the synthetic scene, nothing to download (``make demo``).

Renders the scene (if missing), builds its LMDBs, trains the small Euler net and the small
quaternion (PoseNet-loss) net, evaluates both and the mean-pose baseline, and returns the
comparison table (also written to ``runs/<scene>/demo.md``; with ``results`` a results file with
its provenance, ``experiments/demo/results.json`` under ``make demo``).

``resume=True`` (``make demo RESUME=1``) continues a demo stopped by Ctrl-C: a training that
reached its ``max_iter`` and was evaluated is kept as it is, the interrupted one continues from
its latest snapshot (exactly, as ``run --resume``), one not started yet starts.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .. import log
from ..caffe.io import read_solver_param
from ..files import atomic_write
from ..results import run_by_make
from . import experiment
from .baseline import mean_pose_baseline
from .run_folder import record_resume

MODELS = (("Euler loss (w1 = w2 = 1)", "posenet_euler_small"),
          ("PoseNet quaternion loss", "posenet_quaternion_small"))
SUMMARY_KEYS = ("frames", "median_position_m", "median_orientation_deg", "mean_position_m",
                "mean_orientation_deg")


def demo_resume_command(iterations: int | None = None, runs="runs", data="data",
                        gpu: str | None = None) -> str:
    """``make demo RESUME=1`` (with the same ITERS/GPU/RUNS/DATA) under make, else the CLI's."""
    if run_by_make("demo"):
        extra = "".join(f" {k}={v}" for k, v, d in (
            ("ITERS", iterations, None), ("GPU", gpu, None), ("RUNS", runs, "runs"),
            ("DATA", data, "data")) if v not in (None, "") and str(v) != str(d))
        return f"make demo{extra} RESUME=1"
    flags = "".join(f" --{k} {v}" for k, v, d in (
        ("iterations", iterations, None), ("gpu", gpu, None), ("runs", runs, "runs"),
        ("data", data, "data")) if v not in (None, "") and str(v) != str(d))
    return f"posenet-euler demo{flags} --resume"


def _complete(folder: Path, spec, iterations: int | None) -> dict | None:
    """The summary of a finished, evaluated training of ``max_iter`` iterations, else None."""
    want = iterations if iterations is not None else read_solver_param(spec.solver).max_iter
    try:
        summary = json.loads((folder / "summary.json").read_text())
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return None
    if (info.get("max_iter") == want == summary.get("run", {}).get("iterations")
            and (folder / "snapshots" / f"{spec.name}_iter_{want}.caffemodel").is_file()):
        return summary
    return None


def _train_one(scene, model, beta, *, runs, data, iterations, workers, gpu, fastpath, resume):
    spec = experiment.model_spec(model)
    folder = Path(runs) / scene / model
    weight = beta if "quaternion" in model else None
    if resume:
        done = _complete(folder, spec, iterations)
        if done is not None:
            log.info(f"{folder}: complete ({done['run']['iterations']} iterations, evaluated); kept")
            return done
    go_on = resume and (folder / "run.json").is_file() and any((folder / "snapshots").glob(
        f"{spec.name}_iter_*.solverstate*"))
    r = experiment.prepare(scene, model, runs=runs, data=data, iterations=iterations,
                           workers=workers, orientation_weight=weight, resume=go_on)
    snapshot = r.latest_snapshot() if go_on else None
    if snapshot:
        record_resume(r, snapshot, "demo --resume")
        log.info(f"Resuming {folder} from {snapshot}")
    weights = experiment.train(r, gpu=gpu, fastpath=fastpath, snapshot=snapshot,
                               resume_command=demo_resume_command(iterations, runs, data, gpu))
    return experiment.evaluate_run(r, weights, gpu=gpu)


def run_demo(scene: str = "synthetic", *, runs="runs", data="data", seed: int = 0,
             beta: float | None = None, iterations: int | None = None,
             workers: int | None = None, gpu: str | None = None, fastpath=None,
             resume: bool = False, results=None, provenance=None) -> str:
    """The demo's printed text: a title line and the Markdown comparison table."""
    t0 = time.perf_counter()
    scene_dir = Path(data) / "7scenes" / scene
    if not (scene_dir / "TrainSplit.txt").is_file():
        from .synth import render_scene
        log.info(f"Rendering the synthetic scene into {scene_dir}")
        render_scene(scene_dir, seed=seed, workers=workers or 2)
    rows = []
    for label, model in MODELS:
        summary = _train_one(scene, model, beta, runs=runs, data=data, iterations=iterations,
                             workers=workers, gpu=gpu, fastpath=fastpath, resume=resume)
        rows.append((f"{label} [{model}]", summary))
    spec = experiment.model_spec(MODELS[0][1])
    base = mean_pose_baseline(experiment.lmdb_dir(data, scene, spec),
                              Path(runs) / scene / "mean_pose_baseline")
    table = experiment.comparison_table(rows, base)
    atomic_write(Path(runs) / scene / "demo.md", table)
    if results is not None and provenance is not None:
        from ..results import write_results
        write_results(results, {
            "scene": scene, "test_frames": base["frames"],
            "rows": [{"method": name, "iterations": s.get("run", {}).get("iterations"),
                      "data": s.get("run", {}).get("data"),
                      **{k: s[k] for k in SUMMARY_KEYS if k in s}} for name, s in rows],
            "baseline": {"method": "mean training pose",
                         **{k: base[k] for k in SUMMARY_KEYS if k in base}}}, provenance)
        log.info(f"wrote {results}")
    return (f"\nSynthetic scene '{scene}', {base['frames']} test frames "
            f"({time.perf_counter() - t0:.0f} s in all):\n\n{table}")


def demo_md(res: dict) -> str:
    """README's quick-start table from ``experiments/demo/results.json`` (tools/docs.py)."""
    from ..results import provenance_line
    rows = [(r["method"], r) for r in res["rows"]]
    omp = (res["meta"].get("settings") or {}).get("omp_num_threads")
    return (experiment.comparison_table(rows, res["baseline"])
            + f"\n{res['test_frames']} test frames of scene '{res['scene']}'; "
            + provenance_line(res["meta"]) + (f"; OMP_NUM_THREADS={omp}" if omp else "") + "\n")
