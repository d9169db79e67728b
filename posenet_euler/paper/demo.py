"""The whole pipeline on the synthetic scene, nothing to download (``make demo``).

Renders the scene (if missing), builds its LMDBs, trains the small Euler net and the small
quaternion (PoseNet-loss) net, evaluates both and the mean-pose baseline, and returns the
comparison table (also written to ``runs/<scene>/demo.md``).
"""
from __future__ import annotations

import time
from pathlib import Path

from .. import log
from ..files import atomic_write
from . import experiment
from .baseline import mean_pose_baseline

MODELS = (("Euler loss (w1 = w2 = 1)", "posenet_euler_small"),
          ("PoseNet quaternion loss", "posenet_quaternion_small"))


def run_demo(scene: str = "synthetic", *, runs="runs", data="data", seed: int = 0,
             beta: float | None = None, iterations: int | None = None,
             workers: int | None = None, gpu: str | None = None, fastpath=None) -> str:
    """The demo's printed text: a title line and the Markdown comparison table."""
    t0 = time.perf_counter()
    scene_dir = Path(data) / "7scenes" / scene
    if not (scene_dir / "TrainSplit.txt").is_file():
        from .synth import render_scene
        log.info(f"Rendering the synthetic scene into {scene_dir}")
        render_scene(scene_dir, seed=seed, workers=workers or 2)
    rows = []
    for label, model in MODELS:
        r = experiment.prepare(scene, model, runs=runs, data=data, iterations=iterations,
                               workers=workers,
                               orientation_weight=beta if "quaternion" in model else None)
        weights = experiment.train(r, gpu=gpu, fastpath=fastpath)
        rows.append((f"{label} [{model}]", experiment.evaluate_run(r, weights, gpu=gpu)))
    spec = experiment.model_spec(MODELS[0][1])
    base = mean_pose_baseline(experiment.lmdb_dir(data, scene, spec),
                              Path(runs) / scene / "mean_pose_baseline")
    table = experiment.comparison_table(rows, base)
    atomic_write(Path(runs) / scene / "demo.md", table)
    return (f"\nSynthetic scene '{scene}', {base['frames']} test frames "
            f"({time.perf_counter() - t0:.0f} s in all):\n\n{table}")
