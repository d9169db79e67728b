"""Training beside other work: ``posenet-euler train`` idle and beside two busy processes, same run.

Two workloads, each a real ``posenet-euler train`` command (a fresh process: the thread policy is
chosen where the command starts) on a synthetic LMDB made here:

* ``small``: ``posenet_euler_small`` (64x64 crops, batch 64) on an 85x64 LMDB;
* ``full``: the full PoseNet-Euler GoogLeNet at batch 8 (224 crops) on a 455x256 LMDB.

Each under four policies: ``default`` (the command's own choice, posenet_euler/threads.py and
posenet_euler/malloc.py), ``omp1`` (OMP_NUM_THREADS=1), ``torch`` (POSENET_EULER_THREADS=torch:
torch's thread defaults, as before issue 26) and ``glibc`` (the default threads with glibc's own
malloc, POSENET_EULER_MALLOC=system: what the allocator setting is worth), idle, beside two ``yes > /dev/null`` processes that this script starts and
kills (each bounded by the run's timeout), and (small net) with the two arriving a quarter of the
idle training time after the loop started (``late``: what the in-run Governor of
posenet_euler/threads.py is for). The figure is the command's wall time; a policy's
``kept`` is idle seconds / loaded seconds (1.0: the load cost nothing; 0.5: its fair share of
the cores), from the training loop's seconds in the command's log ("Starting Optimization" to
"Optimization Done."; the wall time with start-up is recorded too). Runs of one workload go idle, loaded, idle, loaded ... so load drift hits all alike.

The full net runs ``default``, ``omp1`` and ``glibc`` only (``torch`` beside the hogs costs minutes).

``python bench/bench_load.py [--small-iters 60] [--full-iters 6] [--policies default,omp1,torch]``
prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from posenet_euler.malloc import SETTINGS  # noqa: E402
from posenet_euler.results import load_now  # noqa: E402

POLICIES = {"default": {}, "omp1": {"OMP_NUM_THREADS": "1"},
            "torch": {"POSENET_EULER_THREADS": "torch"},
            # the default thread policy with glibc's own malloc (posenet_euler/malloc.py)
            "glibc": {"POSENET_EULER_MALLOC": "system"}}
LABELS = {"small": "posenet_euler_small, batch 64, 64x64 crops",
          "full": "full PoseNet-Euler GoogLeNet, batch 8, 224 crops"}
THREADS_LINE = re.compile(r"Threads: .*")
GLOG_TIME = re.compile(r"^[IWEF]\d{4} (\d\d):(\d\d):(\d\d\.\d+) .*?\] (.*)$", re.M)


def solve_seconds(log_text: str) -> float | None:
    """Seconds from the log's "Starting Optimization" to "Optimization Done." (glog times): the
    training loop without the command's start-up (imports, net construction)."""
    marks = {}
    for h, m, sec, msg in GLOG_TIME.findall(log_text):
        for key in ("Starting Optimization", "Optimization Done."):
            if msg.startswith(key):
                marks[key] = int(h) * 3600 + int(m) * 60 + float(sec)
    if len(marks) != 2:
        return None
    return round((marks["Optimization Done."] - marks["Starting Optimization"]) % 86400, 2)


def build_lmdbs(root: Path) -> dict:
    """An 85x64 LMDB (the small nets' synthetic layout, 96 frames) and a 455x256 one (48)."""
    from posenet_euler.data import lmdb_writer, scenes
    from posenet_euler.data.fixtures import make_7scenes

    out = {}
    for name, size, frames in (("small", (85, 64), 96), ("full", (455, 256), 48)):
        src = make_7scenes(root / f"scene_{name}", train=((1, frames),), test=((2, 2),), size=size)
        dst = root / f"lmdb_{name}"
        lmdb_writer.build_scene(scenes.load_scene(str(src)), dst, lmdb_writer.BuildOptions(
            resize=size, workers=1, progress=False, pose_plot=False))
        out[name] = dst
    return out


def solver_file(root: Path, workload: str, lmdb: Path) -> Path:
    """A solver with the workload's train_val inline, its Data layers on ``lmdb``, no TEST phase,
    no snapshots."""
    from google.protobuf import text_format

    from posenet_euler.caffe.io import read_net_param

    model = "posenet_euler_small" if workload == "small" else "posenet_euler"
    net = read_net_param(str(REPO / "caffe_models" / model / "train_val.prototxt"))
    keep = []
    for lp in net.layer:
        if lp.type == "Data":
            if any(r.phase == 1 for r in lp.include):      # the TEST Data layer
                continue
            lp.data_param.source = str(lmdb / "train_lmdb")
            lp.transform_param.mean_file = str(lmdb / "mean.binaryproto")
            if workload == "full":
                lp.data_param.batch_size = 8
        keep.append(lp)
    del net.layer[:]
    net.layer.extend(keep)
    body = re.sub(r"^", "  ", text_format.MessageToString(net, indent=2), flags=re.M)
    solver = ('type: "SGD"\nbase_lr: 1e-6\nlr_policy: "fixed"\nmomentum: 0.9\n'
              'weight_decay: 0.0002\nmax_iter: 1000000\ndisplay: 0\nsnapshot: 0\n'
              f'snapshot_after_train: false\nrandom_seed: 1\nnet_param {{\n{body}}}\n')
    path = root / f"solver_{workload}.prototxt"
    path.write_text(solver)
    return path


