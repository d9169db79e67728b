"""pycaffe's ``caffe.io`` (python/caffe/io.py): proto <-> array conversion, the Transformer, and
image loading / resizing, without skimage or scipy.

Images are read and resized with OpenCV. ``load_image`` returns float32 RGB in [0, 1] (H x W x 3,
or H x W x 1 with ``color=False``, grey by skimage's rgb2gray weights), as skimage gives it;
``resize_image`` interpolates with cv2.resize (order 0 nearest, 1 bilinear, 3 bicubic; pixel
centres aligned), which matches skimage.transform.resize inside the image and may differ by a
fraction at the borders, where skimage pads with zeros (mode='constant').
"""
from __future__ import annotations

import numpy as np

from ..caffe import caffe_pb2
from ..errors import DataError, NetError

# -- proto / datum / array ------------------------------------------------------------------------


def blobproto_to_array(blob, return_diff: bool = False) -> np.ndarray:
    """A BlobProto's data (or diff) as float64, in its legacy 4-D shape when num/channels/height/
    width are set, else in ``shape``."""
    values = np.array(blob.diff if return_diff else blob.data, dtype=np.float64)
    if any(blob.HasField(f) for f in ("num", "channels", "height", "width")):
        return values.reshape(blob.num, blob.channels, blob.height, blob.width)
    return values.reshape(tuple(blob.shape.dim))


def array_to_blobproto(arr, diff=None) -> caffe_pb2.BlobProto:
    """An N-D array (and optionally a diff of the same shape) as a BlobProto with ``shape``."""
    arr = np.asarray(arr)
    blob = caffe_pb2.BlobProto()
    blob.shape.dim.extend(int(d) for d in arr.shape)
    blob.data.extend(arr.astype(float).flat)
    if diff is not None:
        blob.diff.extend(np.asarray(diff).astype(float).flat)
    return blob


def arraylist_to_blobprotovector_str(arraylist) -> bytes:
    vec = caffe_pb2.BlobProtoVector()
    vec.blobs.extend(array_to_blobproto(a) for a in arraylist)
    return vec.SerializeToString()


def blobprotovector_str_to_arraylist(data: bytes) -> list[np.ndarray]:
    vec = caffe_pb2.BlobProtoVector()
    vec.ParseFromString(data)
    return [blobproto_to_array(b) for b in vec.blobs]


def array_to_datum(arr, label=None) -> caffe_pb2.Datum:
    """A C x H x W array as a Datum: uint8 as bytes in ``data``, anything else in ``float_data``."""
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise ValueError("Incorrect array shape.")
    datum = caffe_pb2.Datum()
    datum.channels, datum.height, datum.width = (int(d) for d in arr.shape)
    if arr.dtype == np.uint8:
        datum.data = arr.tobytes()
    else:
        datum.float_data.extend(arr.astype(float).flat)
    if label is not None:
        datum.label = int(label)
    return datum


