"""posenet_euler.pycaffe Classifier and Detector (``caffe.Classifier`` / ``caffe.Detector``):
their predictions are the net's outputs on the crops Caffe 1.0's classifier.py and detector.py
take, preprocessed by the Transformer; checked against crops and forwards done by hand."""
import numpy as np
import pytest

import posenet_euler.pycaffe as caffe

NET = """
name: "cls"
layer { name: "in" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
  convolution_param { num_output: 4 kernel_size: 3 weight_filler { type: "gaussian" std: 0.5 } } }
layer { name: "fc" type: "InnerProduct" bottom: "conv" top: "fc"
  inner_product_param { num_output: 5 weight_filler { type: "gaussian" std: 0.2 } } }
layer { name: "prob" type: "Softmax" bottom: "fc" top: "prob" }
"""


@pytest.fixture()
def files(tmp_path):
    (tmp_path / "net.prototxt").write_text(NET)
    caffe.Net(str(tmp_path / "net.prototxt"), caffe.TEST).save(str(tmp_path / "w.caffemodel"))
    return str(tmp_path / "net.prototxt"), str(tmp_path / "w.caffemodel")


def _by_hand(net, crops, mean, channel_swap=(2, 1, 0), raw_scale=255.0):
    x = np.stack([c.transpose(2, 0, 1)[list(channel_swap)] * raw_scale - mean for c in crops])
    return net.forward_all(data=x.astype(np.float32))["prob"]


def test_classifier_centre_crop_and_oversampling(files):
    rng = np.random.default_rng(0)
    images = [rng.uniform(0, 1, (13, 11, 3)).astype(np.float32) for _ in range(3)]
    mean = rng.uniform(50, 150, (3, 8, 8)).astype(np.float32)
    clf = caffe.Classifier(*files, image_dims=(12, 12), mean=mean, raw_scale=255.0,
                           channel_swap=(2, 1, 0))
    assert list(clf.crop_dims) == [8, 8] and clf.inputs == ["data"]
    resized = [caffe.io.resize_image(im, (12, 12)) for im in images]
    centre = clf.predict(images, oversample=False)
    want = _by_hand(clf, [r[2:10, 2:10] for r in resized], mean)
    np.testing.assert_allclose(centre, want, rtol=1e-5, atol=1e-7)
    ten = clf.predict(images)                        # 4 corners + centre, mirrored: averaged
    crops = caffe.io.oversample(np.stack(resized), (8, 8))
    want = _by_hand(clf, list(crops), mean).reshape(3, 10, 5).mean(1)
    np.testing.assert_allclose(ten, want, rtol=1e-5, atol=1e-7)
    assert ten.shape == (3, 5) and np.allclose(ten.sum(1), 1.0, atol=1e-5)


def test_classifier_defaults_to_the_net_input_size(files):
    clf = caffe.Classifier(*files)
    assert list(clf.image_dims) == [8, 8]
    im = np.random.default_rng(1).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    np.testing.assert_allclose(clf.predict([im], oversample=False),
                               clf.forward_all(data=im.transpose(2, 0, 1)[None])["prob"],
                               rtol=1e-5, atol=1e-7)


def test_detector_windows(files, tmp_path):
    import cv2
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (20, 24, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    det = caffe.Detector(*files, raw_scale=255.0, channel_swap=(2, 1, 0))
    assert list(det.crop_dims) == [8, 8, 3]
    windows = [np.array([0, 0, 10, 12]), np.array([5, 6, 20, 24])]
    out = det.detect_windows([(str(tmp_path / "a.png"), windows)])
    assert [d["filename"] for d in out] == [str(tmp_path / "a.png")] * 2
    im = caffe.io.load_image(str(tmp_path / "a.png"))
    for d, w in zip(out, windows):
        assert d["window"] is w
        crop = caffe.io.resize_image(im[w[0]:w[2], w[1]:w[3]], (8, 8))
        np.testing.assert_allclose(d["prediction"], _by_hand(det, [crop], 0.0)[0], rtol=1e-5,
                                   atol=1e-7)


def test_detector_context_padding_fills_outside_with_the_mean(files):
    mean = np.full((3, 8, 8), 51.0, dtype=np.float32)
    det = caffe.Detector(*files, mean=mean, raw_scale=255.0, context_pad=2)
    assert det.crop_mean.shape == (8, 8, 3) and np.allclose(det.crop_mean, 0.2)
    im = np.random.default_rng(3).uniform(0, 1, (16, 16, 3)).astype(np.float32)
    crop = det.crop(im, np.array([0, 0, 6, 6]))      # the context reaches past the top-left
    assert crop.shape == (8, 8, 3)
    assert np.allclose(crop[0, 0], 0.2) and not np.allclose(crop[-1, -1], 0.2)
    inside = det.crop(im, np.array([4, 4, 10, 10]))  # context inside the image: no mean pixels
    assert not np.isclose(inside, 0.2).all(axis=2).any()
