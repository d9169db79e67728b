"""The two readings of the paper's solver, measured on the full paper nets (issue 20).

The paper (§4): "trained end-to-end using stochastic gradient descent ... using the default
parameters and a learning rate of 10^-3 ... batch size of 64".  Two readings ship beside each
paper net in caffe_models/: ``solver.prototxt`` (PoseNet's released AdaGrad solver) and
``solver_sgd.prototxt`` (plain SGD, momentum 0.9), plus ``solver_sgd_clip.prototxt`` (the SGD
reading with Caffe's ``clip_gradients``).  This script trains each paper net (PoseNet-Euler;
PoseNet's quaternion loss, beta = 500) with each of them from random init on the synthetic
scene's 455x256 LMDBs (``make lmdb SCENE=synthetic``), at a batch the CPU can afford, and records
every iteration's loss and the iteration at which a run diverges (its loss is not finite: the
solver stops before that update).  Everything else of the shipped files is as shipped; testing
and snapshots are off.  ``--parts costs`` times one training iteration of every GoogLeNet paper
net at its shipped batch (64) and of every small net at its shipped batch.

    flock /tmp/posenet-cpu.lock .venv/bin/python experiments/solver_readings.py
    flock /tmp/posenet-cpu.lock .venv/bin/python experiments/solver_readings.py --parts costs

writes experiments/solver_readings.{json,md,png} (a part not run keeps its earlier results in the
JSON).  Cost on 2 cores: caffe_models/README.md, "Solvers".
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from posenet_euler import log
from posenet_euler.caffe.io import read_net_param, read_solver_param
from posenet_euler.errors import SolverError
from posenet_euler.files import atomic_write
from posenet_euler.paper.experiment import ensure_lmdb, model_spec
from posenet_euler.paper.net_edits import retarget_data
from posenet_euler.plots import new_figure, save_figure
from posenet_euler.solver import get_solver

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "caffe_models"
OUT = Path(__file__).resolve().parent / "solver_readings"
PAPER_NETS = ("posenet_euler", "posenet_quaternion")
SMALL_NETS = ("posenet_euler_small", "posenet_quaternion_small")
SOLVERS = ("solver", "solver_sgd", "solver_sgd_clip")
CHECKPOINTS = (0, 10, 100, 300)


def solver_param(model: str, solver: str, *, data: Path, scene: str, batch: int | None,
                 iterations: int, seed: int | None = None):
    """The shipped ``caffe_models/<model>/<solver>.prototxt`` with its train_val inlined and
    pointed at the scene's LMDB for this model; ``batch`` replaces the TRAIN batch (None keeps
    the shipped one); no testing, no snapshots, no display lines."""
    param = read_solver_param(MODELS / model / f"{solver}.prototxt")
    net = read_net_param(MODELS / model / "train_val.prototxt")
    db = ensure_lmdb(scene, model_spec(model), data)   # as `posenet-euler run`: built if missing
    retarget_data(net, str(db / "train_lmdb"), str(db / "test_lmdb"), str(db / "mean.binaryproto"),
                  batch_size=(batch, None))
    param.ClearField("net")
    param.net_param.CopyFrom(net)
    del param.test_iter[:]
    param.test_interval = 0
    param.snapshot = 0
    param.snapshot_after_train = False
    param.display = 0
    param.max_iter = iterations
    if seed is not None:
        param.random_seed = seed
    return param


def settings(param) -> dict:
    """What of the solver decides the trajectory, for the report."""
    keys = ("type", "base_lr", "lr_policy", "gamma", "momentum", "weight_decay", "clip_gradients",
            "delta", "random_seed")
    return {k: (round(v, 10) if isinstance(v, float) else v)
            for k in keys for v in [getattr(param, k)]}


def train_curve(param, iterations: int) -> dict:
    """Losses of iterations 0..iterations (the loss before each update), per loss output too;
    stops at the first non-finite loss (the solver refuses that update)."""
    solver = get_solver(param)
    losses, outputs, seconds, diverged = [], {}, [], None
    for it in range(iterations + 1):
        t = time.perf_counter()
        try:
            solver.step(1)
        except SolverError as e:
            diverged = it
            losses.append(float(solver.net.loss.detach()))
            say(f"  diverged at iteration {it}: {e}")
            break
        seconds.append(time.perf_counter() - t)
        losses.append(float(solver.smoothed_loss))   # average_loss 1: this iteration's loss
        for n in solver.net.loss_outputs():
            outputs.setdefault(n, []).append(float(solver.net.blobs[n].detach()))
    return {"settings": settings(param), "losses": losses, "outputs": outputs,
            "seconds_per_iteration": float(np.median(seconds)) if seconds else None,
            "diverged_at": diverged, "max_loss": max(v for v in losses if math.isfinite(v))}


def run_readings(args, out: dict, save) -> None:
    """Fills ``out`` (net/solver -> curve), calling ``save()`` after each run."""
    for model in args.nets:
        for solver in args.solvers:
            if not (MODELS / model / f"{solver}.prototxt").is_file():
                continue
            param = solver_param(model, solver, data=args.data, scene=args.scene,
                                 batch=args.batch, iterations=args.iterations, seed=args.seed)
            load = os.getloadavg()[0]
            say(f"{model} x {solver}: {args.iterations} iterations at batch {args.batch}")
            t = time.perf_counter()
            res = train_curve(param, args.iterations)
            res.update(wall_s=round(time.perf_counter() - t, 1), load_before=round(load, 2),
                       load_after=round(os.getloadavg()[0], 2))
            out[f"{model}/{solver}"] = res
            save()
            say(f"  losses {[fmt(at(res, i)) for i in CHECKPOINTS]} at {list(CHECKPOINTS)}, "
                f"diverged at {res['diverged_at']}, {res['wall_s']} s")


def run_costs(args, out: dict, save) -> None:
    """One training iteration (forward, backward, update) of each net at its shipped batch, with
    its shipped solver: the median of ``--cost-iterations`` after one warm-up iteration."""
    for model in args.cost_nets:
        param = solver_param(model, "solver", data=args.data, scene=args.scene, batch=None,
                             iterations=args.cost_iterations + 1)
        batch = next(lp.data_param.batch_size for lp in param.net_param.layer
                     if lp.type == "Data" and lp.include[0].phase == 0)
        solver = get_solver(param)
        load = os.getloadavg()[0]
        solver.step(1)
        times = []
        for _ in range(args.cost_iterations):
            t = time.perf_counter()
            solver.step(1)
            times.append(time.perf_counter() - t)
        s = float(np.median(times))
        out[model] = {"batch": batch, "seconds_per_iteration": round(s, 3),
                      "times": [round(x, 3) for x in times], "load_before": round(load, 2),
                      "load_after": round(os.getloadavg()[0], 2),
                      "hours_per_1000_iterations": round(s * 1000 / 3600, 2)}
        say(f"{model}: {s:.3f} s per iteration at batch {batch} (load {load:.2f})")
        save()
        del solver


def say(msg: str) -> None:
    """Progress on stdout; the library's own log lines go to <out>.log."""
    print(msg, flush=True)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def at(res: dict, i: int):
    return res["losses"][i] if i < len(res["losses"]) else None


