"""Caffe's HDF5 snapshot layouts (Net::ToHDF5, SGDSolver::SnapshotSolverStateToHDF5).

Weights: group ``data``, one group per layer (also for layers without parameters), datasets
``0..n-1`` holding float32 blobs of their full shape; HDF5 paths nest, so a layer name with
``/`` becomes nested groups. Solver state: int datasets ``iter`` and ``current_step`` of shape
(1,), a scalar NUL-terminated string ``learned_net``, and ``history/0..n-1``.

Reading takes nothing from outside the file and nothing unbounded: soft and external links,
datasets with external storage and virtual datasets are refused (Caffe writes none of them;
they would read other files), as are cycles of hard links, blobs of more than INT_MAX values
(Caffe's Blob limit) and datasets that declare far more bytes than the file stores for them.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np

from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.blobs import array_to_blob, blob_to_array
from posenet_euler.files import atomic_path
from posenet_euler.inputs import MiB, check_input
from posenet_euler.errors import ModelFileError, PosenetEulerError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_H5_ERRORS = (OSError, KeyError, ValueError, TypeError)
INT_MAX = (1 << 31) - 1          # Caffe's Blob: CHECK_LE(count_, INT_MAX)
# Deflate cannot compress more than ~1032:1, so a dataset decoding to more than that many times
# the bytes it stores is not data (e.g. a huge shape of fill values); 1 MiB of slack for tiny ones.
_MAX_RATIO, _SLACK = 1032, MiB


def is_h5(path: Path) -> bool:
    """HDF5 by suffix, or by signature for regular files (a FIFO is never opened here)."""
    if path.suffix == ".h5":
        return True
    try:
        check_input(path, "model")
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except (OSError, PosenetEulerError):
        return False
    try:
        return os.read(fd, 8) == HDF5_SIGNATURE
    except OSError:
        return False
    finally:
        os.close(fd)


def _open(path: Path, what: str) -> h5py.File:
    check_input(path, what, None, ModelFileError)
    return h5py.File(path, "r")


def checked_child(group, key: str, where: str, seen: set, error=ModelFileError):
    """``group[key]`` after checking the link: hard links only, and no object twice (a cycle).
    Shared with the HDF5Data layer (``error`` its DataError), so every HDF5 file gets one set of
    checks."""
    link = group.get(key, getlink=True)
    if isinstance(link, h5py.ExternalLink):
        raise error(f"{where}: '{key}' is an external link to {link.filename}:"
                             f"{link.path}; refusing to read another file")
    if isinstance(link, h5py.SoftLink):
        raise error(f"{where}: '{key}' is a soft link to {link.path}; Caffe writes "
                             f"none, refusing it")
    obj = group[key]
    if isinstance(obj, h5py.Group):
        ident = hash(obj.id)
        if ident in seen:
            raise error(f"{where}: '{key}' links back to a group already read (a cycle)")
        seen.add(ident)
    return obj


def allocation_bound(stored: int) -> int:
    """The most bytes a dataset storing ``stored`` bytes may decode to (see _MAX_RATIO)."""
    return _MAX_RATIO * stored + _SLACK


def check_dataset(dset, where: str, error=ModelFileError) -> None:
    """Refuse what would read other files or allocate far more than the file holds."""
    if dset.is_virtual:
        raise error(f"{where}: a virtual dataset (its data lives in other files); refusing it")
    if dset.id.get_create_plist().get_external_count():
        raise error(f"{where}: stored in an external raw file; refusing to read another file")
    if dset.dtype.kind not in "fiub":
        raise error(f"{where}: holds {dset.dtype} values, not numbers")
    count = int(np.prod(dset.shape, dtype=np.int64)) if dset.shape else 1
    if count > INT_MAX:
        raise error(f"{where}: {count} values (shape {tuple(dset.shape)}, "
                    f"{count * dset.dtype.itemsize} bytes), more than a Caffe blob can hold "
                    f"(INT_MAX = {INT_MAX} values); refusing to allocate them")
    stored = dset.id.get_storage_size()
    declared = count * dset.dtype.itemsize
    if declared > allocation_bound(stored):
        raise error(f"{where}: declares {declared} bytes but the file stores {stored} for it "
                    f"(shape {tuple(dset.shape)}, {dset.dtype}); refusing to allocate more than "
                    f"{allocation_bound(stored)} bytes for it ({_MAX_RATIO} x the stored bytes + "
                    f"1 MiB, the most compression can reach)")


def _indexed_datasets(group, where: str, seen: set) -> list[np.ndarray]:
    items = [(k, checked_child(group, k, where, seen)) for k in group.keys()]
    names = [k for k, v in items if isinstance(v, h5py.Dataset)]
    try:
        order = sorted(int(k) for k in names)
    except ValueError:
        raise ModelFileError(f"{where}: dataset names must be blob indices, got {sorted(names)}") \
            from None
    if order != list(range(len(order))):
        raise ModelFileError(f"{where}: blob indices {order} are not 0..{len(order) - 1}")
    out = []
    for i in order:
        dset = group[str(i)]
        check_dataset(dset, f"{where} blob {i}")
        out.append(np.asarray(dset[()], dtype=np.float32))
    return out


def read_caffemodel_h5(path: Path) -> "OrderedDict[str, list[np.ndarray]]":
    """Layer name -> arrays; layers come in HDF5's (alphabetical) order, not the net's."""
    out: OrderedDict[str, list[np.ndarray]] = OrderedDict()
    try:
        with _open(path, "caffemodel") as f:
            seen: set = set()
            if "data" not in f or not isinstance(checked_child(f, "data", str(path), seen),
                                                 h5py.Group):
                raise ModelFileError(f"{path}: not a Caffe HDF5 model (no 'data' group)")
            # Iterative, not recursive: a deep nesting of groups is no RecursionError.
            stack = [(f["data"], "")]
            while stack:
                group, prefix = stack.pop()
                where = f"{path}: layer '{prefix}'" if prefix else f"{path}: group 'data'"
                items = [(k, checked_child(group, k, where, seen)) for k in group.keys()]
                subgroups = [(k, v) for k, v in items if isinstance(v, h5py.Group)]
                has_data = any(isinstance(v, h5py.Dataset) for _, v in items)
                # A group with datasets, or an empty one, is a layer; one holding only groups
                # is the "a" of layer names "a/b".
                if prefix and (has_data or not subgroups):
                    out[prefix] = _indexed_datasets(group, where, set())
                for key, sub in reversed(subgroups):
                    stack.append((sub, f"{prefix}/{key}" if prefix else key))
    except PosenetEulerError:
        raise
    except _H5_ERRORS as exc:
        raise ModelFileError(f"{path}: corrupt HDF5 model ({exc})") from None
    return out


def write_caffemodel_h5(path: Path, mapping) -> None:
    with atomic_path(path, what="caffemodel") as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for name, arrays in mapping.items():
                group = data.require_group(name)
                for i, a in enumerate(arrays):
                    group.create_dataset(str(i), data=np.asarray(a, dtype=np.float32))


def _int(f, key: str, path: Path, seen: set) -> int:
    if key not in f:
        raise ModelFileError(f"{path}: not a Caffe HDF5 solverstate (no '{key}')")
    dset = checked_child(f, key, str(path), seen)
    if not isinstance(dset, h5py.Dataset):
        raise ModelFileError(f"{path}: '{key}' should be a dataset holding one integer")
    check_dataset(dset, f"{path}: '{key}'")
    if dset.size != 1:
        raise ModelFileError(f"{path}: '{key}' should hold one integer, has {dset.size} values")
    value = np.asarray(dset[()]).ravel()
    if value.size != 1:
        raise ModelFileError(f"{path}: '{key}' should hold one integer, has {value.size} values")
    return int(value[0])


def read_solverstate_h5(path: Path) -> caffe_pb2.SolverState:
    state = caffe_pb2.SolverState()
    try:
        with _open(path, "solverstate") as f:
            seen: set = set()
            state.iter = _int(f, "iter", path, seen)
            state.current_step = _int(f, "current_step", path, seen)
            if "learned_net" in f:
                dset = checked_child(f, "learned_net", str(path), seen)
                if (not isinstance(dset, h5py.Dataset) or dset.size != 1
                        or dset.dtype.itemsize > 4096 or dset.is_virtual
                        or dset.id.get_create_plist().get_external_count()):
                    raise ModelFileError(f"{path}: 'learned_net' should be one string (a path)")
                raw = dset[()]
                if isinstance(raw, np.ndarray):
                    raw = raw.ravel()[0]
                state.learned_net = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
            if "history" in f:
                history = checked_child(f, "history", str(path), seen)
                if not isinstance(history, h5py.Group):
                    raise ModelFileError(f"{path}: 'history' should be a group of blobs")
                for a in _indexed_datasets(history, f"{path}: history", seen):
                    state.history.append(array_to_blob(a))
    except PosenetEulerError:
        raise
    except _H5_ERRORS as exc:
        raise ModelFileError(f"{path}: corrupt HDF5 solverstate ({exc})") from None
    return state


def write_solverstate_h5(path: Path, state: caffe_pb2.SolverState) -> None:
    history = [blob_to_array(b, name=f"history {i}") for i, b in enumerate(state.history)]
    with atomic_path(path, what="solverstate") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("iter", data=np.array([state.iter], dtype=np.int32))
            # As H5LTmake_dataset_string writes it: scalar, fixed length, NUL-terminated.
            raw = state.learned_net.encode("utf-8")
            tid = h5py.h5t.C_S1.copy()
            tid.set_size(len(raw) + 1)
            tid.set_strpad(h5py.h5t.STR_NULLTERM)
            dset = h5py.h5d.create(f.id, b"learned_net", tid, h5py.h5s.create(h5py.h5s.SCALAR))
            dset.write(h5py.h5s.ALL, h5py.h5s.ALL,
                       np.array(raw + b"\0", dtype=f"S{len(raw) + 1}"), mtype=tid)
            f.create_dataset("current_step", data=np.array([state.current_step], dtype=np.int32))
            group = f.create_group("history")
            for i, a in enumerate(history):
                group.create_dataset(str(i), data=a)
