"""Reliability: mutated real prototxts either build or raise a PosenetEulerError naming a
file:line or a layer (never another exception type, never a hang, never a huge allocation)."""
from __future__ import annotations

import collections
import re
import signal
from pathlib import Path

import h5py
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

import posenet_euler
from posenet_euler.errors import NetError, PosenetEulerError, PrototxtError

ROOT = Path(__file__).resolve().parents[1]
OUTCOMES: collections.Counter = collections.Counter()
GOLDEN_CASES = ("conv_basic", "deconv", "concat_axis1", "batchnorm_train", "pool_max_ceil_7",
                "slice_posenet", "innerproduct_axis2", "eltwise_sum_coeff", "flatten_reshape",
                "v1_format_posenet_head", "lrn_across", "softmax_loss_ignore")
ABSURD = ("0", "-1", "1", "2", "3", "7", "2147483648", "4294967295", "99999999999", "1e30",
          "0.5", "-3")


def _posenet_text(blocks: int | None) -> str:
    """PoseNet's V1 train net with Input blobs instead of its LMDB layers (first ``blocks``)."""
    txt = (ROOT / "caffe_models/posenet_original/train_posenet.prototxt").read_text()
    head, *layers = txt.split("\nlayers {")
    layers = layers[2:]   # the TRAIN and TEST Data layers
    if blocks is not None:
        layers = layers[:blocks]
    return (head + '\ninput: "data" input_shape { dim: 1 dim: 3 dim: 224 dim: 224 }\n'
            'input: "label" input_shape { dim: 1 dim: 7 }'
            + "".join("\nlayers {" + b for b in layers))


def _golden_texts(golden_dir) -> list[tuple[str, str, str]]:
    out = []
    with h5py.File(Path(golden_dir) / "layers.h5", "r") as f:
        for name in GOLDEN_CASES:
            if name in f:
                g = f[name]
                phase = g.attrs.get("phase", "TEST")
                phase = phase.decode() if isinstance(phase, bytes) else str(phase)
                prototxt = g.attrs["prototxt"]
                prototxt = prototxt.decode() if isinstance(prototxt, bytes) else str(prototxt)
                out.append((name, prototxt, phase if phase in ("TRAIN", "TEST") else "TEST"))
    return out


# -- mutations: each takes the text and a hypothesis `data` and returns the mutated text ----------
NUM = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?:e[+-]?\d+)?(?![\w.])")


def _lines(data, text):
    lines = text.split("\n")
    return lines, data.draw(st.integers(0, max(len(lines) - 1, 0)))


def m_delete_line(data, text):
    lines, i = _lines(data, text)
    del lines[i]
    return "\n".join(lines)


def m_swap_numbers(data, text):
    nums = list(NUM.finditer(text))
    if len(nums) < 2:
        return text
    i, j = data.draw(st.integers(0, len(nums) - 1)), data.draw(st.integers(0, len(nums) - 1))
    a, b = sorted((nums[i], nums[j]), key=lambda m: m.start())
    if a.start() == b.start():
        return text
    return (text[:a.start()] + b.group() + text[a.end():b.start()] + a.group() + text[b.end():])


def m_absurd_number(data, text):
    nums = list(NUM.finditer(text))
    if not nums:
        return text
    m = nums[data.draw(st.integers(0, len(nums) - 1))]
    return text[:m.start()] + data.draw(st.sampled_from(ABSURD)) + text[m.end():]


def m_unknown_field(data, text):
    lines, i = _lines(data, text)
    lines.insert(i, data.draw(st.sampled_from(("bogus_field: 3", "frobnicate { x: 1 }",
                                               'layer { name: "z" bogus: 1 }'))))
    return "\n".join(lines)


def _sub_nth(data, pattern, text, repl):
    ms = list(re.finditer(pattern, text))
    if not ms:
        return text
    m = ms[data.draw(st.integers(0, len(ms) - 1))]
    return text[:m.start()] + m.expand(repl) + text[m.end():]


def m_unknown_type(data, text):
    text = _sub_nth(data, r'type: "\w+"', text, 'type: "NoSuchLayer"')
    return _sub_nth(data, r"type: [A-Z_]+\b", text, "type: NO_SUCH_LAYER")


def m_wrong_enum(data, text):
    return _sub_nth(data, r"(\w+): ([A-Z][A-Z_0-9]+)\b", text, r"\1: \2_WRONG")


