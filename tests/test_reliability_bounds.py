"""Unbounded resources refused before they are allocated: a net whose blobs and parameters add
up past the machine's memory (named: total, memory, largest layers), more than 32 axes (Caffe's
kMaxBlobAxes), a pycaffe Blob.reshape past INT_MAX or memory, an image whose header declares more
than 2**28 pixels (lmdb, predict, ImageData), --resize / synth sizes and seeds out of range, a
resume file that asks the data layers to skip 10**12 batches or nests deeper than Python's
stack.  One line, exit 2 for the commands; no file outside the run changes."""
from __future__ import annotations

import json
import struct
import time
import zlib

import pytest

from posenet_euler import Net, get_solver
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.errors import DataError, ModelFileError, NetError, SolverError
from posenet_euler.image_size import header_size
from posenet_euler.layers.python_layer import Blob, BlobError
from posenet_euler.memory import LIMIT_ENV

from reliability_utils import ENV, cli_cases, error_line, golden_solver, snap  # noqa: F401 (fixture)
from tree_hash import tree_hashes


def _ip_net(n: int, width: int = 46340) -> str:
    text = f'layer {{ name: "in" type: "Input" top: "x0" input_param {{ shape {{ dim: 1 dim: {width} }} }} }}\n'
    for i in range(n):
        text += (f'layer {{ name: "fc{i}" type: "InnerProduct" bottom: "x{i}" top: "x{i + 1}" '
                 f'inner_product_param {{ num_output: {width} }} }}\n')
    return text


def test_a_net_past_the_machines_memory_is_refused_before_allocating(monkeypatch):
    monkeypatch.setenv(LIMIT_ENV, str(1 << 30))      # 1 GiB: below one 46,340^2 layer (8 GiB)
    t0 = time.perf_counter()
    with pytest.raises(NetError) as exc:
        Net(_ip_net(10), phase="TEST")
    assert time.perf_counter() - t0 < 10
    assert str(exc.value) == (
        "the net needs at least 80.0 GiB for its blobs and parameters (float32, before "
        "gradients), more than the 1.0 GiB this machine has ($POSENET_EULER_MEMORY_LIMIT); "
        "largest layers: 'fc0' 8.0 GiB, 'fc1' 8.0 GiB, 'fc2' 8.0 GiB")


def test_the_memory_check_via_the_cli(tmp_path):
    (tmp_path / "huge.prototxt").write_text(_ip_net(100))      # 800 GiB: no machine here
    before = tree_hashes(tmp_path)
    (r,) = cli_cases([["time", "--model", "huge.prototxt", "--iterations", "1"]], tmp_path)
    line = error_line(r)
    assert "huge.prototxt: the net needs at least 800.0 GiB" in line and "'fc0' 8.0 GiB" in line
    assert tree_hashes(tmp_path) == before


def test_a_net_that_fits_is_built_as_before(monkeypatch):
    monkeypatch.setenv(LIMIT_ENV, str(1 << 30))
    net = Net(_ip_net(2, 100), phase="TEST")
    assert tuple(net.params["fc1"][0].shape) == (100, 100) and not net.params["fc1"][0].is_meta


def test_more_than_32_axes_is_refused():
    dims = " ".join(["dim: 1"] * 33)
    with pytest.raises(NetError, match=r"input 'x' would have 33 axes, more than Caffe's "
                                       r"kMaxBlobAxes \(32\)"):
        Net(f'layer {{ name: "in" type: "Input" top: "x" input_param {{ shape {{ {dims} }} }} }}',
            phase="TEST")


@pytest.mark.parametrize("shape, words", [
    ((2_700_000_000,), "2700000000 values, more than Caffe's limit of 2**31 - 1"),
    ((1,) * 33, "33 axes, more than Caffe's kMaxBlobAxes (32)"),
    ((40000, 40000), "1600000000 float32 values need 11.9 GiB with their diff, more than the "
                     "1.0 GiB this machine has"),
])
def test_pycaffe_blob_reshape_is_bounded(monkeypatch, shape, words):
    monkeypatch.setenv(LIMIT_ENV, str(1 << 30))
    b = Blob()
    with pytest.raises(BlobError) as exc:
        b.reshape(*shape)
    assert words in str(exc.value)
    assert b.shape == ()


