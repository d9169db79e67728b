"""pycaffe's ``caffe.net_spec``: nets written as Python calls (python/caffe/net_spec.py).

``L.Convolution(bottom, kernel_size=3, num_output=8)`` is a layer; keyword arguments go into the
layer's own parameter message (``convolution_param``) when it has that field, else into the
LayerParameter (``param=[...]``, ``loss_weight``, ``include``); a ``*_param`` keyword goes to the
LayerParameter as given. Dicts become messages, lists repeated fields, and a single value for a
repeated field a one-element list. ``ntop=N`` gives N tops (0: a layer with none),
``in_place=True`` reuses the bottoms as tops. ``NetSpec`` names tops (and so their layers) by the
attribute they are assigned to; unnamed ones are ``<Type><k>`` counting per type, in the order
``to_proto`` reaches them, as Caffe's generator does. ``P.Pooling.MAX`` is
``caffe_pb2.PoolingParameter.MAX``.
"""
from __future__ import annotations

from collections import Counter, OrderedDict

from ..caffe import caffe_pb2


def param_name_dict() -> dict[str, str]:
    """Layer type -> its parameter field stem: {'Convolution': 'convolution', ...}, read from
    LayerParameter's ``*_param`` fields and their message types."""
    out = {}
    for field in caffe_pb2.LayerParameter.DESCRIPTOR.fields:
        if field.name.endswith("_param") and field.message_type is not None:
            kind = field.message_type.name
            if kind.endswith("Parameter"):
                out[kind[: -len("Parameter")]] = field.name[: -len("_param")]
    return out


_PARAM_NAMES = param_name_dict()


def assign_proto(proto, name: str, value) -> None:
    """Set field ``name`` of message ``proto`` from a Python value (recursively)."""
    field = getattr(proto, name)
    repeated = hasattr(field, "extend")
    if repeated and not isinstance(value, list):
        value = [value]
    if isinstance(value, list):
        if value and isinstance(value[0], dict):
            for item in value:
                sub = field.add()
                for k, v in item.items():
                    assign_proto(sub, k, v)
        else:
            field.extend(value)
    elif isinstance(value, dict):
        for k, v in value.items():
            assign_proto(field, k, v)
    else:
        setattr(proto, name, value)


class Top:
    """One output blob of a layer (``fn``), the ``n``-th."""

    def __init__(self, fn: "Function", n: int):
        self.fn, self.n = fn, n

    def to_proto(self) -> caffe_pb2.NetParameter:
        return to_proto(self)

    def _to_proto(self, layers, names, autonames):
        return self.fn._to_proto(layers, names, autonames)


class Function:
    """A layer: its type, bottom Tops and keyword parameters."""

    def __init__(self, type_name: str, inputs, params: dict):
        for i, top in enumerate(inputs):
            if not isinstance(top, Top):
                raise TypeError(f"{type_name} input {i} is not a Top (type is {type(top)})")
        self.type_name = type_name
        self.inputs = tuple(inputs)
        params = dict(params)
        self.ntop = params.pop("ntop", 1)
        self.in_place = params.pop("in_place", False)
        self.params = params
        self.tops = tuple(Top(self, i) for i in range(self.ntop))

    def _top_name(self, top: Top, names, autonames) -> str:
        if top not in names:
            autonames[top.fn.type_name] += 1
            names[top] = f"{top.fn.type_name}{autonames[top.fn.type_name]}"
        return names[top]

    def _name(self, names, autonames) -> str:
        if self not in names:
            if self.ntop > 0:
                names[self] = self._top_name(self.tops[0], names, autonames)
            else:
                autonames[self.type_name] += 1
                names[self] = f"{self.type_name}{autonames[self.type_name]}"
        return names[self]

    def _to_proto(self, layers, names, autonames) -> None:
        if self in layers:
            return
        bottoms = []
        for top in self.inputs:
            top._to_proto(layers, names, autonames)
            bottoms.append(layers[top.fn].top[top.n])
        lp = caffe_pb2.LayerParameter(type=self.type_name)
        lp.bottom.extend(bottoms)
        if self.in_place:
            lp.top.extend(lp.bottom)
        else:
            lp.top.extend(self._top_name(t, names, autonames) for t in self.tops)
        lp.name = self._name(names, autonames)
        stem = _PARAM_NAMES.get(self.type_name)
        for key, value in self.params.items():
            if key.endswith("param") or stem is None:
                assign_proto(lp, key, value)
                continue
            try:
                assign_proto(getattr(lp, stem + "_param"), key, value)
            except AttributeError:
                assign_proto(lp, key, value)
        layers[self] = lp


def to_proto(*tops: Top) -> caffe_pb2.NetParameter:
    """A NetParameter with every layer needed to compute ``tops`` (names generated)."""
    layers, autonames = OrderedDict(), Counter()
    for top in tops:
        top._to_proto(layers, {}, autonames)
    net = caffe_pb2.NetParameter()
    net.layer.extend(layers.values())
    return net


class NetSpec:
    """Tops assigned as attributes (``n.conv1 = L.Convolution(n.data, ...)``) take those names."""

    def __init__(self):
        super().__setattr__("tops", OrderedDict())

    def __setattr__(self, name, value):
        self.tops[name] = value

    def __getattr__(self, name):
        try:
            return self.tops[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setitem__(self, key, value):
        self.tops[key] = value

    def __getitem__(self, key):
        return self.tops[key]

    def to_proto(self) -> caffe_pb2.NetParameter:
        names = {top: name for name, top in self.tops.items()}
        layers, autonames = OrderedDict(), Counter()
        for top in self.tops.values():
            top._to_proto(layers, names, autonames)
        net = caffe_pb2.NetParameter()
        net.layer.extend(layers.values())
        return net


class Layers:
    """``L.<Type>(*bottoms, **params)``: a Top, a tuple of Tops (ntop > 1) or the Function."""

    def __getattr__(self, type_name: str):
        if type_name.startswith("__"):
            raise AttributeError(type_name)

        def make(*bottoms, **params):
            fn = Function(type_name, bottoms, params)
            if fn.ntop == 0:
                return fn
            return fn.tops[0] if fn.ntop == 1 else fn.tops
        return make


class Parameters:
    """``P.<Type>.<CONSTANT>``: the enum value of ``<Type>Parameter``."""

    def __getattr__(self, type_name: str):
        if type_name.startswith("__"):
            raise AttributeError(type_name)
        message = getattr(caffe_pb2, type_name + "Parameter")

        class _Enum:
            def __getattr__(self, constant):
                return getattr(message, constant)
        return _Enum()


layers = Layers()
params = Parameters()

__all__ = ["NetSpec", "layers", "params", "to_proto", "assign_proto", "param_name_dict", "Top",
           "Function"]