def fmt(v) -> str:
    if v is None:
        return "—"
    if not math.isfinite(v):
        return str(v)
    return f"{v:.4g}"


def markdown(doc: dict) -> str:
    c = doc.get("config", {})
    lines = [f"# Solver readings (experiments/solver_readings.py, {c.get('date', '?')})", "",
             f"Random init, scene `{c.get('scene')}` (455x256 LMDB, 224 crops), TRAIN batch "
             f"{c.get('batch')}, {c.get('iterations')} iterations, random_seed "
             f"{'as in each solver file (0)' if c.get('seed') is None else c['seed']}, "
             f"{c.get('threads')} torch threads, {c.get('cpu')}. Loss = the net's total "
             "(Σ loss_weight · loss) before the update of that iteration; 'diverged at' = the "
             "first iteration whose loss is not finite (the solver stops there).", "",
             "| net | solver | " + " | ".join(f"loss @{i}" for i in CHECKPOINTS)
             + " | mean of the last 20 | max (finite) | diverged at | s/iter |",
             "|---|---|" + "---|" * (len(CHECKPOINTS) + 4)]
    for key, r in doc.get("readings", {}).items():
        model, solver = key.split("/")
        tail = r["losses"][-20:] if r["diverged_at"] is None else []
        lines.append(f"| {model} | {label(key, r)} | " + " | ".join(fmt(at(r, i)) for i in CHECKPOINTS)
                     + f" | {fmt(float(np.mean(tail)) if tail else None)} | {fmt(r['max_loss'])} | "
                     f"{'—' if r['diverged_at'] is None else r['diverged_at']} | "
                     f"{fmt(r['seconds_per_iteration'])} |")
    if doc.get("costs"):
        lines += ["", "One training iteration at the shipped batch, shipped solver "
                      f"({doc.get('costs_config', {}).get('date', '?')}):", "",
                  "| net | batch | s / iteration | h / 1000 iterations | load before / after |",
                  "|---|---|---|---|---|"]
        for model, r in doc["costs"].items():
            lines.append(f"| {model} | {r['batch']} | {r['seconds_per_iteration']:.3g} | "
                         f"{r['hours_per_1000_iterations']:g} | {r['load_before']} / "
                         f"{r['load_after']} |")
    return "\n".join(lines) + "\n"


