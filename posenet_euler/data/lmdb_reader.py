"""Reading Caffe Datums back from an LMDB (ours, convert_imageset's or PoseNet's).

Environments are opened read-only with ``lock=False`` so read-only folders (the golden data) work and
several readers never contend for a lock file.
"""
from __future__ import annotations

import os
import threading
import weakref
from pathlib import Path

import cv2
import lmdb
import numpy as np

from ..caffe import caffe_pb2
from ..errors import DataError

# Caffe: DecodeDatumToCVMatNative reads with flag -1, DecodeDatumToCVMat with COLOR / GRAYSCALE.
_DECODE_NATIVE = cv2.IMREAD_UNCHANGED


# py-lmdb refuses to open one database file twice in a process, so readers of the same file (two
# nets on one LMDB, a test reading what a layer reads) share one Environment, keyed by the file's
# inode: a rebuilt LMDB renamed onto the same path is a new file and gets a fresh Environment.
_ENVS: "weakref.WeakValueDictionary[tuple, lmdb.Environment]" = weakref.WeakValueDictionary()
_ENVS_LOCK = threading.Lock()


def open_env(path: str | os.PathLike) -> lmdb.Environment:
    """A shared read-only Environment of the LMDB folder ``path``; do not ``close()`` it."""
    path = Path(path)
    if not (path / "data.mdb").is_file():
        if path.is_file() and path.name.endswith(".mdb"):
            path = path.parent
        else:
            raise DataError(f"{path}: no LMDB here (expected the folder holding data.mdb)")
    st = (path / "data.mdb").stat()
    key = (st.st_dev, st.st_ino)
    with _ENVS_LOCK:
        env = _ENVS.get(key)
        if env is not None:
            try:
                env.info()
                return env
            except lmdb.Error:       # closed by someone
                pass
        try:
            env = lmdb.open(str(path), readonly=True, lock=False, readahead=False,
                            max_readers=512, subdir=True)
        except lmdb.Error as exc:
            raise DataError(f"{path}: cannot open LMDB ({exc})") from None
        _ENVS[key] = env
        return env


def parse_datum(buf, where: str) -> caffe_pb2.Datum:
    d = caffe_pb2.Datum()
    try:
        d.ParseFromString(buf)
    except Exception as exc:  # protobuf raises DecodeError; upb may raise others on garbage
        raise DataError(f"{where}: value is not a Caffe Datum ({exc})") from None
    return d


def decode_flag(force_color: bool = False, force_gray: bool = False) -> int:
    if force_color and force_gray:
        raise DataError("cannot set both force_color and force_gray")
    if force_color:
        return cv2.IMREAD_COLOR
    if force_gray:
        return cv2.IMREAD_GRAYSCALE
    return _DECODE_NATIVE


def datum_to_array(d: caffe_pb2.Datum, where: str, flag: int = _DECODE_NATIVE) -> np.ndarray:
    """The image of a Datum as (C, H, W): uint8 for raw or encoded bytes (a read-only view into the
    Datum for raw ones), float32 when the pixels are in float_data (Caffe's has_uint8 == false)."""
    if d.encoded:
        img = cv2.imdecode(np.frombuffer(d.data, np.uint8), flag)
        if img is None:
            raise DataError(f"{where}: encoded Datum does not decode as an image")
        return img[None] if img.ndim == 2 else img.transpose(2, 0, 1)
    c, h, w = d.channels, d.height, d.width
    n = c * h * w
    if n <= 0:
        raise DataError(f"{where}: raw Datum has shape {c}x{h}x{w}")
    if len(d.data):
        if len(d.data) != n:
            raise DataError(f"{where}: raw Datum says {c}x{h}x{w} = {n} bytes but holds "
                            f"{len(d.data)}")
        return np.frombuffer(d.data, np.uint8).reshape(c, h, w)
    if len(d.float_data) == n:
        return np.asarray(d.float_data, dtype=np.float32).reshape(c, h, w)
    raise DataError(f"{where}: raw Datum {c}x{h}x{w} has no pixel data")


def has_pixel_bytes(d: caffe_pb2.Datum) -> bool:
    """False when float_data holds the pixels (so it is not a label)."""
    return bool(d.encoded or len(d.data))


class LmdbReader:
    """Keys in cursor (sorted) order, random access by index, Datums or arrays."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.env = open_env(self.path)
        with self.env.begin() as txn:
            self.keys: list[bytes] = list(txn.cursor().iternext(keys=True, values=False))

    def __len__(self) -> int:
        return len(self.keys)

    def where(self, key: bytes) -> str:
        return f"{self.path} key {key.decode('ascii', 'replace')}"

    def datum(self, i: int, txn=None) -> caffe_pb2.Datum:
        key = self.keys[i]
        if txn is None:
            with self.env.begin() as t:
                buf = t.get(key)
        else:
            buf = txn.get(key)
        if buf is None:
            raise DataError(f"{self.where(key)}: key vanished from the database")
        return parse_datum(buf, self.where(key))

    def iter_datums(self):
        """(key, Datum) in cursor order, one read transaction."""
        with self.env.begin(buffers=True) as txn:
            for key, buf in txn.cursor():
                k = bytes(key)
                yield k, parse_datum(buf, self.where(k))

    def close(self) -> None:
        # The Environment is shared (see open_env); dropping our reference closes it once unused.
        self.env = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_all(path: str | os.PathLike, flag: int = _DECODE_NATIVE):
    """(keys, images (N, C, H, W), labels (N,), float_data list) of a small LMDB, for tests/tools."""
    keys, images, labels, floats = [], [], [], []
    with LmdbReader(path) as r:
        for k, d in r.iter_datums():
            keys.append(k)
            images.append(np.array(datum_to_array(d, r.where(k), flag)))
            labels.append(d.label)
            floats.append(np.asarray(d.float_data, np.float32) if has_pixel_bytes(d)
                          else np.zeros(0, np.float32))
    return keys, np.stack(images) if images else np.zeros((0,)), np.asarray(labels), floats


def compute_mean(path: str | os.PathLike, progress=None) -> np.ndarray:
    """Caffe's compute_image_mean: the per-pixel mean of every Datum, float32 (1, C, H, W).

    Encoded Datums are decoded natively first, as the tool does; sizes must all agree.
    """
    total = None
    count = 0
    with LmdbReader(path) as r:
        for k, d in r.iter_datums():
            a = datum_to_array(d, r.where(k))
            if total is None:
                total = np.zeros(a.shape, np.float64)
            elif a.shape != total.shape:
                raise DataError(f"{r.where(k)}: image is {'x'.join(map(str, a.shape))} (CxHxW) but "
                                f"the first one is {'x'.join(map(str, total.shape))}; the mean "
                                f"needs one size")
            total += a
            count += 1
            if progress is not None:
                progress.update(1)
    if not count:
        raise DataError(f"{path}: empty LMDB, no mean to compute")
    return (total / count).astype(np.float32)[None]
