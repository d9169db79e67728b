"""pycaffe's ``caffe.Detector``: a TEST Net that scores windows of images (R-CNN style).

``detect_windows([(image file, [window, ...]), ...])`` crops each window (ymin, xmin, ymax, xmax)
from the image (``caffe.io.load_image``), with ``context_pad`` pixels of surrounding context
scaled as R-CNN does (padding outside the image with the mean), warps it to the net's input,
preprocesses it and runs :meth:`Net.forward_all`; each detection is {'window', 'prediction',
'filename'}. ``detect_selective_search`` needs the external selective_search_ijcv_with_python
package, as in Caffe. Mirrors python/caffe/detector.py of Caffe 1.0.
"""
from __future__ import annotations

import os

import numpy as np

from . import io
from .classifier import _transformer
from .net import Net


class Detector(Net):
    """``Detector(model_file, pretrained_file, mean=None, input_scale=None, raw_scale=None,
    channel_swap=None, context_pad=None)``."""

    def __init__(self, model_file, pretrained_file, mean=None, input_scale=None, raw_scale=None,
                 channel_swap=None, context_pad=None):
        from . import TEST
        super().__init__(model_file, TEST, weights=pretrained_file)
        self.transformer = _transformer(self, mean, input_scale, raw_scale, channel_swap)
        self.configure_crop(context_pad)

    def detect_windows(self, images_windows) -> list[dict]:
        images_windows = [(f, list(ws)) for f, ws in images_windows]
        crops = []
        for fname, windows in images_windows:
            image = io.load_image(fname).astype(np.float32)
            crops.extend(self.crop(image, w) for w in windows)
        in_ = self.inputs[0]
        batch = np.zeros((len(crops), crops[0].shape[2]) + tuple(self.blobs[in_].data.shape[2:]),
                         dtype=np.float32)
        for i, c in enumerate(crops):
            batch[i] = self.transformer.preprocess(in_, c)
        predictions = self.forward_all(**{in_: batch})[self.outputs[0]]
        out, i = [], 0
        for fname, windows in images_windows:
            for w in windows:
                out.append({"window": w, "prediction": predictions[i], "filename": fname})
                i += 1
        return out

    def detect_selective_search(self, image_fnames) -> list[dict]:
        import selective_search_ijcv_with_python as selective_search
        image_fnames = [os.path.abspath(f) for f in image_fnames]   # for MATLAB
        windows = selective_search.get_windows(image_fnames, cmd="selective_search_rcnn")
        return self.detect_windows(zip(image_fnames, windows))

    def crop(self, im, window) -> np.ndarray:
        """The window of ``im`` (H x W x K), with the configured context around it."""
        window = np.asarray(window)
        crop = im[window[0]:window[2], window[1]:window[3]]
        if not self.context_pad:
            return crop
        size = self.blobs[self.inputs[0]].width          # a square input, as in Caffe
        scale = size / (1.0 * size - self.context_pad * 2)
        half_h, half_w = (window[2] - window[0] + 1) / 2.0, (window[3] - window[1] + 1) / 2.0
        centre = (window[0] + half_h, window[1] + half_w)
        box = np.round(np.tile(centre, 2) + scale * np.array((-half_h, -half_w, half_h, half_w)))
        scale_h, scale_w = size / (box[2] - box[0] + 1), size / (box[3] - box[1] + 1)
        pad_y, pad_x = round(max(0, -box[0]) * scale_h), round(max(0, -box[1]) * scale_w)
        im_h, im_w = im.shape[:2]
        box = np.clip(box, 0.0, [im_h, im_w, im_h, im_w])
        clip_h, clip_w = box[2] - box[0] + 1, box[3] - box[1] + 1
        if not (clip_h > 0 and clip_w > 0):
            raise AssertionError(f"window {list(window)} lies outside the {im_w}x{im_h} image")
        crop_h = min(round(clip_h * scale_h), size - pad_y)
        crop_w = min(round(clip_w * scale_w), size - pad_x)
        b = box.astype(int)
        context = io.resize_image(im[b[0]:b[2], b[1]:b[3]], (crop_h, crop_w))
        out = np.ones(self.crop_dims, dtype=np.float32) * self.crop_mean
        out[pad_y:pad_y + crop_h, pad_x:pad_x + crop_w] = context
        return out

    def configure_crop(self, context_pad) -> None:
        """Crop dimensions (H x W x K of the input) and, with context, the mean in raw image
        space that pads a window reaching past the image."""
        in_ = self.inputs[0]
        tpose = self.transformer.transpose[in_]
        inv = [tpose[t] for t in tpose]
        self.crop_dims = np.array(self.blobs[in_].data.shape[1:])[inv]
        self.context_pad = context_pad
        if not context_pad:
            return
        mean = self.transformer.mean.get(in_)
        if mean is None:
            self.crop_mean = np.zeros(self.crop_dims, dtype=np.float32)
            return
        crop_mean = mean.copy().transpose(inv)
        order = self.transformer.channel_swap.get(in_)
        if order is not None:
            crop_mean = crop_mean[:, :, [list(order).index(i) for i in range(crop_mean.shape[2])]]
        raw = self.transformer.raw_scale.get(in_)
        if raw is not None:
            crop_mean = crop_mean / raw
        self.crop_mean = crop_mean
