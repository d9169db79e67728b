"""The solver and ``posenet-euler train`` through posenet_euler.fastpath: channels_last and bf16
train within tolerance of the float32 default, the default FastPath is bit for bit the solver
without one, an fp16 overflow skips exactly that iteration's update, and the CLI flags reach the
solver."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from posenet_euler import cli, get_solver
from posenet_euler.training import child_argv
from posenet_euler.fastpath import FastPath, compile_available

from case_utils import write_hdf5_sources

# Convolution and pooling, so channels_last has 4-D weights and activations to change.
NET = """name: "tiny_conv"
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TRAIN }
  hdf5_data_param { source: "train_list.txt" batch_size: 4 } }
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TEST }
  hdf5_data_param { source: "test_list.txt" batch_size: 2 } }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
  param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
  convolution_param { num_output: 4 kernel_size: 3 pad: 1
                      weight_filler { type: "gaussian" std: 0.3 }
                      bias_filler { type: "constant" value: 0.1 } } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "pool1" type: "Pooling" bottom: "conv1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 2 stride: 2 } }
layer { name: "ip1" type: "InnerProduct" bottom: "pool1" top: "pred"
  inner_product_param { num_output: 3 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "pred" bottom: "label" top: "loss" }
"""

SOLVER = ('net: "net.prototxt"\nbase_lr: 0.002 momentum: 0.9 lr_policy: "fixed" '
          'weight_decay: 0.001\nrandom_seed: 3\nsolver_mode: CPU\nsnapshot_after_train: false\n'
          'test_iter: 2 test_interval: 2 display: 0 max_iter: 100\n')

STEPS = 4


@pytest.fixture(autouse=True)
def quiet_one_thread(logbuf):
    return logbuf


def make_case(folder: Path, extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    write_hdf5_sources(folder, {name: (rng.normal(size=(n, 2, 6, 6)).astype(np.float32),
                                       rng.normal(size=(n, 3)).astype(np.float32))
                                for name, n in (("train", 12), ("test", 4))})
    (folder / "net.prototxt").write_text(NET)
    path = folder / "solver.prototxt"
    path.write_text(SOLVER + extra)
    return path


def _rel(a, b) -> float:
    a, b = (torch.as_tensor(x).detach().double() for x in (a, b))
    return float((a - b).abs().max() / max(float(b.abs().max()), 1e-12))


def train(folder: Path, fastpath=None, steps=STEPS, extra=""):
    """(solver, initial weights, per-iteration losses) after ``steps`` iterations."""
    s = get_solver(str(make_case(folder, extra)), fastpath=fastpath)
    init = [p.detach().clone() for p in s.params]
    losses = []
    s.callbacks.append(lambda solver: losses.append(float(solver.net.loss.detach())))
    s.step(steps)
    return s, init, losses


@pytest.fixture
def reference(tmp_path):
    # Per test, not per module: the bitwise comparison needs the same thread count (logbuf's).
    return train(tmp_path / "ref")


# Measured on this net (torch 2.13, CPU): channels_last gives the same bits (its CPU kernels may
# differ by rounding elsewhere, hence 1e-5); bf16 (8 bits of mantissa per product) differs by
# 2.6e-3 in the losses, 2.5e-3 in the weights, 1.3e-2 in their changes and 4.2e-2 in the history.
@pytest.mark.parametrize("fp,loss_tol,weight_tol,delta_tol", [
    (FastPath(channels_last=True), 1e-5, 1e-5, 1e-4),
    (FastPath(amp="bf16"), 2e-2, 2e-2, 1.5e-1),
    (FastPath(channels_last=True, amp="bf16"), 2e-2, 2e-2, 1.5e-1),
], ids=["channels_last", "bf16", "channels_last+bf16"])
def test_fast_paths_train_close_to_the_default(tmp_path, reference, fp, loss_tol, weight_tol,
                                               delta_tol, logbuf):
    ref, ref_init, ref_losses = reference
    s, init, losses = train(tmp_path / "fast", fp)
    assert s.iter == STEPS and len(losses) == STEPS
    for a, b in zip(init, ref_init):
        assert torch.equal(a, b)                  # same seeds, same fillers
    for x, r in zip(losses, ref_losses):
        assert abs(x - r) <= loss_tol * abs(r), (losses, ref_losses)
    for p, q, p0 in zip(s.params, ref.params, init):
        assert p.dtype == torch.float32           # autocast leaves the master weights float32
        assert _rel(p, q) <= weight_tol
        assert float((q - p0).detach().abs().max()) > 0
        assert _rel(p - p0, q - p0) <= delta_tol
    for h, r in zip(s.history, ref.history):
        assert _rel(h, r) <= delta_tol
    # test() ran (iterations 2 and 4 are test_interval multiples) under the same autocast.
    assert s.test_scores[0] and _rel(s.test_scores, ref.test_scores) <= loss_tol
    assert "Fast paths enabled" in logbuf.getvalue()
    if fp.channels_last:
        conv = s.net.layer_dict["conv1"].blobs[0]
        assert conv is s.params[0]
        assert conv.is_contiguous(memory_format=torch.channels_last)
        assert s.history[0].is_contiguous(memory_format=torch.channels_last)
        assert s.test_nets[0].layer_dict["conv1"].blobs[0] is conv


def test_default_fastpath_is_bitwise_the_solver_without_one(tmp_path, reference, logbuf):
    ref, _, ref_losses = reference
    s, _, losses = train(tmp_path / "fast", FastPath())
    assert losses == ref_losses
    assert s.smoothed_loss == ref.smoothed_loss and s.test_scores == ref.test_scores
    for p, q in zip([*s.params, *s.history], [*ref.params, *ref.history]):
        assert torch.equal(p, q)
    assert s._run is s.net
    assert "Fast paths: none" in logbuf.getvalue()


def test_an_overflowed_backward_skips_that_update_only(tmp_path, monkeypatch, logbuf):
    calls = []
    real = FastPath.backward

    def overflow_once(self, loss, params):
        calls.append(1)
        if len(calls) > 1:
            return real(self, loss, params)
        loss.backward()
        for p in params:            # what FastPath.backward does on inf/nan diffs
            p.grad = None
        return False

    monkeypatch.setattr(FastPath, "backward", overflow_once)
    s = get_solver(str(make_case(tmp_path, f'snapshot: 2 snapshot_prefix: "{tmp_path}/it" '
                                           'average_loss: 3\n')))
    init = [p.detach().clone() for p in s.params]
    seen = []   # (weights, history, loss) after each iteration
    s.callbacks.append(lambda solver: seen.append((
        [p.detach().clone() for p in solver.params], [h.clone() for h in solver.history],
        float(solver.net.loss.detach()))))
    s.step(3)
    assert s.iter == 3 and s.skipped_updates == 1 and len(calls) == 3
    weights, history, _ = seen[0]
    assert all(torch.equal(p, p0) for p, p0 in zip(weights, init))
    assert all(not h.any() for h in history)
    assert "Iteration 0, fp16 diffs overflowed: update skipped" in logbuf.getvalue()
    for weights, _, _ in seen[1:]:          # the next iterations update again
        assert any(not torch.equal(p, p0) for p, p0 in zip(weights, init))
    # the skipped iteration's loss is smoothed and logged like any other, the snapshot is on time
    assert s.smoothed_loss == pytest.approx(sum(l for _, _, l in seen) / 3, rel=1e-6)
    assert (tmp_path / "it_iter_2.solverstate").is_file()


def test_fp16_iter_size_accumulates_unscaled_diffs(tmp_path):
    try:
        with torch.autocast("cpu", dtype=torch.float16):
            torch.nn.functional.conv2d(torch.randn(1, 1, 3, 3), torch.randn(1, 1, 1, 1))
    except RuntimeError as exc:       # pragma: no cover - old torch builds
        pytest.skip(f"CPU float16 autocast unavailable: {exc}")
    # FastPath.backward unscales all the diffs it sees: without the solver setting the first
    # pass's aside, that half would be divided by the loss scale twice.
    fp = FastPath(amp="fp16")
    fp._scale = 2.0 ** 6        # the default 2**16 overflows this net's fp16 diffs: no update
    ref, _, ref_losses = train(tmp_path / "a", steps=2, extra="iter_size: 2\n")
    s, init, losses = train(tmp_path / "b", fp, steps=2, extra="iter_size: 2\n")
    assert s.skipped_updates == 0
    # measured: 5e-4 both (the double unscale gave 0.15 and 0.5)
    for x, r in zip(losses, ref_losses):
        assert abs(x - r) <= 5e-3 * abs(r)
    for p, q, p0 in zip(s.params, ref.params, init):
        assert _rel(p - p0, q - p0) <= 1e-2


def test_channels_last_snapshots_restore_into_the_default_layout(tmp_path):
    s, _, _ = train(tmp_path, FastPath(channels_last=True), steps=2,
                    extra=f'snapshot: 2 snapshot_prefix: "{tmp_path}/it"\n')
    state = str(tmp_path / "it_iter_2.solverstate")
    back = get_solver(str(tmp_path / "solver.prototxt"))
    back.restore(state)
    assert back.iter == 2
    for p, q in zip([*back.params, *back.history], [*s.params, *s.history]):
        assert torch.equal(p, q)                  # values in Caffe's NCHW order either way


def test_train_cli_takes_the_fast_path_flags(tmp_path, monkeypatch, logbuf):
    solver = make_case(tmp_path, 'snapshot: 2 snapshot_prefix: "tiny"\n')
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", "--solver", str(solver), "--iterations", "2", "--channels-last",
                     "--amp", "bf16", "--progress_seconds", "0"]) == 0
    text = logbuf.getvalue()
    assert "Fast paths enabled" in text and "channels_last" in text and "amp bf16" in text
    assert "Optimization Done." in text and (tmp_path / "tiny_iter_2.caffemodel").is_file()


def test_train_cli_default_is_float32_and_children_get_the_flags():
    p = cli.build_parser()
    args = p.parse_args(["train", "--solver", "s.prototxt"])
    assert not FastPath.from_args(args).enabled
    args = p.parse_args(["train", "--solver", "s.prototxt", "--channels-last", "--amp", "fp16",
                         "--cudnn-benchmark"])
    argv = child_argv(args.solver, fastpath=FastPath.from_args(args))
    assert {"--channels-last", "--amp=fp16", "--cudnn-benchmark"} <= set(argv)
    again = FastPath.from_args(p.parse_args(["train", *argv]))
    assert again == FastPath.from_args(args)


@pytest.mark.slow   # ~20 s on 2 busy cores, nearly all of it inductor compiling
def test_compiled_solver_matches_eager(tmp_path, reference):
    ok, why = compile_available()
    if not ok:
        pytest.skip(f"torch.compile unavailable: {why}")
    ref, _, ref_losses = reference
    s, init, losses = train(tmp_path / "fast", FastPath(compile=True))
    for x, r in zip(losses, ref_losses):
        assert abs(x - r) <= 1e-5 * abs(r)
    for p, q, p0 in zip(s.params, ref.params, init):
        assert _rel(p - p0, q - p0) <= 1e-4
