"""The net an evaluation runs: a deploy net (or a train_val net with its Data layers made Inputs),
its input shape, its final head's position and orientation blobs, and its trained weights."""
from __future__ import annotations

from .. import log
from ..errors import ModelFileError, NetError

ROT_TOKENS = ("rot", "euler", "wpqr", "quat")


def prepare_net_param(model):
    """(NetParameter, mean file of its TEST Data layer or None): a deploy net as is; a train_val
    net with its Data layers replaced by an Input layer of the crop size."""
    from ..caffe import caffe_pb2
    from ..caffe.io import read_net_param
    from .net_edits import replace_data_with_inputs
    net_param = read_net_param(model)
    inputs = [t for lp in net_param.layer if lp.type == "Input" for t in lp.top]
    mean_file = None
    if "data" not in inputs:
        data = [lp for lp in net_param.layer if lp.type == "Data"]
        if not data:
            raise NetError(f"{model}: no Input or Data layer gives a 'data' blob")
        test = [lp for lp in data if any(r.phase == caffe_pb2.TEST for r in lp.include)] or data
        mean_file = test[0].transform_param.mean_file or None
        replace_data_with_inputs(net_param)
        log.info(f"{model}: Data layers replaced by an Input layer (crop "
                 f"{test[0].transform_param.crop_size})")
    return net_param, mean_file


def input_shape(net_param, blob: str = "data") -> tuple[int, int, int]:
    """(C, H, W) of the Input layer's ``blob``."""
    for lp in net_param.layer:
        if lp.type == "Input" and blob in lp.top:
            shapes = list(lp.input_param.shape)
            s = shapes[list(lp.top).index(blob)] if len(shapes) > 1 else shapes[0]
            if len(s.dim) != 4:
                raise NetError(f"Input layer '{lp.name}': '{blob}' has shape {list(s.dim)}, "
                               f"expected N x C x H x W")
            return int(s.dim[1]), int(s.dim[2]), int(s.dim[3])
    raise NetError(f"net '{net_param.name}': no Input layer gives '{blob}'")


def detect_head_blobs(net_param, xyz_blob=None, rot_blob=None) -> tuple[str, str]:
    """The final head's position and orientation blobs: the last InnerProduct tops naming "xyz"
    and one of rot/euler/wpqr/quat, preferring the cls3/loss3 head."""
    tops = [t for lp in net_param.layer if lp.type == "InnerProduct" for t in lp.top]

    def pick(tokens, what):
        hits = [t for t in tops if any(k in t.lower() for k in tokens)]
        final = [t for t in hits if t.lower().startswith(("cls3", "loss3"))]
        if not (final or hits):
            raise NetError(f"net '{net_param.name}': no InnerProduct top names {'/'.join(tokens)} "
                           f"(tops: {', '.join(tops) or 'none'}); pass --{what}-blob")
        return (final or hits)[-1]

    xyz = xyz_blob or pick(("xyz",), "xyz")
    rot = rot_blob or pick(ROT_TOKENS, "rot")
    return xyz, rot


def load_net(net_param, weights, device, blobs=()):
    """A TEST :class:`~posenet_euler.net.Net` with every layer's weights from ``weights`` (','
    separated), on ``device``; each of ``blobs`` must be one of its tops."""
    from ..net import Net
    net = Net(net_param, phase="TEST")
    for w in str(weights).split(","):
        res = net.copy_from(w)
        if res["missing"]:
            raise ModelFileError(f"{w}: has no weights for layer(s) {', '.join(res['missing'])} of "
                                 f"net '{net.name}'; is it the right model?")
    net = net.to(device).eval()
    all_tops = {t for ts in net.top_names.values() for t in ts}
    for b in blobs:
        if b not in all_tops:
            raise NetError(f"net '{net.name}' has no blob '{b}'")
    return net
