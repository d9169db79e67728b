"""The paper's Table 1 beside our results, as a Markdown table.

The paper's numbers come from ``caffe_models/paper_table1.csv`` (kept as printed, text not floats);
ours from ``runs/<scene>/<model>/summary.json`` written by ``posenet-euler eval`` / ``run``. Each
row names the model, its iterations and its data (real or synthetic: the summary's ``run`` entry,
else the folder's run.json; the data kind is re-read from the run's LMDB manifest and scene
folder, :func:`.run_folder.lmdb_data_kind`, never from a folder's name: "real", "synthetic" or
"unknown"). Only the paper's own nets trained on real data are compared with the paper: ``posenet_quaternion`` with its PoseNet column, ``posenet_euler`` with its Euler column
("Our method"), with the differences; the small nets, any net trained on synthetic data,
``mean_pose_baseline`` and any other folder get rows of their own without paper numbers or Δ.
Scenes in runs/ that the paper does not have (e.g. synthetic) come after the paper's eight.
A compared run short of its solver's ``max_iter`` (caffe_models/<model>/solver.prototxt) or
evaluated on fewer frames than the paper's test split is marked ``partial: 8 of 30,000
iterations, 20 of 2,000 frames`` and gets no Δ.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

from .. import log
from ..errors import ConfigError

PAPER_CSV = Path(__file__).resolve().parents[2] / "caffe_models" / "paper_table1.csv"
METHODS = (("posenet_quaternion", "posenet", "PoseNet (quaternion)"),
           ("posenet_euler", "euler", "Euler"))
# Rows that are not the paper's experiment: their own label, never a paper number or a Δ.
OTHER_LABELS = {"posenet_euler_small": "Euler loss, small net (not the paper's)",
                "posenet_quaternion_small": "quaternion loss, small net (not the paper's)"}
BASELINE = "mean_pose_baseline"
NO_DATA = "no data"
DASH = "—"
_STATS = ("median", "mean")


@dataclass
class PaperRow:
    scene: str
    folder: str
    train_frames: str
    test_frames: str
    values: dict[str, str]          # e.g. "posenet_median_pos_m" -> "0.32", as printed

    @property
    def leaf(self) -> str:
        return self.folder.rstrip("/").split("/")[-1]

    def cell(self, method: str, stat: str) -> str:
        return (f"{self.values[f'{method}_{stat}_pos_m']} m, "
                f"{self.values[f'{method}_{stat}_ori_deg']}°")

    def number(self, method: str, stat: str) -> tuple[float, float]:
        return (float(self.values[f"{method}_{stat}_pos_m"]),
                float(self.values[f"{method}_{stat}_ori_deg"]))


@dataclass
class Run:
    name: str                       # model folder name
    summary: dict | None = None
    problem: str | None = None      # why the summary is unusable
    label: str | None = None        # the Method column, when not the folder's name
    model: str | None = None        # the caffe_models/ model it trained
    iterations: int | None = None
    data: str | None = None         # "real" or "synthetic"

    @property
    def trained(self) -> str:
        its = f"{self.iterations} it." if self.iterations else None
        return ", ".join(x for x in (its, self.data) if x) or DASH


@dataclass
class Paper:
    rows: list[PaperRow]
    notes: list[str] = field(default_factory=list)
    source: str = ""


def load_paper(path=None) -> Paper:
    path = Path(path or PAPER_CSV)
    text = path.read_text(encoding="utf-8").splitlines()
    notes, source = [], ""
    for line in text:
        if line.startswith("#"):
            body = line.lstrip("#").strip()
            if body.lower().startswith("note:"):
                notes.append(body[5:].strip())
            elif body.lower().startswith("source:") and not source:
                source = body[7:].strip()
    rows = []
    for r in csv.DictReader(line for line in text if line.strip() and not line.startswith("#")):
        values = {k: v for k, v in r.items() if k.startswith(("posenet_", "euler_"))}
        rows.append(PaperRow(r["scene"], r["folder"], r["train_frames"], r["test_frames"], values))
    return Paper(rows, notes, source)


def method_of(model_dir: str) -> str | None:
    """The paper column a model folder (``<model>[-<tag>]``) is compared with: only the paper's
    own two nets; None for the small nets and anything else."""
    model = model_dir.split("-", 1)[0]
    for prefix, method, _ in METHODS:
        if model == prefix:
            return method
    return None


def _describe(run: Run, folder: Path) -> None:
    """Model, iterations and data of a run: its summary's 'run' entry, else its run.json."""
    info = dict((run.summary or {}).get("run") or {})
    if not info:
        try:
            meta = json.loads((folder / "run.json").read_text())
            info = {"model": meta.get("model"), "iterations": meta.get("max_iter"),
                    "data": meta.get("data")}
        except (OSError, ValueError):
            pass
    run.model = info.get("model") or run.name.split("-", 1)[0]
    run.iterations = info.get("iterations")
    run.data = info.get("data") or "unknown"
    try:
        lmdb = json.loads((folder / "run.json").read_text()).get("lmdb")
    except (OSError, ValueError, AttributeError):
        lmdb = None
    if lmdb:                      # what the LMDB's manifest and scene folder say, today
        from .run_folder import lmdb_data_kind
        run.data = lmdb_data_kind(lmdb)


