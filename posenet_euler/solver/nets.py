"""Reading a SolverParameter and building its nets the way Caffe's Solver::Init does.

Caffe opens every path (net files, snapshot prefix, learned_net) relative to the working
directory.  That is kept; when the file is not there, the solver prototxt's folder is tried, and an
error names both places.  Data sources inside the nets resolve the same way (``Net(root=...)``).
"""
from __future__ import annotations

import os
from pathlib import Path

from ..caffe import caffe_pb2
from ..caffe.io import read_net_param, read_solver_param
from ..caffe.finite import check_solver_finite
from ..caffe.upgrade import upgrade_solver
from ..errors import SolverError
from ..files import can_create_in, resolve_near
from ..net import Net


def read_param(solver, source=None):
    """``(SolverParameter, source path or None)`` from a path, prototxt text or a message (a
    message is copied). The one place a solver prototxt is parsed."""
    if isinstance(solver, caffe_pb2.SolverParameter):
        param = caffe_pb2.SolverParameter()
        param.CopyFrom(solver)
        if param.HasField("solver_type"):
            upgrade_solver(param, source or "<SolverParameter>")
        check_solver_finite(param, source or "<SolverParameter>", SolverError)
        return param, (str(source) if source else None)
    if isinstance(solver, (str, os.PathLike)) and os.path.isfile(solver):
        return read_solver_param(solver), str(solver)
    return read_solver_param(solver), (str(source) if source else None)


def resolve(path: str, source: str | None, what: str) -> Path:
    """The working directory first (Caffe), then the solver file's folder."""
    return resolve_near(path, source, what=what, error=SolverError)


def snapshot_prefix(param, source: str | None) -> str:
    """Caffe's UpgradeSnapshotPrefixProperty, plus the solver-folder fallback for the folder."""
    if not param.HasField("snapshot_prefix"):
        if source:
            return str(Path(source).with_suffix(""))
        return ""
    prefix = param.snapshot_prefix
    if prefix and os.path.isdir(prefix):
        return str(Path(prefix) / Path(source).stem) if source else os.path.join(prefix, "")
    folder = os.path.dirname(prefix)
    if folder and not os.path.isdir(folder) and source and not os.path.isabs(prefix):
        alt = Path(source).resolve().parent / prefix
        if alt.parent.is_dir():
            return str(alt)
    return prefix


def check_prefix_writable(prefix: str, source: str | None) -> None:
    folder = os.path.dirname(prefix) or "."
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK) or not can_create_in(folder):
        where = f" (solver file {source})" if source else ""
        raise SolverError(f"cannot write to snapshot prefix '{prefix}'{where}: make sure that the "
                          f"folder '{folder}' exists and is writable (looked in {Path.cwd()})")


def _merge_state(phase, net_param, override) -> caffe_pb2.NetState:
    """Solver defaults, then the net's own NetState, then train_state / test_state."""
    state = caffe_pb2.NetState()
    state.phase = phase
    state.MergeFrom(net_param.state)
    if override is not None:
        state.MergeFrom(override)
    return state


def read_net_file(path: Path, parsed: dict | None = None):
    """The NetParameter of a net file, parsed once per solver: the train net and the test nets
    built from one ``net`` file get copies of one parse (``parsed`` maps path -> message)."""
    key = str(Path(path).resolve())
    if parsed is None or key not in parsed:
        msg = read_net_param(str(path))
        if parsed is None:
            return msg
        parsed[key] = msg
    out = caffe_pb2.NetParameter()
    out.CopyFrom(parsed[key])
    return out


def train_net(param, source, seed, root, log, rank=0, world_size=1, parsed=None):
    """Caffe's InitTrainNet: exactly one of net, net_param, train_net, train_net_param."""
    given = [f for f in ("net", "net_param", "train_net", "train_net_param") if param.HasField(f)]
    if len(given) != 1:
        raise SolverError("the solver must specify exactly one train net with one of net, "
                          f"net_param, train_net, train_net_param; it gives {given or 'none'}")
    field = given[0]
    if field.endswith("_param"):
        log(f"Creating training net specified in {field}.")
        net_param, path = read_net_param(getattr(param, field)), None
    else:
        log(f"Creating training net from {'train_net' if field == 'train_net' else 'net'} file: "
            f"{getattr(param, field)}")
        path = resolve(getattr(param, field), source, f"{field}")
        net_param = read_net_file(path, parsed)
    state = _merge_state(caffe_pb2.TRAIN, net_param,
                         param.train_state if param.HasField("train_state") else None)
    return _make(net_param, state, seed, path, root, rank, world_size)


