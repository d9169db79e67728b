#!/usr/bin/env python3
"""Rename layers between PoseNet's released prototxt and ours (bvlc_googlenet trunk + pose heads).

PoseNet (alexgkendall/caffe-posenet, posenet/models/train_posenet.prototxt) names GoogLeNet's layers
as the Places205-GoogLeNet prototxt does (conv1, reduction2, icp1_reduction1, ..., cls3_fc1_pose);
caffe_models/posenet_{euler,quaternion} use bvlc_googlenet's trunk names and the golden case's head
names. The table below pairs every layer of the one with the layer of the other that computes the
same thing. It was derived by aligning the two nets layer by layer (same bottoms, same kernels and
widths); tests/test_models.py re-checks it against both prototxts, so the table is the reference and
the test is its proof. Within an inception module the orders differ (PoseNet lists both reductions
and the pool first), so rows are grouped by module, PoseNet's order.

    python converters/posenet_names.py to-ours IN.caffemodel OUT.caffemodel
    python converters/posenet_names.py to-posenet IN.caffemodel OUT.caffemodel
    python converters/posenet_names.py to-ours --names conv1 icp1_out0 ...

A binary .caffemodel keeps its format (V1 ``layers`` or V2 ``layer``) and everything but the
names: layer names and the bottom/top blob names are rewritten. ``.caffemodel.h5`` files map layer
names only (HDF5 weights hold nothing else). Names not in the table pass through unchanged and are
reported; ``--strict`` makes a layer with weights that the table does not know an error.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

# (PoseNet's name, our name). The heads' orientation layers are *_wpqr in PoseNet and *_rot in ours.
LAYERS: tuple[tuple[str, str], ...] = (
    # stem
    ("data", "data"),
    ("slice_label", "slice_label"),
    ("conv1", "conv1/7x7_s2"),
    ("relu1", "conv1/7x7_s2_relu"),
    ("pool1", "pool1/3x3_s2"),
    ("norm1", "pool1/norm1"),
    ("reduction2", "conv2/3x3_reduce"),
    ("relu_reduction2", "conv2/3x3_reduce_relu"),
    ("conv2", "conv2/3x3"),
    ("relu2", "conv2/3x3_relu"),
    ("norm2", "conv2/norm2"),
    ("pool2", "pool2/3x3_s2"),
    # icp1 = inception_3a
    ("icp1_reduction1", "inception_3a/3x3_reduce"),
    ("relu_icp1_reduction1", "inception_3a/3x3_reduce_relu"),
    ("icp1_reduction2", "inception_3a/5x5_reduce"),
    ("relu_icp1_reduction2", "inception_3a/5x5_reduce_relu"),
    ("icp1_pool", "inception_3a/pool"),
    ("icp1_out0", "inception_3a/1x1"),
    ("relu_icp1_out0", "inception_3a/1x1_relu"),
    ("icp1_out1", "inception_3a/3x3"),
    ("relu_icp1_out1", "inception_3a/3x3_relu"),
    ("icp1_out2", "inception_3a/5x5"),
    ("relu_icp1_out2", "inception_3a/5x5_relu"),
    ("icp1_out3", "inception_3a/pool_proj"),
    ("relu_icp1_out3", "inception_3a/pool_proj_relu"),
    ("icp2_in", "inception_3a/output"),
    # icp2 = inception_3b
    ("icp2_reduction1", "inception_3b/3x3_reduce"),
    ("relu_icp2_reduction1", "inception_3b/3x3_reduce_relu"),
    ("icp2_reduction2", "inception_3b/5x5_reduce"),
    ("relu_icp2_reduction2", "inception_3b/5x5_reduce_relu"),
    ("icp2_pool", "inception_3b/pool"),
    ("icp2_out0", "inception_3b/1x1"),
    ("relu_icp2_out0", "inception_3b/1x1_relu"),
    ("icp2_out1", "inception_3b/3x3"),
    ("relu_icp2_out1", "inception_3b/3x3_relu"),
    ("icp2_out2", "inception_3b/5x5"),
    ("relu_icp2_out2", "inception_3b/5x5_relu"),
    ("icp2_out3", "inception_3b/pool_proj"),
    ("relu_icp2_out3", "inception_3b/pool_proj_relu"),
    ("icp2_out", "inception_3b/output"),
    ("icp3_in", "pool3/3x3_s2"),
    # icp3 = inception_4a
    ("icp3_reduction1", "inception_4a/3x3_reduce"),
    ("relu_icp3_reduction1", "inception_4a/3x3_reduce_relu"),
    ("icp3_reduction2", "inception_4a/5x5_reduce"),
    ("relu_icp3_reduction2", "inception_4a/5x5_reduce_relu"),
    ("icp3_pool", "inception_4a/pool"),
    ("icp3_out0", "inception_4a/1x1"),
    ("relu_icp3_out0", "inception_4a/1x1_relu"),
    ("icp3_out1", "inception_4a/3x3"),
    ("relu_icp3_out1", "inception_4a/3x3_relu"),
    ("icp3_out2", "inception_4a/5x5"),
    ("relu_icp3_out2", "inception_4a/5x5_relu"),
    ("icp3_out3", "inception_4a/pool_proj"),
    ("relu_icp3_out3", "inception_4a/pool_proj_relu"),
    ("icp3_out", "inception_4a/output"),
    # pose head 1 (auxiliary)
    ("cls1_pool", "cls1_pool"),
    ("cls1_reduction_pose", "cls1_reduction_pose"),
    ("relu_cls1_reduction", "cls1_reduction_pose_relu"),
    ("cls1_fc1_pose", "cls1_fc1_pose"),
    ("relu_cls1_fc1", "cls1_fc1_relu"),
    ("cls1_drop", "cls1_drop"),
    ("cls1_fc_pose_xyz", "cls1_fc_pose_xyz"),
    ("loss1/loss1_xyz", "loss1_xyz"),
    ("cls1_fc_pose_wpqr", "cls1_fc_pose_rot"),
    ("loss1/loss1_wpqr", "loss1_rot"),
    # icp4 = inception_4b
    ("icp4_reduction1", "inception_4b/3x3_reduce"),
    ("relu_icp4_reduction1", "inception_4b/3x3_reduce_relu"),
    ("icp4_reduction2", "inception_4b/5x5_reduce"),
    ("relu_icp4_reduction2", "inception_4b/5x5_reduce_relu"),
    ("icp4_pool", "inception_4b/pool"),
    ("icp4_out0", "inception_4b/1x1"),
    ("relu_icp4_out0", "inception_4b/1x1_relu"),
    ("icp4_out1", "inception_4b/3x3"),
    ("relu_icp4_out1", "inception_4b/3x3_relu"),
    ("icp4_out2", "inception_4b/5x5"),
    ("relu_icp4_out2", "inception_4b/5x5_relu"),
    ("icp4_out3", "inception_4b/pool_proj"),
    ("relu_icp4_out3", "inception_4b/pool_proj_relu"),
    ("icp4_out", "inception_4b/output"),
    # icp5 = inception_4c
    ("icp5_reduction1", "inception_4c/3x3_reduce"),
    ("relu_icp5_reduction1", "inception_4c/3x3_reduce_relu"),
    ("icp5_reduction2", "inception_4c/5x5_reduce"),
    ("relu_icp5_reduction2", "inception_4c/5x5_reduce_relu"),
    ("icp5_pool", "inception_4c/pool"),
    ("icp5_out0", "inception_4c/1x1"),
    ("relu_icp5_out0", "inception_4c/1x1_relu"),
    ("icp5_out1", "inception_4c/3x3"),
    ("relu_icp5_out1", "inception_4c/3x3_relu"),
    ("icp5_out2", "inception_4c/5x5"),
    ("relu_icp5_out2", "inception_4c/5x5_relu"),
    ("icp5_out3", "inception_4c/pool_proj"),
    ("relu_icp5_out3", "inception_4c/pool_proj_relu"),
    ("icp5_out", "inception_4c/output"),
    # icp6 = inception_4d
    ("icp6_reduction1", "inception_4d/3x3_reduce"),
    ("relu_icp6_reduction1", "inception_4d/3x3_reduce_relu"),
    ("icp6_reduction2", "inception_4d/5x5_reduce"),
    ("relu_icp6_reduction2", "inception_4d/5x5_reduce_relu"),
    ("icp6_pool", "inception_4d/pool"),
    ("icp6_out0", "inception_4d/1x1"),
    ("relu_icp6_out0", "inception_4d/1x1_relu"),
    ("icp6_out1", "inception_4d/3x3"),
    ("relu_icp6_out1", "inception_4d/3x3_relu"),
    ("icp6_out2", "inception_4d/5x5"),
    ("relu_icp6_out2", "inception_4d/5x5_relu"),
    ("icp6_out3", "inception_4d/pool_proj"),
    ("relu_icp6_out3", "inception_4d/pool_proj_relu"),
    ("icp6_out", "inception_4d/output"),
    # pose head 2 (auxiliary)
    ("cls2_pool", "cls2_pool"),
    ("cls2_reduction_pose", "cls2_reduction_pose"),
    ("relu_cls2_reduction", "cls2_reduction_pose_relu"),
    ("cls2_fc1", "cls2_fc1_pose"),
    ("relu_cls2_fc1", "cls2_fc1_relu"),
    ("cls2_drop", "cls2_drop"),
    ("cls2_fc_pose_xyz", "cls2_fc_pose_xyz"),
    ("loss2/loss2_xyz", "loss2_xyz"),
    ("cls2_fc_pose_wpqr", "cls2_fc_pose_rot"),
    ("loss2/loss2_wpqr", "loss2_rot"),
    # icp7 = inception_4e
    ("icp7_reduction1", "inception_4e/3x3_reduce"),
    ("relu_icp7_reduction1", "inception_4e/3x3_reduce_relu"),
    ("icp7_reduction2", "inception_4e/5x5_reduce"),
    ("relu_icp7_reduction2", "inception_4e/5x5_reduce_relu"),
    ("icp7_pool", "inception_4e/pool"),
    ("icp7_out0", "inception_4e/1x1"),
    ("relu_icp7_out0", "inception_4e/1x1_relu"),
    ("icp7_out1", "inception_4e/3x3"),
    ("relu_icp7_out1", "inception_4e/3x3_relu"),
    ("icp7_out2", "inception_4e/5x5"),
    ("relu_icp7_out2", "inception_4e/5x5_relu"),
    ("icp7_out3", "inception_4e/pool_proj"),
    ("relu_icp7_out3", "inception_4e/pool_proj_relu"),
    ("icp7_out", "inception_4e/output"),
    ("icp8_in", "pool4/3x3_s2"),
    # icp8 = inception_5a
    ("icp8_reduction1", "inception_5a/3x3_reduce"),
    ("relu_icp8_reduction1", "inception_5a/3x3_reduce_relu"),
    ("icp8_reduction2", "inception_5a/5x5_reduce"),
    ("relu_icp8_reduction2", "inception_5a/5x5_reduce_relu"),
    ("icp8_pool", "inception_5a/pool"),
    ("icp8_out0", "inception_5a/1x1"),
    ("relu_icp8_out0", "inception_5a/1x1_relu"),
    ("icp8_out1", "inception_5a/3x3"),
    ("relu_icp8_out1", "inception_5a/3x3_relu"),
    ("icp8_out2", "inception_5a/5x5"),
    ("relu_icp8_out2", "inception_5a/5x5_relu"),
    ("icp8_out3", "inception_5a/pool_proj"),
    ("relu_icp8_out3", "inception_5a/pool_proj_relu"),
    ("icp8_out", "inception_5a/output"),
    # icp9 = inception_5b
    ("icp9_reduction1", "inception_5b/3x3_reduce"),
    ("relu_icp9_reduction1", "inception_5b/3x3_reduce_relu"),
    ("icp9_reduction2", "inception_5b/5x5_reduce"),
    ("relu_icp9_reduction2", "inception_5b/5x5_reduce_relu"),
    ("icp9_pool", "inception_5b/pool"),
    ("icp9_out0", "inception_5b/1x1"),
    ("relu_icp9_out0", "inception_5b/1x1_relu"),
    ("icp9_out1", "inception_5b/3x3"),
    ("relu_icp9_out1", "inception_5b/3x3_relu"),
    ("icp9_out2", "inception_5b/5x5"),
    ("relu_icp9_out2", "inception_5b/5x5_relu"),
    ("icp9_out3", "inception_5b/pool_proj"),
    ("relu_icp9_out3", "inception_5b/pool_proj_relu"),
    ("icp9_out", "inception_5b/output"),
    # pose head 3
    ("cls3_pool", "cls3_pool"),
    ("cls3_fc1_pose", "cls3_fc1_pose"),
    ("relu_cls3_fc1_2", "cls3_fc1_relu"),
    ("cls3_drop", "cls3_drop"),
    ("cls3_fc_pose_xyz", "cls3_fc_pose_xyz"),
    ("loss3/loss3_xyz", "loss3_xyz"),
    ("cls3_fc_pose_wpqr", "cls3_fc_pose_rot"),
    ("loss3/loss3_wpqr", "loss3_rot"),

)

# Blobs are named after the layer producing them in both nets, with these exceptions (PoseNet's
# layer "cls2_fc1" keeps its top "cls2_fc1", which is our blob name too; the orientation outputs and
# label differ). The in-place ReLU / Dropout layers have no blob of their own.
_BLOB_EXCEPTIONS: tuple[tuple[str, str], ...] = (
    ("cls2_fc1", "cls2_fc1"),
    ("cls1_fc_wpqr", "cls1_fc_rot"),
    ("cls2_fc_wpqr", "cls2_fc_rot"),
    ("cls3_fc_wpqr", "cls3_fc_rot"),
    ("label_wpqr", "label_rot"),
)

DIRECTIONS = ("to-ours", "to-posenet")


def _bijection(pairs, what: str) -> tuple[dict, dict]:
    fwd, back = {}, {}
    for a, b in pairs:
        if fwd.get(a, b) != b or back.get(b, a) != a:
            raise AssertionError(f"{what} table is not one-to-one at {a!r} <-> {b!r}")
        fwd[a], back[b] = b, a
    return fwd, back


TO_OURS, TO_POSENET = _bijection(LAYERS, "layer")
_blob_pairs = {a: b for a, b in LAYERS}
_blob_pairs.update(dict(_BLOB_EXCEPTIONS))
BLOBS_TO_OURS, BLOBS_TO_POSENET = _bijection(_blob_pairs.items(), "blob")


def _tables(direction: str) -> tuple[dict, dict]:
    if direction == "to-ours":
        return TO_OURS, BLOBS_TO_OURS
    if direction == "to-posenet":
        return TO_POSENET, BLOBS_TO_POSENET
    raise ValueError(f"unknown direction {direction!r} (use one of {DIRECTIONS})")


def map_names(names, direction: str) -> list[str]:
    """Layer names in the other naming; names the table does not know are returned unchanged."""
    table, _ = _tables(direction)
    return [table.get(n, n) for n in names]


def convert_net(net_param, direction: str) -> list[str]:
    """Rename the layers (and their bottom/top blobs) of a NetParameter in place, V1 or V2.

    Returns the layer names that the table does not know (left unchanged).
    """
    layers, blobs = _tables(direction)
    unknown = []
    for lp in list(net_param.layer) + list(net_param.layers):
        if lp.name in layers:
            lp.name = layers[lp.name]
        else:
            unknown.append(lp.name)
        for field in (lp.bottom, lp.top):
            renamed = [blobs.get(b, b) for b in field]
            del field[:]
            field.extend(renamed)
    return unknown


def convert_caffemodel(src, dst, direction: str, strict: bool = False) -> dict:
    """Write ``dst`` as ``src`` with renamed layers; returns {"renamed", "unknown", "notes"}."""
    from posenet_euler.caffe import io as caffe_io
    from posenet_euler.errors import ModelFileError

    src, dst = Path(src), Path(dst)
    layers, _ = _tables(direction)
    notes = []
    if src.suffix == ".h5":
        weights = caffe_io.read_caffemodel(src)
        unknown = [n for n in weights if n not in layers]
        with_blobs = [n for n in unknown if len(weights[n])]
        out = {layers.get(n, n): arrays for n, arrays in weights.items()}
        shapes = {n: [tuple(a.shape) for a in arrays] for n, arrays in out.items()}
    else:
        net = caffe_io.read_caffemodel_proto(src)
        with_blobs = [lp.name for lp in list(net.layer) + list(net.layers)
                      if len(lp.blobs) and lp.name not in layers]
        unknown = convert_net(net, direction)
        out = net
        shapes = {lp.name: [tuple(caffe_io.blob_shape(b)) for b in lp.blobs]
                  for lp in list(net.layer) + list(net.layers)}
    if strict and with_blobs:
        raise ModelFileError(f"{src}: layers with weights that the PoseNet name table does not know: "
                             f"{with_blobs} (drop --strict to copy them under their own names)")
    if direction == "to-posenet":
        for h in (1, 2, 3):
            s = shapes.get(f"cls{h}_fc_pose_wpqr")
            if s and s[0] and s[0][0] != 4:
                notes.append(f"cls{h}_fc_pose_wpqr has {s[0][0]} outputs (Euler head?); PoseNet's nets "
                             "expect a 4-d quaternion there")
    caffe_io.write_caffemodel(dst, out, format="h5" if dst.suffix == ".h5" else "binary")
    return {"renamed": len(shapes) - len(unknown), "unknown": unknown, "notes": notes}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="posenet_names.py", description=__doc__.split("\n\n")[0])
    p.add_argument("direction", choices=DIRECTIONS,
                   help="to-ours: PoseNet names -> ours; to-posenet: ours -> PoseNet names")
    p.add_argument("paths", nargs="*", metavar="PATH", help="IN.caffemodel OUT.caffemodel")
    p.add_argument("--names", nargs="+", metavar="NAME", help="map these names and print them")
    p.add_argument("--strict", action="store_true",
                   help="fail if a layer with weights is not in the table")
    args = p.parse_intermixed_args(argv)
    if args.names:
        if args.paths:
            p.error("give either --names or IN OUT, not both")
        for a, b in zip(args.names, map_names(args.names, args.direction)):
            print(f"{a}\t{b}")
        return 0
    if len(args.paths) != 2:
        p.error("expected IN.caffemodel OUT.caffemodel")
    from posenet_euler.errors import PosenetEulerError
    try:
        report = convert_caffemodel(args.paths[0], args.paths[1], args.direction, args.strict)
    except PosenetEulerError as e:
        print(f"posenet_names.py: error: {e}", file=sys.stderr)
        return 2
    print(f"{args.paths[1]}: {report['renamed']} layers renamed ({args.direction})")
    if report["unknown"]:
        print(f"kept unchanged (not in the table): {', '.join(report['unknown'])}")
    for n in report["notes"]:
        print(f"note: {n}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
