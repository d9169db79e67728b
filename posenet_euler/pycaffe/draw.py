"""pycaffe's ``caffe.draw``: a NetParameter as a pydot graph, and as an image through graphviz.

Layers are boxes (``record`` nodes) labelled with their name, type, and for Convolution /
Deconvolution / Pooling the kernel size, stride and pad; blobs are grey octagons; an in-place
layer (one bottom, the same top) is a green box; edges out of Convolution / InnerProduct layers
carry num_output, out of a Data layer its batch size. The layout and labels are those of Caffe
1.0's python/caffe/draw.py, so a figure drawn for a paper looks the same.

Needs pydot (``pip install 'posenet-euler[draw]'``) and, for images, graphviz's ``dot`` on PATH;
without either, the call that needs it raises ImportError / RuntimeError saying which and how to
get it. ``get_pydot_graph(...).to_string()`` needs pydot only, and so does a ``.raw`` file, which
holds that dot source.
"""
from __future__ import annotations

import shutil

from ..caffe import caffe_pb2

LAYER_STYLE_DEFAULT = {"shape": "record", "fillcolor": "#6495ED", "style": "filled"}
NEURON_LAYER_STYLE = {"shape": "record", "fillcolor": "#90EE90", "style": "filled"}
BLOB_STYLE = {"shape": "octagon", "fillcolor": "#E0E0E0", "style": "filled"}
_TYPE_COLOURS = {"Convolution": "#FF5050", "Deconvolution": "#FF5050", "Pooling": "#FF9900",
                 "InnerProduct": "#CC33FF"}
_LEARNED = ("Convolution", "Deconvolution", "InnerProduct")
MISSING_PYDOT = ("caffe.draw needs pydot: pip install 'posenet-euler[draw]' (pydot), plus "
                 "graphviz's dot for images (e.g. apt-get install graphviz)")
MISSING_DOT = ("caffe.draw: graphviz's `dot` is not on PATH, so no {fmt} can be drawn; install "
               "graphviz (e.g. apt-get install graphviz), or write a .raw file (the dot source)")


def _pydot():
    try:
        import pydot
    except ImportError:
        raise ImportError(MISSING_PYDOT) from None
    return pydot


def get_pooling_types_dict() -> dict[int, str]:
    """{PoolMethod number: name}, e.g. {0: 'MAX', 1: 'AVE', 2: 'STOCHASTIC'}."""
    return {v.number: name for name, v in
            caffe_pb2.PoolingParameter.PoolMethod.DESCRIPTOR.values_by_name.items()}


def get_edge_label(layer) -> str:
    """The label of a layer's outgoing edges: batch size, num_output, or empty ('""')."""
    if layer.type == "Data":
        return f"Batch {layer.data_param.batch_size}"
    if layer.type in ("Convolution", "Deconvolution"):
        return str(layer.convolution_param.num_output)
    if layer.type == "InnerProduct":
        return str(layer.inner_product_param.num_output)
    return '""'


def get_layer_lr_mult(layer) -> tuple[float, float]:
    """(weights, bias) lr_mult of a Convolution, Deconvolution or InnerProduct layer (1.0 where
    no ParamSpec sets it); ValueError for other types or more than two ParamSpecs."""
    if layer.type not in _LEARNED:
        raise ValueError(f"{layer.type} layers do not have a learning rate multiplier")
    specs = list(layer.param)
    if len(specs) > 2:
        raise ValueError("Could not parse the learning rate multiplier")
    mults = [float(s.lr_mult) for s in specs] + [1.0] * (2 - len(specs))
    return mults[0], mults[1]


def _first(values, default):
    return values[0] if len(values) else default


