"""The Data layer against Caffe's golden outputs, and its transform / prefetch / sharding rules."""
from __future__ import annotations

import os
import time

import cv2
import h5py
import lmdb
import numpy as np
import pytest

from posenet_euler import Net
from posenet_euler.caffe import caffe_pb2
from posenet_euler.data.lmdb_writer import write_mean
from posenet_euler.data.transform import DataTransformer
from posenet_euler.errors import NetError
from posenet_euler.data.prefetch import Prefetcher
from posenet_euler.layers.data import DataLayer, default_workers

CASES = ("encoded_crop", "posenet_style_crop_meanfile", "raw_crop_meanfile_scale", "raw_meanvalue")


def _attr(g, k):
    v = g.attrs[k]
    return v.decode() if isinstance(v, bytes) else str(v)


def _net(text, root, phase="TEST", **kw):
    return Net(text, phase=phase, root=root, **kw)


def _proto(source, batch=2, tp="", top2=True, extra=""):
    tops = 'top: "data" top: "label"' if top2 else 'top: "data"'
    return (f'name: "t" layer {{ name: "data" type: "Data" {tops} transform_param {{ {tp} }} '
            f'data_param {{ source: "{source}" batch_size: {batch} backend: LMDB {extra} }} }}')


# -- golden ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def golden_cases(golden_dir):
    with h5py.File(golden_dir / "data" / "data_layer.h5", "r") as f:
        assert sorted(f) == sorted(CASES)
        yield {k: (_attr(f[k], "prototxt"),
                   [(f[k][f"forward_{i}/data"][()], f[k][f"forward_{i}/label"][()]) for i in range(3)])
               for k in f}


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
@pytest.mark.parametrize("prefetch", [None, 0])
@pytest.mark.parametrize("case", CASES)
def test_golden_data_layer(golden_dir, golden_cases, monkeypatch, case, prefetch, kernel):
    text, fwds = golden_cases[case]
    monkeypatch.setattr(DataTransformer, "use_compiled", kernel == "compiled")
    if prefetch is not None:
        text = text.replace("backend: LMDB", f"backend: LMDB prefetch: {prefetch}")
    # The golden run is stock Caffe, whose label is datum.label even where float_data is set.
    monkeypatch.setattr(DataLayer, "LABEL_FROM", "label")
    net = _net(text, golden_dir / "data")
    exact = "mean" not in text and "scale" not in text
    for i, (gdata, glabel) in enumerate(fwds):
        out = net.forward()
        d, lab = out["data"].numpy(), out["label"].numpy()
        assert d.shape == gdata.shape and d.dtype == np.float32
        if exact:
            np.testing.assert_array_equal(d, gdata, err_msg=f"{case} forward {i}")
        else:
            err = np.max(np.abs(d - gdata)) / max(1.0, np.max(np.abs(gdata)))
            assert err <= 1e-5, f"{case} forward {i}: rel err {err}"
        np.testing.assert_array_equal(lab, glabel)


def test_golden_posenet_style_label_is_float_data(golden_dir, golden_cases):
    """PoseNet's Data layer (the default here) outputs float_data: the 7 pose values per record,
    in the same wrap-around order as Caffe's batches (records 0 1 | 2 3 | 4 0)."""
    text, fwds = golden_cases["posenet_style_crop_meanfile"]
    poses = np.load(golden_dir / "data" / "posenet_style_poses.npy")
    net = _net(text, golden_dir / "data")
    assert net.blob_shapes["label"] == (2, 7)
    for (gdata, _), recs in zip(fwds, [(0, 1), (2, 3), (4, 0)]):
        out = net.forward()
        np.testing.assert_array_equal(out["data"].numpy(), gdata)
        np.testing.assert_array_equal(out["label"].numpy(), poses[list(recs)])


# -- small LMDBs of our own -------------------------------------------------------------------------

def _write_lmdb(path, images, floats=None, labels=None, encode=None):
    env = lmdb.open(str(path), map_size=64 << 20)
    with env.begin(write=True) as txn:
        for i, img in enumerate(images):
            d = caffe_pb2.Datum()
            if encode:
                hwc = img.transpose(1, 2, 0) if img.shape[0] == 3 else img[0]
                d.data = cv2.imencode("." + encode, hwc)[1].tobytes()
                d.encoded = True
            else:
                d.channels, d.height, d.width = img.shape
                d.data = img.tobytes()
            if floats is not None:
                d.float_data.extend(floats[i])
            if labels is not None:
                d.label = int(labels[i])
            txn.put(b"%010d" % i, d.SerializeToString())
    env.close()
    return path


