"""Peak memory: the LMDB build (must not grow with the frame count) and a training iteration.

Every figure comes from a fresh subprocess, so no measurement inherits another's peak:
  * LMDB build: the parent writes N tiny PNG frames (7-Scenes layout), then a fresh child process
    runs ``lmdb_writer.build_scene`` on them and reports ``getrusage(RUSAGE_SELF).ru_maxrss`` (the
    writer) and ``RUSAGE_CHILDREN`` (its decode workers, the largest one); an import-only child
    gives the floor both start from.
  * Training: a fresh child builds the net, runs warm-up + timed iterations at batch 8 and reports
    its ru_maxrss (ours through the solver; the hand-written model for comparison).

``python bench/bench_memory.py [--frames 1000,4000] [--train]`` prints JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
FRAME_SIZE = (128, 96)       # tiny frames; kept as they are (no resize) so a build is seconds


def _mib(kib: int) -> float:
    return round(kib / 1024.0, 1)


def _child(code: str, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{HERE}")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=timeout, env=env, cwd=str(REPO))
    if out.returncode != 0:
        raise RuntimeError(f"child failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


_BUILD = r"""
import json, resource, sys, threading, time
from pathlib import Path
from posenet_euler.data import lmdb_writer, scenes
src, out, workers = {src!r}, {out!r}, {workers}
peak = {{"RssAnon": 0, "RssFile": 0}}
done = threading.Event()

def sample():
    # Which part of the resident set is the process's own memory (anonymous) and which is pages of
    # mapped files (the LMDB map: page cache the kernel reclaims at will).
    while not done.is_set():
        try:
            for line in open("/proc/self/status"):
                k = line.split(":")[0]
                if k in peak:
                    peak[k] = max(peak[k], int(line.split()[1]))
        except OSError:
            return
        done.wait(0.02)

threading.Thread(target=sample, daemon=True).start()
t0 = time.perf_counter()
{body}
done.set()
print(json.dumps({{"self_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "children_kib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss,
                  "anon_kib": peak["RssAnon"], "file_kib": peak["RssFile"],
                  "seconds": time.perf_counter() - t0}}))
"""


def lmdb_build_peak(frames: int, root: Path, workers: int = 2, timeout: float = 300) -> dict:
    from posenet_euler.data.fixtures import make_7scenes

    src = root / f"scene_{frames}"
    t0 = time.perf_counter()
    make_7scenes(src, train=((1, frames),), test=((2, 4),), size=FRAME_SIZE, seed=frames)
    gen_s = time.perf_counter() - t0
    out = root / f"lmdb_{frames}"
    body = ("scene = scenes.load_scene(src)\n"
            "lmdb_writer.build_scene(scene, out, lmdb_writer.BuildOptions("
            "workers=workers, progress=False, resize=None))")
    res = _child(_BUILD.format(src=str(src), out=str(out), workers=workers, body=body), timeout)
    # The scene's frame list alone (paths + poses): what a build holds per frame by design.
    listed = _child(_BUILD.format(src=str(src), out="", workers=0,
                                  body="scene = scenes.load_scene(src)"), timeout)
    size = sum(f.stat().st_size for f in (out / "train_lmdb").glob("*"))
    return {"frames": frames + 4, "frame_size": f"{FRAME_SIZE[0]}x{FRAME_SIZE[1]}",
            "workers": workers, "writer_peak_rss_mib": _mib(res["self_kib"]),
            "worker_peak_rss_mib": _mib(res["children_kib"]),
            "writer_peak_anon_mib": _mib(res["anon_kib"]),
            "writer_peak_file_mapped_mib": _mib(res["file_kib"]),
            "scene_list_only_peak_rss_mib": _mib(listed["self_kib"]),
            "build_seconds": round(res["seconds"], 2),
            "generate_seconds": round(gen_s, 2), "train_lmdb_mib": round(size / 2 ** 20, 1)}


def import_floor(timeout: float = 120) -> dict:
    body = "pass"
    res = _child(_BUILD.format(src="", out="", workers=0, body=body), timeout)
    return {"import_only_peak_rss_mib": _mib(res["self_kib"])}


_TRAIN = r"""
import json, resource, time, torch
import bench_train as bt
batch = {batch}
torch.manual_seed(0)
if {hand!r}:
    solver = None
    from posenet_euler.net import Net
    import netdefs
    net = Net(netdefs.input_net(batch), phase="TRAIN")
    r = bt.Handwritten(net, bt.make_inputs(batch))
    del net
else:
    solver = bt.make_solver(batch)
    r = bt.OursSolver(solver, bt.make_inputs(batch))
for _ in range({iters}):
    r.step()
print(json.dumps({{"self_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


def training_peak(batch: int = 8, iters: int = 2, handwritten: bool = False,
                  timeout: float = 300) -> dict:
    res = _child(_TRAIN.format(batch=batch, iters=iters, hand=handwritten), timeout)
    return {"batch": batch, "iterations": iters, "peak_rss_mib": _mib(res["self_kib"])}


def run(frames=(1000, 4000), train: bool = True, batch: int = 8, timeout: float = 300) -> dict:
    res: dict = {}
    with tempfile.TemporaryDirectory(prefix="pe_bench_mem_") as tmp:
        res["lmdb_build"] = dict(import_floor(timeout))
        runs = [lmdb_build_peak(n, Path(tmp), timeout=timeout) for n in frames]
        res["lmdb_build"]["runs"] = runs
        if len(runs) >= 2:
            a, b = runs[0], runs[-1]
            growth = b["writer_peak_rss_mib"] - a["writer_peak_rss_mib"]
            res["lmdb_build"]["writer_growth_mib"] = round(growth, 1)
            res["lmdb_build"]["writer_anon_growth_mib"] = round(
                b["writer_peak_anon_mib"] - a["writer_peak_anon_mib"], 1)
            res["lmdb_build"]["worker_growth_mib"] = round(
                b["worker_peak_rss_mib"] - a["worker_peak_rss_mib"], 1)
            res["lmdb_build"]["scene_list_growth_mib"] = round(
                b["scene_list_only_peak_rss_mib"] - a["scene_list_only_peak_rss_mib"], 1)
            # "Does not grow": the extra frames' pixels would add this much if they were kept.
            # The writer's own (anonymous) memory is what must stay flat; the file-mapped part
            # is LMDB pages in the page cache, shared and reclaimable, growing with the database.
            kept = (b["frames"] - a["frames"]) * 3 * FRAME_SIZE[0] * FRAME_SIZE[1] / 2 ** 20
            res["lmdb_build"]["pixels_of_extra_frames_mib"] = round(kept, 1)
            anon = res["lmdb_build"]["writer_anon_growth_mib"]
            res["lmdb_build"]["flat"] = bool(abs(anon) < max(8.0, 0.1 * kept))
    if train:
        res["training"] = {"ours": training_peak(batch, timeout=timeout),
                           "handwritten": training_peak(batch, handwritten=True, timeout=timeout)}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", default="1000,4000")
    p.add_argument("--train", action="store_true", help="also the training peak at --batch")
    p.add_argument("--batch", type=int, default=8)
    a = p.parse_args(argv)
    sys.path.insert(0, str(REPO))
    print(json.dumps(run(tuple(int(n) for n in a.frames.split(",")), a.train, a.batch)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
