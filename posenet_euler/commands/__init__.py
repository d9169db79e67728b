"""The subcommands of ``posenet-euler``, one module each (see cli.py); arguments several share."""
from __future__ import annotations


def add_python_path(p) -> None:
    """``--python-path DIR`` (repeatable): where Python layers' modules may come from, besides
    PYTHONPATH; cli.py puts them on sys.path before the command runs."""
    p.add_argument("--python-path", action="append", default=None, metavar="DIR",
                   help="folder to import Python layer modules from (as PYTHONPATH; the "
                        "prototxt's folder is never searched)")
