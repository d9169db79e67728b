"""posenet_euler.pycaffe against real Caffe: every layer case of layers.h5 run the pycaffe way
(weights and inputs written through ``blob.data``, top diffs through ``blob.diff``, then
``forward()`` / ``backward()``), every blob, input diff and parameter diff compared."""
import h5py
import numpy as np
import pytest

import posenet_euler.pycaffe as caffe
from golden_utils import rel_err, unescape

TOL = 1e-4


def _cases():
    from conftest import golden_root
    with h5py.File(golden_root() / "layers.h5", "r") as f:
        return sorted(f.keys())


def _attr(group, key):
    v = group.attrs[key]
    return v.decode() if isinstance(v, bytes) else str(v)


@pytest.mark.parametrize("case", _cases())
def test_layer_case_the_pycaffe_way(golden_dir, case):
    with h5py.File(golden_dir / "layers.h5", "r") as f:
        g = f[case]
        phase = caffe.TRAIN if _attr(g, "phase") == "TRAIN" else caffe.TEST
        net = caffe.Net(caffe_pb2_text(g), phase)
        for lname in g.get("params", {}):
            for i in g["params"][lname]:
                net.params[unescape(lname)][int(i)].data[...] = np.asarray(g["params"][lname][i])
        for k, v in g["inputs"].items():
            blob = net.blobs[unescape(k)]
            v = np.asarray(v)
            if blob.shape != v.shape:
                blob.reshape(*v.shape)
            blob.data[...] = v
        net.forward()
        errs = {}
        for k, v in g["outputs"].items():
            name = unescape(k)
            if "_split_" in name:    # Caffe's Split blobs are not listed (see pycaffe/net.py)
                continue
            errs[f"output {name}"] = rel_err(net.blobs[name].data, v)
        if "bottom_diff" in g or "param_diff" in g:
            for k, d in g.get("top_diff", {}).items():
                net.blobs[unescape(k)].diff[...] = np.asarray(d).reshape(net.blobs[unescape(k)].shape)
            net.backward()
            for k, v in g.get("bottom_diff", {}).items():
                errs[f"bottom_diff {k}"] = rel_err(net.blobs[unescape(k)].diff, v)
            for lname in g.get("param_diff", {}):
                for i, v in g["param_diff"][lname].items():
                    errs[f"param_diff {lname}[{i}]"] = rel_err(
                        net.params[unescape(lname)][int(i)].diff, v)
    bad = {k: e for k, e in errs.items() if not e <= TOL}
    assert errs and not bad, bad


def caffe_pb2_text(group) -> str:
    return _attr(group, "prototxt")


@pytest.mark.slow
def test_googlenet_posenet_the_pycaffe_way(golden_dir):
    """The whole div8 GoogLeNet PoseNet-Euler of nets.h5: its 155 stored blobs, the data diff and
    all 68 parameter diffs, through blob.data / blob.diff and the layer-by-layer backward."""
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        g = f["posenet_euler_googlenet_div8"]
        net = caffe.Net(caffe_pb2_text(g), caffe.TEST)
        for lname in g["params"]:
            for i in g["params"][lname]:
                net.params[unescape(lname)][int(i)].data[...] = np.asarray(g["params"][lname][i])
        for k, v in g["inputs"].items():
            net.blobs[unescape(k)].data[...] = np.asarray(v)
        net.forward()
        net.backward()
        errs = {f"output {k}": rel_err(net.blobs[unescape(k)].data, v)
                for k, v in g["outputs"].items() if "_split_" not in unescape(k)}
        errs.update({f"bottom_diff {k}": rel_err(net.blobs[unescape(k)].diff, v)
                     for k, v in g["bottom_diff"].items()})
        for lname in g["param_diff"]:
            for i, v in g["param_diff"][lname].items():
                errs[f"param_diff {lname}[{i}]"] = rel_err(
                    net.params[unescape(lname)][int(i)].diff, v)
    bad = {k: e for k, e in errs.items() if not e <= TOL}
    assert len(errs) > 200 and not bad, bad
