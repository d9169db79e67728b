"""The proxy as a study: every cell of the Table 1 proxy over seeds, two solvers and newer losses.

A *cell* is (scene, method, solver, seed); its record in the ledger (``results.json``, one record
per cell: median and mean position and orientation errors, iterations, solver, seed, wall time,
commit) says it is complete, so a re-run skips it (:func:`run_study`). The renders are fixed per
scene (:func:`posenet_euler.paper.proxy.render.prepare_scene`); the seed is the solver's
``random_seed``, which sets the initialisation, the crops and the data order (the TRAIN Data
layer's ``rand_skip``: Caffe's seed-dependent start offset into the LMDB, :mod:`.train`).

Methods (:data:`METHODS`): the paper's two losses (Euler ZYX, w1 = w2 = 1; PoseNet's quaternion
loss, β 500), the Euler net with YZX labels on the scene most exposed to gimbal lock (Office), and
the losses after the paper: learned loss weighting (Kendall & Cipolla 2017) on both and the 6-D
rotation representation (Zhou et al. 2019). Solvers (:data:`SOLVERS`): the small nets' own Adam
and the paper's family, AdaGrad as caffe_models/posenet_euler/solver.prototxt ships it but at
lr 1e-2 (the shipped lr 1e-3 does not train the small nets in 1500 iterations; see SOLVERS).
``family="paper"`` runs the same cells with the paper's GoogLeNet nets (their own AdaGrad).

Order (:func:`plan`): the most important answers first. Stage 1 is Office with ZYX, YZX and the
quaternion, stage 2 Euler and quaternion on the other scenes, stage 3 the same under AdaGrad,
stages 4-5 the newer losses under each solver; inside a stage seed 0 of every cell comes first,
so a stopped study has a 1-seed table before it has three seeds of anything.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ... import log
from ...errors import ConfigError, UsageError

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
LOCK_SCENE = "office"           # the one scene with ZYX gimbal-lock exposure (15.5 % of test)
BETA = 500.0


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    small: str | None                  # model folder of caffe_models/ (small nets)
    paper: str | None                  # the paper's GoogLeNet net, None where there is none
    euler_seq: str = "ZYX"
    beta: float | None = None          # set_loss_weights(orientation=beta) when not None
    scenes: tuple[str, ...] | None = None   # None: every scene
    newer: bool = False                # a loss after the paper (stages 4-5)


METHODS = {m.key: m for m in (
    Method("euler", "Euler ZYX", "posenet_euler_small", "posenet_euler"),
    Method("euler_yzx", "Euler YZX", "posenet_euler_small", "posenet_euler", euler_seq="YZX",
           scenes=(LOCK_SCENE,)),
    Method("quaternion", "quaternion β 500", "posenet_quaternion_small", "posenet_quaternion",
           beta=BETA),
    Method("quaternion_learned", "quaternion, learned weighting",
           "posenet_quaternion_learned_small", None, newer=True),
    Method("euler_learned", "Euler ZYX, learned weighting", "posenet_euler_learned_small", None,
           newer=True),
    Method("rot6d", "6-D (Gram–Schmidt)", "posenet_6d_small", None, newer=True),
)}
# The small nets' own Adam, and AdaGrad at the nearest setting that trains them at the study's
# 1500 iterations: AdaGrad as the paper ships it (lr 1e-3, weight_decay 0.5) leaves Office's
# position at 2.96 m (Euler) and 1.76 m (quaternion) against Adam's 1.11 and 0.56 m; of lr 1e-3,
# 1e-2, 3e-2 (weight_decay 0.5) and 1e-2 with weight_decay 1e-4 (Office, seed 0; ledgers in
# experiments/proxy_study/adagrad_probe*), lr 1e-2 with the shipped weight_decay has the lowest
# position error of both nets (2.18 m, 0.89 m). "adagrad" (as shipped) stays a named solver.
SOLVERS = ("adam", "adagrad-lr0.01")
PAPER_METHODS = ("euler", "euler_yzx", "quaternion")


@dataclass(frozen=True)
class Cell:
    scene: str
    method: str
    solver: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.scene}/{self.method}/{self.solver}/s{self.seed}"


_NUM = r"[0-9.]+(?:[eE][+-]?[0-9]+)?"
_VARIANT = re.compile(rf"^adagrad((?:-(?:lr|wd){_NUM})*)$")


def solver_overrides(name: str) -> dict:
    """{"lr": …, "wd": …} of a solver name: ``adam``, ``adagrad`` (as the paper ships it: {}) or
    ``adagrad-lr0.01``, ``adagrad-lr0.01-wd0.0001`` (AdaGrad with that base_lr / weight_decay)."""
    if name == "adam":
        return {}
    m = _VARIANT.match(name)
    if not m:
        raise UsageError(f"unknown solver '{name}' (solvers: adam, adagrad, or adagrad-lrX[-wdY] "
                         f"for AdaGrad at another base_lr / weight_decay)")
    try:
        return {k: float(v) for k, v in re.findall(rf"-(lr|wd)({_NUM})", m.group(1))}
    except ValueError:
        raise UsageError(f"solver '{name}': not a number in it") from None


def model_of(method: str, family: str) -> str | None:
    m = METHODS[method]
    return m.small if family == "small" else m.paper


def plan(scenes=SCENES, methods=tuple(METHODS), solvers=SOLVERS, seeds=(0, 1, 2),
         family: str = "small") -> list[tuple[str, list[Cell]]]:
    """[(stage name, its cells)] in the order they run (see the module text); a method with no
    model in ``family`` (the newer losses for the paper's nets) has no cells."""
    for m in methods:
        if m not in METHODS:
            raise UsageError(f"unknown method '{m}' (methods: {', '.join(METHODS)})")
    for s in solvers:
        solver_overrides(s)
    bad = [s for s in scenes if s not in SCENES]
    if bad:
        raise UsageError(f"unknown scene(s) {', '.join(bad)} (scenes: {', '.join(SCENES)})")
    if family == "paper":
        methods = [m for m in methods if METHODS[m].paper]

    def cells(scn, meths, solver):
        return [Cell(s, m, solver, seed) for seed in seeds for s in scn for m in meths
                if METHODS[m].scenes is None or s in METHODS[m].scenes]

    old = [m for m in methods if not METHODS[m].newer]
    new = [m for m in methods if METHODS[m].newer]
    first = [s for s in scenes if s == LOCK_SCENE]
    rest = [s for s in scenes if s != LOCK_SCENE]
    stages = []
    for solver in solvers:
        if solver == solvers[0]:
            stages.append((f"{LOCK_SCENE}, {solver}", cells(first, old, solver)))
            stages.append((f"other scenes, {solver}", cells(rest, old, solver)))
        else:
            stages.append((f"all scenes, {solver}", cells(first + rest, old, solver)))
    for solver in solvers:
        stages.append((f"newer losses, {solver}", cells(first + rest, new, solver)))
    return [(name, c) for name, c in stages if c]


# Settings that define a cell's figures: a ledger made with others is another study.
DEFINING = ("family", "every", "iterations", "beta", "render_size", "adagrad")


def load_ledger(path) -> dict:
    """The ledger's records by cell key ({} when there is no file)."""
    from ...results import read_results
    path = Path(path)
    if not path.is_file():
        return {}
    doc = read_results(path)
    return {r["key"]: r for r in doc.get("records", [])}


def check_settings(path, settings: dict) -> None:
    """A ledger made with other defining settings is refused (its cells are not this study's)."""
    from ...results import read_results
    path = Path(path)
    if not path.is_file():
        return
    theirs = read_results(path)["meta"]["settings"]
    diff = [f"{k} {theirs.get(k)!r} there, {settings.get(k)!r} here" for k in DEFINING
            if theirs.get(k) != settings.get(k)]
    if diff:
        raise ConfigError(f"{path}: made with other settings ({'; '.join(diff)}); give another "
                          f"--out, or the same settings to resume it")


def expected_seconds(cell_s: dict, default_s: float, cells: list[Cell]) -> float:
    """Time left for ``cells``: each at the mean wall time of the completed cells of its method
    (``cell_s``: method -> [seconds]), else ``default_s``."""
    total = 0.0
    for c in cells:
        done = cell_s.get(c.method) or [s for v in cell_s.values() for s in v]
        total += sum(done) / len(done) if done else default_s
    return total


def _fmt(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600} h {s % 3600 // 60:02d} min" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


def run_study(stages, *, ledger, settings: dict, provenance, trainer, prepare=None,
              default_cell_s: float = 180.0, stop_after: int | None = None,
              jobs: int = 1) -> dict:
    """Run every cell of ``stages`` without a record in ``ledger``, writing the ledger after each
    (atomically, so a stop loses at most the running cells); returns the final document.

    ``trainer(cell) -> dict`` trains and evaluates one cell (:func:`.train.train_in_process`,
    or a fake in tests); ``prepare(scene)`` renders the scene and builds its LMDBs before its first
    cell (None: nothing to prepare). ``jobs`` cells of a stage run at a time (threads, each
    waiting on its trainer's process). ``stop_after``: at most that many cells this call. The
    ledger is locked for the run (``<ledger>.lock``, :func:`posenet_euler.solver.lock.acquire_ledger`):
    ``make table1-proxy`` and ``make proxy-study`` on one ledger at once is refused, not lost."""
    # Here, not at the top: `posenet-euler --help` and `predict --onnx` import this module for
    # the command's choices, and solver/ imports torch, which an ONNX-only machine has not.
    from ...solver.lock import acquire_ledger, release

    check_settings(ledger, settings)
    Path(ledger).parent.mkdir(parents=True, exist_ok=True)
    held = acquire_ledger(ledger)       # one study per ledger: the second would drop cells
    try:
        return _run(stages, ledger, settings, provenance, trainer, prepare, default_cell_s,
                    stop_after, jobs)
    finally:
        release(held)


def _run(stages, ledger, settings, provenance, trainer, prepare, default_cell_s, stop_after,
         jobs) -> dict:
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from ...results import machine, write_results

    # A cell's figures are its seed's and its CPU's: the float rounding of another CPU's kernels
    # (AVX-512 or AVX2) takes the same seed elsewhere (Office, Euler, adagrad-lr0.01, seed 0:
    # 2.18 m on an Intel Xeon, 2.28 m on an AMD EPYC), so every record names its CPU.
    cpu = machine().get("cpu_model")
    records = load_ledger(ledger)       # read under the lock: what another study added counts
    all_cells = [c for _, cs in stages for c in cs]
    todo = [c for c in all_cells if c.key not in records]
    cell_s: dict[str, list[float]] = {}
    for r in records.values():
        cell_s.setdefault(r["method"], []).append(r["wall_s"])

    def left_s(cells):
        return expected_seconds(cell_s, default_cell_s, cells) / max(1, jobs)

    log.info(f"proxy-study: {len(all_cells)} cells in {len(stages)} stages, "
             f"{len(all_cells) - len(todo)} complete in {ledger}, {len(todo)} to run; expected "
             f"{_fmt(left_s(todo))} ({settings.get('iterations')} iterations a cell, {jobs} at "
             f"a time)")
    prepared: set[str] = set()
    budget = len(todo) if stop_after is None else min(stop_after, len(todo))
    t0 = time.monotonic()

    def timed(cell):
        start = time.monotonic()
        figures = trainer(cell)
        return figures, round(time.monotonic() - start, 1)

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        for i, (name, cells) in enumerate(stages, 1):
            left = [c for c in cells if c.key not in records]
            log.info(f"proxy-study: stage {i}/{len(stages)} ({name}): {len(cells)} cells, "
                     f"{len(cells) - len(left)} complete" + (", skipped" if not left else ""))
            queue, running, done = list(left), {}, 0
            while (queue and budget) or running:
                while queue and budget and len(running) < max(1, jobs):
                    cell = queue.pop(0)
                    budget -= 1
                    if prepare and cell.scene not in prepared:
                        prepare(cell.scene)
                        prepared.add(cell.scene)
                    running[pool.submit(timed, cell)] = cell
                finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in finished:
                    cell = running.pop(fut)
                    figures, wall = fut.result()
                    records[cell.key] = {"key": cell.key, **asdict(cell), **figures,
                                         "wall_s": wall, "cpu_model": cpu}
                    cell_s.setdefault(cell.method, []).append(wall)
                    done += 1
                    write_results(ledger, _document(records, settings), provenance)
                    log.info(f"proxy-study: stage {i}/{len(stages)} ({name}) cell {done}/"
                             f"{len(left)} {cell.key}: {figures['median_position_m']:.3f} m, "
                             f"{figures['median_orientation_deg']:.2f}° in {wall:.0f} s; stage "
                             f"left ~{_fmt(left_s(queue + list(running.values())))}, study left "
                             f"~{_fmt(left_s([c for c in all_cells if c.key not in records]))} "
                             f"({_fmt(time.monotonic() - t0)} so far)")
            if not budget and queue:
                break
    return _document(records, settings)


def _document(records: dict, settings: dict) -> dict:
    order = sorted(records.values(), key=lambda r: (r["scene"], r["method"], r["solver"],
                                                    r["seed"]))
    return {"records": order}


def write_json(path, doc) -> None:
    from ...files import atomic_write
    atomic_write(path, json.dumps(doc, indent=1) + "\n")


PAPER_RENDER = ((341, 256), 1.0)   # 4:3 at the paper LMDBs' 256 rows; the build resizes to 455x256


def study(trainval, *, scenes=SCENES, methods=tuple(METHODS), solvers=SOLVERS, seeds=(0, 1, 2),
          study_seeds: int = 3, iterations: int | None = 1500, every: int = 2,
          family: str = "small", data="data/proxy", runs="runs/proxy_study",
          out="experiments/proxy_study/results.json", adagrad_lr=None, adagrad_wd=None,
          workers: int = 2, threads: int = 1, jobs: int = 1, command=(), make=None,
          trainer=None, default_cell_s: float | None = None) -> dict:
    """``posenet-euler proxy-study``: the cells of ``scenes`` x ``methods`` x ``solvers`` x
    ``seeds`` (:func:`plan`) into the ledger ``out`` (resuming it), each in its own process;
    then the table (``out``'s folder, ``table.md``) and the figure (``proxy_study.png``).
    ``study_seeds``: the seeds a complete cell has (the tables report fewer as missing)."""
    from ...results import Provenance
    from .render import SIZE, RENDER_SCALE, prepare_scene
    from .train import train_in_process

    if family not in ("small", "paper"):
        raise UsageError(f"--model must be 'small' or 'paper', got '{family}'")
    if family == "paper" and "adam" in solvers:
        raise UsageError("the paper's nets ship AdaGrad only: give --solvers adagrad")
    size, scale = (SIZE, RENDER_SCALE) if family == "small" else PAPER_RENDER
    data = Path(data) if family == "small" else Path(str(data) + "_paper")
    stages = plan(scenes, methods, solvers, seeds, family)
    settings = {"family": family, "every": every, "iterations": iterations, "beta": BETA,
                "render_size": list(size), "study_seeds": study_seeds,
                "solvers_all": list(SOLVERS) if family == "small" else ["adagrad"],
                "adagrad": {"lr": adagrad_lr, "weight_decay": adagrad_wd,
                            "as": "caffe_models/posenet_euler/solver.prototxt"},
                "selection": {"scenes": list(scenes), "methods": list(methods),
                              "solvers": list(solvers), "seeds": list(seeds)},
                "data": str(data), "runs": str(runs), "trainval": str(trainval),
                "threads_per_training": threads, "jobs": jobs}
    cfg = {"data": str(data), "runs": str(runs), "iterations": iterations, "family": family,
           "adagrad_lr": adagrad_lr, "adagrad_wd": adagrad_wd, "threads": threads}

    def prepare(scene):
        builds = sorted({(model_of(c.method, family), METHODS[c.method].euler_seq)
                         for _, cs in stages for c in cs if c.scene == scene})
        prepare_scene(scene, trainval, data=data, every=every, workers=workers, builds=builds,
                      size=size, render_scale=scale)

    if default_cell_s is None:
        # Until a cell of this ledger has finished: the small nets at 6 iterations/s (README's
        # proxy run measured 8.6 per process at load 2.35) plus ~30 s of set-up and evaluation;
        # the paper's GoogLeNet at the Makefile's CPU figure, 6.1 s an iteration.
        default_cell_s = (iterations or 2400) / 6.0 + 30 if family == "small" else \
            (iterations or 30000) * 6.1 + 60
    prov = Provenance(list(command), settings, make)
    doc = run_study(stages, ledger=out, settings=settings, provenance=prov,
                    trainer=trainer or (lambda cell: train_in_process(cell, cfg)),
                    prepare=prepare, default_cell_s=default_cell_s, jobs=jobs)
    return doc