def label(key: str, r: dict) -> str:
    s = r["settings"]
    clip = f", clip {s['clip_gradients']:g}" if s["clip_gradients"] > 0 else ""
    return f"{key.split('/')[1]} ({s['type']}{clip})"


def plot(doc: dict, path: Path) -> None:
    """Fig. 2 of the paper (training loss against iteration), one panel per net, log scale; a
    diverged run is cut at the top of the stable runs' range and annotated with its last losses."""
    readings = doc.get("readings", {})
    nets = [m for m in PAPER_NETS if any(k.startswith(m + "/") for k in readings)]
    if not nets:
        return
    fig, axes = new_figure(1, len(nets), size=(6.0 * len(nets), 4.5))
    for ax, model in zip(axes[0], nets):
        runs = {k: r for k, r in readings.items() if k.startswith(model + "/")}
        stable = [v for r in runs.values() if r["diverged_at"] is None for v in r["losses"]]
        top = 3 * max(stable) if stable else None
        for key, r in runs.items():
            y = np.asarray(r["losses"], float)
            ok = np.isfinite(y) & (y <= top if top else True)
            text = label(key, r)
            if r["diverged_at"] is not None:
                text += (f": {' → '.join(f'{v:.3g}' for v in y)} (iterations 0–{len(y) - 1}),"
                         " stopped")
            line, = ax.plot(np.arange(len(y))[ok], y[ok], lw=1, label=text)
            if r["diverged_at"] is not None and top:
                ax.plot([r["diverged_at"]], [top], "x", ms=10, color=line.get_color())
        ax.set_yscale("log")
        if top:
            ax.set_ylim(top=top * 1.5)
        ax.set_xlabel("iteration")
        ax.set_ylabel("training loss (Σ loss_weight · loss)")
        ax.set_title(f"{model}, TRAIN batch {doc['config']['batch']}, random init")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    save_figure(fig, path)


# README's and caffe_models/README.md's tables (tools/docs.py renders them from this JSON).
def _spec_max_iter(net: str) -> int:
    from posenet_euler.paper.experiment import model_spec as _spec
    return read_solver_param(_spec(net).solver).max_iter


def _dur(seconds: float) -> str:
    if seconds >= 3600:
        return f"about {seconds / 3600:.0f} h" + (f" ({seconds / 86400:.1f} days)"
                                                  if seconds >= 86400 else "")
    return f"about {seconds / 60:.1f} min"


def cost_md(doc: dict) -> str:
    """Training cost per model: s / iteration, 1,000 iterations, its max_iter."""
    from posenet_euler.results import provenance_line
    crops = {"posenet_euler": "GoogLeNet, 224 crops", "posenet_quaternion": "GoogLeNet, 224 crops"}
    lines = ["| model | batch | s / iteration | 1,000 iterations | its `max_iter` |",
             "|---|---:|---:|---:|---|"]
    for net, c in doc["costs"].items():
        s, n = c["seconds_per_iteration"], _spec_max_iter(net)
        k = f"{s * 1000 / 3600:.1f} h" if s * 1000 >= 3600 else f"{s * 1000:.0f} s"
        lines.append(f"| `{net}` ({crops.get(net, '64×64 crops')}) | {c['batch']} | {s:g} | {k} | "
                     f"{n:,}: {_dur(s * n)} |")
    return "\n".join(lines) + "\n\n" + provenance_line(doc["meta"]) + "\n"


