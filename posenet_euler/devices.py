"""Turning Caffe's ``--gpu`` flag into a torch device."""
from __future__ import annotations

import torch

from . import log
from .errors import ConfigError


def parse_gpus(gpu: str | None) -> list[int]:
    """``None``/"" → [] (CPU); "0" → [0]; "1,2" → [1, 2]; "all" → every visible GPU."""
    if gpu is None or str(gpu).strip() == "":
        return []
    text = str(gpu).strip().lower()
    if text == "all":
        n = torch.cuda.device_count()
        if n == 0:
            raise ConfigError("--gpu all: no CUDA device is visible")
        return list(range(n))
    try:
        ids = [int(t) for t in text.split(",") if t.strip() != ""]
    except ValueError:
        raise ConfigError(f"--gpu expects a device id, a comma-separated list or 'all', got '{gpu}'") from None
    if any(i < 0 for i in ids):
        raise ConfigError(f"--gpu ids must be ≥ 0, got '{gpu}'")
    return ids


def select_device(gpu: str | None, quiet: bool = False) -> torch.device:
    """One device for this process: the first id of ``--gpu``, or the CPU when none is given."""
    ids = parse_gpus(gpu)
    if not ids:
        if not quiet:
            log.info("Use CPU.")
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"--gpu {gpu}: CUDA is not available on this machine (run without --gpu "
                          f"to use the CPU)")
    if ids[0] >= torch.cuda.device_count():
        raise ConfigError(f"--gpu {ids[0]}: only {torch.cuda.device_count()} CUDA device(s) visible")
    if not quiet:
        log.info(f"Use GPU with device ID {ids[0]}")
    return torch.device("cuda", ids[0])
