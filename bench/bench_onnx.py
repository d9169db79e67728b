"""ONNX export of every shipped deploy net: what it costs, how close onnxruntime stays to the Net,
and the latency per frame of each at batch 1 (what a robot or a phone runs per camera frame).

For each net (caffe_models/<name>/deploy.prototxt, weights from its own fillers, BatchNorm
statistics and Scale parameters moved off their fillers so that they count): the export's wall
time and file size (``posenet_euler.export.export_onnx``, a caffemodel on disk to an .onnx file),
the largest relative difference max|onnx - net| / max|net| over the six outputs on random input at
batch 1 and 4, then batch-1 latency of onnxruntime (CPU provider, as many intra-op threads as torch
uses) and of ``Net.forward`` under ``torch.no_grad()``, timed in turns one frame each so that load
from other processes hits both alike. Median and p90 are over the timed frames of this one run.

``python bench/bench_onnx.py [--frames 40] [--warmup 5] [--nets a,b] [--threads N] [--out FILE]``
prints the figures as JSON (with ``--out``, also writes them with a ``meta`` block,
posenet_euler.results).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

NETS = ("posenet_euler", "posenet_quaternion", "posenet_euler_small", "posenet_quaternion_small")


def _stats(ms: list[float]) -> dict:
    q = statistics.quantiles(ms, n=10)
    return {"median_ms": round(statistics.median(ms), 2), "p90_ms": round(q[-1], 2),
            "frames": len(ms)}


def _moved_off_fillers(net, seed: int = 0) -> None:
    import torch
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in net.layer_list:
            if layer.param.type == "BatchNorm":
                c = layer.blobs[0].numel()
                layer.blobs[0].copy_(torch.randn(c, generator=g))
                layer.blobs[1].copy_(torch.rand(c, generator=g) * 2 + 0.1)
                layer.blobs[2].fill_(1.0)
            elif layer.param.type == "Scale":
                for b in layer.blobs:
                    b.copy_(torch.randn(b.shape, generator=g) * 0.3 + 1.0)


def measure(name: str, frames: int, warmup: int, tmp: Path) -> dict:
    import numpy as np
    import onnxruntime as ort
    import torch

    from posenet_euler.export import export_onnx
    from posenet_euler.net import Net

    model = REPO / "caffe_models" / name / "deploy.prototxt"
    net = Net(str(model), phase="TEST", seed=7).eval()
    _moved_off_fillers(net)
    weights = tmp / f"{name}.caffemodel"
    net.save(weights)
    t0 = time.perf_counter()
    res = export_onnx(model, weights, tmp / f"{name}.onnx")
    export_s = time.perf_counter() - t0
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()
    # onnxruntime's threads spin after each run by default; timed in turns with torch, that spin
    # would take the cores from the Net's next frame (measured: the Net 10x slower with it on).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    t0 = time.perf_counter()
    sess = ort.InferenceSession(str(res.path), opts, providers=["CPUExecutionProvider"])
    session_s = time.perf_counter() - t0
    (inp,) = net.inputs
    shape = tuple(net.blob_shapes[inp][1:])
    rng = np.random.default_rng(0)
    diffs = {}
    for n in (1, 4):
        x = rng.normal(0.0, 60.0, (n,) + shape).astype(np.float32)
        with torch.no_grad():
            ref = {k: v.numpy() for k, v in net.forward(**{inp: torch.from_numpy(x)}).items()}
        got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {inp: x})))
        worst = max(np.abs(got[k] - r).max() / max(np.abs(r).max(), 1e-30) for k, r in ref.items())
        diffs[str(n)] = float(f"{worst:.3g}")
    x = rng.normal(0.0, 60.0, (1,) + shape).astype(np.float32)
    xt = torch.from_numpy(x)

    def run_onnx():
        sess.run(None, {inp: x})

    def run_net():
        with torch.no_grad():
            net.forward(**{inp: xt})

    for _ in range(warmup):
        run_onnx()
        run_net()
    times = {"onnx": [], "net": []}
    for i in range(frames):
        order = (("onnx", run_onnx), ("net", run_net))
        for key, fn in (order if i % 2 == 0 else order[::-1]):
            t0 = time.perf_counter()
            fn()
            times[key].append(1000.0 * (time.perf_counter() - t0))
    lat = {k: _stats(v) for k, v in times.items()}
    return {"model": str(model.relative_to(REPO)), "layers": res.layers, "nodes": res.nodes,
            "parameters": res.parameters, "onnx_mib": round(res.size_bytes / 2**20, 1),
            "export_s": round(export_s, 2), "session_s": round(session_s, 2),
            "max_rel_diff": diffs, "latency_batch1": lat,
            "onnx_vs_net_median": round(lat["onnx"]["median_ms"] / lat["net"]["median_ms"], 3)}


def markdown(results: dict) -> str:
    """The README table of a results file of this script (tools/docs.py renders it)."""
    meta = results["meta"]
    rows = ["| net | layers -> ONNX nodes | parameters | .onnx | export | max rel. diff "
            "batch 1 / 4 | batch 1, onnxruntime: median / p90 | Net: median / p90 | ratio |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results["nets"].items():
        o, n = r["latency_batch1"]["onnx"], r["latency_batch1"]["net"]
        rows.append(f"| `{name}` | {r['layers']} -> {r['nodes']} | {r['parameters']:,} | "
                    f"{r['onnx_mib']} MiB | {r['export_s']} s | {r['max_rel_diff']['1']:.1e} / "
                    f"{r['max_rel_diff']['4']:.1e} | {o['median_ms']} / {o['p90_ms']} ms | "
                    f"{n['median_ms']} / {n['p90_ms']} ms | {r['onnx_vs_net_median']} |")
    m, load = meta["machine"], meta["load"]
    rows.append("")
    rows.append(f"`{' '.join(meta['command'])}` ({meta['date'][:10]}, commit "
                f"{(meta['commit'] or '?')[:7]}, {m.get('cpus')} CPUs {m.get('cpu_model', '')}, "
                f"torch {results['torch']} with {results['threads']} threads, onnxruntime "
                f"{results['onnxruntime']}; load average {load['start']} -> {load['end']} on "
                f"{load['cpus']} CPUs, so both runners were slowed alike; {meta['wall_s']} s); "
                f"{r['latency_batch1']['onnx']['frames']} frames per runner, timed in turns.")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=40, help="timed frames per runner and net (40)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--nets", default=",".join(NETS))
    p.add_argument("--threads", type=int, default=0,
                   help="intra-op threads of both runners (default: torch's default); 1 keeps "
                        "a shared machine's load from hitting one runner's thread barriers")
    p.add_argument("--out", help="write the figures with a meta block here (else: stdout only)")
    a = p.parse_args(argv)
    import onnxruntime
    import torch

    from posenet_euler import log
    from posenet_euler.malloc import keep_freed_memory
    keep_freed_memory()     # as the posenet-euler command does (bench_infer.py likewise)
    from posenet_euler.results import Provenance, write_results
    log.set_stream(open("/dev/null", "w"))     # Net's build lines are not figures
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    prov = Provenance(["python", "bench/bench_onnx.py", *(argv if argv is not None
                                                          else sys.argv[1:])],
                      {"frames": a.frames, "warmup": a.warmup, "nets": a.nets,
                       "threads": a.threads or "default"})
    res = {"batch": 1, "threads": torch.get_num_threads(), "torch": torch.__version__,
           "onnxruntime": onnxruntime.__version__, "nets": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in [n for n in a.nets.split(",") if n]:
            if name not in NETS:
                p.error(f"unknown net {name!r}; known: {', '.join(NETS)}")
            res["nets"][name] = measure(name, a.frames, a.warmup, Path(tmp))
    if a.out:
        write_results(a.out, res, prov)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
