"""Data pipeline figures: LMDB build rate, raw cursor read rate, Data layer rate, data wait.

``run()`` returns a dict of figures; ``python bench/bench_data.py [--images N] [--workers W]`` prints
them as JSON. Targets: build >= 150 images/s for 640x480 PNGs on 2 cores; Data layer (TRAIN, crop 224
+ mean file, batch 64) >= 1000 images/s and >= half the raw cursor read rate of the same records.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from posenet_euler.caffe import caffe_pb2  # noqa: E402
from posenet_euler.data import lmdb_writer, scenes  # noqa: E402
from posenet_euler.data.fixtures import make_7scenes  # noqa: E402
from posenet_euler.data.lmdb_reader import open_env  # noqa: E402


def _raw_read_rate(path: Path, min_seconds: float = 1.0) -> tuple[float, float]:
    """Cursor walk + Datum parse + uint8 array of the pixels: what a plain reader of these records
    pays. Returns (images/s wall, CPU microseconds per image)."""
    env = open_env(path)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        with env.begin(buffers=True) as txn:
            for _, buf in txn.cursor():
                d = caffe_pb2.Datum()
                d.ParseFromString(buf)
                np.frombuffer(d.data, np.uint8).reshape(d.channels, d.height, d.width)
                n += 1
        dt = time.perf_counter() - t0
        if dt >= min_seconds:
            return n / dt, 1e6 * (time.process_time() - c0) / n


def _data_net(out: Path, batch: int, crop: int, seed: int, threads: int | None,
              compiled: bool = True):
    from posenet_euler import Net
    from posenet_euler.layers.data import DataLayer

    DataLayer.PREFETCH_WORKERS = threads
    proto = (f'name: "bench" layer {{ name: "data" type: "Data" top: "data" top: "label" '
             f'include {{ phase: TRAIN }} transform_param {{ crop_size: {crop} mirror: false '
             f'mean_file: "{out / "mean.binaryproto"}" }} data_param {{ source: '
             f'"{out / "train_lmdb"}" batch_size: {batch} backend: LMDB }} }}')
    net = Net(proto, phase="TRAIN", seed=seed)
    layer = net.layer_dict["data"]
    layer.transformer.use_compiled = compiled
    return net, layer


def _data_layer_rate(net, layer, iters: int, step_seconds: float) -> dict:
    """Steady-state images/s of ``net.forward()``: the prefetch threads are started and the
    batches they queued while idle are drained before the clock starts, and stopped after it,
    so they never run beside another measurement."""
    for _ in range(layer.prefetch_depth + 1):
        net.forward()
    w0 = layer.wait_seconds
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(iters):
        net.forward()
        if step_seconds:
            time.sleep(step_seconds)        # stands in for forward/backward of the model
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    wait = layer.wait_seconds - w0
    layer.close(wait=True)
    batch = layer.batch_size
    return {"images_per_s": iters * batch / dt, "wait_per_iter_ms": 1e3 * wait / iters,
            "cpu_us_per_image": 1e6 * cpu / (iters * batch)}


def _median(xs) -> float:
    return float(np.median(np.asarray(xs, float)))


def run(images: int = 256, workers: int = 2, batch: int = 64, crop: int = 224, iters: int = 30,
        step_ms: float = 50.0, root: str | None = None, threads: int | None = None,
        rounds: int = 5) -> dict:
    """``rounds`` alternations of raw read / Data layer / NumPy-reference Data layer: this
    machine's memory bandwidth swings 2x from minute to minute, so each ratio compares
    neighbours, and the medians are reported."""
    tmp = tempfile.TemporaryDirectory(dir=root)
    base = Path(tmp.name)
    try:
        src = make_7scenes(base / "scene", train=((1, images),), test=((2, 8),), size=(640, 480))
        png_kb = np.mean([p.stat().st_size for p in (src / "seq-01").glob("*.png")]) / 1024
        scene = scenes.load_scene(str(src))
        out = base / "lmdb"
        t0 = time.perf_counter()
        manifest = lmdb_writer.build_scene(scene, out, lmdb_writer.BuildOptions(
            workers=workers, progress=False))
        build_s = time.perf_counter() - t0
        cpu_ms = manifest["build"]["decode_cpu_ms_per_frame"]
        write_s = manifest["build"]["seconds"]    # decode, resize, Datums, LMDB, mean: per frame
        n_frames = images + 8

        from posenet_euler.data import kernels
        net, layer = _data_net(out, batch, crop, 0, threads)
        ref_net, ref_layer = _data_net(out, batch, crop, 0, threads, compiled=False)
        raws, raw_cpus, lays, refs = [], [], [], []
        for _ in range(max(1, rounds)):
            raw, raw_cpu = _raw_read_rate(out / "train_lmdb", min_seconds=0.5)
            raws.append(raw)
            raw_cpus.append(raw_cpu)
            lays.append(_data_layer_rate(net, layer, iters, 0.0))
            refs.append(_data_layer_rate(ref_net, ref_layer, max(5, iters // 3), 0.0))
        busy = _data_layer_rate(net, layer, max(10, iters // 3), step_ms / 1e3)
        rate = [d["images_per_s"] for d in lays]
        ref = [d["images_per_s"] for d in refs]
        vs_raw = [a / b for a, b in zip(rate, raws)]
        return {
            "cpu_count": os.cpu_count(),
            "build_workers": workers,
            "build_images": n_frames,
            "source_png_kb": round(float(png_kb), 1),
            "lmdb_build_images_per_s": round(n_frames / write_s, 1),
            # build_scene end to end: also the pose report's histogram plot (matplotlib), a
            # fixed ~1-2 s per build that a 264-frame benchmark does not amortise
            "lmdb_build_end_to_end_images_per_s": round(n_frames / build_s, 1),
            "lmdb_build_fixed_seconds": round(build_s - write_s, 2),
            "lmdb_build_decode_cpu_ms_per_image": cpu_ms,
            # what `workers` uncontended cores would reach (the main process only writes)
            "lmdb_build_images_per_s_cpu_bound": round(workers * 1e3 / cpu_ms, 1),
            "rounds": len(raws),
            "raw_cursor_read_images_per_s": round(_median(raws), 1),
            "raw_cursor_read_range": [round(min(raws)), round(max(raws))],
            "raw_cursor_read_cpu_us_per_image": round(_median(raw_cpus), 1),
            "data_layer_images_per_s": round(_median(rate), 1),
            "data_layer_range": [round(min(rate)), round(max(rate))],
            "data_layer_cpu_us_per_image": round(_median([d["cpu_us_per_image"] for d in lays]), 1),
            "data_layer_vs_raw_read": round(_median(vs_raw), 3),
            "data_layer_vs_raw_read_range": [round(min(vs_raw), 3), round(max(vs_raw), 3)],
            "data_layer_kernel": ("numba, streaming stores" if kernels.compiled()
                                  and kernels.can_stream(kernels.aligned_empty((3, 8, 8)))
                                  else f"numpy ({kernels.unavailable_reason() or 'no x86-64'})"),
            "data_layer_numpy_reference_images_per_s": round(_median(ref), 1),
            "data_layer_vs_numpy_reference": round(_median([a / b for a, b in zip(rate, ref)]), 2),
            "data_wait_per_iter_ms_no_compute": round(_median([d["wait_per_iter_ms"]
                                                               for d in lays]), 2),
            f"data_wait_per_iter_ms_with_{step_ms:g}ms_step": round(busy["wait_per_iter_ms"], 2),
            "batch": batch, "crop": crop, "image_size": "455x256",
            "prefetch_threads": threads or "default",
        }
    finally:
        tmp.cleanup()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--images", type=int, default=256)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--step-ms", type=float, default=50.0)
    p.add_argument("--threads", type=int, default=None, help="Data layer prefetch threads")
    p.add_argument("--rounds", type=int, default=5, help="raw read / Data layer alternations")
    p.add_argument("--json", help="also write the figures to this file")
    a = p.parse_args(argv)
    figs = run(a.images, a.workers, a.batch, iters=a.iters, step_ms=a.step_ms, threads=a.threads,
               rounds=a.rounds)
    text = json.dumps(figs, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
