"""``caffe.proto``: ``caffe.proto.caffe_pb2`` is posenet_euler's generated module (Caffe's
messages, field names and numbers, plus caffe-posenet's ``sample_weights_test``)."""
import sys

from ...caffe import caffe_pb2

# ``import caffe.proto.caffe_pb2`` / ``import posenet_euler.pycaffe.proto.caffe_pb2`` find the
# one module, so isinstance checks agree across both names.
sys.modules.setdefault(__name__ + ".caffe_pb2", caffe_pb2)

__all__ = ["caffe_pb2"]
