"""Reading Caffe Datums back from an LMDB (ours, convert_imageset's or PoseNet's).

Environments are opened read-only.  Where the LMDB has a writable ``lock.mdb`` (every build of ours,
every LMDB Caffe or any writer made) they open it with LMDB's locking, as Caffe's ``db_lmdb`` does:
the reader then holds LMDB's shared lock on ``lock.mdb`` and takes a slot in its reader table, so a
rebuild in another process sees it (:func:`~.lmdb_check.refuse_if_in_use`) and refuses to replace
the LMDB under a training.  Without one (a read-only folder, the golden data, which has no
``lock.mdb``) they open with ``lock=False``: nothing is created in the folder, and such a reader is
not seen by the in-use check.
"""
from __future__ import annotations

import functools
import gc
import os
import stat
import struct
import threading
import time
import weakref
from pathlib import Path
from typing import NamedTuple

import cv2
import lmdb
import numpy as np

from ..caffe import caffe_pb2
from ..errors import DataError
from .lmdb_check import check_lmdb

# Caffe: DecodeDatumToCVMatNative reads with flag -1, DecodeDatumToCVMat with COLOR / GRAYSCALE.
_DECODE_NATIVE = cv2.IMREAD_UNCHANGED


# py-lmdb refuses to open one database file twice in a process, so readers of the same file (two
# nets on one LMDB, a test reading what a layer reads) share one Environment, keyed by the file's
# inode: a rebuilt LMDB renamed onto the same path is a new file and gets a fresh Environment.
_ENVS: "weakref.WeakValueDictionary[tuple, lmdb.Environment]" = weakref.WeakValueDictionary()
_ENVS_LOCK = threading.Lock()


