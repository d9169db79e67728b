"""Render the tables of README.md and docs/*.md from committed results files (``make docs``).

A rendered block in a Markdown file is::

    <!-- results: experiments/proxy_study/results.json render: posenet_euler.paper.table1:proxy_md -->
    | … the table, written by this tool …
    <!-- /results -->

``render`` names a function ``f(results: dict) -> str`` (``results`` is the whole file as
``posenet_euler.results.read_results`` returns it, ``meta`` included); its text replaces
whatever stands between the two markers. ``python tools/docs.py`` rewrites the documents,
``python tools/docs.py --check`` exits 1 naming every block that differs, every results file
whose ``meta.make`` no longer matches what that Makefile target runs, and every table of numbers
outside a rendered block that ``ALLOWED`` does not name with a reason (tests/test_docs.py).
"""
from __future__ import annotations

import argparse
import importlib
import re
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from posenet_euler.files import atomic_write  # noqa: E402
from posenet_euler.errors import ConfigError  # noqa: E402
from posenet_euler.results import read_results  # noqa: E402

BLOCK = re.compile(r"(?P<open><!-- results: (?P<path>\S+) render: (?P<func>[\w.]+:\w+) -->\n)"
                   r"(?P<body>.*?)(?P<close><!-- /results -->)", re.S)


def documents(root: Path = REPO) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md")),
            *sorted(p for p in root.glob("experiments/**/*.md") if p.name != "table.md"),
            root / "caffe_models" / "README.md"]     # table.md: proxy-study's own output


def render_block(path: str, func: str, root: Path = REPO) -> str:
    module, name = func.split(":")
    text = getattr(importlib.import_module(module), name)(read_results(root / path))
    return text if text.endswith("\n") else text + "\n"


def render_text(text: str, root: Path = REPO, problems: list | None = None
                ) -> tuple[str, list[str]]:
    """(the text with every block rendered, the blocks whose text changed). With ``problems``,
    a block whose results file cannot be read stays as it is and the reason is appended."""
    changed: list[str] = []

    def sub(m: re.Match) -> str:
        try:
            body = render_block(m["path"], m["func"], root)
        except ConfigError as exc:
            if problems is None:
                raise
            problems.append(str(exc))
            return m[0]
        if body != m["body"]:
            changed.append(f"{m['path']} ({m['func']})")
        return m["open"] + body + m["close"]

    return BLOCK.sub(sub, text), changed


# Tables with digits outside rendered blocks, each with why it is not a results file's (matched
# by the start of the table's header line). Everything else with a digit in a body cell fails.
ALLOWED = {
    ("README.md", "| command | what it does |"):
        "command reference: what each command does and sample lines it prints",
    ("README.md", "| what | measured (max"):
        "tolerances that tests/test_*_golden.py assert against Caffe's outputs on every run",
    ("README.md", "| when… | you get |"):
        "behaviour on bad input, each row asserted by the test it names (owned by robust/safety)",
    ("README.md", "| full PoseNet-Euler GoogLeNet"): "Benchmarks: bench/results.json (owned by perf)",
    ("README.md", "| also in the same run |"): "Benchmarks: bench/results.json (owned by perf)",
    ("README.md", "| data pipeline (batch 64"): "Benchmarks: bench/results.json (owned by perf)",
    ("README.md", "| scene | ZYX lock (test) | paper PoseNet"): "Table 1 proxy (owned by study)",
    ("README.md", "| scene | paper PoseNet | paper Euler | proxy"): "Table 1 proxy (owned by study)",
    ("README.md", "| Euler net's labels |"): "Table 1 proxy (owned by study)",
    ("docs/benchmarks.md", "|"): "bench/results.json (owned by perf)",
    ("experiments/solver_readings.md", "|"):
        "written by experiments/solver_readings.py from solver_readings.json beside it",
    ("docs/median_vs_mean.md", "| # | 1 | 2 |"): "a worked example of ten made-up errors",
    ("caffe_models/README.md", "| folder | what | input |"): "the shipped models' settings",
    ("caffe_models/README.md", "| | `solver.prototxt`"): "the shipped solvers' settings",
    ("caffe_models/README.md", "| scene | β here |"): "the β each scene is given (the Makefile's table)",
}
TABLE_LINE = re.compile(r"^\s*\|")
CODE = re.compile(r"`[^`]*`")


