"""Non-finite numbers in a parsed solver or net: refused when the file is read.

Caffe's text parser accepts ``nan`` and ``inf`` for any float field, and a ``gamma: nan``, a
``base_lr: nan`` or an ``lr_mult: inf`` then trains to "Optimization Done" with weights that are
all NaN.  No float field of caffe.proto has a meaning for NaN or infinity (the "unset" values are
finite: ``clip_gradients: -1``, ``base: -1``), so every one is refused, named by its path
(``layer 'fc' param[0].lr_mult``).  ``blobs`` (weights given in the prototxt) are data; the net
checks them where it copies them, as it checks a caffemodel's.
"""
from __future__ import annotations

import math

from google.protobuf.descriptor import FieldDescriptor

_FLOATS = (FieldDescriptor.TYPE_FLOAT, FieldDescriptor.TYPE_DOUBLE)
_SKIPPED = {"blobs"}          # weights: checked with the shapes when they are copied


def non_finite_field(msg, path: str = "") -> str | None:
    """The path and value of the first NaN or infinite float field in ``msg`` (depth first, in
    field order), or None."""
    for field, value in msg.ListFields():
        if field.name in _SKIPPED:
            continue
        name = f"{path}.{field.name}" if path else field.name
        repeated = getattr(field, "is_repeated", None)
        if repeated is None:          # protobuf < 5.28 has no is_repeated
            repeated = field.label == FieldDescriptor.LABEL_REPEATED
        values = list(value) if repeated else [value]
        for i, v in enumerate(values):
            where = f"{name}[{i}]" if repeated else name
            if field.type in _FLOATS:
                if not math.isfinite(v):
                    return f"{where}: {v}"
            elif field.type == FieldDescriptor.TYPE_MESSAGE:
                found = non_finite_field(v, where)
                if found:
                    return found
    return None


def may_hold_non_finite(msg) -> bool:
    """False when no 4 or 8 bytes of the message's wire form can be a NaN or infinite float or
    double (exponent bits all set); then no field walk is needed.  The walk costs ~0.1 ms a
    layer in Python (9.6 s for a 100,000-layer net under load 5.8); this screen, one
    serialization and a few numpy passes, 0.35 s.  Names and other bytes rarely match; when they
    do, the walk decides."""
    import numpy as np
    b = np.frombuffer(msg.SerializeToString(), dtype=np.uint8)
    if b.size < 4:
        return False
    f32 = ((b[3:] & 0x7F) == 0x7F) & ((b[2:-1] & 0x80) == 0x80)
    f64 = ((b[7:] & 0x7F) == 0x7F) & ((b[6:-1] & 0xF0) == 0xF0) if b.size >= 8 else f32[:0]
    return bool(f32.any() or f64.any())


def check_net_finite(net, source: str, error) -> None:
    """Refuse a NetParameter with a non-finite float, naming the layer and the field."""
    if not may_hold_non_finite(net):
        return
    for kind, layers in (("layer", net.layer), ("layers", net.layers)):
        for layer in layers:
            found = non_finite_field(layer)
            if found:
                raise error(f"{source}: layer '{layer.name}': {_say(found)}")
    rest = type(net)()
    rest.CopyFrom(net)
    del rest.layer[:], rest.layers[:]
    found = non_finite_field(rest)
    if found:
        raise error(f"{source}: {_say(found)}")


def check_solver_finite(solver, source: str, error) -> None:
    """Refuse a SolverParameter with a non-finite float (base_lr, gamma, momentum, delta, ...;
    an inline net_param is checked layer by layer)."""
    if solver.HasField("net_param"):
        check_net_finite(solver.net_param, f"{source}: net_param", error)
    for net in solver.test_net_param:
        check_net_finite(net, f"{source}: test_net_param", error)
    rest = type(solver)()
    rest.CopyFrom(solver)
    rest.ClearField("net_param")
    rest.ClearField("test_net_param")
    found = non_finite_field(rest)
    if found:
        raise error(f"{source}: {_say(found)}")


def _say(found: str) -> str:
    field, value = found.rsplit(": ", 1)
    return (f"{field} is {value}; a solver or net field must be a finite number (NaN or "
            f"infinity would train to NaN weights)")