def _lockable(folder: Path) -> bool:
    """Whether a reader can register in ``folder``'s lock.mdb: it exists as a regular file (not a
    link) that this process may write.  A missing one is not created (the folder is the user's)."""
    lock = folder / "lock.mdb"
    try:
        fd = os.open(lock, os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        return stat.S_ISREG(os.fstat(fd).st_mode)
    finally:
        os.close(fd)


def open_env(path: str | os.PathLike) -> lmdb.Environment:
    """A shared read-only Environment of the LMDB folder ``path``; do not ``close()`` it."""
    path = Path(path)
    if path.name.endswith(".mdb") and path.is_file():
        path = path.parent
    # Before mapping: a truncated or damaged data.mdb would end in SIGBUS / SIGSEGV inside LMDB.
    check_lmdb(path)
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
        lock = _lockable(path)
        for attempt in range(20):
            try:
                env = lmdb.open(str(path), readonly=True, lock=lock, readahead=False,
                                max_readers=512, subdir=True)
                break
            except lmdb.Error as exc:
                # An Environment that just became garbage (its weak reference already cleared,
                # e.g. by a collection running in another thread) is still open until it is
                # deallocated; collect and retry instead of failing on that race.
                if lock and "already open" not in str(exc):
                    lock = False    # a lock.mdb LMDB cannot use (another version's, damaged):
                    continue        # read lock-free, as before, rather than refuse the data
                if "already open" not in str(exc) or attempt == 19:
                    raise DataError(f"{path}: cannot open LMDB ({exc})") from None
                gc.collect()
                time.sleep(0.01 * attempt)
        _ENVS[key] = env
        return env


def parse_datum(buf, where: str) -> caffe_pb2.Datum:
    d = caffe_pb2.Datum()
    try:
        d.ParseFromString(buf)
    except Exception as exc:  # protobuf raises DecodeError; upb may raise others on garbage
        raise DataError(f"{where}: value is not a Caffe Datum ({exc})") from None
    return d


class DatumView(NamedTuple):
    """A Datum read in place: ``data`` is a slice of the record's buffer, nothing is copied."""
    channels: int
    height: int
    width: int
    data: memoryview | None
    label: int
    float_data: list
    encoded: bool


def _varint(b, i: int, n: int, where) -> tuple[int, int]:
    result = shift = 0
    while i < n:
        x = b[i]
        i += 1
        result |= (x & 0x7F) << shift
        if x < 0x80:
            return result, i
        shift += 7
        if shift > 63:
            break
    raise DataError(f"{where}: value is not a Caffe Datum (bad varint)")


_F6_TAG = bytes([6 << 3 | 5])        # float_data, one 32-bit value


@functools.lru_cache(maxsize=64)
def _floats_after_tags(k: int) -> struct.Struct:
    """k little-endian floats, each after a one-byte tag that is skipped."""
    return struct.Struct("<" + "xf" * k)


def view_datum(buf, where: "str | Where") -> DatumView:
    """Parse Datum's wire format without copying ``data`` (the Data layer's hot path: a 455x256
    image is 350 KB that protobuf would copy out of the LMDB map, then numpy would view)."""
    b = memoryview(buf)
    if b.format != "B" or b.ndim != 1:
        b = b.cast("B")
    n = len(b)
    i = 0
    c = h = w = label = 0
    enc = False
    data = None
    floats: list = []
    while i < n:
        key = b[i]                   # one-byte varints (every tag here, most values) inline
        if key < 0x80:
            i += 1
        else:
            key, i = _varint(b, i, n, where)
        field, wt = key >> 3, key & 7
        if wt == 0:
            if i < n and b[i] < 0x80:
                v = b[i]
                i += 1
            else:
                v, i = _varint(b, i, n, where)
            if field == 1:
                c = v
            elif field == 2:
                h = v
            elif field == 3:
                w = v
            elif field == 5:
                label = v - (1 << 64) if v >= 1 << 63 else v
            elif field == 7:
                enc = bool(v)
        elif wt == 2:
            ln, i = _varint(b, i, n, where)
            if i + ln > n:
                raise DataError(f"{where}: value is not a Caffe Datum (truncated field {field})")
            if field == 4:
                data = b[i:i + ln]
            elif field == 6:                       # packed float_data
                floats.extend(struct.unpack_from(f"<{ln // 4}f", b, i))
            i += ln
        elif wt == 5:
            if i + 4 > n:
                raise DataError(f"{where}: value is not a Caffe Datum (truncated)")
            if field == 6:                         # proto2 default: one tag per float
                k, rest = divmod(n - i + 1, 5)
                if not rest and b[i - 1:n:5].tobytes() == _F6_TAG * k:
                    # the record ends in k of them (how Caffe and we write the pose): one
                    # unpack instead of k trips round this loop (a 455x256 pose Datum: 10.2 -> 4.1 us)
                    floats.extend(_floats_after_tags(k).unpack_from(b, i - 1))
                    i = n
                    continue
                floats.append(struct.unpack_from("<f", b, i)[0])
            i += 4
        elif wt == 1:
            i += 8
        else:
            raise DataError(f"{where}: value is not a Caffe Datum (wire type {wt})")
    if i != n:
        raise DataError(f"{where}: value is not a Caffe Datum (truncated)")
    return DatumView(c, h, w, data, label, floats, enc)


def view_to_array(v: DatumView, where: "str | Where", flag: int = cv2.IMREAD_UNCHANGED
                  ) -> np.ndarray:
    """The image of a :class:`DatumView` as (C, H, W); raw pixels stay a view of the buffer."""
    if v.encoded:
        if v.data is None:
            raise DataError(f"{where}: encoded Datum without data")
        img = cv2.imdecode(np.frombuffer(v.data, np.uint8), flag)
        if img is None:
            raise DataError(f"{where}: encoded Datum does not decode as an image")
        return img[None] if img.ndim == 2 else img.transpose(2, 0, 1)
    c, h, w = v.channels, v.height, v.width
    count = c * h * w
    if count <= 0:
        raise DataError(f"{where}: raw Datum has shape {c}x{h}x{w}")
    if v.data is not None and len(v.data):
        if len(v.data) != count:
            raise DataError(f"{where}: raw Datum says {c}x{h}x{w} = {count} bytes but holds "
                            f"{len(v.data)}")
        return np.frombuffer(v.data, np.uint8).reshape(c, h, w)
    if len(v.float_data) == count:
        return np.asarray(v.float_data, dtype=np.float32).reshape(c, h, w)
    raise DataError(f"{where}: raw Datum {c}x{h}x{w} has no pixel data")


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
    return view_to_array(DatumView(d.channels, d.height, d.width, d.data, d.label, d.float_data,
                                   d.encoded), where, flag)


def has_pixel_bytes(d: caffe_pb2.Datum) -> bool:
    """False when float_data holds the pixels (so it is not a label)."""
    return bool(d.encoded or len(d.data))


class Where:
    __slots__ = ("reader", "key")

    def __init__(self, reader: "LmdbReader", key: bytes):
        self.reader, self.key = reader, key

    def __str__(self) -> str:
        return self.reader.where(self.key)


class LmdbReader:
    """Keys in cursor (sorted) order, random access by index, Datums or arrays."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.env = open_env(self.path)
        try:
            with self.env.begin() as txn:
                self.keys: list[bytes] = list(txn.cursor().iternext(keys=True, values=False))
        except lmdb.Error as exc:
            raise DataError(f"{self.path}: damaged LMDB ({exc})") from None

    def __len__(self) -> int:
        return len(self.keys)

    def where(self, key: bytes) -> str:
        return f"{self.path} key {key.decode('ascii', 'replace')}"

    def lazy_where(self, key: bytes) -> "Where":
        """:meth:`where` formatted only if an error message needs it (the hot path's records)."""
        return Where(self, key)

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
        try:
            with self.env.begin(buffers=True) as txn:
                for key, buf in txn.cursor():
                    k = bytes(key)
                    yield k, parse_datum(buf, self.where(k))
        except lmdb.Error as exc:
            raise DataError(f"{self.path}: damaged LMDB ({exc})") from None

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
