"""caffe.io: proto/datum/array conversions, load_image, resize_image, oversample, Transformer."""
import cv2
import numpy as np
import pytest

from posenet_euler.caffe import caffe_pb2
from posenet_euler.pycaffe import io


def test_blobproto_round_trips_and_legacy_shape():
    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    blob = io.array_to_blobproto(a, diff=-a)
    assert list(blob.shape.dim) == [2, 3, 4]
    np.testing.assert_array_equal(io.blobproto_to_array(blob), a)
    np.testing.assert_array_equal(io.blobproto_to_array(blob, return_diff=True), -a)
    legacy = caffe_pb2.BlobProto(num=1, channels=2, height=3, width=4, data=list(range(24)))
    assert io.blobproto_to_array(legacy).shape == (1, 2, 3, 4)
    s = io.arraylist_to_blobprotovector_str([a, a[0]])
    back = io.blobprotovector_str_to_arraylist(s)
    assert [b.shape for b in back] == [(2, 3, 4), (3, 4)]


def test_datums_uint8_float_and_encoded():
    img = np.random.default_rng(0).integers(0, 256, (3, 5, 7), dtype=np.uint8)
    d = io.array_to_datum(img, label=4)
    assert (d.channels, d.height, d.width, d.label) == (3, 5, 7, 4) and len(d.data) == 105
    out = io.datum_to_array(d)
    assert out.dtype == np.uint8 and out.flags.writeable
    np.testing.assert_array_equal(out, img)
    f = io.array_to_datum(img.astype(np.float32) / 2)
    assert not f.data and len(f.float_data) == 105
    np.testing.assert_allclose(io.datum_to_array(f), img / 2)
    ok, png = cv2.imencode(".png", img.transpose(1, 2, 0))
    enc = caffe_pb2.Datum(channels=3, height=5, width=7, data=png.tobytes(), encoded=True)
    np.testing.assert_array_equal(io.datum_to_array(enc), img)
    with pytest.raises(ValueError, match="Incorrect array shape"):
        io.array_to_datum(np.zeros((2, 2)))


def test_load_image_rgb_float_and_grey(tmp_path):
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 0], bgr[..., 2] = 255, 51       # blue 1.0, red 0.2
    cv2.imwrite(str(tmp_path / "a.png"), bgr)
    rgb = io.load_image(tmp_path / "a.png")
    assert rgb.shape == (4, 6, 3) and rgb.dtype == np.float32
    np.testing.assert_allclose(rgb[0, 0], [0.2, 0.0, 1.0], atol=1e-6)
    grey = io.load_image(tmp_path / "a.png", color=False)
    assert grey.shape == (4, 6, 1)
    assert grey[0, 0, 0] == pytest.approx(0.2125 * 0.2 + 0.0721 * 1.0, abs=1e-6)
    cv2.imwrite(str(tmp_path / "g.png"), np.full((2, 3), 128, np.uint8))
    assert io.load_image(tmp_path / "g.png").shape == (2, 3, 3)


def test_resize_image_interpolates_a_ramp_exactly():
    # bilinear with aligned pixel centres keeps a linear ramp linear inside the image
    x = np.tile(np.arange(8, dtype=np.float32), (4, 1))[:, :, None].repeat(3, 2)
    up = io.resize_image(x, (8, 16))
    assert up.shape == (8, 16, 3) and up.dtype == np.float32
    centres = (np.arange(16) + 0.5) / 2 - 0.5
    np.testing.assert_allclose(up[3, 1:-1, 0], centres[1:-1], atol=1e-5)
    assert io.resize_image(np.ones((5, 5, 7)), (2, 3)).shape == (2, 3, 7)


def test_oversample_corners_centre_and_mirrors():
    im = np.arange(6 * 8, dtype=np.float32).reshape(6, 8, 1)
    crops = io.oversample([im, im + 100], (4, 4))
    assert crops.shape == (20, 4, 4, 1)
    np.testing.assert_array_equal(crops[0], im[:4, :4])
    np.testing.assert_array_equal(crops[3], im[2:, 4:])
    np.testing.assert_array_equal(crops[4], im[1:5, 2:6])
    np.testing.assert_array_equal(crops[5], im[:4, :4][:, ::-1])
    np.testing.assert_array_equal(crops[14], (im + 100)[1:5, 2:6])


def test_transformer_preprocess_and_deprocess_invert():
    t = io.Transformer({"data": (1, 3, 4, 6)})
    t.set_transpose("data", (2, 0, 1))
    t.set_channel_swap("data", (2, 1, 0))
    t.set_raw_scale("data", 255)
    t.set_mean("data", np.array([10.0, 20.0, 30.0]))
    t.set_input_scale("data", 0.5)
    img = np.random.default_rng(1).random((4, 6, 3)).astype(np.float32)
    keep = img.copy()
    x = t.preprocess("data", img)
    np.testing.assert_array_equal(img, keep)
    assert x.shape == (3, 4, 6) and x.dtype == np.float32
    np.testing.assert_allclose(x[0], (img[:, :, 2] * 255 - 10) * 0.5, rtol=1e-5)
    np.testing.assert_allclose(t.deprocess("data", x), img, rtol=1e-5, atol=1e-6)
    assert t.preprocess("data", np.zeros((8, 12, 3), np.float32)).shape == (3, 4, 6)
    t.set_mean("data", np.ones((3, 8, 12)))        # an image mean of another size is resized
    assert t.mean["data"].shape == (3, 4, 6)
    with pytest.raises(Exception, match="not one of the net inputs"):
        t.preprocess("label", img)
    with pytest.raises(Exception, match="Channel swap"):
        t.set_channel_swap("data", (1, 0))
