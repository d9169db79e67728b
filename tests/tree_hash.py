"""The byte-for-byte check of the reliability tests: the hash of every file under a folder, so a
test can assert that a refused command left every file it did not make unchanged."""
from __future__ import annotations

import hashlib
from pathlib import Path


def tree_hashes(folder) -> dict[str, str]:
    """``relative path -> sha256`` of every regular file under ``folder`` (links not followed)."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out
