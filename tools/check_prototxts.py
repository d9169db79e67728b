"""Build and run forward every net prototxt under the given folders (BVLC Caffe's models/ and
examples/, caffe-posenet's posenet/models/): the acceptance check of issue 16, item 6.

    .venv/bin/python tools/check_prototxts.py /path/to/caffe/models /path/to/caffe/examples

Each net is built in TRAIN and in TEST (under each stage its include rules name for that phase,
as a solver's train_state / test_state would ask) and run forward once. The data its layers name is not on this machine, so the checker writes stand-ins in
a temporary folder and points the layers at them: an LMDB of random Datums (1x28x28 for sources
named like MNIST, 2x28x28 for the siamese pairs, 3x32x32 for CIFAR, 3x256x256 otherwise; the label
is 7 floats when a Slice cuts it, as PoseNet's, else a class index 0), an image list for ImageData,
an .h5 list for HDF5Data and a mean file of the stand-in's size. LEVELDB sources and WindowData
layers are left alone: those stay unsupported, and the check records the error that says so.
Python layers import their module from sys.path, as in Caffe: the checker puts each prototxt's
folder and its ``layers/`` subfolder there (what BVLC's examples ask of $PYTHONPATH), with
``import caffe`` bound to posenet_euler.pycaffe.
Batch sizes are capped at 2 to keep the run short. Solver prototxts are skipped. Prints one line
per net and a summary per folder; the tests do not need this script.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from posenet_euler.caffe import caffe_pb2  # noqa: E402
from posenet_euler.caffe.io import read_net_param, read_prototxt  # noqa: E402
from posenet_euler.errors import PosenetEulerError  # noqa: E402

BATCH_CAP = 2


def _shape_for(source: str) -> tuple[int, int, int]:
    s = source.lower()
    if "siamese" in s or "pairs" in s:
        return (2, 28, 28)
    if "mnist" in s:
        return (1, 28, 28)
    if "cifar" in s:
        return (3, 32, 32)
    return (3, 256, 256)


def _sliced_label(net, top: str) -> bool:
    return any(lp.type == "Slice" and top in lp.bottom for lp in net.layer)


class StandIns:
    """Writes each stand-in data source once per (kind, shape)."""

    def __init__(self, root: Path):
        self.root = root
        self.made: dict = {}
        self.rng = np.random.default_rng(0)

    def lmdb(self, shape, float_label: bool) -> str:
        key = ("lmdb", shape, float_label)
        if key not in self.made:
            import lmdb
            path = self.root / f"lmdb_{len(self.made)}"
            env = lmdb.open(str(path), map_size=1 << 28)
            with env.begin(write=True) as txn:
                for i in range(4):
                    d = caffe_pb2.Datum(channels=shape[0], height=shape[1], width=shape[2],
                                        data=self.rng.integers(0, 256, shape, np.uint8).tobytes(),
                                        label=0)
                    if float_label:
                        d.float_data.extend([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
                    txn.put(f"{i:08d}".encode(), d.SerializeToString())
            env.close()
            self.made[key] = str(path)
        return self.made[key]

    def mean(self, shape) -> str:
        key = ("mean", shape)
        if key not in self.made:
            from posenet_euler.caffe.io import write_binaryproto
            path = self.root / f"mean_{len(self.made)}.binaryproto"
            write_binaryproto(path, np.full((1,) + tuple(shape), 100.0, np.float32))
            self.made[key] = str(path)
        return self.made[key]

    def image_list(self) -> str:
        if "images" not in self.made:
            import cv2
            lines = []
            for i in range(4):
                p = self.root / f"img_{i}.png"
                cv2.imwrite(str(p), self.rng.integers(0, 256, (256, 256, 3), np.uint8))
                lines.append(f"{p} 0")
            path = self.root / "images.txt"
            path.write_text("\n".join(lines) + "\n")
            self.made["images"] = str(path)
        return self.made["images"]

    def hdf5_list(self, tops) -> str:
        key = ("h5", tuple(tops))
        if key not in self.made:
            import h5py
            path = self.root / f"data_{len(self.made)}.h5"
            with h5py.File(path, "w") as f:
                for j, t in enumerate(tops):
                    shape = (8, 4) if j == 0 else (8,)
                    f[t] = self.rng.random(shape).astype(np.float32) if j == 0 else np.zeros(shape, np.float32)
            lst = self.root / f"h5_{len(self.made)}.txt"
            lst.write_text(f"{path}\n")
            self.made[key] = str(lst)
        return self.made[key]


def point_at_stand_ins(net, stand: StandIns) -> None:
    """Rewrites data sources, mean files and batch sizes of ``net`` in place."""
    for lp in net.layer:
        shape = None
        if lp.type == "Data":
            dp = lp.data_param
            if dp.backend == caffe_pb2.DataParameter.LMDB:
                shape = _shape_for(dp.source)
                dp.source = stand.lmdb(shape, len(lp.top) > 1 and _sliced_label(net, lp.top[1]))
            dp.batch_size = min(dp.batch_size, BATCH_CAP)
        elif lp.type == "ImageData":
            lp.image_data_param.source = stand.image_list()
            lp.image_data_param.root_folder = ""
            lp.image_data_param.batch_size = min(lp.image_data_param.batch_size, BATCH_CAP)
            h = lp.image_data_param.new_height or 256
            shape = (3, h, lp.image_data_param.new_width or 256)
        elif lp.type == "HDF5Data":
            lp.hdf5_data_param.source = stand.hdf5_list(list(lp.top))
            lp.hdf5_data_param.batch_size = min(lp.hdf5_data_param.batch_size, BATCH_CAP)
        elif lp.type == "Input":
            for s in lp.input_param.shape:
                if len(s.dim):
                    s.dim[0] = min(s.dim[0], BATCH_CAP)
        elif lp.type == "DummyData":
            for s in lp.dummy_data_param.shape:
                if len(s.dim):
                    s.dim[0] = min(s.dim[0], BATCH_CAP)
        if lp.transform_param.mean_file:
            lp.transform_param.mean_file = stand.mean(shape or (3, 256, 256))


def _is_solver(path: Path) -> bool:
    try:
        read_prototxt(path, caffe_pb2.SolverParameter)
        return True
    except Exception:
        return False


def _runs(net) -> list[tuple[str, tuple[str, ...]]]:
    """(phase, stages) to build: each phase with layers, under each stage its include rules name
    (a net whose layers need a stage, as mnist_autoencoder's TEST data layers, is built as the
    solver's test_state would build it), or with no stage when none is named."""
    from posenet_euler.net import PHASES, filter_layers
    out = []
    for name, value in PHASES.items():
        stages = sorted({s for lp in net.layer for r in lp.include
                         if not r.HasField("phase") or r.phase == value for s in r.stage})
        for stage in ([(s,) for s in stages] or [()]):
            state = caffe_pb2.NetState()
            state.CopyFrom(net.state)
            state.phase = value
            state.stage.extend(stage)
            if filter_layers(net, state):
                out.append((name, stage))
    return out


def check(path: Path, stand: StandIns) -> tuple[bool, str]:
    from posenet_euler.net import Net
    try:
        net = read_net_param(path)
    except PosenetEulerError as exc:
        return False, str(exc).splitlines()[0]
    point_at_stand_ins(net, stand)
    for folder in (path.parent, path.parent / "layers"):
        if str(folder) not in sys.path:
            sys.path.append(str(folder))
    done = []
    for phase, stages in _runs(net):
        label = phase + (f"[{','.join(stages)}]" if stages else "")
        try:
            n = Net(net, phase=phase, stages=stages, root=path.parent)
            n.forward()
            for layer in n.layer_list:
                if hasattr(layer, "close"):
                    layer.close()
        except Exception as exc:   # the check records any failure, ours or not
            kind = "" if isinstance(exc, PosenetEulerError) else f"{type(exc).__name__}: "
            msg = str(exc).splitlines()[0] if str(exc) else traceback.format_exc().splitlines()[-1]
            return False, f"[{label}] {kind}{msg}"
        done.append(label)
    return True, ", ".join(done)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args(argv)
    from posenet_euler import log
    from posenet_euler.pycaffe.__main__ import install_aliases
    install_aliases()
    log.set_stream(open("/dev/null", "w"))
    total_ok = total = 0
    with tempfile.TemporaryDirectory() as tmp:
        stand = StandIns(Path(tmp))
        for folder in args.folders:
            files = sorted(p for p in folder.rglob("*.prototxt") if not _is_solver(p))
            ok = 0
            for p in files:
                good, msg = check(p, stand)
                ok += good
                print(f"{'OK  ' if good else 'FAIL'} {p.relative_to(folder)}: {msg}", flush=True)
            print(f"{folder}: {ok}/{len(files)} nets build and run forward", flush=True)
            total_ok, total = total_ok + ok, total + len(files)
    print(f"all: {total_ok}/{total}")
    return 0 if total_ok == total else 1


if __name__ == "__main__":
    sys.exit(main())