def divergence_md(doc: dict) -> str:
    """Each paper net x each solver: the loss at iterations 0/10/100/300, where it diverged."""
    from posenet_euler.results import provenance_line
    names = {"posenet_euler": "PoseNet-Euler", "posenet_quaternion": "quaternion, β = 500"}
    kinds = {"solver": "(AdaGrad)", "solver_sgd": "(SGD)", "solver_sgd_clip": ""}
    lines = ["| net | solver | loss @0 | @10 | @100 | @300 | diverged at |",
             "|---|---|---|---|---|---|---|"]
    for key, r in doc["readings"].items():
        net, solver = key.split("/")
        losses, div = r["losses"], r.get("diverged_at")
        at = [("—" if div is not None and i >= div or i >= len(losses) else
               f"{losses[i]:,.0f}" if losses[i] >= 1000 else f"{losses[i]:.4g}")
              for i in (0, 10, 100, 300)]
        where = "—" if div is None else f"**{div}** (largest finite loss {r['max_loss']:.3g})"
        lines.append(f"| {names.get(net, net)} | `{solver}.prototxt` {kinds.get(solver, '')} | "
                     + " | ".join(at) + f" | {where} |")
    return "\n".join(lines) + "\n\n" + provenance_line(doc["meta"]) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", default="readings,costs",
                   help="readings, costs, both (default), or report (only rewrite the .md and "
                        ".png from the .json)")
    p.add_argument("--nets", default=",".join(PAPER_NETS))
    p.add_argument("--solvers", default=",".join(SOLVERS),
                   help="solver file names in caffe_models/<net>/ (a missing one is skipped)")
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--batch", type=int, default=8, help="TRAIN batch of the readings")
    p.add_argument("--cost-iterations", type=int, default=3)
    p.add_argument("--cost-nets", default=",".join(PAPER_NETS + SMALL_NETS))
    p.add_argument("--scene", default="synthetic")
    p.add_argument("--data", type=Path, default=Path("data"))
    p.add_argument("--seed", type=int, default=None, help="default: the solver file's random_seed")
    p.add_argument("--out", type=Path, default=OUT, help="output prefix (.json, .md, .png)")
    args = p.parse_args(argv)
    args.nets, args.solvers = args.nets.split(","), args.solvers.split(",")
    args.cost_nets = args.cost_nets.split(",")
    parts = set(args.parts.split(","))
    from posenet_euler.results import Provenance, command_line
    prov = Provenance(command_line("python", ["experiments/solver_readings.py",
                                              *(sys.argv[1:] if argv is None else argv)]),
                      {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()})
    json_path = args.out.with_suffix(".json")
    doc = json.loads(json_path.read_text()) if json_path.is_file() else {}
    now = _dt.datetime.now().isoformat(timespec="seconds")
    machine = {"date": now, "threads": torch.get_num_threads(), "cpu": cpu_name(),
               "python": sys.version.split()[0], "torch": torch.__version__}
    args.out.parent.mkdir(parents=True, exist_ok=True)

    def save():
        atomic_write(json_path, json.dumps(doc, indent=1) + "\n")

    if parts & {"readings", "costs"}:
        args.out.with_suffix(".log").write_text("")   # this run's log (not kept in git)
        log_file = log.add_file(args.out.with_suffix(".log"))
        log.set_stream(open(os.devnull, "w"))
        if "readings" in parts:
            t = time.perf_counter()
            doc["config"] = {**machine, "scene": args.scene, "batch": args.batch,
                             "iterations": args.iterations, "seed": args.seed}
            doc["readings"] = {}
            run_readings(args, doc["readings"], save)
            doc["config"]["wall_s"] = round(time.perf_counter() - t, 1)
        if "costs" in parts:
            t = time.perf_counter()
            doc["costs_config"] = {**machine, "scene": args.scene}
            doc["costs"] = {}
            run_costs(args, doc["costs"], save)
            doc["costs_config"]["wall_s"] = round(time.perf_counter() - t, 1)
        log.remove_file(log_file)
        doc["meta"] = prov.meta()
        save()
    atomic_write(args.out.with_suffix(".md"), markdown(doc))
    plot(doc, args.out.with_suffix(".png"))
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
