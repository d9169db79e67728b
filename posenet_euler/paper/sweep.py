"""How sensitive is each loss to its orientation weight?

The paper's claim is that the Euler loss needs no β tuning while PoseNet's quaternion loss does.
:func:`run_sweep` trains the quaternion net over a range of β and the Euler net over a range of
w2, each for the same number of iterations, then the Euler net with other label sequences and with
the wrapped ``EulerLoss``, and tabulates (``sweep.md``, ``sweep.json``) and plots (``sweep.png``)
the median errors against the weight.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..files import atomic_write
from . import experiment

STATS = ("median_position_m", "median_orientation_deg", "mean_position_m", "mean_orientation_deg")


def _one(scene, model, runs, data, iterations, workers, gpu, fastpath, **kw) -> tuple[int, dict]:
    r = experiment.prepare(scene, model, runs=runs, data=data, iterations=iterations,
                           workers=workers, **kw)
    weights = experiment.train(r, gpu=gpu, fastpath=fastpath)
    s = experiment.evaluate_run(r, weights, gpu=gpu, plots=False)
    return r.max_iter, {k: s[k] for k in STATS}


def run_sweep(scene: str = "synthetic", *, runs="runs", data="data", betas=(1, 10, 100, 500, 2000),
              w2=(0.3, 1, 3), euler_seqs=("ZYX", "YXZ"), euler_loss: bool = True,
              euler_model: str = "posenet_euler_small",
              quaternion_model: str = "posenet_quaternion_small", iterations: int | None = None,
              workers: int | None = None, gpu: str | None = None, fastpath=None,
              results_path=None, provenance=None) -> tuple[str, list[Path]]:
    """Every run of the sweep; returns (the Markdown table, the files written; with
    ``results_path`` and ``provenance`` also a results file, ``make sweep``'s
    experiments/sweep/results.json)."""
    common = dict(runs=runs, data=data, iterations=iterations, workers=workers, gpu=gpu,
                  fastpath=fastpath)
    results = []
    for model, key, values in ((quaternion_model, "beta", betas), (euler_model, "w2", w2)):
        for v in values:
            its, s = _one(scene, model, tag=f"{key}{v:g}", orientation_weight=v, **common)
            results.append({"model": model, "weight": key, "value": float(v), "iterations": its,
                            **s})
    variants = [(f"seq{q}", {"euler_seq": q}) for q in list(euler_seqs)[1:] if q]
    if euler_loss:
        variants.append(("eulerloss", {"euler_loss": True}))
    for tag, kw in variants:
        its, s = _one(scene, euler_model, tag=tag, **kw, **common)
        what = (f"Euler sequence {kw['euler_seq']}" if "euler_seq" in kw else "EulerLoss (wrapped)")
        results.append({"model": euler_model, "weight": what, "value": 1.0, "iterations": its,
                        **s})
    out = Path(runs) / Path(scene).name
    table = sweep_table(results)
    atomic_write(out / "sweep.md", table)
    atomic_write(out / "sweep.json", json.dumps(results, indent=2) + "\n")
    plot_sweep(results, quaternion_model, euler_model, out / "sweep.png")
    files = [out / "sweep.md", out / "sweep.json", out / "sweep.png"]
    if results_path is not None and provenance is not None:
        from ..results import write_results
        files.append(write_results(results_path, {"scene": Path(scene).name, "runs": results},
                                   provenance))
    return table, files


def sweep_md(res: dict) -> str:
    """README's sweep table from ``experiments/sweep/results.json`` (tools/docs.py)."""
    from ..results import provenance_line
    its = sorted({x["iterations"] for x in res["runs"]})
    return (sweep_table(res["runs"]) + f"\n{', '.join(map(str, its))} iterations per run; "
            + provenance_line(res["meta"]) + "\n")


def sweep_table(results: list[dict]) -> str:
    lines = ["| model | setting | median position | median orientation | mean position | "
             "mean orientation |", "|---|---|---|---|---|---|"]
    for x in results:
        setting = (f"{x['weight']} = {x['value']:g}" if x["weight"] in ("beta", "w2")
                   else f"{x['weight']}, w2 = 1")
        lines.append(f"| {x['model']} | {setting} | {x['median_position_m']:.3f} m"
                     f" | {x['median_orientation_deg']:.2f}° | {x['mean_position_m']:.3f} m | "
                     f"{x['mean_orientation_deg']:.2f}° |")
    return "\n".join(lines) + "\n"


def plot_sweep(results: list[dict], quaternion_model: str, euler_model: str, path) -> Path:
    from ..plots import new_figure, save_figure
    fig, axes = new_figure(1, 2, size=(10.0, 4.0))
    axes = axes[0]
    for key in ("beta", "w2"):
        xs = [x for x in results if x["weight"] == key]
        label = f"quaternion ({quaternion_model}), β" if key == "beta" else \
            f"Euler ({euler_model}), w2"
        axes[0].plot([x["value"] for x in xs], [x["median_position_m"] for x in xs], "o-",
                     label=label)
        axes[1].plot([x["value"] for x in xs], [x["median_orientation_deg"] for x in xs], "o-",
                     label=label)
    for ax, what in zip(axes, ("median position error (m)", "median orientation error (°)")):
        ax.set_xscale("log")
        ax.set_xlabel("orientation loss weight")
        ax.set_ylabel(what)
        ax.legend()
    return save_figure(fig, path)
