"""A deploy net and its weights as an ONNX file (``posenet-euler export``).

A direct converter: every layer of the TEST net becomes ONNX nodes built with ``onnx.helper`` by
the converter registered under its Caffe type (:mod:`.vision`, :mod:`.common`), from the built
:class:`~posenet_euler.net.Net`'s parsed parameters and weights. Tracing the torch module instead
would not see through the compiled pooling and LRN loops, and would bake in torch's pooling rules
rather than Caffe's. The batch axis of every input and output is dynamic (``batch``); inputs and
outputs keep the prototxt's blob names; :mod:`.metadata` records the mean image, the input
layout and the label convention.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import ExportError
from .graph import OPSET, Graph

# Layers that read data or compute a loss belong to training nets, not to what a deploy exports.
_NOT_DEPLOY = {"Data": "a data source", "ImageData": "a data source", "HDF5Data": "a data source",
               "DummyData": "a data source", "MemoryData": "a data source",
               "WindowData": "a data source", "HDF5Output": "writes files"}


def converters() -> dict:
    """The registry, filled on first use: the converters import the layers (torch), and
    ``predict --onnx`` reads this package's metadata without torch."""
    from . import common, vision  # noqa: F401  (register the converters)
    from .graph import CONVERTERS
    return CONVERTERS


@dataclass
class Exported:
    path: Path
    layers: int
    nodes: int
    parameters: int
    size_bytes: int
    inputs: dict
    outputs: list
    metadata: dict
    seconds: float

    def line(self) -> str:
        ins = ", ".join(f"{k} {'x'.join(['batch'] + [str(d) for d in v[1:]])}"
                        for k, v in self.inputs.items())
        return (f"wrote {self.path} ({self.layers} layers -> {self.nodes} ONNX nodes, opset "
                f"{OPSET}, {self.parameters:,} parameters, {self.size_bytes / 2**20:.1f} MiB; "
                f"input {ins}; outputs {', '.join(self.outputs)}) in {self.seconds:.1f}s")


def _refuse_early(lp, source) -> None:
    """Refuse a layer before the net is built (a Python layer's module is never imported)."""
    where = f" ({source})" if source else ""
    head = f"layer '{lp.name}' (type {lp.type}){where} cannot be exported to ONNX: "
    if lp.type == "Python":
        raise ExportError(head + "Python layers are refused (their forward is arbitrary Python "
                                 "code, which an ONNX graph cannot hold)")
    if lp.type in _NOT_DEPLOY:
        raise ExportError(head + f"{_NOT_DEPLOY[lp.type]}; export the deploy net, whose images "
                                 f"come from an Input layer")
    if lp.type != "Input" and lp.type not in converters():
        from ..layers.base import layer_class
        cls = layer_class(lp.type, lp.name)            # unknown to Caffe: layer_class says so
        why = ("a loss layer; export the deploy net" if cls.IS_LOSS else
               "no ONNX conversion is written for this type")
        raise ExportError(head + why)


def build_model(net, metadata_props: dict[str, str] | None = None):
    """The ONNX ModelProto of a built TEST :class:`~posenet_euler.net.Net`."""
    from onnx import TensorProto, helper

    g = Graph()
    last_write: dict[str, int] = {}
    for i, tops in enumerate(net.layer_tops):
        for t in tops:
            last_write[t] = i
    inputs = []
    for name in net.inputs:
        shape = net.blob_shapes[name]
        inputs.append(helper.make_tensor_value_info(g.claim(name), TensorProto.FLOAT,
                                                    ["batch"] + list(shape[1:])))
        g.current[name] = name
    for i, layer in enumerate(net.layer_list):
        if i in net._input_layers:
            continue
        bottoms = [g.current[b] for b in net.layer_bottoms[i]]
        tops = []
        for t in net.layer_tops[i]:
            plain = last_write[t] == i and t not in net.inputs
            tops.append(g.claim(t) if plain else g.unique(f"{t}/{layer.name}"))
        converters()[layer.param.type](g, layer, bottoms, tops)
        for t, v in zip(net.layer_tops[i], tops):
            g.current[t] = v
    outputs = [helper.make_tensor_value_info(g.current[o], TensorProto.FLOAT,
                                             ["batch"] + list(net.blob_shapes[o][1:]))
               for o in net.outputs]
    graph = helper.make_graph(g.nodes, net.name or "net", inputs, outputs, g.initializers)
    model = helper.make_model(graph, producer_name="posenet-euler",
                              opset_imports=[helper.make_opsetid("", OPSET)])
    if metadata_props:
        helper.set_model_props(model, metadata_props)
    return model


def export_onnx(model, weights, out, *, lmdb=None, mean=None) -> Exported:
    """Export ``model`` (a deploy prototxt) with ``weights`` (',' separated caffemodels) to
    ``out``, written under a temporary name and renamed when complete and checked."""
    import onnx

    from ..caffe import caffe_pb2
    from ..caffe.io import read_net_param
    from ..errors import ModelFileError
    from ..files import atomic_write
    from ..net import Net, filter_layers
    from . import metadata

    t0 = time.perf_counter()
    source = str(model)
    net_param = read_net_param(model, source_name=source)
    state = caffe_pb2.NetState()
    state.CopyFrom(net_param.state)
    state.phase = caffe_pb2.TEST
    for lp in filter_layers(net_param, state):
        _refuse_early(lp, source)
    net = Net(net_param, phase="TEST", source=source)
    if not net.inputs:
        raise ExportError(f"{source}: no Input layer; the exported graph needs a named input")
    for w in str(weights).split(","):
        res = net.copy_from(w)
        if res["missing"]:
            raise ModelFileError(f"{w}: has no weights for layer(s) {', '.join(res['missing'])} "
                                 f"of net '{net.name}'; is it the right model?")
    proto = build_model(net.eval())            # a layer that cannot be exported stops here
    inputs = {n: ["batch"] + list(net.blob_shapes[n][1:]) for n in net.inputs}
    doc = metadata.describe(net_param, inputs, list(net.outputs), model=model, lmdb=lmdb,
                            mean=mean)
    if doc["label_layout"] is None and doc["rot_blob"]:  # no manifest, no model.json
        width = net.blob_shapes[doc["rot_blob"]][-1]
        doc["label_layout"] = {3: "euler", 4: "quaternion"}.get(width)
        doc["source"] += f"; layout from the width {width} of '{doc['rot_blob']}'"
    onnx.helper.set_model_props(proto, metadata.props(doc))
    try:
        onnx.checker.check_model(proto, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as exc:
        raise ExportError(f"{source}: the exported graph fails ONNX's checker: "
                          f"{str(exc).splitlines()[0]}") from None
    data = proto.SerializeToString()
    path = atomic_write(out, data, what="ONNX file")
    params = sum(p.numel() for layer in net.layer_list for p in layer.blobs)
    return Exported(Path(path), len(net.layer_list), len(proto.graph.node), params, len(data),
                    inputs, list(net.outputs), doc, time.perf_counter() - t0)