def _make(net_param, state, seed, path, root, rank=0, world_size=1):
    net_param.state.CopyFrom(state)
    phase = "TRAIN" if state.phase == caffe_pb2.TRAIN else "TEST"
    # The parsed message (its state merged) goes to the net with the file it came from, which the
    # net names in errors; the file is not read again.
    # rank / world_size let the data layers read their share in TRAIN (Caffe's Skip); the seed is
    # the same on every rank, so fillers and shuffles agree and the ranks split one data stream.
    return Net(net_param, phase=phase, stages=list(state.stage), level=int(state.level),
               seed=seed, root=root, rank=rank, world_size=world_size,
               source=str(path) if path is not None else None)


def test_nets(param, source, seed, root, log, rank=0, world_size=1, parsed=None):
    """Caffe's InitTestNets: test_net_param, then test_net files, then copies of the generic net."""
    generic = int(param.HasField("net")) + int(param.HasField("net_param"))
    if generic > 1:
        raise SolverError("both net_param and net may not be specified")
    n_specific = len(param.test_net_param) + len(param.test_net)
    if generic:
        if len(param.test_iter) < n_specific:
            raise SolverError(f"test_iter must be specified for each test network: "
                              f"{n_specific} test nets, {len(param.test_iter)} test_iter")
    elif len(param.test_iter) != n_specific:
        raise SolverError(f"test_iter must be specified for each test network: {n_specific} test "
                          f"nets, {len(param.test_iter)} test_iter")
    total = len(param.test_iter) if generic else n_specific
    if len(param.test_state) and len(param.test_state) != total:
        raise SolverError(f"test_state must be unspecified or specified once per test net "
                          f"({total} test nets, {len(param.test_state)} test_state)")
    if total and param.test_interval <= 0:
        raise SolverError(f"test_interval must be > 0 when there are test nets ({total}), got "
                          f"{param.test_interval}")
    specs = [("test_net_param", p, None) for p in param.test_net_param]
    for f in param.test_net:
        specs.append((f"test_net file: {f}", None, resolve(f, source, "test_net")))
    for _ in range(total - n_specific):
        if param.HasField("net_param"):
            specs.append(("net_param", param.net_param, None))
        else:
            specs.append((f"net file: {param.net}", None, resolve(param.net, source, "net")))
    nets = []
    for i, (label, msg, path) in enumerate(specs):
        net_param = read_net_param(msg) if msg is not None else read_net_file(path, parsed)
        state = _merge_state(caffe_pb2.TEST, net_param,
                             param.test_state[i] if len(param.test_state) else None)
        log(f"Creating test net (#{i}) specified by {label}")
        nets.append(_make(net_param, state, seed + 1 + i, path, root, rank, world_size))
    return nets


def share_trained_layers(target: Net, source: Net) -> None:
    """Caffe's ShareTrainedLayersWith: same-named layers of ``target`` use ``source``'s blobs."""
    by_name = target.layer_dict
    for name, src in zip(source.layer_names, source.layers):
        dst = by_name.get(name)
        if dst is None or not len(src.blobs):
            continue
        if len(dst.blobs) != len(src.blobs):
            raise SolverError(f"cannot share the parameters of layer '{name}' with the test net: "
                              f"{len(src.blobs)} blobs in the train net, {len(dst.blobs)} there")
        for j, (s, d) in enumerate(zip(src.blobs, dst.blobs)):
            if s is d:
                continue
            if tuple(s.shape) != tuple(d.shape):
                raise SolverError(f"cannot share param {j} weights from layer '{name}'; shape "
                                  f"mismatch: train net {tuple(s.shape)}, test net {tuple(d.shape)}")
            dst.blobs[j] = s