def m_duplicate_top(data, text):
    tops = re.findall(r'top: "([^"]+)"', text)
    if not tops:
        return text
    return _sub_nth(data, r'top: "[^"]+"', text, f'top: "{data.draw(st.sampled_from(tops))}"')


def m_missing_bottom(data, text):
    return _sub_nth(data, r'bottom: "[^"]+"', text, 'bottom: "nowhere"')


def m_big_kernel(data, text):
    return _sub_nth(data, r"kernel_(size|h|w): \d+", text, r"kernel_\1: 999")


def m_zero_outputs(data, text):
    return _sub_nth(data, r"num_output: \d+", text, "num_output: 0")


def m_absurd_dim(data, text):
    return _sub_nth(data, r"dim: \d+", text,
                    "dim: " + data.draw(st.sampled_from(("0", "2147483648", "-5"))))


MUTATIONS = [m_delete_line, m_swap_numbers, m_absurd_number, m_unknown_field, m_unknown_type,
             m_wrong_enum, m_duplicate_top, m_missing_bottom, m_big_kernel, m_zero_outputs,
             m_absurd_dim]


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang("building the net took more than 30 s")


def _build_mutated(data, bases, counter_key):
    name, text, phase = bases[data.draw(st.integers(0, len(bases) - 1), label="base")]
    for m in data.draw(st.lists(st.sampled_from(MUTATIONS), min_size=1, max_size=3)):
        text = m(data, text)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(30)
    try:
        posenet_euler.Net(text, phase=phase)
    except PosenetEulerError as exc:
        msg = str(exc)
        assert msg.strip(), f"{name}: empty error message"
        if isinstance(exc, PrototxtError):
            assert exc.line is not None or "<text>" in msg, msg
        else:
            assert "layer" in msg or "<text>" in msg or ":" in msg, (name, msg)
        OUTCOMES[(counter_key, type(exc).__name__)] += 1
    else:
        OUTCOMES[(counter_key, "built")] += 1
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


FUZZ = settings(max_examples=60, deadline=5000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def _one_thread_and_summary():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
    total = sum(OUTCOMES.values())
    print(f"\nprototxt fuzz: {total} cases; " + ", ".join(
        f"{k[0]}/{k[1]}={v}" for k, v in sorted(OUTCOMES.items())))


SMALL_DEPLOY = [("posenet_euler_small",
                 (ROOT / "caffe_models/posenet_euler_small/deploy.prototxt").read_text(), "TEST")]


@FUZZ
@given(st.data())
def test_fuzz_small_deploy(data):
    _build_mutated(data, SMALL_DEPLOY, "deploy")


def test_fuzz_golden_layer_cases(golden_dir):
    bases = _golden_texts(golden_dir)
    assert len(bases) >= 8

    @FUZZ
    @given(st.data())
    def run(data):
        _build_mutated(data, bases, "golden")
    run()


@settings(max_examples=30, deadline=4000, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.data())
def test_fuzz_posenet_v1_train_head(data):
    _build_mutated(data, [("posenet_head", _posenet_text(40), "TRAIN")], "posenet")


@pytest.mark.slow
@settings(max_examples=8, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.data())
def test_fuzz_posenet_v1_train_full(data):
    _build_mutated(data, [("posenet_full", _posenet_text(None), "TRAIN")], "posenet_full")


def test_fuzz_ran_cases():
    assert sum(v for (k, _), v in OUTCOMES.items() if k == "deploy") > 0
    # Every base builds unmutated, so an outcome "built" is possible and errors are real checks.
    posenet_euler.Net(SMALL_DEPLOY[0][1])
    posenet_euler.Net(_posenet_text(40), phase="TRAIN")


@pytest.mark.parametrize("text, match", [
    ('layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 65536 dim: 65536 } } }',
     "layer 'in'"),
    ('layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 2 dim: 8 } } }\n'
     'layer { name: "ip" type: "InnerProduct" bottom: "x" top: "y" '
     'inner_product_param { num_output: 2147483647 } }', "layer 'ip'"),
    ('layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 2 dim: -3 } } }',
     "layer 'in'"),
])
def test_absurd_sizes_are_refused_at_setup(text, match):
    with pytest.raises(NetError, match=match):
        posenet_euler.Net(text)