@pytest.fixture
def small(tmp_path):
    rng = np.random.default_rng(5)
    imgs = rng.integers(0, 256, (10, 3, 12, 16), dtype=np.uint8)
    imgs[:, 0, 0, 0] = np.arange(10)                 # record id in a pixel
    floats = rng.normal(size=(10, 6)).astype(np.float32)
    _write_lmdb(tmp_path / "db", imgs, floats, labels=np.arange(10) % 3)
    mean = rng.uniform(0, 255, (1, 3, 12, 16)).astype(np.float32)
    write_mean(tmp_path / "mean.binaryproto", mean)
    return tmp_path, imgs, floats, mean[0]


def test_float_data_label_wraps_around_mid_batch(small):
    root, imgs, floats, _ = small
    net = _net(_proto("db", batch=4), root)
    assert net.blob_shapes == {"data": (4, 3, 12, 16), "label": (4, 6)}
    seen = []
    for _ in range(3):
        out = net.forward()
        seen += out["data"][:, 0, 0, 0].int().tolist()
        np.testing.assert_array_equal(out["label"].numpy(), floats[seen[-4:]])
        np.testing.assert_array_equal(out["data"].numpy(), imgs[seen[-4:]].astype(np.float32))
    assert seen == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0, 1]


def test_stock_label_and_single_top(tmp_path):
    imgs = np.zeros((3, 1, 4, 4), np.uint8)
    _write_lmdb(tmp_path / "db", imgs, labels=[7, 8, 9])
    net = _net(_proto("db", batch=2), tmp_path)
    assert net.blob_shapes["label"] == (2,)
    np.testing.assert_array_equal(net.forward()["label"].numpy(), [7, 8])
    net = _net(_proto("db", batch=2, top2=False), tmp_path)
    assert list(net.forward()) == ["data"]


def test_sharding_per_rank_in_train_only(small):
    root, *_ = small
    for rank in (0, 1):
        net = _net(_proto("db", batch=3), root, phase="TRAIN", rank=rank, world_size=2)
        ids = [int(v) for _ in range(3) for v in net.forward()["data"][:, 0, 0, 0]]
        want = list(range(rank, 10, 2))
        assert ids == (want * 2)[:9]
    net = _net(_proto("db", batch=3), root, phase="TEST", rank=1, world_size=2)
    assert net.forward()["data"][:, 0, 0, 0].tolist() == [0, 1, 2]


def _crops(img, c):
    for h in range(img.shape[1] - c + 1):
        for w in range(img.shape[2] - c + 1):
            yield h, w


def test_train_random_crop_mirror_mean_scale_reproducible(small):
    root, imgs, _, mean = small
    tp = 'crop_size: 8 mirror: true scale: 0.25 mean_file: "mean.binaryproto"'
    outs = {}
    for seed in (0, 0, 1):
        net = _net(_proto("db", batch=5, tp=tp), root, phase="TRAIN", seed=seed)
        outs.setdefault(seed, []).append(np.concatenate([net.forward()["data"].numpy()
                                                         for _ in range(4)]))
    np.testing.assert_array_equal(outs[0][0], outs[0][1])
    assert not np.array_equal(outs[0][0], outs[1][0])
    offsets, mirrors = set(), set()
    for k, out in enumerate(outs[0][0]):
        src = imgs[k % 10].astype(np.float32)
        hits = []
        for h, w in _crops(src, 8):
            base = (src[:, h:h + 8, w:w + 8] - mean[:, h:h + 8, w:w + 8]) * np.float32(0.25)
            for mir in (False, True):
                if np.array_equal(out, base[:, :, ::-1] if mir else base):
                    hits.append((h, w, mir))
        assert len(hits) == 1, f"item {k}: {hits}"
        offsets.add(hits[0][:2])
        mirrors.add(hits[0][2])
    assert len(offsets) > 5 and mirrors == {False, True}


@pytest.mark.parametrize("mirror,crop,phase", [(True, 224, "TRAIN"), (False, 224, "TRAIN"),
                                                (True, 0, "TRAIN"), (True, 224, "TEST"),
                                                (True, 256, "TRAIN"), (False, 0, "TEST")])
