"""Read and write Caffe's files: .prototxt, .caffemodel(.h5), .binaryproto, .solverstate(.h5).

Binary files are protobuf messages from caffe.proto; the HDF5 variants follow Caffe's
``Net::ToHDF5`` / ``SGDSolver::SnapshotSolverStateToHDF5`` layout:
``data/<layer name>/<i>`` for weights (a ``/`` in a layer name nests groups), and
``iter``, ``learned_net``, ``current_step``, ``history/<i>`` for solver states.
Every writer goes through a temporary file in the target folder and ``os.replace``.
"""

from __future__ import annotations

import os
import tempfile
from collections import OrderedDict
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from google.protobuf import message as _pb_message
from google.protobuf import text_format
from google.protobuf.unknown_fields import UnknownFieldSet

from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.upgrade import upgrade_net, upgrade_solver
from posenet_euler.errors import ModelFileError, PosenetEulerError, PrototxtError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"



# -- helpers ---------------------------------------------------------------------------------

def _is_h5(path: Path) -> bool:
    """HDF5 by suffix, or by signature for files that exist (Caffe snapshots end in .h5)."""
    if path.suffix == ".h5":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(8) == HDF5_SIGNATURE
    except OSError:
        return False


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path}: is a directory, expected a {what} file") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read {what} file: {exc.strerror or exc}") from None
    if not data:
        raise ModelFileError(f"{path}: empty {what} file")
    return data


def _has_unknown(msg) -> bool:
    return len(UnknownFieldSet(msg)) > 0


