"""``make bench``: every CPU performance figure of the project, into bench/results.json and a table.

Each part runs in its own subprocess (own memory peak, own torch state, a timeout) within one
overall budget (default 1500 s); a part that does not fit is recorded as skipped, never guessed.
results.json is rewritten atomically after every part, so an interrupted run keeps what it measured.

Parts, most important first: the GEMM peak of this machine on the same threads (bench_peak.py),
forward + backward of the full net at batch 8, 32 and 64 with peak memory,
ours and the hand-written module, each in a fresh process (bench/bench_step.py); the training
iteration ours vs hand-written with the equality check (bench_train.py); deploy latency at batch 1
(bench_infer.py); training idle and beside two busy processes (bench_load.py); per-layer times
and GFLOP/s at batch 64 (``posenet-euler time``'s code); start-up costs;
LMDB build memory; the data pipeline; the fast paths (bf16 only on a CPU with native bf16, or
with ``--bf16``); torch.compile only with ``--compile``. Achieved GFLOP/s are divided by the peak
of the same run (bench/report/__init__.py's summary).
Caffe's figures are a reference measured elsewhere (bench/report/): printed, never divided into.

The machine is described (CPU model, cores, load average before and after each part, and the CPU
share each part actually got): on a shared machine, throughput scales with that share.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import CAFFE_REFERENCE, GOALS, summary, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from posenet_euler.malloc import keep_freed_memory  # noqa: E402
from posenet_euler.results import Provenance, write_results  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results.json"

def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_flags() -> list[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
                        if f in have]
    except OSError:
        pass
    return []


def machine() -> dict:
    import torch

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, text=True,
                            capture_output=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=REPO, text=True, capture_output=True).stdout.strip())
    return {
        "cpu_model": _cpu_model(), "logical_cpus": os.cpu_count(),
        "cpu_flags": _cpu_flags(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "mkldnn": torch.backends.mkldnn.is_available(),
        "python": platform.python_version(), "platform": platform.platform(),
        "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30, 1),
        "git_commit": commit + ("+dirty" if dirty else ""),
    }


def calibrate(seconds: float = 1.0) -> dict:
    """How fast the machine is right now: float32 GEMM GFLOP/s over all threads. On a quiet
    2-core machine of this type it is the ceiling the convolutions work against; a low value
    means other processes hold the cores and every figure of this run is pulled down alike."""
    import torch

    a = torch.randn(1024, 1024)
    a @ a
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ a
        n += 1
    dt = time.perf_counter() - t0
    return {"gemm_gflops": round(2 * 1024 ** 3 * n / dt / 1e9, 1),
            "loadavg_1min": round(os.getloadavg()[0], 2)}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _last_json(text: str) -> dict:
    """The last JSON object a script printed (one line, or indented over several)."""
    lines = text.strip().splitlines()
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].startswith("{"):
            try:
                return json.loads("\n".join(lines[i:]))
            except json.JSONDecodeError:
                continue
    raise ValueError("no JSON object in the output")


def part(cmd: list[str], timeout: float, json_file: Path | None = None) -> dict:
    """Run a bench script that prints one JSON object last (or writes ``json_file``); wrap it
    with timing and load."""
    load0, cpu0, t0 = os.getloadavg()[0], _children_cpu(), time.perf_counter()
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{HERE}", PYTHONUNBUFFERED="1")
    meta: dict = {}
    try:
        out = subprocess.run([sys.executable, *cmd], capture_output=True, text=True, cwd=REPO,
                             env=env, timeout=max(1.0, timeout))
        if out.returncode != 0:
            meta = {"status": "failed", "returncode": out.returncode,
                    "stderr_tail": out.stderr[-1500:]}
        else:
            if json_file is not None and json_file.is_file():
                figures = json.loads(json_file.read_text())
            else:
                figures = _last_json(out.stdout)
            meta = {"status": "ok", **figures}
    except subprocess.TimeoutExpired:
        meta = {"status": f"timed out after {timeout:.0f} s (budget)"}
        if json_file is not None and json_file.is_file():     # what it measured before that
            meta = {**json.loads(json_file.read_text()),
                    "status": f"partial: timed out after {timeout:.0f} s (budget)"}
    except ValueError as exc:
        meta = {"status": f"failed: {exc}", "stdout_tail": out.stdout[-1500:]}
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    meta["_run"] = {"wall_s": round(wall, 1), "cpu_share": round(cpu / wall / (os.cpu_count() or 1), 2),
                    "loadavg_1min_before": round(load0, 2),
                    "loadavg_1min_after": round(os.getloadavg()[0], 2)}
    return meta


_PROVENANCE: Provenance | None = None


def write(results: dict, path: Path) -> None:
    """results.json with its meta block (posenet_euler/results.py), atomically, after each part."""
    write_results(path, results, _PROVENANCE)


def infer_cmd(quick: bool, bf16: bool) -> list[str]:
    """The latency part's command: bf16 variants only where the CPU multiplies bf16 (as the fast
    paths): emulated, they overran the part's then 150 s on this AMD EPYC in both runs of
    2026-12-21; fp32 and channels_last alone took 165 s beside a proxy study's two cells."""
    return ([str(HERE / "bench_infer.py")] + (["--frames", "10", "--warmup", "2"] if quick else [])
            + ([] if bf16 else ["--variants", "fp32,channels_last"]))