def get_layer_label(layer, rankdir, display_lrm: bool = False) -> str:
    """The quoted record label of a layer node: name, (type), geometry, optional lr mult. Words
    are separated by spaces in a vertical layout (TB, BT) and by line breaks otherwise."""
    sep = " " if rankdir in ("TB", "BT") else r"\n"
    kind = layer.type
    if kind == "Pooling":
        kind = f"{kind} {get_pooling_types_dict()[layer.pooling_param.pool]}"
    parts = [layer.name, f"({kind})"]
    if layer.type == "Pooling":
        pp = layer.pooling_param
        k, s, p = pp.kernel_size, pp.stride, pp.pad
    elif layer.type in ("Convolution", "Deconvolution"):
        cp = layer.convolution_param
        k, s, p = _first(cp.kernel_size, 1), _first(cp.stride, 1), _first(cp.pad, 0)
    else:
        k = None
    if k is not None:
        parts.append(sep.join([f"kernel size: {k}", f"stride: {s}", f"pad: {p}"]))
    if display_lrm and layer.type in _LEARNED:
        w, b = get_layer_lr_mult(layer)
        if w or b:
            parts.append(f"lr mult: {w:.1f}, {b:.1f}")
    return '"' + sep.join(parts) + '"'


def choose_color_by_layertype(layertype: str) -> str:
    return _TYPE_COLOURS.get(layertype, LAYER_STYLE_DEFAULT["fillcolor"])


def _in_phase(layer, phase) -> bool:
    """Whether ``layer`` belongs to ``phase`` by its include / exclude phase rules (None: all)."""
    if phase is None:
        return True
    if len(layer.include) and len(layer.exclude):
        raise ValueError(f"layer {layer.name} has both include and exclude specified.")
    if len(layer.include):
        return any(r.phase == phase for r in layer.include)
    return not any(r.phase == phase for r in layer.exclude)


def get_pydot_graph(caffe_net, rankdir, label_edges: bool = True, phase=None,
                    display_lrm: bool = False):
    """The pydot.Dot of a NetParameter: a node per layer and per blob, an edge per bottom and top.
    ``phase`` (caffe.TRAIN / caffe.TEST) keeps that phase's layers only."""
    pydot = _pydot()
    graph = pydot.Dot(caffe_net.name or "Net", graph_type="digraph", rankdir=rankdir)
    nodes: dict = {}
    edges: list[tuple[str, str, str]] = []
    for layer in caffe_net.layer:
        if not _in_phase(layer, phase):
            continue
        key = f"{layer.name}_{layer.type}"
        in_place = len(layer.bottom) == 1 and list(layer.bottom) == list(layer.top)
        style = (NEURON_LAYER_STYLE if in_place else
                 dict(LAYER_STYLE_DEFAULT, fillcolor=choose_color_by_layertype(layer.type)))
        nodes[key] = pydot.Node(get_layer_label(layer, rankdir, display_lrm), **style)
        for b in layer.bottom:
            nodes[b + "_blob"] = pydot.Node(b, **BLOB_STYLE)
            edges.append((b + "_blob", key, '""'))
        for t in layer.top:
            nodes[t + "_blob"] = pydot.Node(t)
            edges.append((key, t + "_blob", get_edge_label(layer) if label_edges else '""'))
    for node in nodes.values():
        graph.add_node(node)
    for src, dst, label in edges:
        graph.add_edge(pydot.Edge(nodes[src], nodes[dst], label=label))
    return graph


def draw_net(caffe_net, rankdir, ext: str = "png", phase=None, display_lrm: bool = False):
    """The drawing of ``caffe_net`` in format ``ext`` (bytes from graphviz; ``raw``: the dot
    source as bytes, without graphviz)."""
    graph = get_pydot_graph(caffe_net, rankdir, phase=phase, display_lrm=display_lrm)
    if ext == "raw":
        return graph.to_string().encode()
    if shutil.which("dot") is None:
        raise RuntimeError(MISSING_DOT.format(fmt=ext))
    return graph.create(format=ext)


def draw_net_to_file(caffe_net, filename, rankdir="LR", phase=None, display_lrm: bool = False):
    """Draw ``caffe_net`` into ``filename``, its format taken from the extension (``.png``,
    ``.pdf``, ``.svg``, ``.raw`` for the dot source)."""
    from ..files import atomic_write
    ext = str(filename)[str(filename).rfind(".") + 1:]
    atomic_write(filename, draw_net(caffe_net, rankdir, ext, phase, display_lrm),
                 what="drawing")
