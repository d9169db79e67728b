"""``predict --onnx``: the pose report from an exported file alone, in a process where torch cannot
be imported, states the poses ``predict --model --weights`` states."""
import re
import subprocess
import sys

import numpy as np
import pytest

from posenet_euler.caffe.io import write_binaryproto
from posenet_euler.cli import main
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.net import Net

pytest.importorskip("onnxruntime")
NUMBER = re.compile(r"-?\d+\.(\d+)")


def _numbers(line):
    """(value, printed decimals) of every decimal number of a predict line after the image."""
    return [(float(m.group(0)), len(m.group(1))) for m in NUMBER.finditer(line.split(": ", 1)[1])]


def _no_torch(tmp_path):
    site = tmp_path / "notorch"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import sys\nsys.modules['torch'] = None\n")
    return str(site)


def _calibrated(model, seed):
    """The net with each BatchNorm's statistics set from its own input on a sample batch (as
    training would leave them), so the outputs are of a trained net's size, not 1/sqrt(eps)."""
    import torch
    net = Net(model, phase="TEST", seed=seed)
    x = torch.from_numpy(np.random.default_rng(seed).normal(0, 40, (4, 3, 64, 64)).astype(
        np.float32))
    for layer in net.layer_list:
        if layer.param.type != "BatchNorm":
            continue
        with torch.no_grad():
            net.forward(data=x)     # statistics 0 and scale factor 0: the top is x / sqrt(eps)
            v = net.blobs[layer.param.top[0]] * float(np.sqrt(layer.eps))
            v = v.transpose(0, 1).reshape(v.shape[1], -1)
            layer.blobs[0].copy_(v.mean(1))
            layer.blobs[1].copy_(v.var(1))
            layer.blobs[2].fill_(1.0)
    return net


@pytest.mark.parametrize("name", ["posenet_euler_small", "posenet_quaternion_small"])
def test_predict_onnx_without_torch_matches_predict(tmp_path, capsys, name):
    model = f"caffe_models/{name}/deploy.prototxt"
    _calibrated(model, 11).save(tmp_path / "w.caffemodel")
    rng = np.random.default_rng(4)
    write_binaryproto(tmp_path / "mean.binaryproto",
                      rng.uniform(60, 190, (1, 3, 64, 85)).astype(np.float32))
    scene = make_7scenes(tmp_path / "scene", train=((1, 3),), test=((2, 1),), size=(96, 72))
    images = sorted(str(p) for p in scene.glob("seq-*/*.color.png"))
    assert main(["export", "--model", model, "--weights", str(tmp_path / "w.caffemodel"),
                 "--onnx", str(tmp_path / "m.onnx"), "--mean",
                 str(tmp_path / "mean.binaryproto")]) == 0
    capsys.readouterr()
    assert main(["predict", *images, "--model", model, "--weights", str(tmp_path / "w.caffemodel"),
                 "--mean", str(tmp_path / "mean.binaryproto"), "--resize", "85x64"]) == 0
    want = capsys.readouterr().out.strip().splitlines()
    env = {"PYTHONPATH": _no_torch(tmp_path), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    probe = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True,
                           text=True)
    assert probe.returncode != 0 and "import of torch halted" in probe.stderr    # torch really is gone
    out = subprocess.run([sys.executable, "-m", "posenet_euler", "predict", "--onnx",
                          str(tmp_path / "m.onnx"), *images], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = out.stdout.strip().splitlines()
    assert len(got) == len(want) == len(images)
    for g, w, img in zip(got, want, images):
        assert g.startswith(img + ": position ") and w.startswith(img + ": position ")
        assert re.sub(NUMBER, "#", g) == re.sub(NUMBER, "#", w)      # same words, same fields
        nums = _numbers(w)
        scale = max(abs(v) for v, _ in nums)
        for (a, d), (b, _) in zip(_numbers(g), nums):
            # the last printed digit, or onnxruntime's float32 rounding (~1e-6 of the largest)
            assert abs(a - b) <= 1.01 * 10.0 ** -d + 1e-5 * scale, (g, w)


def test_predict_onnx_refuses_a_file_without_metadata(tmp_path):
    import onnx
    from onnx import TensorProto, helper
    from posenet_euler.errors import DataError
    from posenet_euler.paper.predict import predict_onnx
    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    onnx.save(helper.make_model(g), tmp_path / "plain.onnx")
    with pytest.raises(DataError, match="no 'posenet_euler' metadata"):
        predict_onnx(["x.png"], tmp_path / "plain.onnx")


def test_predict_needs_onnx_or_model_and_weights(capsys):
    assert main(["predict", "img.png", "--model", "deploy.prototxt"]) == 2
    assert "give --model and --weights, or --onnx" in capsys.readouterr().err
    assert main(["predict", "img.png", "--onnx", "m.onnx", "--weights", "w"]) == 2
    assert "--onnx replaces --model and --weights" in capsys.readouterr().err