def tables(text: str):
    """(line number, header line, body lines) of every Markdown table outside rendered blocks."""
    text = BLOCK.sub(lambda m: m["open"] + "\n" * m["body"].count("\n") + m["close"], text)
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        if TABLE_LINE.match(lines[i]) and i + 1 < len(lines) and re.match(r"^\s*\|[\s:|-]+\|\s*$", lines[i + 1]):
            j = i + 2
            while j < len(lines) and TABLE_LINE.match(lines[j]):
                j += 1
            out.append((i + 1, lines[i], lines[i + 2:j]))
            i = j
        else:
            i += 1
    return out


def unbacked_tables(doc: Path, root: Path = REPO) -> list[str]:
    """Tables of ``doc`` with a digit in a body cell (code spans aside) that are neither a
    rendered block nor in ``ALLOWED``."""
    rel = doc.relative_to(root).as_posix()
    bad = []
    for line, head, body in tables(doc.read_text()):
        if any(rel == d and head.strip().startswith(h) for d, h in ALLOWED):
            continue
        if any(re.search(r"\d", CODE.sub("", row)) for row in body):
            bad.append(f"{rel}:{line}: a table of numbers outside a rendered block: {head[:60]}")
    return bad


def results_files(root: Path = REPO) -> list[str]:
    """Every results file that a document renders from."""
    found = []
    for doc in documents(root):
        if doc.is_file():
            found += [m["path"] for m in BLOCK.finditer(doc.read_text()) if m["path"] not in found]
    return found


def make_command(target: str, variables: dict, root: Path = REPO) -> list[str]:
    """The command that ``make TARGET VARS…`` runs today (``make -n``; the venv and the synthetic
    scene taken as made): ``posenet-euler`` and its arguments after ``-m posenet_euler``, or
    ``python`` and a script's path and arguments (``make bench``)."""
    out = subprocess.run(["make", "-n", "-s", "-o", ".venv/.installed", "-o", "synth",
                          "--no-print-directory", target,
                          *(f"{k}={v}" for k, v in variables.items())],
                         cwd=root, capture_output=True, text=True, timeout=60)
    script = out.stdout.replace("\\\n", " ")
    for line in script.splitlines():
        words = shlex.split(line)
        if "posenet_euler" in words and "-m" in words:
            return ["posenet-euler", *words[words.index("posenet_euler") + 1:]]
        if words and re.fullmatch(r"(.*/)?python3?", words[0]):     # a script: bench/run.py
            return ["python", *words[1:]]
    raise ValueError(f"make -n {target} runs no posenet-euler command:\n{out.stdout}{out.stderr}")


def stale_commands(root: Path = REPO, skip_missing: bool = False) -> list[str]:
    """Results files whose ``meta.command`` is not what their ``meta.make`` target runs today."""
    bad = []
    for path in results_files(root):
        if skip_missing and not (root / path).is_file():
            continue
        meta = read_results(root / path)["meta"]
        make = meta.get("make")
        if not make:
            continue
        today = make_command(make["target"], make.get("vars") or {}, root)
        if today != meta["command"]:
            bad.append(f"{path}: made by {shlex.join(meta['command'])}; "
                       f"make {make['target']} runs {shlex.join(today)} today")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a block differs")
    args = ap.parse_args(argv)
    stale, unreadable = [], []
    for doc in documents():
        if not doc.is_file():
            continue
        text = doc.read_text()
        new, changed = render_text(text, problems=unreadable)
        stale += [f"{doc.relative_to(REPO)}: {c}" for c in changed]
        if changed and not args.check:
            atomic_write(doc, new, what="document")
    for line in stale:
        print(("differs from its results file: " if args.check else "rendered ") + line)
    problems = unreadable + stale_commands(skip_missing=True) + [b for d in documents() if d.is_file() for b in unbacked_tables(d)]
    for line in problems:
        print(line)
    return 1 if (stale and args.check) or problems else 0


if __name__ == "__main__":
    sys.exit(main())