def _parse_binary(cls, data: bytes, path: Path, what: str):
    msg = cls()
    try:
        msg.ParseFromString(data)
    except (_pb_message.DecodeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{path}: corrupt or truncated {what} file ({exc})") from None
    # protobuf skips fields it does not know; in these messages they mean garbage.
    if _has_unknown(msg):
        raise ModelFileError(f"{path}: corrupt {what} file (unknown fields in {cls.__name__})")
    return msg


@contextmanager
def _atomic_path(path: str | os.PathLike):
    """Yield a temporary name next to ``path``; move it over ``path`` only on success."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with _atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def _h5py():
    import h5py  # deferred: only HDF5 paths need it
    return h5py


# -- blobs -----------------------------------------------------------------------------------

def blob_shape(blob: caffe_pb2.BlobProto) -> tuple[int, ...]:
    """The blob's shape as Caffe's Blob::FromProto sees it (legacy 4-D fields win if present)."""
    if any(blob.HasField(f) for f in ("num", "channels", "height", "width")):
        return (blob.num, blob.channels, blob.height, blob.width)
    return tuple(int(d) for d in blob.shape.dim)


def blob_to_array(blob: caffe_pb2.BlobProto, *, diff: bool = False,
                  name: str = "blob") -> np.ndarray:
    """A float32 array of the blob's ``data`` (or ``diff``), from ``data`` or ``double_data``.

    Raises ModelFileError when the shape and the number of values disagree (``name`` says
    which blob in the message).
    """
    if _has_unknown(blob) or _has_unknown(blob.shape):
        raise ModelFileError(f"{name}: corrupt blob (unknown fields)")
    shape = blob_shape(blob)
    if any(d < 0 for d in shape):
        raise ModelFileError(f"{name}: negative dimension in shape {shape}")
    count = int(np.prod(shape, dtype=np.int64))
    single, double = (blob.diff, blob.double_diff) if diff else (blob.data, blob.double_data)
    if len(double) and not len(single):
        values = np.asarray(double, dtype=np.float64).astype(np.float32)
    else:
        values = np.asarray(single, dtype=np.float32)
    if values.size != count:
        field = "diff" if diff else "data"
        raise ModelFileError(f"{name}: shape {shape} holds {count} values but {field} has "
                             f"{values.size}")
    return values.reshape(shape)


def array_to_blob(array, diff=None) -> caffe_pb2.BlobProto:
    """A BlobProto holding ``array`` as float32 ``data`` with an N-d ``shape`` (Blob::ToProto)."""
    arr = np.asarray(array, dtype=np.float32)
    blob = caffe_pb2.BlobProto()
    blob.shape.dim.extend(int(d) for d in arr.shape)
    blob.data.extend(arr.ravel().tolist())
    if diff is not None:
        d = np.asarray(diff, dtype=np.float32)
        if d.shape != arr.shape:
            raise ValueError(f"diff shape {d.shape} differs from data shape {arr.shape}")
        blob.diff.extend(d.ravel().tolist())
    return blob


# -- prototxt --------------------------------------------------------------------------------

def _looks_like_text(s: str) -> bool:
    return "{" in s or "\n" in s or ":" in s


def read_prototxt(path_or_text, message_cls=caffe_pb2.NetParameter, source_name=None):
    """Parse a text-format message from a path (str or Path) or from prototxt text itself.

    A str is taken as text when no such file exists and it contains ``{``, ``:`` or a newline.
    Errors are PrototxtError ``path:line:col: message`` (``source_name`` or ``<text>`` for text).
    """
    if isinstance(path_or_text, bytes):
        path_or_text = path_or_text.decode("utf-8")
    if isinstance(path_or_text, os.PathLike):
        path, text = Path(path_or_text), None
    elif isinstance(path_or_text, str):
        if os.path.isfile(path_or_text) or not _looks_like_text(path_or_text):
            path, text = Path(path_or_text), None
        else:
            path, text = None, path_or_text
    else:
        raise TypeError(f"read_prototxt expects a path or prototxt text, got "
                        f"{type(path_or_text).__name__}")
    if path is not None:
        name = source_name or str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise PrototxtError(name, None, None, "no such file") from None
        except IsADirectoryError:
            raise PrototxtError(name, None, None, "is a directory, expected a prototxt") from None
        except UnicodeDecodeError as exc:
            raise PrototxtError(name, None, None, f"not UTF-8 text ({exc.reason})") from None
        except OSError as exc:
            raise PrototxtError(name, None, None, f"cannot read: {exc.strerror or exc}") from None
    else:
        name = source_name or "<text>"
    msg = message_cls()
    try:
        text_format.Merge(text, msg)
    except text_format.ParseError as exc:
        raise PrototxtError(name, exc.GetLine(), exc.GetColumn(), _parse_message(exc)) from None
    return msg


def _parse_message(exc: text_format.ParseError) -> str:
    """ParseError's text without the "line:col : " prefix it adds itself."""
    text = str(exc)
    line, col = exc.GetLine(), exc.GetColumn()
    if line is not None:
        prefix = f"{line}:{col} : " if col else f"{line} : "
        if text.startswith(prefix):
            return text[len(prefix):]
    return text


def write_prototxt(path, message) -> None:
    """Write ``message`` in text format (atomically)."""
    _write_bytes_atomic(path, text_format.MessageToString(message).encode("utf-8"))


def read_net_param(path_or_text_or_message, source_name=None) -> caffe_pb2.NetParameter:
    """A NetParameter from a prototxt path/text or a message (copied), upgraded like Caffe."""
    src = path_or_text_or_message
    if isinstance(src, caffe_pb2.NetParameter):
        net = caffe_pb2.NetParameter()
        net.CopyFrom(src)
    else:
        net = read_prototxt(src, caffe_pb2.NetParameter, source_name)
        if source_name is None and isinstance(src, (str, os.PathLike)) and os.path.isfile(src):
            source_name = os.fspath(src)
    return upgrade_net(net, source_name)


def read_solver_param(path_or_text, source_name=None) -> caffe_pb2.SolverParameter:
    """A SolverParameter from a prototxt, with the legacy ``solver_type`` upgraded to ``type``."""
    solver = read_prototxt(path_or_text, caffe_pb2.SolverParameter, source_name)
    if source_name is None and isinstance(path_or_text, (str, os.PathLike)) \
            and os.path.isfile(path_or_text):
        source_name = os.fspath(path_or_text)
    return upgrade_solver(solver, source_name or "<text>")


# -- caffemodel ------------------------------------------------------------------------------

def _layer_blob_lists(net: caffe_pb2.NetParameter, where: str) -> "OrderedDict[str, list]":
    """Layer name -> blobs of a NetParameter in V2, V1 or V0 form (Caffe copies by name)."""
    out: OrderedDict[str, list[np.ndarray]] = OrderedDict()
    entries = [(l.name, l.blobs) for l in net.layer]
    for v1 in net.layers:
        if v1.HasField("layer"):
            entries.append((v1.layer.name or v1.name, v1.layer.blobs))
        else:
            entries.append((v1.name, v1.blobs))
    for name, blobs in entries:
        arrays = [blob_to_array(b, name=f"{where}: layer '{name}' blob {i}")
                  for i, b in enumerate(blobs)]
        # Caffe copies every source layer in turn, so a later layer of the same name wins.
        if name not in out or arrays:
            out[name] = arrays
    return out


def read_caffemodel_proto(path) -> caffe_pb2.NetParameter:
    """The binary .caffemodel as a NetParameter (not upgraded), validated."""
    path = Path(path)
    net = _parse_binary(caffe_pb2.NetParameter, _read_bytes(path, "caffemodel"), path,
                        "caffemodel")
    if not len(net.layer) and not len(net.layers):
        raise ModelFileError(f"{path}: not a caffemodel (no layers)")
    _layer_blob_lists(net, str(path))  # validates every blob
    return net


def read_caffemodel(path) -> "OrderedDict[str, list[np.ndarray]]":
    """Layer name -> list of float32 arrays, from a binary .caffemodel or a .caffemodel.h5.

    Every layer of the file is listed, those without parameters with an empty list.
    """
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"{path}: no such caffemodel file")
    if _is_h5(path):
        return _read_caffemodel_h5(path)
    net = _parse_binary(caffe_pb2.NetParameter, _read_bytes(path, "caffemodel"), path,
                        "caffemodel")
    if not len(net.layer) and not len(net.layers):
        raise ModelFileError(f"{path}: not a caffemodel (no layers)")
    return _layer_blob_lists(net, str(path))


def _h5_indexed_datasets(group, where: str) -> list[np.ndarray]:
    h5py = _h5py()
    names = [k for k, v in group.items() if isinstance(v, h5py.Dataset)]
    try:
        order = sorted(int(k) for k in names)
    except ValueError:
        raise ModelFileError(f"{where}: dataset names must be blob indices, got {sorted(names)}") \
            from None
    if order != list(range(len(order))):
        raise ModelFileError(f"{where}: blob indices {order} are not 0..{len(order) - 1}")
    return [np.asarray(group[str(i)][()], dtype=np.float32) for i in order]


def _read_caffemodel_h5(path: Path) -> "OrderedDict[str, list[np.ndarray]]":
    h5py = _h5py()
    out: OrderedDict[str, list[np.ndarray]] = OrderedDict()
    try:
        with h5py.File(path, "r") as f:
            if "data" not in f or not isinstance(f["data"], h5py.Group):
                raise ModelFileError(f"{path}: not a Caffe HDF5 model (no 'data' group)")

            def walk(group, prefix):
                subgroups = [(k, v) for k, v in group.items() if isinstance(v, h5py.Group)]
                has_data = any(isinstance(v, h5py.Dataset) for v in group.values())
                if prefix and (has_data or not subgroups):
                    out[prefix] = _h5_indexed_datasets(group, f"{path}: layer '{prefix}'")
                for key, sub in subgroups:
                    walk(sub, f"{prefix}/{key}" if prefix else key)

            walk(f["data"], "")
    except PosenetEulerError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ModelFileError(f"{path}: corrupt HDF5 model ({exc})") from None
    return out


def _as_blob_mapping(source, where: str) -> "OrderedDict[str, list[np.ndarray]]":
    if isinstance(source, caffe_pb2.NetParameter):
        return _layer_blob_lists(source, where)
    if isinstance(source, Mapping):
        return OrderedDict((str(k), [np.asarray(a, dtype=np.float32) for a in v])
                           for k, v in source.items())
    raise TypeError("write_caffemodel expects a NetParameter or a mapping of layer name -> "
                    f"arrays, got {type(source).__name__}")


def write_caffemodel(path, source, format: str | None = None) -> None:
    """Write weights as a binary .caffemodel (``format="binary"``) or Caffe's HDF5 (``"h5"``).

    ``source`` is a NetParameter with blobs (written as is in binary form) or a mapping
    layer name -> arrays. ``format=None`` picks "h5" for paths ending in ``.h5``.
    """
    path = Path(path)
    fmt = format or ("h5" if path.suffix == ".h5" else "binary")
    if fmt == "binary":
        if isinstance(source, caffe_pb2.NetParameter):
            net = source
        else:
            net = caffe_pb2.NetParameter()
            for name, arrays in _as_blob_mapping(source, str(path)).items():
                layer = net.layer.add(name=name)
                for a in arrays:
                    layer.blobs.append(array_to_blob(a))
        _write_bytes_atomic(path, net.SerializeToString())
    elif fmt == "h5":
        mapping = _as_blob_mapping(source, str(path))
        h5py = _h5py()
        with _atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                data = f.create_group("data")
                for name, arrays in mapping.items():
                    group = data.require_group(name)  # "a/b" nests, as HDF5 paths do
                    for i, a in enumerate(arrays):
                        group.create_dataset(str(i), data=np.asarray(a, dtype=np.float32))
    else:
        raise ValueError(f"unknown caffemodel format {format!r} (use 'binary' or 'h5')")


# -- binaryproto -----------------------------------------------------------------------------

def read_binaryproto(path) -> np.ndarray:
    """A BlobProto file (e.g. a mean file) as a float32 array of the blob's full shape."""
    path = Path(path)
    blob = _parse_binary(caffe_pb2.BlobProto, _read_bytes(path, "binaryproto"), path,
                         "binaryproto")
    array = blob_to_array(blob, name=str(path))
    if array.size == 0:
        # A valid but empty BlobProto is what a file cut after its header parses as.
        raise ModelFileError(f"{path}: binaryproto holds no values (shape {array.shape})")
    return array


def write_binaryproto(path, array) -> None:
    _write_bytes_atomic(path, array_to_blob(array).SerializeToString())


# -- solverstate -----------------------------------------------------------------------------

def read_solverstate(path) -> caffe_pb2.SolverState:
    """A SolverState from a binary .solverstate or a .solverstate.h5, blobs validated."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"{path}: no such solverstate file")
    if _is_h5(path):
        return _read_solverstate_h5(path)
    state = _parse_binary(caffe_pb2.SolverState, _read_bytes(path, "solverstate"), path,
                          "solverstate")
    for i, blob in enumerate(state.history):
        blob_to_array(blob, name=f"{path}: history {i}")
    return state


def _h5_int(f, key: str, path: Path) -> int:
    if key not in f:
        raise ModelFileError(f"{path}: not a Caffe HDF5 solverstate (no '{key}')")
    value = np.asarray(f[key][()]).ravel()
    if value.size != 1:
        raise ModelFileError(f"{path}: '{key}' should hold one integer, has {value.size} values")
    return int(value[0])


def _read_solverstate_h5(path: Path) -> caffe_pb2.SolverState:
    h5py = _h5py()
    state = caffe_pb2.SolverState()
    try:
        with h5py.File(path, "r") as f:
            state.iter = _h5_int(f, "iter", path)
            state.current_step = _h5_int(f, "current_step", path)
            if "learned_net" in f:
                raw = f["learned_net"][()]
                if isinstance(raw, np.ndarray):
                    raw = raw.ravel()[0]
                state.learned_net = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
            if "history" in f:
                for a in _h5_indexed_datasets(f["history"], f"{path}: history"):
                    state.history.append(array_to_blob(a))
    except PosenetEulerError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ModelFileError(f"{path}: corrupt HDF5 solverstate ({exc})") from None
    return state


def write_solverstate(path, state: caffe_pb2.SolverState, format: str | None = None) -> None:
    """Write a SolverState in binary form or Caffe's HDF5 layout (``format=None``: by suffix)."""
    path = Path(path)
    fmt = format or ("h5" if path.suffix == ".h5" else "binary")
    if fmt == "binary":
        _write_bytes_atomic(path, state.SerializeToString())
        return
    if fmt != "h5":
        raise ValueError(f"unknown solverstate format {format!r} (use 'binary' or 'h5')")
    h5py = _h5py()
    with _atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("iter", data=np.array([state.iter], dtype=np.int32))
            # H5LTmake_dataset_string: a scalar, NUL-terminated fixed-length string.
            raw = state.learned_net.encode("utf-8")
            tid = h5py.h5t.C_S1.copy()
            tid.set_size(len(raw) + 1)
            tid.set_strpad(h5py.h5t.STR_NULLTERM)
            space = h5py.h5s.create(h5py.h5s.SCALAR)
            dset = h5py.h5d.create(f.id, b"learned_net", tid, space)
            dset.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array(raw + b"\0", dtype=f"S{len(raw) + 1}"),
                       mtype=tid)
            f.create_dataset("current_step", data=np.array([state.current_step], dtype=np.int32))
            history = f.create_group("history")
            for i, blob in enumerate(state.history):
                history.create_dataset(str(i), data=blob_to_array(blob, name=f"history {i}"))


__all__ = [
    "read_prototxt", "write_prototxt", "read_net_param", "read_solver_param",
    "read_caffemodel", "read_caffemodel_proto", "write_caffemodel", "blob_shape",
    "blob_to_array", "array_to_blob", "read_binaryproto", "write_binaryproto",
    "read_solverstate", "write_solverstate",
]
