"""``posenet-euler export``: a deploy net and its weights as an ONNX file
(:func:`posenet_euler.export.export_onnx`)."""
from __future__ import annotations


def register(sub):
    p = sub.add_parser("export", help="write a deploy net and its weights as an ONNX file",
                       description="Convert every layer of a deploy net to ONNX nodes (dynamic "
                                   "batch axis, inputs and outputs named as in the prototxt) and "
                                   "record the mean image, the input layout and the label "
                                   "convention in the file's metadata.")
    p.add_argument("--model", required=True, help="deploy prototxt (Input layers, no losses)")
    p.add_argument("--weights", required=True, help=".caffemodel (or .caffemodel.h5)")
    p.add_argument("--onnx", required=True, help="the ONNX file to write")
    p.add_argument("--lmdb", help="the training LMDB folder: its manifest gives the label layout, "
                                  "the Euler convention, the resize and the mean image")
    p.add_argument("--mean", help="mean .binaryproto to record (default: the LMDB folder's)")
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..export import export_onnx
    print(export_onnx(args.model, args.weights, args.onnx, lmdb=args.lmdb, mean=args.mean).line())
    return 0
