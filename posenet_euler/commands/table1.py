"""``posenet-euler table1``: the paper's Table 1 beside ours, printed and written to runs/table1.md."""
from __future__ import annotations

from pathlib import Path


def register(sub):
    p = sub.add_parser(
        "table1", help="the paper's Table 1 beside our results (Markdown)",
        description="Print the paper's Table 1 (PoseNet and Euler, median and mean) beside the "
                    "summary.json of every run in runs/<scene>/<model>/, with ours − paper, and "
                    "write it to runs/table1.md.")
    p.add_argument("--runs", default="runs", help="runs folder (default: runs)")
    p.add_argument("--paper", default=None,
                   help="the paper's numbers (default: caffe_models/paper_table1.csv)")
    p.add_argument("--out", default=None, help="Markdown file to write (default: <runs>/table1.md)")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--results", metavar="PATH",
                   help="also write the table with its provenance to PATH (make table1: "
                        "experiments/table1/results.json)")
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..paper import table1
    from ..files import atomic_write

    from ..results import Provenance, command_line, make_invocation, write_results
    prov = Provenance(command_line(argv=args._argv), {"runs": args.runs, "paper": args.paper},
                      make_invocation("table1"))
    parts = table1.table_rows(args.runs, table1.load_paper(args.paper))
    text = table1.format_table(parts)
    print(text, end="")
    if args.results:
        write_results(args.results, {"table": parts}, prov)
    if not args.no_write:
        out = Path(args.out) if args.out else Path(args.runs) / "table1.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out, text)
    return 0