def _png_header(w: int, h: int) -> bytes:
    """A PNG that declares w x h pixels (the IDAT is a stub: the header is all that is read)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def test_image_headers_are_read():
    assert header_size(_png_header(40000, 30000)) == (40000, 30000)
    jpeg = (b"\xff\xd8" + b"\xff\xe0\x00\x10" + b"JFIF\0" + b"\0" * 9
            + b"\xff\xc0\x00\x11\x08" + struct.pack(">HH", 1080, 1920) + b"\0" * 12)
    assert header_size(jpeg) == (1920, 1080)
    bmp = b"BM" + b"\0" * 16 + struct.pack("<ii", 640, -480) + b"\0" * 8
    assert header_size(bmp) == (640, 480)
    assert header_size(b"GIF89a") is None


def test_huge_images_and_sizes_are_refused_in_one_line(tmp_path):
    root = make_7scenes(tmp_path / "chess", train=((1, 2),), test=((2, 1),), size=(16, 12))
    bomb = root / "seq-01" / "frame-000001.color.png"
    bomb.write_bytes(_png_header(40000, 40000))
    deploy = ('layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 '
              'dim: 3 dim: 8 dim: 8 } } }\n' + "".join(
                  f'layer {{ name: "{t}" type: "InnerProduct" bottom: "data" top: "{t}" '
                  f'inner_product_param {{ num_output: 3 }} }}\n' for t in ("xyz", "euler")))
    (tmp_path / "deploy.prototxt").write_text(deploy)
    Net(deploy, phase="TEST").save(tmp_path / "w.caffemodel")
    ok = make_7scenes(tmp_path / "ok" / "chess", train=((1, 2),), test=((2, 1),), size=(16, 12))
    before = tree_hashes(tmp_path)
    cases = [
        ["lmdb", root, "--out", tmp_path / "o1", "--workers", 1, "--quiet"],
        ["predict", bomb, "--model", tmp_path / "deploy.prototxt", "--weights",
         tmp_path / "w.caffemodel", "--resize", "8x8"],
        ["lmdb", ok, "--out", tmp_path / "o2", "--resize", "100000x100000", "--quiet"],
        ["lmdb", ok, "--out", tmp_path / "o3", "--resize", "20000", "--quiet"],
        ["lmdb", ok, "--out", tmp_path / "o4", "--seed", "-1", "--quiet"],
        ["synth", "--out", tmp_path / "s1", "--width", "200000"],
        ["synth", "--out", tmp_path / "s2", "--seed", "-1", "--frames", "1"],
    ]
    want = [f"{bomb}: the image header declares 40000 x 40000 pixels, more than the 268,435,456",
            f"{bomb}: the image header declares 40000 x 40000 pixels",
            "--resize '100000x100000': at most 8192 pixels a side",
            "--resize '20000': at most 8192 pixels a side",
            "--seed -1: the shuffle seed is 0 to 2**63 - 1",
            "synth: 200000 x 480 frames: at most 16384 pixels a side",
            "synth: --seed -1: use 0 to 2**63 - 1"]
    for r, words in zip(cli_cases(cases, tmp_path, timeout=120), want):
        assert words in error_line(r), (words, r)
    assert tree_hashes(tmp_path) == before


def test_resume_file_asking_for_10_12_batches_is_refused_at_once(snap):
    case, path = snap
    resume = case / "sgd_step_iter_2.resume.json"
    data = json.loads(resume.read_text())
    data["forwards"][0] = 10 ** 12
    resume.write_text(json.dumps(data))
    t0 = time.perf_counter()
    with pytest.raises(SolverError) as exc:
        get_solver(case / "sgd_step.solver.prototxt").restore(path)
    assert time.perf_counter() - t0 < 10
    assert "forwards[0] is 1000000000000; it should be an integer 0..4" in str(exc.value)


def test_deeply_nested_resume_file_is_one_error(snap):
    case, path = snap
    (case / "sgd_step_iter_2.resume.json").write_text("[" * 200000 + "]" * 200000)
    with pytest.raises(ModelFileError, match="unreadable resume file \\(nested too deeply\\)"):
        get_solver(case / "sgd_step.solver.prototxt").restore(path)


def test_dummy_data_past_the_memory_is_not_allocated_first(monkeypatch):
    """A constant DummyData top is made at setup; past the memory it is left to the refusal."""
    monkeypatch.setenv(LIMIT_ENV, str(1 << 30))
    t0 = time.perf_counter()
    with pytest.raises(NetError, match=r"needs at least 6\.7 GiB .* largest layers: 'd' 6\.7 GiB"):
        Net('layer { name: "d" type: "DummyData" top: "x" dummy_data_param { shape { dim: 30000 '
            'dim: 60000 } } }', phase="TEST")
    assert time.perf_counter() - t0 < 5


def test_deeply_nested_manifest_is_one_error(tmp_path):
    from posenet_euler.data.manifest import Manifest
    (tmp_path / "manifest.json").write_text("[" * 200000 + "]" * 200000)
    with pytest.raises(DataError, match=r"manifest.json: cannot read the manifest \(nested too "
                                        r"deeply\)"):
        Manifest.read(tmp_path)
