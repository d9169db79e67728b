"""Checks of a restored solver state before any of it is applied: files with valid syntax but
impossible values (a negative iteration, history blobs of the wrong size or holding NaN, random
generator states of the wrong size or type) are one :class:`SolverError` naming the file and the
value, never a Python error from deep inside the update or the generators.

Self-contained: the functions take the parsed files and what the solver is (its history shapes,
its nets, its lr policy), and return what is safe to apply; ``SnapshotMixin.restore`` calls them
first and changes the solver only when both passed.
"""
from __future__ import annotations

import base64
import binascii
import math

import numpy as np
import torch

from .. import log
from ..caffe.io import blob_to_array
from ..errors import SolverError

INT32_MAX = (1 << 31) - 1
_CPU_STATE = len(torch.Generator().get_state())           # 5056 bytes (mt19937)
_MT_KEYS = 624                                             # numpy's MT19937 key words


def check_state(state, state_file, history_shapes, *, type_name: str, copies: int,
                params: int, policy: str, stepvalues: int) -> list[np.ndarray]:
    """The history arrays of a SolverState, after checking iter, current_step and every blob
    against the solver's history (``history_shapes``)."""
    where = str(state_file)
    if not 0 <= state.iter <= INT32_MAX:
        raise SolverError(f"{where}: iteration {state.iter} is impossible (a solver state counts "
                          f"its completed iterations, 0 or more)")
    if state.current_step < 0 or (policy == "multistep" and state.current_step > stepvalues):
        raise SolverError(f"{where}: current_step {state.current_step} is impossible for lr "
                          f"policy '{policy}' with {stepvalues} stepvalue(s)")
    if len(state.history) != len(history_shapes):
        raise SolverError(
            f"{where}: incorrect length of history blobs: the file has {len(state.history)}, a "
            f"{type_name} solver keeps {len(history_shapes)} for this net ({params} learnable "
            f"parameters x {copies})")
    out = []
    for i, (blob, shape) in enumerate(zip(state.history, history_shapes)):
        a = blob_to_array(blob, name=f"{where}: history {i}")
        if a.size != int(np.prod(shape)):
            raise SolverError(f"{where}: history blob {i} has {a.size} values, the parameter it "
                              f"belongs to has shape {tuple(shape)}")
        if not np.isfinite(a).all():
            raise SolverError(f"{where}: history blob {i} holds "
                              f"{int(a.size - np.count_nonzero(np.isfinite(a)))} non-finite "
                              f"value(s); the update would spread them to every weight")
        out.append(a.reshape(tuple(shape)))
    return out


def _b64(value, size: int | None, where: str) -> None:
    if not isinstance(value, str):
        raise SolverError(f"{where} should be a base64 string, is {type(value).__name__}")
    try:
        raw = base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise SolverError(f"{where} is not valid base64") from None
    if size is not None and len(raw) != size:
        raise SolverError(f"{where} holds {len(raw)} bytes; a generator state has {size}")


