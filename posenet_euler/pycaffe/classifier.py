"""pycaffe's ``caffe.Classifier``: a TEST Net that classifies H x W x K images (python/classify.py).

Each image is resized to ``image_dims``, then either the centre crop of the net's input size is
taken or (``oversample``) the four corners and the centre, each also mirrored; every crop goes
through the :class:`~posenet_euler.pycaffe.io.Transformer` (transpose to C x H x W, channel swap,
raw scale, mean, input scale) and :meth:`Net.forward_all`; the first output, averaged over the
ten crops when oversampling, is the prediction. Mirrors python/caffe/classifier.py of Caffe 1.0.
"""
from __future__ import annotations

import numpy as np

from . import io
from .net import Net


def _transformer(net, mean, input_scale, raw_scale, channel_swap) -> io.Transformer:
    """The preprocessing pycaffe's Classifier and Detector share."""
    in_ = net.inputs[0]
    t = io.Transformer({in_: net.blobs[in_].data.shape})
    t.set_transpose(in_, (2, 0, 1))
    if mean is not None:
        t.set_mean(in_, mean)
    if input_scale is not None:
        t.set_input_scale(in_, input_scale)
    if raw_scale is not None:
        t.set_raw_scale(in_, raw_scale)
    if channel_swap is not None:
        t.set_channel_swap(in_, channel_swap)
    return t


class Classifier(Net):
    """``Classifier(model_file, pretrained_file, image_dims=None, mean=None, input_scale=None,
    raw_scale=None, channel_swap=None)``; ``image_dims`` defaults to the net's input size."""

    def __init__(self, model_file, pretrained_file, image_dims=None, mean=None,
                 input_scale=None, raw_scale=None, channel_swap=None):
        from . import TEST
        super().__init__(model_file, TEST, weights=pretrained_file)
        self.transformer = _transformer(self, mean, input_scale, raw_scale, channel_swap)
        self.crop_dims = np.array(self.blobs[self.inputs[0]].data.shape[2:])
        self.image_dims = self.crop_dims if image_dims is None or not len(image_dims) \
            else image_dims

    def predict(self, inputs, oversample: bool = True) -> np.ndarray:
        """(N x classes) predictions of N H x W x K images: averaged over ten crops, or of the
        centre crop only (``oversample=False``)."""
        in_ = self.inputs[0]
        h, w = int(self.image_dims[0]), int(self.image_dims[1])
        resized = np.zeros((len(inputs), h, w, inputs[0].shape[2]), dtype=np.float32)
        for i, im in enumerate(inputs):
            resized[i] = io.resize_image(im, (h, w))
        if oversample:
            crops = io.oversample(resized, self.crop_dims)
        else:
            y0 = int(h / 2.0 - self.crop_dims[0] / 2.0)
            x0 = int(w / 2.0 - self.crop_dims[1] / 2.0)
            y1 = int(h / 2.0 + self.crop_dims[0] / 2.0)
            x1 = int(w / 2.0 + self.crop_dims[1] / 2.0)
            crops = resized[:, y0:y1, x0:x1, :]
        batch = np.zeros((crops.shape[0], crops.shape[3]) + crops.shape[1:3], dtype=np.float32)
        for i, crop in enumerate(crops):
            batch[i] = self.transformer.preprocess(in_, crop)
        predictions = self.forward_all(**{in_: batch})[self.outputs[0]]
        if oversample:
            predictions = predictions.reshape((len(predictions) // 10, 10, -1)).mean(1)
        return predictions
