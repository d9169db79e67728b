"""Snapshot files: Caffe's ``<prefix>_iter_<N>.caffemodel`` / ``.solverstate`` (or ``.h5`` forms)
plus our own ``<prefix>_iter_<N>.resume.json``.

Caffe's SolverState holds iter, current_step, learned_net and the history blobs, nothing about the
data: a resumed Caffe run restarts every data layer at its first batch and reseeds nothing.  The
resume file adds what an exact continuation needs (how many forward passes each net has made, so
data layers can be put back at the same batch, and the random generators' states).  Caffe never
reads it, so the Caffe files stay exactly Caffe's.

Data layers are positioned by ``layer.skip_batches(n)`` when a layer offers it, else by running the
layer's forward ``n`` times (slow for long runs, but exact for any deterministic reader).
"""
from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import ModelFileError, SolverError
from ..files import atomic_write, resolve_near as _resolve_near
from ..inputs import MiB, read_input

RESUME_FORMAT = 1


def snapshot_filename(prefix: str, it: int, extension: str) -> str:
    return f"{prefix}_iter_{int(it)}{extension}"


def resume_path(state_path) -> Path:
    """``x_iter_3.solverstate(.h5)`` → ``x_iter_3.resume.json``."""
    name = str(state_path)
    for ext in (".solverstate.h5", ".solverstate"):
        if name.endswith(ext):
            return Path(name[: -len(ext)] + ".resume.json")
    return Path(name + ".resume.json")


def resolve_near(path: str, anchor, what: str) -> Path:
    """Caffe opens ``path`` relative to the working directory; fall back to ``anchor``'s folder."""
    return _resolve_near(path, anchor, what=what, error=SolverError)


# -- random generators ----------------------------------------------------------------------------
def _b64(t: torch.Tensor) -> str:
    return base64.b64encode(t.cpu().numpy().tobytes()).decode("ascii")


def _unb64(s: str) -> torch.Tensor:
    return torch.from_numpy(np.frombuffer(base64.b64decode(s), dtype=np.uint8).copy())


def _layer_generators(layer):
    """(key, generator) pairs for generators a layer keeps as attributes or in a dict by device."""
    for attr, val in sorted(vars(layer).items()):
        if isinstance(val, torch.Generator):
            yield attr, val
        elif isinstance(val, dict):
            for k, g in sorted(val.items(), key=lambda kv: str(kv[0])):
                if isinstance(g, torch.Generator):
                    yield f"{attr}[{k}]", g


def capture_rng(nets) -> dict:
    out = {"torch": _b64(torch.get_rng_state()), "nets": []}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = [_b64(s) for s in torch.cuda.get_rng_state_all()]
    st = np.random.get_state()
    out["numpy"] = [st[0], base64.b64encode(np.asarray(st[1], dtype=np.uint32).tobytes()).decode(),
                    int(st[2]), int(st[3]), float(st[4])]
    for net in nets:
        entry = {"ctx": _b64(net.ctx.generator.get_state()), "layers": {}}
        for name, layer in zip(net.layer_names, net.layers):
            gens = {k: _b64(g.get_state()) for k, g in _layer_generators(layer)}
            if gens:
                entry["layers"][name] = gens
        out["nets"].append(entry)
    return out


def restore_rng(nets, rng: dict) -> None:
    torch.set_rng_state(_unb64(rng["torch"]))
    if "cuda" in rng and torch.cuda.is_available():
        for i, s in enumerate(rng["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(_unb64(s), i)
    if "numpy" in rng:
        kind, keys, pos, has_gauss, cached = rng["numpy"]
        np.random.set_state((kind, np.frombuffer(base64.b64decode(keys), dtype=np.uint32).copy(),
                             pos, has_gauss, cached))
    for net, entry in zip(nets, rng.get("nets", [])):
        net.ctx.generator.set_state(_unb64(entry["ctx"]))
        by_name = net.layer_dict
        for lname, gens in entry.get("layers", {}).items():
            layer = by_name.get(lname)
            if layer is None:
                continue
            have = dict(_layer_generators(layer))
            for key, state in gens.items():
                g = have.get(key)
                if g is None and "[" in key:
                    # A per-device generator the layer creates lazily: create it now, in its dict.
                    attr, dev = key[:-1].split("[", 1)
                    table = getattr(layer, attr, None)
                    if isinstance(table, dict):
                        g = table[dev] = torch.Generator(device=dev)
                if g is not None:
                    g.set_state(_unb64(state))


# -- data position --------------------------------------------------------------------------------
def data_layers(net):
    return [(n, l) for n, l in zip(net.layer_names, net.layers) if getattr(l, "IS_DATA_SOURCE", False)]


def skip_batches(net, n: int) -> None:
    """Advance every data layer of ``net`` by ``n`` batches."""
    if n <= 0:
        return
    for _, layer in data_layers(net):
        skip = getattr(layer, "skip_batches", None)
        if callable(skip):
            skip(int(n))
            continue
        with torch.no_grad():
            for _ in range(int(n)):
                layer()


# -- the resume file ------------------------------------------------------------------------------
def write_resume(path, info: dict) -> None:
    """Write the resume file through a temporary name in the same folder, then rename."""
    text = json.dumps(dict(info, format=RESUME_FORMAT), indent=1, sort_keys=True) + "\n"
    atomic_write(path, text, what="resume file")


def read_resume(path) -> dict | None:
    path = Path(path)
    if not os.path.lexists(path):
        return None
    # A resume file is a few KB per random generator; 64 MiB bounds what a stray file costs.
    raw = read_input(path, "resume", 64 * MiB, ModelFileError)
    try:
        data = json.loads(raw.decode("utf-8"))
    except RecursionError:      # '[[[[...' nested deeper than the interpreter's stack
        raise ModelFileError(f"{path}: unreadable resume file (nested too deeply); delete it to "
                             f"resume the way Caffe does (data layers from their first batch)"
                             ) from None
    except ValueError as exc:
        raise ModelFileError(f"{path}: unreadable resume file ({exc}); delete it to resume the way "
                             f"Caffe does (data layers from their first batch)") from None
    if not isinstance(data, dict) or data.get("format") != RESUME_FORMAT:
        raise ModelFileError(f"{path}: not a resume file of format {RESUME_FORMAT}")
    return data


def remove_quietly(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