def _die_with_parent() -> None:
    """In the child, before exec: SIGKILL when this process dies (Linux PR_SET_PDEATHSIG), so a
    caller's timeout that kills this script never leaves a busy process or a training behind."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Hogs:
    """``n`` busy processes (``yes > /dev/null``), started on entry and killed on exit (and with
    this process, whatever ends it)."""

    def __init__(self, n: int = 2):
        self.n, self.procs = n, []

    def __enter__(self):
        self.procs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL,
                                       preexec_fn=_die_with_parent) for _ in range(self.n)]
        time.sleep(0.2)
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()
        self.procs = []


def train_once(solver: Path, iters: int, extra_env: dict, timeout: float,
               hogs_after: float | None = None, hogs: int = 2) -> dict:
    """One ``posenet-euler train`` command; with ``hogs_after``, ``hogs`` busy processes start
    that many seconds after its "Starting Optimization" line (load arriving mid-run) and stop
    with it."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "KMP_BLOCKTIME", "GOMP_SPINCOUNT",
                        "POSENET_EULER_THREADS", "POSENET_EULER_MALLOC", *SETTINGS)}
    env.update(extra_env, PYTHONPATH=str(REPO))
    load0 = load_now()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "posenet_euler", "train", "--solver",
                             str(solver), "--iterations", str(iters), "--progress_seconds", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            cwd=REPO, preexec_fn=_die_with_parent)
    lines, late = [], None
    try:
        if hogs_after is not None:
            for line in proc.stdout:                  # the training loop has started
                lines.append(line)
                if "Starting Optimization" in line or time.perf_counter() - t0 > timeout:
                    break
            time.sleep(hogs_after)
            late = Hogs(hogs).__enter__()
        rest, _ = proc.communicate(timeout=max(1.0, timeout - (time.perf_counter() - t0)))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return {"status": f"timed out after {timeout:.0f} s", "load_start": load0}
    finally:
        if late is not None:
            late.__exit__()
    wall = time.perf_counter() - t0
    text = "".join(lines) + rest
    if proc.returncode != 0:
        return {"status": f"failed ({proc.returncode})", "stderr_tail": text[-800:]}
    line = THREADS_LINE.search(text)
    return {"status": "ok", "wall_s": round(wall, 2), "train_s": solve_seconds(text),
            "load_start": load0, "load_end": load_now(),
            "threads_line": line.group(0) if line else None,
            "thread_changes": re.findall(r"Threads: \d+ intra-op now .*", text)}


def _save(res: dict, path: str | None) -> None:
    if path:
        tmp = Path(path).with_suffix(".tmp")
        tmp.write_text(json.dumps(res) + "\n")
        os.replace(tmp, path)


def run(small_iters: int = 60, full_iters: int = 6, policies=("default", "omp1", "torch", "glibc"),
        hogs: int = 2, timeout: float = 120.0, workloads=("small", "full"),
        full_policies=("default", "omp1", "glibc"), json_path: str | None = None,
        late_after: float | None = 0.25) -> dict:
    """Every run in turn; the figures so far are rewritten to ``json_path`` after each pair, so a
    caller that stops this process early keeps them."""
    res = {"hogs": hogs, "hog_command": "yes > /dev/null", "cpus": os.cpu_count(),
           "iterations": {"small": small_iters, "full": full_iters}, "workloads": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        lmdbs = build_lmdbs(root)
        for wl in workloads:
            solver = solver_file(root, wl, lmdbs[wl])
            iters = small_iters if wl == "small" else full_iters
            rows = {}
            for pol in (policies if wl == "small" else [p for p in policies if p in full_policies]):
                idle = train_once(solver, iters, POLICIES[pol], timeout)
                with Hogs(hogs):
                    loaded = train_once(solver, iters, POLICIES[pol], timeout)
                row = {"idle": idle, "loaded": loaded}
                if idle.get("train_s") and loaded.get("train_s"):
                    row["kept"] = round(idle["train_s"] / loaded["train_s"], 3)
                if wl == "small" and late_after is not None and idle.get("train_s"):
                    # the busy processes arrive after a quarter of the idle training time
                    after = round(idle["train_s"] * late_after, 1)
                    row["late"] = {**train_once(solver, iters, POLICIES[pol], timeout, after,
                                                hogs), "hogs_after_s": after}
                    if row["late"].get("train_s"):
                        row["kept_late"] = round(idle["train_s"] / row["late"]["train_s"], 3)
                rows[pol] = row
                res["workloads"][wl] = {"iterations": iters, "policies": rows, "label": LABELS[wl]}
                _save(res, json_path)
                print(f"[bench_load] {wl} {pol}: training idle {idle.get('train_s')} s, loaded "
                      f"{loaded.get('train_s')} s, kept {row.get('kept')}, late "
                      f"{row.get('late', {}).get('train_s')} s", file=sys.stderr,
                      flush=True)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--small-iters", type=int, default=60)
    p.add_argument("--full-iters", type=int, default=6)
    p.add_argument("--policies", default="default,omp1,torch,glibc")
    p.add_argument("--workloads", default="small,full")
    p.add_argument("--hogs", type=int, default=2)
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per training command")
    p.add_argument("--json", help="also write the figures here (after every run)")
    a = p.parse_args(argv)
    pols = [v for v in a.policies.split(",") if v]
    bad = [v for v in pols if v not in POLICIES]
    if bad:
        p.error(f"unknown policies {bad}: {', '.join(POLICIES)}")
    res = run(a.small_iters, a.full_iters, pols, a.hogs, a.timeout,
              [w for w in a.workloads.split(",") if w], json_path=a.json)
    _save(res, a.json)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
