"""``posenet-euler plot-log LOG...``: training loss curves from Caffe-format logs (the paper's Fig. 2)."""
from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, UsageError
from ..inputs import check_input


def register(sub):
    p = sub.add_parser(
        "plot-log", help="plot the training loss of Caffe-format training logs (Fig. 2)",
        description="Parse 'Iteration N (...), loss = X', 'Train net output #k: name = v' and "
                    "'Test net output' lines and plot them; several logs give one panel each, "
                    "except the parts of one resumed run (train.part1.log … train.log of one "
                    "folder), which are stitched into one continued curve. Points above 1e6 x "
                    "the median (iteration-0 test losses of BatchNorm nets) are left out of the "
                    "y range and named on the plot.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="training log(s) (ours or Caffe's)")
    p.add_argument("--out", default=None,
                   help="PNG to write (default: beside the first log, <log stem>.loss.png)")
    p.add_argument("--title", action="append", default=None,
                   help="panel title, once per panel (default: the run folder or file name)")
    p.set_defaults(func=run, _parser=p)
    return p


def _text_log(path: str) -> None:
    """Empty and binary files are not logs: one line, nothing plotted."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    if not head:
        raise ConfigError(f"{path}: empty file; expected a Caffe-format training log")
    if b"\0" in head:
        raise ConfigError(f"{path}: binary file (NUL bytes), not a text training log")


def _summary(name, lg) -> str:
    outs = ", ".join(sorted(lg.train_outputs))
    return (f"{name}: {len(lg.iterations)} iterations"
            + (f" ({lg.iterations[0]}..{lg.iterations[-1]})" if lg.iterations else "")
            + (f", outputs {outs}" if outs else "")
            + (f", {len(lg.test_outputs)} test output(s)" if lg.test_outputs else ""))


def run(args) -> int:
    from .. import plots

    parsed = {}
    for path in args.logs:
        check_input(path, "log", None, ConfigError)     # missing, a FIFO, a folder: named
        _text_log(path)
        lg = plots.parse_training_log(path)
        if not plots.log_series(lg):
            raise ConfigError(f"{path}: no training iterations in the log (no 'Iteration N (…), "
                              f"loss = X' or 'net output' lines); nothing plotted")
        parsed[path] = lg
        print(_summary(path, lg))
    groups = plots.run_groups(args.logs)
    if args.title and len(args.title) != len(groups):
        raise UsageError(f"{len(args.title)} --title for {len(groups)} panels")
    panels, resumed = [], []
    for i, group in enumerate(groups):
        lg, starts = plots.stitch_logs([parsed[str(p)] for p in group])
        name = " + ".join(str(p) for p in group)
        if len(group) > 1:
            print(f"{name}: one run in {len(group)} parts, resumed at iteration "
                  f"{', '.join(map(str, starts))}; "
                  + _summary("stitched", lg).split(": ", 1)[1])
        for label, it, v in plots.outliers(lg):
            print(f"{name}: {label} = {v:.3g} at iteration {it} is left out of the y range "
                  f"(> {plots.OUTLIER_RATIO:.0e} x the median; marked on the plot)")
        title = args.title[i] if args.title else plots.log_title(group[-1]) + (
            f" ({len(group)} parts, one run)" if len(group) > 1 else "")
        panels.append((title, lg))
        resumed.append(starts)
    first = Path(args.logs[0])
    out = Path(args.out) if args.out else first.with_name(first.name.split(".")[0] + ".loss.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    plots.plot_training_logs(panels, out, resumed)
    print(f"wrote {out}")
    return 0
