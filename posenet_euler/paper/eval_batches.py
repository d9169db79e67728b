"""An evaluation's input: every frame of a test LMDB once, in key order (the test sequence order),
transformed as Caffe's TEST Data layer does (centre crop to the net's input, the mean image
subtracted at the crop offset; :class:`~posenet_euler.data.transform.DataTransformer`)."""
from __future__ import annotations

import numpy as np

from ..errors import DataError


def iter_batches(lmdb, batch: int, shape_chw, mean: np.ndarray | None, mean_source, layout,
                 progress=None):
    """(keys, images float32 (n, C, h, w), labels float64 (n, L)) in key order; ``progress``
    (a :class:`~posenet_euler.data.progress.Progress`) is told of every frame."""
    from ..caffe import caffe_pb2
    from ..data.lmdb_reader import LmdbReader, datum_to_array, has_pixel_bytes
    from ..data.kernels import aligned_empty
    from ..data.transform import DataTransformer
    from ..data.labels import label_size

    c, h, w = shape_chw
    tf = DataTransformer(caffe_pb2.TransformationParameter(), "TEST", mean=mean,
                         mean_source=str(mean_source) if mean_source else None)
    checked = set()
    want = label_size(layout) if layout else None
    keys, imgs, labels = [], [], []
    with LmdbReader(lmdb) as reader:
        for key, d in reader.iter_datums():
            where = reader.where(key)
            if not has_pixel_bytes(d):
                raise DataError(f"{where}: pixels are in float_data, so the Datum has no pose label")
            lab = np.asarray(d.float_data, dtype=np.float64)
            if lab.size == 0:
                raise DataError(f"{where}: no pose in float_data (a stock Caffe LMDB with class "
                                f"labels?)")
            if want is None:
                want = lab.size
            if lab.size != want:
                raise DataError(f"{where}: label has {lab.size} floats, expected {want}"
                                + (f" (layout {layout})" if layout else " (as the first frame)"))
            img = datum_to_array(d, where)
            if img.shape not in checked:
                tf.check(img.shape, where)        # validates the mean against the full image
                if img.shape[0] != c or img.shape[1] < h or img.shape[2] < w:
                    raise DataError(f"{where}: image is {'x'.join(map(str, img.shape))} (CxHxW) "
                                    f"but the net takes {c}x{h}x{w} crops")
                checked.add(img.shape)
            out = aligned_empty((c, h, w))          # the transform's fast path needs it
            # Caffe's TEST crop: integer-division centre offsets, the mean cut at the same place.
            tf.transform_into(out, img, False, (img.shape[1] - h) // 2, (img.shape[2] - w) // 2)
            keys.append(key.decode("ascii", "replace"))
            imgs.append(out)
            labels.append(lab)
            if progress is not None:
                progress.update()
            if len(keys) == batch:
                yield keys, np.stack(imgs), np.stack(labels)
                keys, imgs, labels = [], [], []
    if keys:
        yield keys, np.stack(imgs), np.stack(labels)


def count_frames(lmdb) -> int:
    from ..data.lmdb_reader import LmdbReader
    with LmdbReader(lmdb) as reader:
        return len(reader)