def _int(value, where: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or \
            (hi is not None and value > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise SolverError(f"{where} is {value!r}; it should be an integer {rng}")
    return value


def _generator_size(dev: str) -> int | None:
    """The state size of a generator on ``dev``, or None when this machine has no such device."""
    try:
        return len(torch.Generator(device=dev).get_state())
    except (RuntimeError, ValueError):
        return None


def _check_rng(rng, where: str, nets) -> dict:
    if not isinstance(rng, dict):
        raise SolverError(f"{where} should be an object, is {type(rng).__name__}")
    _b64(rng.get("torch"), _CPU_STATE, f"{where}.torch")
    if "cuda" in rng:
        cuda = rng["cuda"]
        if not isinstance(cuda, list):
            raise SolverError(f"{where}.cuda should be a list of generator states")
        size = _generator_size("cuda") if torch.cuda.is_available() else None
        for i, s in enumerate(cuda):
            _b64(s, size, f"{where}.cuda[{i}]")
    if "numpy" in rng:
        st = rng["numpy"]
        if not (isinstance(st, list) and len(st) == 5 and st[0] == "MT19937"):
            raise SolverError(f"{where}.numpy should be ['MT19937', keys, pos, has_gauss, cached]")
        _b64(st[1], 4 * _MT_KEYS, f"{where}.numpy keys")
        _int(st[2], f"{where}.numpy position", 0, _MT_KEYS)
        _int(st[3], f"{where}.numpy has_gauss", 0, 1)
        if isinstance(st[4], bool) or not isinstance(st[4], (int, float)) or \
                not math.isfinite(st[4]):
            raise SolverError(f"{where}.numpy cached gaussian is {st[4]!r}, not a number")
    entries = rng.get("nets", [])
    if not isinstance(entries, list):
        raise SolverError(f"{where}.nets should be a list")
    out = dict(rng, nets=[])
    for n, (net, entry) in enumerate(zip(nets, entries)):
        w = f"{where}.nets[{n}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("layers", {}), dict):
            raise SolverError(f"{w} should be an object with 'ctx' and 'layers'")
        _b64(entry.get("ctx"), _CPU_STATE, f"{w}.ctx")
        layers = {}
        for lname, gens in entry.get("layers", {}).items():
            if not isinstance(gens, dict):
                raise SolverError(f"{w}.layers['{lname}'] should be an object")
            kept = {}
            for key, state in gens.items():
                dev = key[:-1].split("[", 1)[1] if key.endswith("]") and "[" in key else "cpu"
                size = _generator_size(dev)
                _b64(state, size, f"{w}.layers['{lname}']['{key}']")
                if size is None:
                    log.warning(f"{w}: layer '{lname}' generator '{key}' is for {dev}, which this "
                                f"machine lacks; it starts afresh")
                    continue
                kept[key] = state
            layers[lname] = kept
        out["nets"].append(dict(entry, layers=layers))
    return out


def check_resume(info: dict, resume_path, *, iteration: int, nets, world_size: int,
                 rank: int, max_forwards=None) -> dict:
    """A resume file's content made safe to apply: every value of the right type, size and range
    (generator states of a device this machine lacks are dropped with a warning).
    ``max_forwards[i]``: the most batches net i can have read by ``iteration`` (a count past it
    would have the data layers skip batches for hours: ``forwards: [10**12]``)."""
    where = str(resume_path)
    it = info.get("iter", -1)
    if isinstance(it, bool) or not isinstance(it, int) or it != iteration:
        raise SolverError(f"{where} is for iteration {it!r} but the solver state for {iteration}")
    forwards = info.get("forwards", [])
    if not isinstance(forwards, list):
        raise SolverError(f"{where}: 'forwards' should be a list of batch counts")
    for i, n in enumerate(forwards):
        hi = max_forwards[i] if max_forwards is not None and i < len(max_forwards) else None
        _int(n, f"{where}: forwards[{i}]", 0, hi)
    if len(forwards) != len(nets):
        log.warning(f"{where} counts batches of {len(forwards)} net(s), this solver has "
                    f"{len(nets)}; the extra ones start at their first batch")
    written_by = _int(info.get("world_size", 1), f"{where}: world_size", 1)
    out = dict(info, forwards=forwards, world_size=written_by)
    if "rng" in info:
        out["rng"] = _check_rng(info["rng"], f"{where}: rng", nets)
    ranks = info.get("rank_rng")
    if ranks is not None:
        if not isinstance(ranks, list) or len(ranks) != written_by:
            raise SolverError(f"{where}: rank_rng should hold {written_by} generator sets")
        out["rank_rng"] = [_check_rng(r, f"{where}: rank_rng[{i}]", nets) if i == rank else r
                           for i, r in enumerate(ranks)]
    return out


__all__ = ["check_state", "check_resume"]
