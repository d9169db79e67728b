"""One cell of the proxy study (:mod:`.study`): its run folder, solver, training, evaluation.

:func:`train_cell` writes the run folder with :func:`posenet_euler.paper.experiment.prepare`
(the scene's LMDB, β, the seed as the solver's ``random_seed``), then edits it for the cell:

* the solver: ``adam`` is the model's shipped solver (the small nets' Adam, its multistep
  schedule scaled to the iterations, :func:`.render.scale_schedule`); ``adagrad`` takes type,
  base_lr, lr policy and weight_decay from caffe_models/posenet_euler/solver.prototxt (PoseNet's
  AdaGrad: lr 1e-3 constant, weight_decay 0.5), or the override the study states
  (``adagrad_lr`` / ``adagrad_wd``);
* the data order: the TRAIN Data layer's ``rand_skip`` is the training set's size, so each seed
  starts the LMDB's fixed order at its own offset (Caffe's ``DataParameter.rand_skip``; the offset
  is drawn from the seed, :mod:`posenet_euler.layers.data`).

Each cell trains in its own process (:func:`train_in_process`): one torch thread (two trainings
sharing two cores with two threads each fell from 5.3 to 0.8 iterations/s, OpenMP's spin-waits:
README's proxy section), a fresh import of the package, and the memory back after it.
"""
from __future__ import annotations

from pathlib import Path

from google.protobuf import text_format

from ...errors import ConfigError

PAPER_SOLVER = "posenet_euler"          # the model folder whose solver.prototxt is the paper's


def adagrad_solver(sp, lr: float | None = None, wd: float | None = None):
    """Make SolverParameter ``sp`` the paper's AdaGrad (caffe_models/posenet_euler/
    solver.prototxt), keeping its net, iterations, tests and snapshots; ``lr`` / ``wd`` override
    base_lr / weight_decay."""
    from ...caffe.io import read_solver_param
    from ..experiment import model_spec

    paper = read_solver_param(model_spec(PAPER_SOLVER).solver)
    for f in ("momentum", "momentum2", "stepvalue", "stepsize", "gamma", "delta", "type",
              "solver_type"):
        sp.ClearField(f)
    sp.type = paper.type
    sp.base_lr = paper.base_lr if lr is None else float(lr)
    sp.lr_policy = paper.lr_policy
    sp.gamma = paper.gamma
    sp.stepsize = paper.stepsize
    sp.weight_decay = paper.weight_decay if wd is None else float(wd)
    if paper.HasField("delta"):
        sp.delta = paper.delta
    return sp


def seed_data_order(train_val, n_train: int) -> None:
    """Set ``rand_skip`` of the TRAIN Data layer(s) of ``train_val`` (a prototxt file) to
    ``n_train``."""
    from ...caffe.io import read_net_param
    from ...files import atomic_write

    net = read_net_param(train_val)
    hit = 0
    for lp in net.layer:
        if lp.type == "Data" and any(r.phase == 0 for r in lp.include):
            lp.data_param.rand_skip = int(n_train)
            hit += 1
    if not hit:
        raise ConfigError(f"{train_val}: no TRAIN Data layer to seed the data order of")
    atomic_write(train_val, text_format.MessageToString(net))


def train_cell(cell, cfg: dict) -> dict:
    """Train and evaluate ``cell`` (:class:`.study.Cell`) with the study's ``cfg`` (data,
    runs, iterations, family, adagrad_lr, adagrad_wd, threads); returns its record's figures."""
    from ... import log
    from ...caffe.io import read_solver_param
    from ...data.lmdb_reader import LmdbReader
    from ...files import atomic_write
    from .. import experiment
    from .render import scale_schedule
    from .study import METHODS, model_of, solver_overrides

    if cfg.get("threads"):
        import torch
        torch.set_num_threads(int(cfg["threads"]))
    method = METHODS[cell.method]
    model = model_of(cell.method, cfg["family"])
    if model is None:
        raise ConfigError(f"method '{cell.method}' has no {cfg['family']} model")
    spec = experiment.model_spec(model)
    shipped = read_solver_param(spec.solver)
    if cell.solver == "adam" and shipped.type != "Adam":  # the paper's nets ship AdaGrad
        raise ConfigError(f"model '{model}' ships {shipped.type}, not Adam: its study cells use "
                          f"solver 'adagrad'")
    tag = f"{cell.method}-{cell.solver}-s{cell.seed}"
    r = experiment.prepare(cell.scene, model, runs=cfg["runs"], data=cfg["data"], tag=tag,
                           iterations=cfg.get("iterations"), orientation_weight=method.beta,
                           seed=cell.seed, workers=1, euler_seq=method.euler_seq)
    sp = read_solver_param(r.solver)
    over = solver_overrides(cell.solver)
    lr, wd = over.get("lr", cfg.get("adagrad_lr")), over.get("wd", cfg.get("adagrad_wd"))
    if cell.solver == "adam":
        scale_schedule(r.solver, spec.solver)
    elif shipped.type != "AdaGrad" or lr is not None or wd is not None:
        adagrad_solver(sp, lr, wd)
        atomic_write(r.solver, text_format.MessageToString(sp))
    with LmdbReader(r.lmdb / "train_lmdb") as rd:
        n_train = len(rd)
    seed_data_order(r.folder / "train_val.prototxt", n_train)
    weights = experiment.train(r)
    s = experiment.evaluate_run(r, weights, plots=False)
    sp = read_solver_param(r.solver)
    log.info(f"proxy-study {cell.key}: {s['median_position_m']:.3f} m, "
             f"{s['median_orientation_deg']:.2f}° ({r.folder})")
    return {"model": model, "euler_seq": method.euler_seq, "beta": method.beta,
            "iterations": int(sp.max_iter), "solver_type": sp.type, "base_lr": sp.base_lr,
            "weight_decay": sp.weight_decay, "test_frames": int(s["frames"]),
            **{k: float(s[k]) for k in ("median_position_m", "median_orientation_deg",
                                        "mean_position_m", "mean_orientation_deg")},
            "run": str(r.folder)}


def train_in_process(cell, cfg: dict) -> dict:
    """:func:`train_cell` in a fresh spawned process (see the module text) that dies with the
    study: a ``kill`` (SIGTERM) of the study loses its running cells, nothing else."""
    from concurrent.futures.process import BrokenProcessPool

    from ...errors import SolverError
    from ...processes import run_in_fresh_process

    try:
        return run_in_fresh_process(train_cell, cell, cfg)
    except BrokenProcessPool:
        raise SolverError(f"proxy-study {cell.key}: the cell's process died before it finished "
                          f"(killed, or out of memory); the ledger keeps every cell before it, "
                          f"and a re-run starts this one again") from None


def loss_curves(records: list[dict], out) -> Path | None:
    """A PNG of the training loss against iteration, from each record's ``train.log``, one line
    per record (labelled scene/method/solver/seed); None when no log is there."""
    from ...plots import new_figure, parse_training_log, save_figure

    curves = []
    for r in records:
        logf = Path(r["run"]) / "train.log"
        if logf.is_file():
            tl = parse_training_log(logf)
            if tl.iterations:
                curves.append((r["key"], tl.iterations, tl.loss))
    if not curves:
        return None
    fig, axes = new_figure(size=(7.5, 4.2))
    ax = axes[0][0]
    for label, it, loss in curves:
        ax.plot(it, loss, label=label, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("training loss (weighted sum, log)")
    ax.set_title("the small nets' training loss under each solver")
    ax.legend(fontsize=7)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, out)
