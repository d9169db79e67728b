"""``posenet-euler predict``: the pose of each image, from a deploy net and its weights
(:func:`posenet_euler.paper.predict.predict`)."""
from __future__ import annotations

from . import add_python_path


def register(sub):
    p = sub.add_parser("predict", help="print the camera pose of each image",
                       description="Resize each image as the training LMDB was, centre-crop it to "
                                   "the deploy net's input, subtract the mean image and print "
                                   "position (m), Euler angles (yaw pitch roll, °) and quaternion.")
    p.add_argument("images", nargs="+", help="image files (PNG/JPEG)")
    p.add_argument("--model", help="deploy prototxt (an Input blob 'data')")
    p.add_argument("--weights", help=".caffemodel (or .caffemodel.h5)")
    p.add_argument("--onnx", help="an ONNX file of `posenet-euler export` instead of --model and "
                                  "--weights: run in onnxruntime (CPU, no torch), its metadata "
                                  "giving the mean, resize and label convention")
    p.add_argument("--lmdb", help="the training LMDB folder: its manifest gives the resize, the "
                                  "mean image and the Euler convention")
    p.add_argument("--mean", help="mean .binaryproto (default: the LMDB folder's)")
    p.add_argument("--resize", help="WIDTHxHEIGHT or shorter side (default: the manifest's, else "
                                    "455x256)")
    p.add_argument("--gpu", help="GPU id (default: CPU)")
    add_python_path(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from ..errors import UsageError
    if args.onnx:
        if args.model or args.weights or args.gpu:
            raise UsageError("--onnx replaces --model and --weights (and runs on the CPU)")
        from ..paper.predict import predict_onnx
        preds = predict_onnx(args.images, args.onnx, lmdb=args.lmdb, mean=args.mean,
                             resize=args.resize)
    else:
        if not (args.model and args.weights):
            raise UsageError("give --model and --weights, or --onnx")
        from ..paper.predict import predict
        preds = predict(args.images, args.model, args.weights, lmdb=args.lmdb, mean=args.mean,
                        resize=args.resize, gpu=args.gpu)
    for p in preds:
        print(p.line())
    return 0
