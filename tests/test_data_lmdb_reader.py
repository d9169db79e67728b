"""The Data layer's in-place Datum reader (data/lmdb_reader.view_datum): the fields protobuf
reads, whatever the field order and float encoding, and errors that name the record."""
from __future__ import annotations

import numpy as np
import pytest

from posenet_euler.caffe import caffe_pb2
from posenet_euler.data.lmdb_reader import view_datum
from posenet_euler.errors import DataError


def _packed_floats(values) -> bytes:
    body = np.asarray(values, "<f4").tobytes()
    return bytes([6 << 3 | 2, len(body)]) + body           # field 6, length-delimited (packed)


@pytest.mark.parametrize("c,h,w,label,floats,encoded", [
    (3, 4, 5, 0, [], False),
    (3, 256, 455, 7, [0.5, -1.25, 3.0, 1.0, 0.0, 0.0, 0.0], False),   # 2-byte varints
    (1, 300, 70000 // 300, -5, [1.5], False),                          # 10-byte negative label
    (0, 0, 0, 129, [2.0, 4.0], True),
])
def test_view_datum_reads_what_protobuf_reads(c, h, w, label, floats, encoded):
    d = caffe_pb2.Datum(channels=c, height=h, width=w, label=label, encoded=encoded)
    d.data = bytes(np.random.default_rng(0).integers(0, 256, max(1, c * h * w), np.uint8))
    d.float_data.extend(floats)
    for buf in (d.SerializeToString(),
                caffe_pb2.Datum(channels=c, height=h, width=w, label=label, encoded=encoded,
                                data=d.data).SerializeToString() + _packed_floats(floats)):
        ref = caffe_pb2.Datum.FromString(buf)
        v = view_datum(buf, "db key 0000000001")
        assert (v.channels, v.height, v.width, v.label, v.encoded) == (
            ref.channels, ref.height, ref.width, ref.label, ref.encoded)
        assert bytes(v.data) == ref.data
        np.testing.assert_array_equal(np.float32(v.float_data), np.float32(list(ref.float_data)))


@pytest.mark.parametrize("tail", [
    b"",                                     # the pose's six tagged floats end the record
    b"\x38\x01",                              # ... then another field (encoded)
    b"\x28\x85\x01\x38\x00",                  # ... then 5 bytes that are not a float's tag
    b"\x35\x00\x00\x80\x3f" + b"\x28\x07",     # one more float, then a field
])
def test_view_datum_tagged_floats_then_anything(tail):
    """The one-unpack path for trailing float_data tags takes only a tail of whole tags."""
    d = caffe_pb2.Datum(channels=3, height=2, width=2, data=bytes(range(12)))
    d.float_data.extend([0.5, -1.25, 3.0, 10.0, -20.0, 30.0])
    buf = d.SerializeToString() + tail
    ref = caffe_pb2.Datum.FromString(buf)
    v = view_datum(buf, "db key 0000000001")
    assert (v.label, v.encoded) == (ref.label, ref.encoded)
    np.testing.assert_array_equal(np.float32(v.float_data), np.float32(list(ref.float_data)))


@pytest.mark.parametrize("buf", [b"\x08", b"\x08\xff\xff", b"\x22\x05ab", b"\x0f", b"\x35\x00"])
def test_view_datum_errors_name_where(buf):
    with pytest.raises(DataError, match=r"^db key 0000000009: value is not a Caffe Datum"):
        view_datum(buf, "db key 0000000009")