def native_bf16(flags: list[str]) -> bool:
    """Whether this CPU multiplies bf16 in hardware (AVX512-BF16 or AMX); without, torch emulates
    it (a bf16 GEMM ran at 10 GFLOP/s against fp32's 50 on an AVX-512 Xeon without them)."""
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--budget", type=float, default=1500.0,
                   help="seconds for everything (1500: every part fits on 2 idle cores, ~19 min)")
    p.add_argument("--batch", type=int, default=8, help="training-iteration batch (8)")
    p.add_argument("--batches", default="8,32,64", help="forward + backward batches (8,32,64)")
    p.add_argument("--iters", type=int, default=5, help="timed iterations per runner (5)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--compile", action="store_true", help="also time torch.compile (~5 min cold)")
    p.add_argument("--skip-data", action="store_true")
    p.add_argument("--skip-load", action="store_true", help="no idle-vs-busy training rows")
    p.add_argument("--bf16", action="store_true",
                   help="time the bf16 fast paths even on a CPU without native bf16")
    p.add_argument("--quick", action="store_true", help="fewer iterations, tiny memory runs")
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args(argv)
    malloc = keep_freed_memory()    # what a posenet-euler command does; its parts inherit it
    global _PROVENANCE
    _PROVENANCE = Provenance(["python", "bench/run.py", *(argv if argv is not None else sys.argv[1:])],
                             {k: v for k, v in vars(a).items() if k != "out"},
                             make=({"target": "bench", "vars": {"ARGS": " ".join(
                                 argv if argv is not None else sys.argv[1:])}}
                                 if os.environ.get("MAKELEVEL") else None))
    start = time.perf_counter()
    deadline = start + a.budget
    left = lambda reserve=0.0: deadline - time.perf_counter() - reserve  # noqa: E731
    iters, warm = (2, 1) if a.quick else (a.iters, a.warmup)
    out = Path(a.out)
    res = {"date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
           "caffe_reference": CAFFE_REFERENCE, "goals": GOALS, "budget_s": a.budget,
           "calibration_start": calibrate(), "allocator": malloc}
    if res["calibration_start"]["loadavg_1min"] > (os.cpu_count() or 1) + 0.5:
        res["warning"] = ("the machine was busy when the run started (1-min load average "
                          f"{res['calibration_start']['loadavg_1min']} on {os.cpu_count()} CPUs): "
                          "throughput figures are lower bounds; ratios timed round-robin hold "
                          "better")
        print(f"[bench] warning: {res['warning']}", flush=True)
    from netdefs import source_net
    res["net"] = source_net()[1]
    write(res, out)
    bt = str(HERE / "bench_train.py")

    def step(key, cmd, cap, reserve, json_file=None, into=None):
        t = min(cap, left(reserve))
        target = res if into is None else into
        if t < 20:
            target[key] = {"status": "skipped: time budget"}
        else:
            print(f"[bench] {key} (up to {t:.0f} s) ...", flush=True)
            target[key] = part(cmd, t, json_file)
            print(f"[bench] {key}: {target[key].get('status')} in {target[key]['_run']['wall_s']} s "
                  f"(CPU share {target[key]['_run']['cpu_share']})", flush=True)
        write(res, out)

    # The limit the rest is measured against: large GEMMs on the same threads, fp32 and bf16.
    step("peak", [str(HERE / "bench_peak.py")] + (["--sizes", "2048", "--reps", "1"]
                                                  if a.quick else []), 90, 480)
    # Forward + backward with peak memory, ours and hand-written, one fresh process each.
    res["steps"] = {}
    for b in [int(v) for v in a.batches.split(",") if v]:
        res["steps"][str(b)] = {}
        n, w = (iters, warm) if b <= 16 else (max(2, iters - 2), 1)
        for who in ("ours", "handwritten"):
            step(who, [str(HERE / "bench_step.py"), "--model", who, "--batch", str(b), "--iters",
                       str(n), "--warmup", str(w)], 200, 300, into=res["steps"][str(b)])
    train_cmd = [bt, "--baseline", "--batch", str(a.batch), "--iters", str(iters), "--warmup",
                 str(warm)]
    step("train", train_cmd, 260, 240)
    if a.skip_load:
        res["load"] = {"status": "skipped (--skip-load)"}
    else:
        with tempfile.TemporaryDirectory() as tmp:
            jf = Path(tmp) / "load.json"
            step("load", [str(HERE / "bench_load.py"), "--json", str(jf)]
                 + (["--small-iters", "10", "--full-iters", "2"] if a.quick else []), 600, 150, jf)
    bf16 = a.bf16 or native_bf16(res["machine"]["cpu_flags"])
    step("infer", infer_cmd(a.quick, bf16), 240, 200)
    # ONNX export per shipped deploy net: cost, onnxruntime vs Net difference, batch-1 latency.
    step("onnx", [str(HERE / "bench_onnx.py")] + (["--frames", "6", "--warmup", "1"]
                                                   if a.quick else []), 240, 170)
    step("layers", [str(HERE / "bench_layers.py"), "--batch", "8" if a.quick else "64",
                    "--iterations", "1", "--audit"], 150, 170)
    step("startup", [str(HERE / "bench_startup.py"), "--batch", str(a.batch)], 120, 150)
    frames = "100,400" if a.quick else "1000,4000"
    step("memory", [str(HERE / "bench_memory.py"), "--frames", frames], 240, 120)
    data_script = HERE / "bench_data.py"
    if a.skip_data:
        res["data"] = {"status": "skipped (--skip-data)"}
    else:
        with tempfile.TemporaryDirectory() as tmp:
            jf = Path(tmp) / "data.json"
            args = [str(data_script), "--json", str(jf)]
            if a.quick:
                args += ["--images", "64", "--iters", "5"]
            step("data", args, 150, 60, jf)
    variants = ["channels_last", "channels_last_torch_lrn"]
    if bf16:
        variants += ["bf16", "channels_last_bf16", "channels_last_bf16_torch_lrn"]
    else:
        res["bf16_skipped"] = ("this CPU has no native bf16 (avx512_bf16 / amx_bf16 absent: torch "
                               "emulates bf16 products); the bf16 fast paths are not timed "
                               "(make bench ARGS=--bf16 times them anyway)")
    step("fastpaths", [bt, "--variants", ",".join(variants), "--batch",
                       str(a.batch), "--iters", str(max(2, iters - 2)), "--warmup", "1"], 200, 0)
    if a.compile:
        step("compile", [bt, "--variants", "compile", "--batch", str(a.batch), "--iters",
                         str(max(2, iters - 1)), "--warmup", "2"], 600, 0)
    else:
        res["compile"] = {"status": "not run (make bench ARGS=--compile; ~5 min with a cold "
                                    "inductor cache)"}
    res["calibration_end"] = calibrate()
    res["summary"] = summary(res)
    res["total_s"] = round(time.perf_counter() - start, 1)
    write(res, out)
    print(table(res))
    print(f"[bench] wrote {out} in {res['total_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