def datum_to_array(datum) -> np.ndarray:
    """A Datum's pixels as C x H x W: uint8 from ``data`` (decoded first when ``encoded``, which
    pycaffe itself cannot do), else float64 from ``float_data``. The label is not returned."""
    if len(datum.data):
        if datum.encoded:
            import cv2
            img = cv2.imdecode(np.frombuffer(datum.data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DataError("datum_to_array: encoded Datum that OpenCV cannot decode")
            return (img[None] if img.ndim == 2 else img.transpose(2, 0, 1)).copy()
        return np.frombuffer(datum.data, dtype=np.uint8).reshape(
            datum.channels, datum.height, datum.width).copy()
    return np.array(datum.float_data, dtype=np.float64).reshape(
        datum.channels, datum.height, datum.width)


# -- images -------------------------------------------------------------------------------------

_GREY = np.array([0.2125, 0.7154, 0.0721], np.float32)   # skimage.color.rgb2gray


def load_image(filename, color: bool = True) -> np.ndarray:
    """An image as float32 in [0, 1]: H x W x 3 RGB, or H x W x 1 (``color=False``)."""
    import cv2
    from ..image_size import check_image_pixels
    check_image_pixels(filename, DataError)
    img = cv2.imread(str(filename), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{filename}: no such image, or not one OpenCV can read")
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(img.dtype, 1.0)
    img = img.astype(np.float32) / np.float32(scale)
    if img.ndim == 3:
        img = img[:, :, [2, 1, 0]] if img.shape[2] >= 3 else img[:, :, :1]   # BGR(A) -> RGB
        if not color and img.shape[2] == 3:
            img = (img @ _GREY)[:, :, None]
    if img.ndim == 2:
        img = img[:, :, None]
        if color:
            img = np.tile(img, (1, 1, 3))
    return np.ascontiguousarray(img, dtype=np.float32)


def resize_image(im, new_dims, interp_order: int = 1) -> np.ndarray:
    """``im`` (H x W x K) resized to ``new_dims`` (height, width), float32."""
    import cv2
    flags = {0: cv2.INTER_NEAREST, 1: cv2.INTER_LINEAR, 3: cv2.INTER_CUBIC}
    if interp_order not in flags:
        raise ValueError(f"interp_order {interp_order} is not supported (use 0, 1 or 3)")
    im = np.asarray(im, dtype=np.float32)
    h, w = int(new_dims[0]), int(new_dims[1])
    chans = [im[:, :, k] for k in range(im.shape[2])]
    out = [cv2.resize(np.ascontiguousarray(c), (w, h), interpolation=flags[interp_order])
           for c in chans]
    return np.stack(out, axis=2).astype(np.float32)


def oversample(images, crop_dims) -> np.ndarray:
    """The four corner and the centre crops of each image, then the same five mirrored:
    (10 N) x h x w x K."""
    ch, cw = int(crop_dims[0]), int(crop_dims[1])
    h, w = images[0].shape[:2]
    boxes = [(0, 0), (0, w - cw), (h - ch, 0), (h - ch, w - cw)]
    boxes.append((int(h / 2.0 - ch / 2.0), int(w / 2.0 - cw / 2.0)))
    out = np.empty((10 * len(images), ch, cw, images[0].shape[-1]), dtype=np.float32)
    for i, im in enumerate(images):
        for j, (y, x) in enumerate(boxes):
            crop = im[y:y + ch, x:x + cw, :]
            out[10 * i + j] = crop
            out[10 * i + 5 + j] = crop[:, ::-1, :]
    return out


# -- the Transformer ------------------------------------------------------------------------------


class Transformer:
    """Turns H x W x K images into a net's C x H x W input, and back (pycaffe's Transformer).

    ``inputs``: {input name: blob shape}. preprocess: float32, resize to the blob's H x W,
    transpose, channel swap, ``* raw_scale``, ``- mean``, ``* input_scale``; deprocess undoes it.
    """

    def __init__(self, inputs: dict):
        self.inputs = {k: tuple(int(d) for d in v) for k, v in inputs.items()}
        self.transpose, self.channel_swap, self.raw_scale = {}, {}, {}
        self.mean, self.input_scale = {}, {}

    def _check(self, name: str) -> None:
        if name not in self.inputs:
            raise NetError(f"{name} is not one of the net inputs: {list(self.inputs)}")

    def preprocess(self, in_: str, data) -> np.ndarray:
        self._check(in_)
        x = np.array(data, dtype=np.float32)     # a copy: the caller's image is not changed
        dims = self.inputs[in_][2:]
        if x.shape[:2] != dims:
            x = resize_image(x, dims)
        if in_ in self.transpose:
            x = x.transpose(self.transpose[in_])
        if in_ in self.channel_swap:
            x = x[list(self.channel_swap[in_]), :, :]
        if in_ in self.raw_scale:
            x = x * np.float32(self.raw_scale[in_])
        if in_ in self.mean:
            x = x - self.mean[in_]
        if in_ in self.input_scale:
            x = x * np.float32(self.input_scale[in_])
        return x.astype(np.float32, copy=False)

    def deprocess(self, in_: str, data) -> np.ndarray:
        self._check(in_)
        x = np.array(data, copy=True).squeeze()
        if in_ in self.input_scale:
            x = x / self.input_scale[in_]
        if in_ in self.mean:
            x = x + self.mean[in_]
        if in_ in self.raw_scale:
            x = x / self.raw_scale[in_]
        if in_ in self.channel_swap:
            x = x[np.argsort(self.channel_swap[in_]), :, :]
        if in_ in self.transpose:
            x = x.transpose(np.argsort(self.transpose[in_]))
        return x

    def set_transpose(self, in_: str, order) -> None:
        self._check(in_)
        if len(order) != len(self.inputs[in_]) - 1:
            raise NetError("Transpose order needs to have the same number of dimensions as the "
                           "input.")
        self.transpose[in_] = tuple(order)

    def set_channel_swap(self, in_: str, order) -> None:
        self._check(in_)
        if len(order) != self.inputs[in_][1]:
            raise NetError("Channel swap needs to have the same number of dimensions as the input "
                           "channels.")
        self.channel_swap[in_] = tuple(order)

    def set_raw_scale(self, in_: str, scale) -> None:
        self._check(in_)
        self.raw_scale[in_] = scale

    def set_input_scale(self, in_: str, scale) -> None:
        self._check(in_)
        self.input_scale[in_] = scale

    def set_mean(self, in_: str, mean) -> None:
        """A per-channel mean (K,) or an image mean (K x H x W, resized to the input if needed)."""
        self._check(in_)
        mean = np.asarray(mean)
        shape = self.inputs[in_]
        if mean.ndim == 1:
            if mean.shape[0] != shape[1]:
                raise ValueError("Mean channels incompatible with input.")
            mean = mean[:, None, None]
        else:
            ms = mean.shape if mean.ndim != 2 else (1,) + mean.shape
            if len(ms) != 3:
                raise ValueError("Mean shape invalid")
            mean = mean.reshape(ms)
            if ms != shape[1:]:
                lo, hi = float(mean.min()), float(mean.max())
                span = (hi - lo) or 1.0
                unit = ((mean - lo) / span).transpose(1, 2, 0)
                mean = resize_image(unit, shape[2:]).transpose(2, 0, 1) * span + lo
        self.mean[in_] = mean


__all__ = ["blobproto_to_array", "array_to_blobproto", "arraylist_to_blobprotovector_str",
           "blobprotovector_str_to_arraylist", "array_to_datum", "datum_to_array", "load_image",
           "resize_image", "oversample", "Transformer"]
