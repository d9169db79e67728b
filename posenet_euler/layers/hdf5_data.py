"""HDF5Data: batches read row by row from the .h5 files listed in a text file, as Caffe does.

Each top is the dataset of that name in every file.  Caffe keeps one file in memory, walks its rows
(through a shuffled permutation when ``shuffle``), moves to the next file at the end, and wraps to the
first after the last; a batch may span files.  With several processes (rank/world_size) row number
``offset`` goes to rank ``offset % world_size`` (Caffe's Skip), except in TEST, where every rank
reads everything.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..caffe.hdf5 import check_dataset, checked_child
from ..errors import DataError
from ..inputs import check_input, read_input
from .base import Layer, register


def _resolve_listed(layer: Layer, entry: str, list_file: Path) -> Path:
    """A listed file: as given (Caffe: relative to the working directory), or next to the list or
    the prototxt."""
    r = layer.ctx.resolve(entry)
    if r.exists():
        return r
    if (list_file.parent / entry).exists():
        return list_file.parent / entry
    raise DataError(f"layer '{layer.name}' (type HDF5Data): {list_file}: listed file '{entry}' not "
                    f"found (looked in {Path.cwd()}, {layer.ctx.root}, {list_file.parent}"
                    + (f", {Path(layer.ctx.source).resolve().parent}" if layer.ctx.source else "")
                    + ")")


def _dataset(f, name: str, where: str):
    """The dataset ``name`` (a path of groups, "a/b"), each link on the way checked."""
    import h5py
    node, seen = f, set()
    for part in [p for p in name.split("/") if p]:
        if not isinstance(node, h5py.Group) or part not in node:
            have = ", ".join(sorted(f.keys()))
            raise DataError(f"{where} has no dataset '{name}' (it has: {have})")
        node = checked_child(node, part, where, seen, DataError)
    if not isinstance(node, h5py.Dataset):
        raise DataError(f"{where}: '{name}' is a group, not a dataset")
    return node


@register("HDF5Data")
class HDF5DataLayer(Layer):
    NUM_BOTTOM = (0, 0)
    NUM_TOP = (1, None)
    IS_DATA_SOURCE = True

    def setup(self, bottom_shapes):
        hp = self.param.hdf5_data_param
        if not hp.source:
            raise self.error("hdf5_data_param.source is required (a text file listing .h5 files)")
        self.batch_size = int(hp.batch_size)
        if self.batch_size < 1:
            raise self.error("hdf5_data_param.batch_size must be positive")
        self.shuffle = bool(hp.shuffle)
        list_file = self.ctx.resolve(hp.source)
        if not list_file.exists():
            raise DataError(f"layer '{self.name}' (type HDF5Data): source list '{hp.source}' not found "
                            f"(resolved to {list_file})")
        text = read_input(list_file, "HDF5 source list", 64 << 20, DataError).decode("utf-8",
                                                                                 "replace")
        entries = [ln.strip() for ln in text.splitlines() if ln.strip()]
        if not entries:
            raise DataError(f"layer '{self.name}' (type HDF5Data): {list_file} lists no files")
        self.files = [_resolve_listed(self, e, list_file) for e in entries]
        # The net's generator seeds a private one so shuffling is reproducible per seed.
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.ctx.generator).item())
        self._gen = torch.Generator().manual_seed(seed)
        self.file_perm = list(range(len(self.files)))
        if self.shuffle:
            self.file_perm = self._perm(len(self.files))
        self.current_file = 0
        self._load(self.files[self.file_perm[0]])
        self.current_row = 0
        self.offset = 0
        return [(self.batch_size,) + a.shape[1:] for a in self.data]

    def _perm(self, n: int) -> list[int]:
        return torch.randperm(n, generator=self._gen).tolist()

    def _load(self, path: Path) -> None:
        """Caffe's hdf5_load_nd_dataset, with the checks every HDF5 file of the project gets
        (:mod:`posenet_euler.caffe.hdf5`): no external, soft or cyclic links, no external raw
        storage or virtual datasets (they would read other files), nothing declared beyond what
        the file can decode to, checked before anything is allocated."""
        import h5py
        arrays = []
        check_input(path, "HDF5 data", None, DataError)     # a FIFO would block the open
        try:
            with h5py.File(path, "r") as f:
                for t in self.param.top:
                    where = f"layer '{self.name}' (type HDF5Data): {path}"
                    dset = _dataset(f, t, where)
                    check_dataset(dset, f"{where}: dataset '{t}'", DataError)
                    a = np.asarray(dset[()], dtype=np.float32)
                    if a.ndim < 1:
                        raise DataError(f"layer '{self.name}' (type HDF5Data): {path}: dataset '{t}' "
                                        f"is a scalar; it needs a first (row) axis")
                    arrays.append(a)
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise DataError(f"layer '{self.name}' (type HDF5Data): cannot read {path}: {exc}") from None
        rows = arrays[0].shape[0]
        for t, a in zip(self.param.top, arrays):
            if a.shape[0] != rows:
                raise DataError(f"layer '{self.name}' (type HDF5Data): {path}: dataset '{t}' has "
                                f"{a.shape[0]} rows but '{self.param.top[0]}' has {rows}")
        if rows == 0:
            raise DataError(f"layer '{self.name}' (type HDF5Data): {path} has no rows")
        if hasattr(self, "data"):
            for t, a, old in zip(self.param.top, arrays, self.data):
                if a.shape[1:] != old.shape[1:]:
                    raise DataError(f"layer '{self.name}' (type HDF5Data): {path}: dataset '{t}' has "
                                    f"rows of shape {a.shape[1:]}, earlier files {old.shape[1:]}")
        self.data = arrays
        self.row_perm = self._perm(rows) if self.shuffle else list(range(rows))

    def _next(self) -> None:
        self.current_row += 1
        if self.current_row == self.data[0].shape[0]:
            if len(self.files) > 1:
                self.current_file += 1
                if self.current_file == len(self.files):
                    self.current_file = 0
                    if self.shuffle:
                        self.file_perm = self._perm(len(self.files))
                self._load(self.files[self.file_perm[self.current_file]])
            elif self.shuffle:
                self.row_perm = self._perm(self.data[0].shape[0])
            self.current_row = 0
        self.offset += 1

    def _skip(self) -> bool:
        ws = max(1, int(self.ctx.world_size))
        return self.phase != "TEST" and self.offset % ws != int(self.ctx.rank)

    def forward(self):
        out = [np.empty((self.batch_size,) + a.shape[1:], dtype=np.float32) for a in self.data]
        for i in range(self.batch_size):
            while self._skip():
                self._next()
            r = self.row_perm[self.current_row]
            for o, a in zip(out, self.data):
                o[i] = a[r]
            self._next()
        return tuple(torch.from_numpy(o) for o in out)
