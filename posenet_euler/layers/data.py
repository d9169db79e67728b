"""The ``Data`` layer: batches of Datums from an LMDB, transformed like Caffe's DataTransformer.

Tops: ``data`` (N, C, h, w) and optionally ``label``. The label is PoseNet's: when the Datums carry
``float_data`` (and their pixels are in ``data``) it is that vector, (N, len(float_data)); otherwise
stock Caffe's ``datum.label``, (N,). ``DataLayer.LABEL_FROM`` ("auto", "float_data" or "label")
forces one of the two, e.g. to compare with stock Caffe on a PoseNet-style LMDB.

Records are read in key order and wrap around at the end, continuing mid-batch as Caffe's cursor
does. In TRAIN with ``world_size > 1`` rank r reads records r, r + W, r + 2W, ... (Caffe's
DataLayer::Skip; TEST is not sharded, since Caffe runs test nets on rank 0 only). Batches are prepared
by a :class:`~posenet_euler.data.prefetch.Prefetcher` (``data_param.prefetch`` deep, default 4); the
random crop / mirror draws of batch b come from a generator seeded with (ctx.seed, ctx.rank, b), so
a run is reproducible whatever the thread timing.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from .. import log, threads
from ..caffe import caffe_pb2
from ..errors import DataError
from ..data.lmdb_reader import (LmdbReader, datum_to_array, decode_flag, has_pixel_bytes, view_datum,
                                view_to_array)
from ..data.prefetch import BufferPool, Prefetcher
from ..data.transform import DataTransformer
from .base import Layer, register


def layer_transformer(layer: Layer, tp) -> DataTransformer:
    """Caffe's DataTransformer for a data layer's ``transform_param`` (Data, ImageData): the mean
    file resolved beside the prototxt and read with :func:`posenet_euler.caffe.io.read_binaryproto`;
    every error names the layer."""
    from ..caffe.io import read_binaryproto
    mean = mean_src = None
    if tp.mean_file:
        mean_path = layer.ctx.resolve(tp.mean_file)
        try:
            mean = read_binaryproto(mean_path)
        except Exception as exc:
            raise layer.error(f"transform_param.mean_file: {exc}") from None
        mean_src = str(mean_path)
    try:
        return DataTransformer(tp, layer.phase, mean, mean_src)
    except DataError as exc:
        raise layer.error(str(exc)) from None


class BatchSource:
    """``source(b)`` → (data float32 (N, C, h, w), label float32 or None) of batch ``b``.

    Holds no reference to the layer, so the prefetch threads never keep a dropped net alive.
    """

    def __init__(self, reader: LmdbReader, records: np.ndarray, batch_size: int,
                 transformer: DataTransformer, label_mode: str | None, label_size: int,
                 flag: int, seed: int, rank: int, skip: int = 0):
        self.reader = reader
        self.records = records
        self.batch_size = batch_size
        self.transformer = transformer
        self.label_mode = label_mode          # None (no label top), "float_data" or "label"
        self.label_size = label_size
        self.flag = flag
        self.seed, self.rank, self.skip = seed, rank, skip
        self.needs_rng = transformer.mirror or (transformer.crop and transformer.phase == "TRAIN")
        self.buffers = BufferPool()

    def positions(self, b: int) -> np.ndarray:
        start = b * self.batch_size + self.skip
        return self.records[(start + np.arange(self.batch_size)) % len(self.records)]

    def __call__(self, b: int):
        r = self.reader
        keys = r.keys
        positions = self.positions(b)
        images, views = [], []
        rng = np.random.default_rng([self.seed, self.rank, b]) if self.needs_rng else None
        # Raw pixels are views into the LMDB map, valid while the transaction is open: the crop and
        # mean subtraction read them in place.
        with r.env.begin(buffers=True) as txn:
            for i in positions:
                key = keys[i]
                buf = txn.get(key)
                if buf is None:
                    raise DataError(f"{r.where(key)}: key vanished from the database")
                where = r.lazy_where(key)
                v = view_datum(buf, where)
                img = view_to_array(v, where, self.flag)
                if images and img.shape != images[0].shape:
                    raise DataError(f"{r.where(key)}: image is {'x'.join(map(str, img.shape))} but "
                                    f"the batch started with {'x'.join(map(str, images[0].shape))}")
                images.append(img)
                views.append(v)
            out = self.buffers.get((len(images),) + self.transformer.output_shape(images[0].shape))
            data = self.transformer.transform_batch(images, rng, out)
            del images
        if self.label_mode is None:
            return data, None
        if self.label_mode == "label":
            return data, np.array([v.label for v in views], dtype=np.float32)
        label = np.empty((len(views), self.label_size), np.float32)
        for j, (i, v) in enumerate(zip(positions, views)):
            if len(v.float_data) != self.label_size:
                raise DataError(f"{r.where(keys[i])}: float_data has {len(v.float_data)} values, "
                                f"the first record has {self.label_size}")
            label[j] = v.float_data
        return data, label


def default_workers() -> int:
    """This process's share of the cores (LOCAL_WORLD_SIZE ranks share a machine), at least 1;
    the Prefetcher uses no more than its depth. The threads sleep while the queue is full, so in
    CPU training they cost nothing beside the model; on a GPU host they are what feeds it."""
    policy = threads.current()
    if policy is not None:          # the command counted them with its intra-op threads
        return policy.prefetch
    try:
        local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        local = 1
    return max(1, threads.available_cores() // local)


@register("Data")
class DataLayer(Layer):
    NUM_BOTTOM = (0, 0)
    NUM_TOP = (1, 2)
    IS_DATA_SOURCE = True
    LABEL_FROM = "auto"          # "auto" (PoseNet's layer), "float_data" or "label" (stock Caffe)
    PREFETCH_WORKERS: int | None = None   # threads preparing batches; None: default_workers()

    def setup(self, bottom_shapes):
        dp = self.param.data_param
        tp = self.param.transform_param
        if not dp.source:
            raise self.error("data_param.source is not set")
        if dp.batch_size <= 0:
            raise self.error("data_param.batch_size must be positive")
        path = self.ctx.resolve(dp.source)
        is_lmdb = (path / "data.mdb").is_file()
        if dp.backend == caffe_pb2.DataParameter.LEVELDB and (dp.HasField("backend") or not is_lmdb):
            default = "" if dp.HasField("backend") else " (Caffe's default)"
            raise self.error(
                f"backend LEVELDB{default} is not supported (source '{dp.source}'); convert the "
                f"data to LMDB (`posenet-euler lmdb`) and set data_param {{ backend: LMDB }}")
        try:
            self.reader = LmdbReader(path)
        except DataError as exc:
            raise self.error(f"data_param.source: {exc}") from None
        if not len(self.reader):
            raise self.error(f"{path}: the LMDB is empty")
        self.batch_size = int(dp.batch_size)
        legacy = [f for f in ("scale", "mean_file", "crop_size", "mirror") if dp.HasField(f)]
        if legacy:
            # Caffe upgrades these only in V1 'layers'; a V2 layer's data_param copies are unread.
            log.warning(f"layer '{self.name}': data_param {', '.join(legacy)} ignored (as Caffe "
                        f"does for 'layer' definitions); put them in transform_param")
        self.transformer = layer_transformer(self, tp)

        world, rank = int(self.ctx.world_size), int(self.ctx.rank)
        n = len(self.reader)
        if world > 1 and self.phase == "TRAIN":
            records = np.arange(rank, n, world)
            if not len(records):
                raise self.error(f"{path}: {n} records cannot be shared by {world} ranks")
        else:
            records = np.arange(n)
        first = self.reader.datum(int(records[0]))
        flag = decode_flag(self.transformer.force_color, self.transformer.force_gray)
        if (self.transformer.force_color or self.transformer.force_gray) and not first.encoded:
            log.warning(f"layer '{self.name}': force_color and force_gray only apply to encoded "
                        f"Datums")
        where = self.reader.where(self.reader.keys[int(records[0])])
        img = datum_to_array(first, where, flag)
        try:
            out_shape = self.transformer.check(img.shape, f"{path}")
        except DataError as exc:
            raise self.error(str(exc)) from None

        tops = [(self.batch_size,) + tuple(out_shape)]
        label_mode, label_size = None, 0
        if len(self.param.top) > 1:
            mode = getattr(self.ctx, "data_label", None) or self.LABEL_FROM
            if mode == "auto":
                mode = "float_data" if (len(first.float_data) and has_pixel_bytes(first)) else "label"
            if mode not in ("float_data", "label"):
                raise self.error(f"label source '{mode}': use auto, float_data or label")
            label_mode = mode
            if mode == "float_data":
                label_size = len(first.float_data)
                if not label_size:
                    raise self.error(f"{where}: no float_data to use as the label")
                tops.append((self.batch_size, label_size))
            else:
                tops.append((self.batch_size,))
        skip = 0
        if dp.rand_skip:
            skip = int(np.random.default_rng([self.ctx.seed, rank, 1 << 20]).integers(dp.rand_skip))
        self.source = BatchSource(self.reader, records, self.batch_size, self.transformer,
                                  label_mode, label_size, flag, int(self.ctx.seed), rank, skip)
        self.prefetch_depth = int(dp.prefetch)
        self._prefetcher: Prefetcher | None = None
        self._start_index = 0
        return tops

    # -- running -------------------------------------------------------------------------------
    def _start(self) -> Prefetcher:
        workers = self.PREFETCH_WORKERS or default_workers()
        self._prefetcher = Prefetcher(self.source, self.prefetch_depth, workers,
                                      start=self._start_index)
        return self._prefetcher

    @property
    def next_batch(self) -> int:
        """Index of the batch the next forward() returns."""
        return self._prefetcher.next_index if self._prefetcher is not None else self._start_index

    def skip_batches(self, n: int) -> None:
        """Move ``n`` batches ahead without reading them (a resumed run). Exact: the records and
        the random crop/mirror draws of batch b depend on b alone."""
        nxt = self.next_batch + int(n)
        if self._prefetcher is not None:
            self._prefetcher.close()
            self._prefetcher = None
        self._start_index = nxt

    @property
    def wait_seconds(self) -> float:
        """Total time forward() waited for a batch that was not ready yet."""
        return self._prefetcher.wait_seconds if self._prefetcher is not None else 0.0

    @property
    def batches_served(self) -> int:
        return self._prefetcher.batches if self._prefetcher is not None else 0

    def forward(self):
        pf = self._prefetcher or self._start()
        data, label = pf.get()
        if label is None:
            return torch.from_numpy(data)
        return torch.from_numpy(data), torch.from_numpy(label)

    def close(self, wait: bool = False) -> None:
        """Stop the prefetch threads (``wait``: until their current batch is done); a later
        forward() starts them again where this one was."""
        if self._prefetcher is not None:
            self._start_index = self._prefetcher.next_index
            self._prefetcher.close(wait)
            self._prefetcher = None

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, type={self.TYPE}, source={self.param.data_param.source!r}, "
                f"batch_size={self.batch_size}")