def test_offsets_draw_what_one_call_per_bound_draws(mirror, crop, phase):
    """The crops and mirrors of a seeded run: one Rand(2), Rand(H - crop + 1), Rand(W - crop + 1)
    per item in Caffe's order, as earlier versions drew them one call at a time (the published
    figures' crops), whether the draws are one call or many."""
    from posenet_euler.caffe import caffe_pb2
    tr = DataTransformer(caffe_pb2.TransformationParameter(crop_size=crop, mirror=mirror), phase)
    for b in range(20):
        mir, ho, wo = tr.offsets(64, (3, 256, 455), np.random.default_rng([7, 0, b]))
        rng = np.random.default_rng([7, 0, b])
        for i in range(64):
            m = bool(rng.integers(2)) if mirror else False
            if crop and phase == "TRAIN":
                want = (rng.integers(256 - crop + 1), rng.integers(455 - crop + 1))
            else:
                want = ((256 - crop) // 2, (455 - crop) // 2) if crop else (0, 0)
            assert (bool(mir[i]), int(ho[i]), int(wo[i])) == (m, *want), (b, i)


def test_test_phase_centre_crop_integer_division(small):
    root, imgs, _, mean = small
    net = _net(_proto("db", batch=2, tp='crop_size: 7 mean_file: "mean.binaryproto"'), root)
    out = net.forward()["data"].numpy()
    h, w = (12 - 7) // 2, (16 - 7) // 2
    want = imgs[:2, :, h:h + 7, w:w + 7].astype(np.float32) - mean[:, h:h + 7, w:w + 7]
    np.testing.assert_array_equal(out, want)


@pytest.mark.parametrize("values,want", [("mean_value: 100", [100, 100, 100]),
                                         ("mean_value: 1 mean_value: 2 mean_value: 3", [1, 2, 3])])
def test_mean_values(small, values, want):
    root, imgs, _, _ = small
    out = _net(_proto("db", batch=2, tp=values), root).forward()["data"].numpy()
    np.testing.assert_array_equal(out, imgs[:2].astype(np.float32)
                                  - np.float32(want)[None, :, None, None])


def test_transform_param_errors(small, tmp_path):
    root, *_ = small
    write_mean(root / "big.binaryproto", np.zeros((1, 3, 24, 32), np.float32))
    with pytest.raises(NetError, match=r"mean file .*big\.binaryproto is 3x24x32 \(CxHxW\) but the "
                                       r"images of .*db are 3x12x16"):
        _net(_proto("db", tp='mean_file: "big.binaryproto"'), root)
    with pytest.raises(NetError, match="either 1 mean_value or as many as channels: 3"):
        _net(_proto("db", tp="mean_value: 1 mean_value: 2"), root)
    with pytest.raises(NetError, match="cannot specify mean_file and mean_value"):
        _net(_proto("db", tp='mean_value: 1 mean_file: "mean.binaryproto"'), root)
    with pytest.raises(NetError, match="crop_size 13 is larger than the image"):
        _net(_proto("db", tp="crop_size: 13"), root)
    with pytest.raises(NetError, match="cannot set both force_color and force_gray"):
        _net(_proto("db", tp="force_color: true force_gray: true"), root)


def test_backend_and_source_errors(small):
    root, *_ = small
    with pytest.raises(NetError, match="backend LEVELDB is not supported"):
        _net(_proto("db").replace("backend: LMDB", "backend: LEVELDB"), root)
    # Caffe's default backend is LEVELDB: accepted only when the source is an LMDB folder.
    assert _net(_proto("db").replace("backend: LMDB", ""), root).forward()["data"].shape[0] == 2
    (root / "empty").mkdir()
    with pytest.raises(NetError, match="LEVELDB.*Caffe.s default.*not supported"):
        _net(_proto("empty").replace("backend: LMDB", ""), root)
    with pytest.raises(NetError, match=r"layer 'data' \(type Data\).*no LMDB here"):
        _net(_proto("nothere"), root)


def test_encoded_force_gray_and_force_color(tmp_path):
    rng = np.random.default_rng(2)
    color = rng.integers(0, 256, (3, 3, 10, 12), dtype=np.uint8)
    _write_lmdb(tmp_path / "png", color, encode="png")
    out = _net(_proto("png", batch=3), tmp_path).forward()["data"].numpy()
    np.testing.assert_array_equal(out, color.astype(np.float32))
    gray = _net(_proto("png", batch=3, tp="force_gray: true"), tmp_path).forward()["data"].numpy()
    want = [cv2.cvtColor(c.transpose(1, 2, 0), cv2.COLOR_BGR2GRAY) for c in color]
    assert gray.shape == (3, 1, 10, 12)
    assert np.max(np.abs(gray[:, 0] - np.stack(want))) <= 1      # imdecode GRAYSCALE rounding
    g1 = rng.integers(0, 256, (2, 1, 10, 12), dtype=np.uint8)
    _write_lmdb(tmp_path / "gray", g1, encode="png")
    native = _net(_proto("gray", batch=2), tmp_path).forward()["data"].numpy()
    assert native.shape == (2, 1, 10, 12)
    col = _net(_proto("gray", batch=2, tp="force_color: true"), tmp_path).forward()["data"].numpy()
    np.testing.assert_array_equal(col, np.repeat(g1, 3, axis=1).astype(np.float32))


def test_prefetch_threads_same_batches_and_wait_seconds(small):
    root, *_ = small
    tp = 'crop_size: 8 mirror: true mean_file: "mean.binaryproto"'
    nets = [_net(_proto("db", batch=3, tp=tp, extra=f"prefetch: {p}"), root, phase="TRAIN", seed=4)
            for p in (0, 4)]
    for _ in range(5):
        a, b = (n.forward() for n in nets)
        np.testing.assert_array_equal(a["data"].numpy(), b["data"].numpy())
        np.testing.assert_array_equal(a["label"].numpy(), b["label"].numpy())
    layer = nets[1].layer_dict["data"]
    assert isinstance(layer.wait_seconds, float) and layer.wait_seconds >= 0
    assert layer.batches_served == 5
    for _ in range(20):
        nets[1].forward()
    # batch arrays are recycled once the consumer lets go of them: depth 4 + the one in net.blobs
    # + the one being filled, not one per batch
    assert layer.source.buffers.allocated <= 7
    layer.close()


def test_two_nets_share_one_lmdb(small):
    root, *_ = small
    a, b = _net(_proto("db"), root), _net(_proto("db"), root, phase="TRAIN")
    np.testing.assert_array_equal(a.forward()["data"].numpy(), b.forward()["data"].numpy())


def test_skip_batches_resumes_exactly(small):
    root, *_ = small
    tp = 'crop_size: 8 mirror: true mean_file: "mean.binaryproto"'
    ref = _net(_proto("db", batch=3, tp=tp), root, phase="TRAIN", seed=9)
    want = [ref.forward()["data"].numpy().copy() for _ in range(6)]
    for started in (False, True):
        net = _net(_proto("db", batch=3, tp=tp), root, phase="TRAIN", seed=9)
        layer = net.layer_dict["data"]
        if started:
            np.testing.assert_array_equal(net.forward()["data"].numpy(), want[0])
            layer.skip_batches(3)
        else:
            layer.skip_batches(4)
        assert layer.next_batch == 4
        np.testing.assert_array_equal(net.forward()["data"].numpy(), want[4])
        layer.close()                      # restarts where it stopped
        np.testing.assert_array_equal(net.forward()["data"].numpy(), want[5])


def test_default_workers_share_the_cores_between_local_ranks(monkeypatch):
    from posenet_euler import threads

    monkeypatch.setattr(threads, "available_cores", lambda *a, **k: 8)   # the affinity's cores
    monkeypatch.setattr(threads, "_current", None)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert default_workers() == 8
    for local, want in (("2", 4), ("3", 2), ("16", 1), ("not a number", 8)):
        monkeypatch.setenv("LOCAL_WORLD_SIZE", local)
        assert default_workers() == want, local


def test_prefetcher_close_wait_lets_running_batches_finish():
    started, finished = [], []

    def make(b):
        started.append(b)
        time.sleep(0.05)
        finished.append(b)
        return b

    pf = Prefetcher(make, depth=4, workers=2)
    assert pf.get() == 0
    pf.close(wait=True)
    assert len(started) >= 2 and sorted(finished) == sorted(started)


def test_default_workers_follow_the_commands_thread_policy(monkeypatch):
    from posenet_euler import threads

    monkeypatch.setattr(threads, "_current", threads.choose(2, 2.0, {}, "small"))
    assert default_workers() == 1          # one intra-op thread on a busy machine: one prefetch

