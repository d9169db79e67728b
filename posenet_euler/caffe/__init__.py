"""Caffe's protobuf schema (caffe_pb2) and readers/writers for Caffe's file formats."""

from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import (
    array_to_blob, blob_shape, blob_to_array, read_binaryproto, read_caffemodel,
    read_caffemodel_proto, read_net_param, read_prototxt, read_solver_param, read_solverstate,
    write_binaryproto, write_caffemodel, write_prototxt, write_solverstate,
)
from posenet_euler.caffe.upgrade import upgrade_net, upgrade_solver

__all__ = [
    "caffe_pb2", "array_to_blob", "blob_shape", "blob_to_array", "read_binaryproto",
    "read_caffemodel", "read_caffemodel_proto", "read_net_param", "read_prototxt",
    "read_solver_param", "read_solverstate", "write_binaryproto", "write_caffemodel",
    "write_prototxt", "write_solverstate", "upgrade_net", "upgrade_solver",
]