def shipped_max_iter(model: str | None) -> int | None:
    """``max_iter`` of caffe_models/<model>/solver.prototxt (None for a model not shipped)."""
    from ..caffe.io import read_solver_param
    from .experiment import model_spec
    try:
        return int(read_solver_param(model_spec(model).solver).max_iter)
    except Exception:  # noqa: BLE001 - not one of caffe_models/: nothing to compare with
        return None


def partial(run: Run, paper: PaperRow | None) -> str | None:
    """'partial: 8 of 30,000 iterations, 20 of 2,000 frames' for a run shorter than its solver's
    max_iter or evaluated on fewer frames than the paper's test split; None when complete."""
    parts = []
    want = shipped_max_iter(run.model)
    if run.iterations is None:
        parts.append("iterations unknown")
    elif want and run.iterations < want:
        parts.append(f"{run.iterations:,} of {want:,} iterations")
    if paper is not None and run.summary is not None:
        n, got = int(paper.test_frames.replace(",", "")), int(run.summary["frames"])
        if got < n:
            parts.append(f"{got:,} of {n:,} frames")
    return "partial: " + ", ".join(parts) if parts else None


def comparable(run: Run) -> str | None:
    """The paper method a run is compared with, or None: the paper's nets on real data only."""
    method = method_of(run.model or run.name)
    return method if method and run.data == "real" else None


def _read_summary(path: Path) -> Run:
    run = Run(path.parent.name)
    try:
        s = json.loads(path.read_text())
        keys = ("frames", "median_position_m", "median_orientation_deg", "mean_position_m",
                "mean_orientation_deg")
        missing = [k for k in keys if not isinstance(s.get(k), (int, float))]
        if missing:
            run.problem = f"summary.json lacks {', '.join(missing)}"
        else:
            run.summary = s
    except (OSError, ValueError) as exc:
        run.problem = f"unreadable summary.json ({exc.__class__.__name__})"
    if run.problem:
        log.warning(f"{path}: {run.problem}")
    _describe(run, path.parent)
    return run


def scan_runs(runs) -> dict[str, list[Run]]:
    """scene folder name -> its model folders that hold a summary.json (sorted by name)."""
    runs = Path(runs)
    found: dict[str, list[Run]] = {}
    if not runs.is_dir():
        return found
    for scene in sorted(p for p in runs.iterdir() if p.is_dir()):
        items = [_read_summary(m / "summary.json") for m in sorted(scene.iterdir())
                 if m.is_dir() and (m / "summary.json").is_file()]
        if items:
            found[scene.name] = items
    return found


def _ours(run: Run | None, stat: str) -> str:
    if run is None:
        return NO_DATA
    if run.summary is None:
        return run.problem or NO_DATA
    s = run.summary
    return f"{s[f'{stat}_position_m']:.4f} m, {s[f'{stat}_orientation_deg']:.4f}°"


def _delta(run: Run | None, paper: PaperRow | None, method: str | None, stat: str) -> str:
    if run is None or run.summary is None or paper is None or method is None:
        return DASH
    if partial(run, paper):
        return f"{DASH} (partial)"
    p, o = paper.number(method, stat)
    s = run.summary
    return (f"{s[f'{stat}_position_m'] - p:+.4f} m, "
            f"{s[f'{stat}_orientation_deg'] - o:+.4f}°")


