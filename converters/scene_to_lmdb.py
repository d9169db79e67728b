#!/usr/bin/env python3
"""A scene folder → LMDBs + mean image; the same code as `posenet-euler lmdb` (see --help)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout uninstalled

from posenet_euler.commands.lmdb import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
