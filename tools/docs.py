"""Render the tables of README.md and docs/*.md from committed results files (``make docs``).

A rendered block in a Markdown file is::

    <!-- results: experiments/proxy_study/results.json render: posenet_euler.paper.table1:proxy_md -->
    | … the table, written by this tool …
    <!-- /results -->

``render`` names a function ``f(results: dict) -> str`` (``results`` is the whole file as
``posenet_euler.results.read_results`` returns it, ``meta`` included); its text replaces
whatever stands between the two markers. ``python tools/docs.py`` rewrites the documents,
``python tools/docs.py --check`` exits 1 naming every block that differs (tests/test_docs.py).
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from posenet_euler.files import atomic_write  # noqa: E402
from posenet_euler.results import read_results  # noqa: E402

BLOCK = re.compile(r"(?P<open><!-- results: (?P<path>\S+) render: (?P<func>[\w.]+:\w+) -->\n)"
                   r"(?P<body>.*?)(?P<close><!-- /results -->)", re.S)


def documents(root: Path = REPO) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md")),
            *sorted(root.glob("experiments/**/*.md")), root / "caffe_models" / "README.md"]


def render_block(path: str, func: str, root: Path = REPO) -> str:
    module, name = func.split(":")
    text = getattr(importlib.import_module(module), name)(read_results(root / path))
    return text if text.endswith("\n") else text + "\n"


def render_text(text: str, root: Path = REPO) -> tuple[str, list[str]]:
    """(the text with every block rendered, the blocks whose text changed)."""
    changed: list[str] = []

    def sub(m: re.Match) -> str:
        body = render_block(m["path"], m["func"], root)
        if body != m["body"]:
            changed.append(f"{m['path']} ({m['func']})")
        return m["open"] + body + m["close"]

    return BLOCK.sub(sub, text), changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a block differs")
    args = ap.parse_args(argv)
    stale = []
    for doc in documents():
        if not doc.is_file():
            continue
        text = doc.read_text()
        new, changed = render_text(text)
        stale += [f"{doc.relative_to(REPO)}: {c}" for c in changed]
        if changed and not args.check:
            atomic_write(doc, new, what="document")
    for line in stale:
        print(("differs from its results file: " if args.check else "rendered ") + line)
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
