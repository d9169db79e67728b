"""What a user waits for before the first result: import, building the net from its prototxt, and
the first passes (one-time costs: oneDNN primitive creation, numba loading its compiled loops from
the cache, first-touch page faults), against the hand-written module, each in a fresh process.

  * deploy: ``Net(deploy.prototxt)`` (TEST) and its first / second forward at batch 1;
    the hand-written module built and given the same weights, its first / second forward;
  * train: ``Net`` of the train_val net (Input layer instead of Data, TRAIN) at ``--batch`` and its
    first / second forward + backward; the hand-written module the same.

``python bench/bench_startup.py [--batch 8]`` prints a JSON object (seconds).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from posenet_euler.malloc import keep_freed_memory
keep_freed_memory()
import torch
import posenet_euler
from posenet_euler.net import Net
t_import = time.perf_counter() - t0
sys.path.insert(0, {here!r})
import netdefs
from handwritten_googlenet import PoseNetEulerGoogLeNet
kind, who, batch = {kind!r}, {who!r}, {batch}
g = torch.Generator().manual_seed(0)
out = {{"import_s": round(t_import, 3)}}
t0 = time.perf_counter()
if kind == "deploy":
    net = Net({deploy!r}, phase="TEST")
    x = torch.randn(1, 3, 224, 224, generator=g) * 60
    if who == "ours":
        step = lambda: net.forward(data=x)
    else:
        hw = PoseNetEulerGoogLeNet().eval()
        hw.copy_from_net(net)
        step = lambda: hw.heads(x)
    ctx = torch.no_grad
else:
    net = Net(netdefs.input_net(batch), phase="TRAIN")
    x = torch.randn(batch, 3, 224, 224, generator=g) * 60
    lab = torch.randn(batch, 6, generator=g)
    if who == "ours":
        def step():
            net.forward(data=x, label=lab)
            net.backward()
    else:
        hw = PoseNetEulerGoogLeNet().train()
        hw.copy_from_net(net)
        def step():
            hw(x, lab)[1].backward()
    import contextlib
    ctx = contextlib.nullcontext
out["build_s"] = round(time.perf_counter() - t0, 3)
with ctx():
    for key in ("first_s", "second_s", "third_s"):
        t0 = time.perf_counter()
        step()
        out[key] = round(time.perf_counter() - t0, 3)
print(json.dumps(out))
"""


def child(kind: str, who: str, batch: int, timeout: float = 600) -> dict:
    code = _CHILD.format(here=str(HERE), kind=kind, who=who, batch=batch,
                         deploy=str(REPO / "caffe_models" / "posenet_euler" / "deploy.prototxt"))
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{HERE}")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=timeout, env=env, cwd=str(REPO))
    if res.returncode != 0:
        raise RuntimeError(f"{kind}/{who} failed: {res.stderr[-1500:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8, help="training batch (8)")
    a = p.parse_args(argv)
    res = {"train_batch": a.batch}
    for kind in ("deploy", "train"):
        res[kind] = {who: child(kind, who, a.batch) for who in ("ours", "handwritten")}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
