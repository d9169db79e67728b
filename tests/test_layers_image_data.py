"""layers/image_data.py: the ImageData layer reads images as Caffe does and transforms them with
the Data layer's DataTransformer and a mean read by caffe.io.read_binaryproto."""
import cv2
import numpy as np
import pytest

from posenet_euler import Net
from posenet_euler.errors import NetError


def test_image_data_reads_bgr_chw_with_transform(tmp_path):
    imgs = []
    for i in range(3):
        img = (np.arange(4 * 5 * 3).reshape(4, 5, 3) * (i + 1) % 256).astype(np.uint8)
        cv2.imwrite(str(tmp_path / f"im{i}.png"), img)
        imgs.append(img)
    (tmp_path / "list.txt").write_text("im0.png 5\nim1.png 6\nim2.png 7\n")
    net = Net(f'layer {{ name: "d" type: "ImageData" top: "data" top: "label" transform_param {{ '
              f'crop_size: 2 mean_value: 10 mean_value: 20 mean_value: 30 scale: 0.5 }} image_data_param {{ '
              f'source: "{tmp_path / "list.txt"}" root_folder: "{tmp_path}/" batch_size: 2 }} }}')
    assert net.blob_shapes == {"data": (2, 3, 2, 2), "label": (2,)}
    mean = np.array([10, 20, 30], np.float32)[:, None, None]
    want = [(im[1:3, 1:3].transpose(2, 0, 1) - mean) * 0.5 for im in imgs]  # TEST: centre crop
    out1, out2 = net.forward(), net.forward()
    np.testing.assert_allclose(out1["data"].numpy(), np.stack(want[:2]))
    np.testing.assert_allclose(out2["data"].numpy(), np.stack([want[2], want[0]]))
    assert out1["label"].tolist() == [5, 6] and out2["label"].tolist() == [7, 5]


def test_image_data_mean_file_is_read_like_the_data_layer(tmp_path):
    """ImageData reads its mean with caffe.io.read_binaryproto and crops it with the image (the
    Data layer's DataTransformer); a mean of another size names the layer and both sizes."""
    from posenet_euler.caffe.io import write_binaryproto
    img = (np.arange(4 * 5 * 3).reshape(4, 5, 3) * 7 % 256).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (tmp_path / "list.txt").write_text("a.png 1\n")
    mean = np.random.default_rng(0).uniform(0, 255, (1, 3, 4, 5)).astype(np.float32)
    write_binaryproto(tmp_path / "mean.binaryproto", mean)
    text = (f'layer {{ name: "d" type: "ImageData" top: "data" top: "label" transform_param {{ '
            f'crop_size: 2 mean_file: "{tmp_path / "MEAN"}" }} image_data_param {{ '
            f'source: "{tmp_path / "list.txt"}" root_folder: "{tmp_path}/" batch_size: 1 }} }}')
    net = Net(text.replace("MEAN", "mean.binaryproto"))
    want = img.transpose(2, 0, 1).astype(np.float32) - mean[0]
    np.testing.assert_array_equal(net.forward()["data"].numpy()[0], want[:, 1:3, 1:3])
    write_binaryproto(tmp_path / "small.binaryproto", mean[:, :, :3, :3])
    with pytest.raises(NetError, match=r"layer 'd'.*3x3x3.*3x4x5"):
        Net(text.replace("MEAN", "small.binaryproto"))
