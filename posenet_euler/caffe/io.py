"""Read and write Caffe's files: .prototxt, .caffemodel(.h5), .binaryproto, .solverstate(.h5).

Binary files are protobuf messages from caffe.proto; the HDF5 variants follow Caffe's
``Net::ToHDF5`` / ``SGDSolver::SnapshotSolverStateToHDF5`` layout:
``data/<layer name>/<i>`` for weights (a ``/`` in a layer name nests groups), and
``iter``, ``learned_net``, ``current_step``, ``history/<i>`` for solver states.
Every writer goes through a temporary file in the target folder and ``os.replace``.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from google.protobuf import message as _pb_message
from google.protobuf import text_format

from posenet_euler.caffe import caffe_pb2, hdf5
from posenet_euler.caffe.blobs import (
    array_to_blob, blob_shape, blob_to_array, has_unknown_fields,
)
from posenet_euler.caffe.upgrade import upgrade_net, upgrade_solver
from posenet_euler.caffe.finite import check_net_finite, check_solver_finite
from posenet_euler.errors import ModelFileError, NetError, PrototxtError, SolverError
from posenet_euler.files import atomic_write
from posenet_euler.inputs import MiB, PROTO_LIMIT, check_input, read_input

# A prototxt is text; the largest net here is ~50 KB and 100,000 layers are ~10 MB.
PROTOTXT_LIMIT = 256 * MiB


# -- helpers ---------------------------------------------------------------------------------

def _read_bytes(path: Path, what: str) -> bytes:
    """A binary Caffe file, bounded by protobuf's 2 GiB limit (Caffe's kProtoReadBytesLimit);
    FIFOs, devices and directories are refused before anything opens them."""
    data = read_input(path, what, PROTO_LIMIT, ModelFileError,
                      "the 2 GiB protobuf limit Caffe reads with")
    if not data:
        raise ModelFileError(f"{path}: empty {what} file")
    return data


def _parse_binary(cls, data: bytes, path: Path, what: str):
    msg = cls()
    try:
        msg.ParseFromString(data)
    except (_pb_message.DecodeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{path}: corrupt or truncated {what} file ({exc})") from None
    # protobuf skips fields it does not know; in these messages they mean garbage.
    if has_unknown_fields(msg):
        raise ModelFileError(f"{path}: corrupt {what} file (unknown fields in {cls.__name__})")
    return msg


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

        def _error(msg, head=f"{path}: "):
            # read_input's messages start with the path; PrototxtError puts it back itself.
            msg = msg[len(head):] if msg.startswith(head) else msg
            return PrototxtError(name, None, None, msg.replace("no such prototxt file", "no such file"))
        raw = read_input(path, "prototxt", PROTOTXT_LIMIT, _error)
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PrototxtError(name, None, None, f"not UTF-8 text ({exc.reason})") from None
    else:
        name = source_name or "<text>"
    msg = message_cls()
    try:
        # Parse, not Merge: Caffe's TextFormat::Parse refuses a singular field given twice
        # ("num_output: 4 num_output: 5"), which Merge would take as the last one.
        text_format.Parse(text, msg)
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
    atomic_write(path, text_format.MessageToString(message), what="prototxt")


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
    # Errors of the upgrade name their source like the parser's: the file, or <text>.
    where = source_name or ("<message>" if isinstance(src, caffe_pb2.NetParameter) else "<text>")
    net = upgrade_net(net, where)
    check_net_finite(net, where, NetError)
    return net


def read_solver_param(path_or_text, source_name=None) -> caffe_pb2.SolverParameter:
    """A SolverParameter from a prototxt, with the legacy ``solver_type`` upgraded to ``type``."""
    solver = read_prototxt(path_or_text, caffe_pb2.SolverParameter, source_name)
    if source_name is None and isinstance(path_or_text, (str, os.PathLike)) \
            and os.path.isfile(path_or_text):
        source_name = os.fspath(path_or_text)
    solver = upgrade_solver(solver, source_name or "<text>")
    check_solver_finite(solver, source_name or "<text>", SolverError)
    return solver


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


def _parse_caffemodel(path: Path) -> caffe_pb2.NetParameter:
    net = _parse_binary(caffe_pb2.NetParameter, _read_bytes(path, "caffemodel"), path,
                        "caffemodel")
    if not len(net.layer) and not len(net.layers):
        raise ModelFileError(f"{path}: not a caffemodel (no layers)")
    return net


def read_caffemodel_proto(path) -> caffe_pb2.NetParameter:
    """The binary .caffemodel as a NetParameter (not upgraded), every blob validated."""
    path = Path(path)
    net = _parse_caffemodel(path)
    _layer_blob_lists(net, str(path))
    return net


def read_caffemodel(path) -> "OrderedDict[str, list[np.ndarray]]":
    """Layer name -> list of float32 arrays, from a binary .caffemodel or a .caffemodel.h5.

    Every layer of the file is listed, those without parameters with an empty list. Binary
    files keep the net's layer order; HDF5 files list layers by name (HDF5 keeps no order).
    V1 and V0 caffemodels are read as well (blobs are matched by layer name).
    """
    path = Path(path)
    check_input(path, "caffemodel", None, ModelFileError)
    if hdf5.is_h5(path):
        return hdf5.read_caffemodel_h5(path)
    return _layer_blob_lists(_parse_caffemodel(path), str(path))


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
        atomic_write(path, net.SerializeToString(), what="caffemodel")
    elif fmt == "h5":
        hdf5.write_caffemodel_h5(path, _as_blob_mapping(source, str(path)))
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
    atomic_write(path, array_to_blob(array).SerializeToString(), what="binaryproto")


# -- solverstate -----------------------------------------------------------------------------

def read_solverstate(path) -> caffe_pb2.SolverState:
    """A SolverState from a binary .solverstate or a .solverstate.h5, blobs validated."""
    path = Path(path)
    check_input(path, "solverstate", None, ModelFileError)
    if hdf5.is_h5(path):
        return hdf5.read_solverstate_h5(path)
    state = _parse_binary(caffe_pb2.SolverState, _read_bytes(path, "solverstate"), path,
                          "solverstate")
    for i, blob in enumerate(state.history):
        blob_to_array(blob, name=f"{path}: history {i}")
    return state


def write_solverstate(path, state: caffe_pb2.SolverState, format: str | None = None) -> None:
    """Write a SolverState in binary form or Caffe's HDF5 layout (``format=None``: by suffix)."""
    path = Path(path)
    fmt = format or ("h5" if path.suffix == ".h5" else "binary")
    if fmt == "binary":
        atomic_write(path, state.SerializeToString(), what="solverstate")
        return
    if fmt != "h5":
        raise ValueError(f"unknown solverstate format {format!r} (use 'binary' or 'h5')")
    hdf5.write_solverstate_h5(path, state)

__all__ = [
    "read_prototxt", "write_prototxt", "read_net_param", "read_solver_param",
    "read_caffemodel", "read_caffemodel_proto", "write_caffemodel", "blob_shape",
    "blob_to_array", "array_to_blob", "read_binaryproto", "write_binaryproto",
    "read_solverstate", "write_solverstate",
]
