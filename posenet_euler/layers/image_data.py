"""ImageData: batches of images named in a "path label" list, read with OpenCV as Caffe does.

Images are read BGR (or grayscale when ``is_color: false``), resized with cv2.resize's default
bilinear filter when new_height/new_width are set, and transformed by the Data layer's
:class:`~posenet_euler.data.transform.DataTransformer` (Caffe's: crop random in TRAIN, centred in
TEST; mirror random when enabled, in either phase; then ``(pixel - mean) * scale``).  The random
draws come from generators seeded by the net's, so a seed reproduces a run, though not Caffe's own
random stream.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import DataError
from ..image_size import check_image_pixels
from ..inputs import check_input, read_input
from .base import Layer, register
from .data import layer_transformer


@register("ImageData")
class ImageDataLayer(Layer):
    NUM_BOTTOM = (0, 0)
    NUM_TOP = (2, 2)
    IS_DATA_SOURCE = True

    def setup(self, bottom_shapes):
        ip = self.param.image_data_param
        self.batch_size = int(ip.batch_size)
        self.new_h, self.new_w = int(ip.new_height), int(ip.new_width)
        if (self.new_h == 0) != (self.new_w == 0):
            raise self.error("new_height and new_width must be set together")
        self.is_color = bool(ip.is_color)
        self.root = ip.root_folder
        self.shuffle = bool(ip.shuffle)
        if not ip.source:
            raise self.error("image_data_param.source is required")
        src = self.ctx.resolve(ip.source)
        if not src.exists():
            raise DataError(f"layer '{self.name}' (type ImageData): source list '{ip.source}' not "
                            f"found (resolved to {src})")
        self.lines: list[tuple[str, int]] = []
        text = read_input(src, "image list", 64 << 20, DataError).decode("utf-8", "replace")
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            # Caffe splits at the last space; atoi of a missing label is 0.
            pos = line.rfind(" ")
            name, lab = (line[:pos], line[pos + 1:]) if pos >= 0 else (line, "0")
            try:
                label = int(lab.strip())
            except ValueError:
                raise DataError(f"{src}:{n}: layer '{self.name}': label '{lab}' is not an integer") \
                    from None
            self.lines.append((name, label))
        if not self.lines:
            raise DataError(f"layer '{self.name}' (type ImageData): {src} lists no images")
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.ctx.generator).item())
        self.gen = torch.Generator().manual_seed(seed + int(self.ctx.rank))
        if self.shuffle:
            self._shuffle()
        self.pos = 0
        if ip.rand_skip:
            skip = int(torch.randint(0, int(ip.rand_skip), (1,), generator=self.gen).item())
            if skip >= len(self.lines):
                raise self.error(f"rand_skip drew {skip}, but the list has {len(self.lines)} images")
            self.pos = skip
        self.transform = layer_transformer(self, self.param.transform_param)
        self.rng = np.random.default_rng([seed, int(self.ctx.rank)])   # mirror and crop draws
        first = self._read(self.lines[self.pos][0])
        c, h, w = self._check(first, self.lines[self.pos][0])
        return [(self.batch_size, c, h, w), (self.batch_size,)]

    def _check(self, img: np.ndarray, name: str) -> tuple[int, int, int]:
        try:
            return self.transform.check(img.shape, f"image '{name}'")
        except DataError as exc:
            raise self.error(str(exc)) from None

    def _shuffle(self) -> None:
        perm = torch.randperm(len(self.lines), generator=self.gen).tolist()
        self.lines = [self.lines[i] for i in perm]

    def _read(self, name: str) -> np.ndarray:
        import cv2
        path = self.root + name
        p = Path(path)
        if not p.is_absolute() and not p.exists():
            p = self.ctx.resolve(path)
        check_input(p, "image", None, DataError)     # a FIFO would block cv2.imread forever
        check_image_pixels(p, DataError)
        img = cv2.imread(str(p), cv2.IMREAD_COLOR if self.is_color else cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(f"layer '{self.name}' (type ImageData): could not load image '{path}'")
        if self.new_h > 0:
            img = cv2.resize(img, (self.new_w, self.new_h))
        if img.ndim == 2:
            img = img[:, :, None]
        return np.ascontiguousarray(img.transpose(2, 0, 1))     # C x H x W, as a Datum holds it

    def forward(self):
        data = labels = None
        for i in range(self.batch_size):
            name, label = self.lines[self.pos]
            img = self._read(name)
            shape = self._check(img, name)
            if data is None:  # Caffe reshapes the batch to its first image
                data = np.empty((self.batch_size,) + shape, dtype=np.float32)
                labels = np.empty((self.batch_size,), dtype=np.float32)
            elif shape != data.shape[1:]:
                raise self.error(f"image '{name}' gives {shape} but this batch holds "
                                 f"{data.shape[1:]}; images in one batch must share their size "
                                 f"(set new_height/new_width)")
            mirror, ho, wo = self.transform.offsets(1, img.shape, self.rng)
            self.transform.transform_into(data[i], img, bool(mirror[0]), int(ho[0]), int(wo[0]))
            labels[i] = label
            self.pos += 1
            if self.pos >= len(self.lines):
                self.pos = 0
                if self.shuffle:
                    self._shuffle()
        return torch.from_numpy(data), torch.from_numpy(labels)