def _row(scene: str, label: str, paper: PaperRow | None, method: str | None, run: Run | None
         ) -> list[str]:
    frames_p = paper.test_frames if paper else DASH
    frames_o = str(run.summary["frames"]) if run and run.summary else NO_DATA
    short = partial(run, paper) if (run and paper and method) else None
    trained = f"{short}; {run.data}" if short else (run.trained if run else DASH)
    cells = [scene, label, run.name if run else DASH, trained, f"{frames_p} / {frames_o}"]
    for stat in _STATS:
        cells += [paper.cell(method, stat) if (paper and method) else DASH, _ours(run, stat),
                  _delta(run, paper, method, stat)]
    return cells


def _scene_rows(scene: str, paper: PaperRow | None, runs: list[Run]) -> list[list[str]]:
    rows = []
    for prefix, method, label in METHODS:
        mine = [r for r in runs if comparable(r) == method]
        for run in mine or ([None] if paper else []):
            rows.append(_row(scene, label, paper, method, run))
    for run in runs:
        if comparable(run) is None:
            if run.label:
                label = run.label
            elif run.name == BASELINE:
                label = "mean-pose baseline"
            elif method_of(run.model or run.name):
                label = dict((m, l) for _, m, l in METHODS)[method_of(run.model or run.name)] \
                    + f" ({run.data or 'unknown'} data, not the paper's)"
            else:
                label = OTHER_LABELS.get(run.model or "", run.name)
            rows.append(_row(scene, label, None, None, run))
    return rows


HEADER = ["Scene", "Method", "Run", "Trained (iterations, data)", "Test frames (paper / ours)",
          "Median, paper", "Median, ours",
          "Δ median (ours − paper)", "Mean, paper", "Mean, ours", "Δ mean (ours − paper)"]


def table_rows(runs, paper: Paper | None = None) -> dict:
    """The table's parts: ``title``, ``header``, ``rows`` (lists of cells) and ``notes``."""
    if not Path(runs).is_dir():
        raise ConfigError(f"{runs}: no such runs folder (make train writes runs/<scene>/<model>/; "
                          f"--runs names another)")
    paper = paper or load_paper()
    found = scan_runs(runs)
    from .real_baselines import JSON_NAME, table1_rows      # <runs>/real_baselines.json's rows
    for scene, items in table1_rows(runs).items():
        found.setdefault(scene, []).extend(
            Run(JSON_NAME, s, label=lab, data="real poses") for lab, s in items)
    lower = {k.lower(): k for k in found}
    rows, used = [], set()
    for pr in paper.rows:
        key = pr.leaf if pr.leaf in found else lower.get(pr.leaf.lower())
        if key:
            used.add(key)
        rows += _scene_rows(pr.scene, pr, found.get(key, []) if key else [])
    for name in sorted(set(found) - used):
        rows += _scene_rows(name, None, found[name])
    notes = ["Only the paper's nets trained on real data stand beside the paper's numbers; the "
             "small nets and synthetic or unknown data are rows of their own, without paper "
             "numbers or Δ. A run short of its solver's max_iter or of the test split's frames "
             "is marked partial, without Δ."]
    if paper.source:
        notes.append(f"Paper numbers: {paper.source}, as printed.")
    notes += [f"Note: {n}" for n in paper.notes]
    return {"title": f"Table 1 of Fang & Hu beside our runs in {Path(runs)}/ "
                     f"(errors in metres and degrees; Δ = ours − paper).",
            "header": HEADER, "rows": rows, "notes": notes}


def format_table(t: dict) -> str:
    out = [t["title"], "", "| " + " | ".join(t["header"]) + " |",
           "|" + "|".join("---" for _ in t["header"]) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in t["rows"]]
    out += ["", t["notes"][0]] + ([""] + t["notes"][1:] if len(t["notes"]) > 1 else [])
    return "\n".join(out) + "\n"


def build_table(runs, paper: Paper | None = None) -> str:
    return format_table(table_rows(runs, paper))


def table1_md(res: dict) -> str:
    """README's Table 1 from ``experiments/table1/results.json`` (``make table1``; tools/docs.py)."""
    from ..results import provenance_line
    return format_table(res["table"]) + "\n" + provenance_line(res["meta"]) + "\n"


__all__ = ["PAPER_CSV", "Paper", "PaperRow", "Run", "load_paper", "scan_runs", "build_table",
           "method_of", "comparable", "table_rows", "format_table", "table1_md", "partial"]
