"""``python -m posenet_euler.pycaffe SCRIPT [ARGS]``: run a pycaffe script unchanged.

``import caffe``, ``caffe.io``, ``caffe.proto.caffe_pb2``, ``caffe.net_spec``, ``caffe.draw``,
``caffe.coord_map``, ``caffe.classifier``, ``caffe.detector`` (and ``from caffe import layers as
L``) resolve to posenet_euler.pycaffe whatever the script puts on sys.path.
``-m MODULE [ARGS]`` runs a module the same way (e.g. ``-m unittest test_net``). As ``python
SCRIPT`` does, the script's folder comes first on sys.path and sys.argv is ``[SCRIPT, ARGS...]``.
"""
from __future__ import annotations

import os
import runpy
import sys

USAGE = "usage: python -m posenet_euler.pycaffe SCRIPT [ARGS...] | -m MODULE [ARGS...]"


def install_aliases() -> None:
    """Bind the module names pycaffe scripts import to this package."""
    import posenet_euler.pycaffe as caffe
    from posenet_euler.caffe import caffe_pb2
    from posenet_euler.pycaffe import (classifier, coord_map, detector, draw, io, net, net_spec,
                                       proto)
    names = {"caffe": caffe, "caffe.io": io, "caffe.proto": proto,
             "caffe.proto.caffe_pb2": caffe_pb2, "caffe.net_spec": net_spec, "caffe.pycaffe": net,
             "caffe.draw": draw, "caffe.coord_map": coord_map, "caffe.classifier": classifier,
             "caffe.detector": detector}
    for name, module in names.items():
        sys.modules[name] = module
    caffe.draw = draw       # `import caffe.draw` binds the attribute, as Python's import would


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE, file=sys.stderr if not argv else sys.stdout)
        return 0 if argv else 2
    install_aliases()
    if argv[0] == "-m":
        if len(argv) < 2:
            print(USAGE, file=sys.stderr)
            return 2
        sys.argv = [argv[1]] + argv[2:]
        sys.path.insert(0, os.getcwd())
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
        return 0
    script = argv[0]
    if not os.path.isfile(script):
        print(f"posenet_euler.pycaffe: {script}: no such script", file=sys.stderr)
        return 2
    sys.argv = argv
    sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
    runpy.run_path(script, run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
