"""``posenet-euler time``: per-layer forward/backward times like ``caffe time``."""
import io

import pytest

from posenet_euler import Net, log
from posenet_euler.cli import main
from posenet_euler.profile import benchmark

NET = """
name: "t"
layer { name: "data" type: "Input" top: "data" top: "label"
        input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } shape { dim: 2 dim: 4 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 weight_filler { type: "xavier" } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "pool" type: "Pooling" bottom: "conv" top: "pool" pooling_param { pool: MAX kernel_size: 2 stride: 2 } }
layer { name: "fc" type: "InnerProduct" bottom: "pool" top: "fc" inner_product_param { num_output: 4 } }
layer { name: "loss" type: "EuclideanLoss" bottom: "fc" bottom: "label" top: "loss" }
"""


def test_benchmark_reports_every_layer():
    net = Net(NET)
    res = benchmark(net, iterations=2, inputs={})
    assert [l["name"] for l in res["layers"]] == net.layer_names
    by = {l["name"]: l for l in res["layers"]}
    assert by["conv"]["forward_ms"] > 0 and by["conv"]["backward_ms"] > 0
    assert by["data"]["backward_ms"] == 0
    assert len(res["per_iteration_ms"]) == 2
    assert res["forward_backward_ms"] == pytest.approx(res["forward_ms"] + res["backward_ms"])


def test_time_command_prints_caffe_shaped_lines(tmp_path):
    model = tmp_path / "net.prototxt"
    model.write_text(NET)
    buf = io.StringIO()
    log.set_stream(buf)
    try:
        assert main(["time", "--model", str(model), "--iterations", "2", "--batch", "3"]) == 0
    finally:
        log.set_stream(None)
    out = buf.getvalue()
    for want in ("*** Benchmark begins ***", "Iteration: 2 forward-backward time:",
                 "conv\tforward:", "conv\tbackward:", "Average Forward pass:",
                 "Average Backward pass:", "Average Forward-Backward:", "*** Benchmark ends ***"):
        assert want in out, want


def test_time_command_rejects_zero_iterations(tmp_path, capsys):
    model = tmp_path / "net.prototxt"
    model.write_text(NET)
    assert main(["time", "--model", str(model), "--iterations", "0"]) == 2
    assert "at least 1" in capsys.readouterr().err


def test_time_command_with_fast_paths_and_without_compile(tmp_path, capsys, logbuf):
    model = tmp_path / "net.prototxt"
    model.write_text(NET)
    assert main(["time", "--model", str(model), "--iterations", "2", "--channels-last",
                 "--amp", "bf16"]) == 0
    out = logbuf.getvalue()
    assert "channels_last memory format" in out and "amp bf16 autocast" in out
    assert "conv\tbackward:" in out and "Average Forward-Backward:" in out
    assert main(["time", "--model", str(model), "--compile"]) == 2
    assert "no per-layer times" in capsys.readouterr().err


def test_layer_backward_replay_skips_bottoms_caffe_does_not_backpropagate_into():
    """As Caffe's bottom_need_backward: no diff for the data blob or the labels, so the replay of
    the first convolution times its weight gradient only; the timed pass's blobs are released
    before the replay holds its own set."""
    from posenet_euler.profile import bottoms_needing_diffs

    net = Net(NET)
    benchmark(net, iterations=1, inputs={})
    assert net.blobs == {}
    net.forward()
    needs = bottoms_needing_diffs(net)
    assert needs["conv"] == [False] and needs["relu"] == [True] and needs["loss"] == [True, False]


def test_time_prints_operations_and_gflops_per_layer_type(tmp_path):
    import torch

    model = tmp_path / "net.prototxt"
    model.write_text(NET)
    buf = io.StringIO()
    log.set_stream(buf)
    n = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "time", "--model", str(model), "--iterations", "2",
                     "--batch", "3"]) == 0
    finally:
        log.set_stream(None)
        torch.set_num_threads(n)
    out = buf.getvalue()
    # conv: 3 x 4 x 6 x 6 tops, 3 x 3 x 3 per top: 2 x 3888 x 27 + 432 bias forward; backward
    # weights and bias only (the Input blob takes no diff).
    conv = 2 * 3 * 4 * 6 * 6 * 27 + 3 * 4 * 6 * 6
    assert f"Convolution\t1 layers, {conv / 1e9:.4g} / {conv / 1e9:.4g} GFLOP, " in out
    assert "Achieved GFLOP/s per layer type (forward / backward):" in out
    assert "GFLOP counted" in out
    assert "Threads: 1 intra-op (--threads; " in out and "OMP wait policy" in out


def test_benchmark_rows_carry_the_operation_counts():
    net = Net(NET)
    by = {l["name"]: l for l in benchmark(net, iterations=1, inputs={})["layers"]}
    assert by["fc"]["forward_flops"] == 2 * 2 * 36 * 4 + 2 * 4      # 2 x 4x3x3 pooled -> 4
    assert by["relu"]["forward_flops"] == 2 * 4 * 6 * 6
