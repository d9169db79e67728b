"""``posenet-euler plot-log LOG...``: training loss curves from Caffe-format logs (the paper's Fig. 2)."""
from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, UsageError
from ..inputs import check_input


def register(sub):
    p = sub.add_parser(
        "plot-log", help="plot the training loss of Caffe-format training logs (Fig. 2)",
        description="Parse 'Iteration N (...), loss = X', 'Train net output #k: name = v' and "
                    "'Test net output' lines and plot them; several logs give one panel each.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="training log(s) (ours or Caffe's)")
    p.add_argument("--out", default=None,
                   help="PNG to write (default: beside the first log, <log stem>.loss.png)")
    p.add_argument("--title", action="append", default=None,
                   help="panel title, once per log (default: the run folder or file name)")
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from .. import plots

    if args.title and len(args.title) != len(args.logs):
        raise UsageError(f"{len(args.title)} --title for {len(args.logs)} logs")
    logs = []
    for i, path in enumerate(args.logs):
        check_input(path, "log", None, ConfigError)     # missing, a FIFO, a folder: named
        lg = plots.parse_training_log(path)
        title = args.title[i] if args.title else plots.log_title(path)
        logs.append((title, lg))
        outs = ", ".join(sorted(lg.train_outputs))
        print(f"{path}: {len(lg.iterations)} iterations"
              + (f" ({lg.iterations[0]}..{lg.iterations[-1]})" if lg.iterations else "")
              + (f", outputs {outs}" if outs else "")
              + (f", {len(lg.test_outputs)} test output(s)" if lg.test_outputs else ""))
    first = Path(args.logs[0])
    out = Path(args.out) if args.out else first.with_name(first.name.split(".")[0] + ".loss.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    plots.plot_training_logs(logs, out)
    print(f"wrote {out}")
    return 0
