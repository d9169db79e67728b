"""``make bench``: every performance figure of the project, into bench/results.json and a table.

Each part runs in its own subprocess (own memory peak, own torch state, a timeout) within one
overall budget (default 600 s); a part that does not fit is recorded as skipped, never guessed.
results.json is rewritten atomically after every part, so an interrupted run keeps what it measured.

Parts, most important first: training throughput ours vs hand-written (+ equality check), per-layer
times (``posenet-euler time``), memory (LMDB build at 1,000 / 4,000 frames, training peak), data
pipeline (bench/bench_data.py), fast paths (channels_last, CPU bf16), torch.compile.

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

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results.json"

CAFFE_REFERENCE = {
    "images_per_s": 4.0,
    "seconds_per_iteration_batch8": 2.0,
    "what": "forward + backward of the PoseNet-Euler GoogLeNet at batch 8, 224x224 (caffe time)",
    "source": "measured by the project on this machine type, Caffe 1.0 CPU OpenBLAS",
}
HANDWRITTEN_REFERENCE = {
    "images_per_s": 5.0,
    "what": "a hand-written PyTorch GoogLeNet, forward + backward at batch 8",
    "source": "measured by the project on this machine type (earlier, outside this benchmark)",
}
GOALS = {"cpu_images_per_s": 6.0, "cpu_vs_caffe": 1.5, "ours_vs_handwritten": 0.97,
         "gpu_h100_amp_images_per_s": 4000.0, "lmdb_build_images_per_s": 150.0,
         "data_layer_images_per_s": 1000.0, "data_layer_vs_raw_read": 0.5}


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
    except ValueError as exc:
        meta = {"status": f"failed: {exc}", "stdout_tail": out.stdout[-1500:]}
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    meta["_run"] = {"wall_s": round(wall, 1), "cpu_share": round(cpu / wall / (os.cpu_count() or 1), 2),
                    "loadavg_1min_before": round(load0, 2),
                    "loadavg_1min_after": round(os.getloadavg()[0], 2)}
    return meta


def write(results: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    os.replace(tmp, path)


def _get(d, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def summary(res: dict) -> dict:
    base = _get(res, "train", "baseline")
    out: dict = {}
    if base:
        ours, hand = base["ours"]["images_per_s"], base["handwritten"]["images_per_s"]
        out["cpu_ours_images_per_s"] = ours
        out["cpu_handwritten_images_per_s"] = hand
        out["ours_vs_handwritten"] = base["ratio_ours_vs_handwritten"]
        out["ours_vs_handwritten_same_kernels"] = base.get("ratio_ours_vs_handwritten_same_kernels")
        out["ours_vs_caffe_reference"] = round(ours / CAFFE_REFERENCE["images_per_s"], 3)
        out["goal_ours_vs_handwritten_met"] = base["ratio_ours_vs_handwritten"] >= GOALS[
            "ours_vs_handwritten"]
        out["goal_cpu_6_images_per_s_met"] = ours >= GOALS["cpu_images_per_s"]
    fast = {}
    for key in ("fastpaths", "compile"):
        for name, v in (_get(res, key, "fastpaths") or {}).items():
            if name != "fp32" and isinstance(v, dict) and "speedup_vs_fp32" in v:
                fast[name] = {"images_per_s": v["images_per_s"],
                              "speedup_vs_fp32": v["speedup_vs_fp32"],
                              "speedup_vs_fp32_of_min": v.get("speedup_vs_fp32_of_min"),
                              "losses_max_rel_diff": _get(v, "vs_fp32", "losses_max_rel_diff")}
    if fast:
        out["fast_paths"] = fast
    data = res.get("data", {})
    if data.get("status") == "ok":
        for key in ("lmdb_build_images_per_s", "data_layer_images_per_s", "data_layer_vs_raw_read"):
            out[key] = data[key]
            out[f"goal_{key}_met"] = data[key] >= GOALS[key]
    return out


def table(res: dict) -> str:
    rows = []
    m = res["machine"]
    rows.append(f"machine: {m['cpu_model']}, {m['logical_cpus']} logical CPUs, torch {m['torch']} "
                f"({m['torch_threads']} threads), {res['date']}")
    c0, c1 = res.get("calibration_start", {}), res.get("calibration_end", {})
    rows.append(f"GEMM GFLOP/s at start / end: {c0.get('gemm_gflops')} / {c1.get('gemm_gflops')} "
                f"(load {c0.get('loadavg_1min')} / {c1.get('loadavg_1min')})")
    if res.get("warning"):
        rows.append(f"WARNING: {res['warning']}")
    base = _get(res, "train", "baseline")
    if base:
        share = _get(res, "train", "_run", "cpu_share")
        rows.append(f"training iteration, batch {res['train']['batch']} 224x224 (fwd+bwd+SGD), CPU "
                    f"share got {share}:")
        for k in ("ours", "handwritten", "handwritten_project_lrn"):
            if k not in base:
                continue
            rows.append(f"  {base[k]['label']:<44} {base[k]['images_per_s']:>7.2f} images/s "
                        f"(median {base[k]['median_s']:.2f} s/iter)")
        rows.append(f"  {'Caffe 1.0 CPU OpenBLAS (reference, fwd+bwd)':<44} "
                    f"{CAFFE_REFERENCE['images_per_s']:>7.2f} images/s")
        rows.append(f"  ours / hand-written = {base['ratio_ours_vs_handwritten']:.3f} (goal >= "
                    f"{GOALS['ours_vs_handwritten']}; same kernels: "
                    f"{base.get('ratio_ours_vs_handwritten_same_kernels')}); ours / Caffe = "
                    f"{base['ours']['images_per_s'] / CAFFE_REFERENCE['images_per_s']:.2f} "
                    f"(goal >= {GOALS['cpu_vs_caffe']})")
        eq = base["equality_check"]
        rows.append(f"  equality: losses rel {eq['float32_losses_max_rel_diff']:.1e} (fp32), grads "
                    f"rel {eq['float64_grads_max_rel_diff']:.1e} (fp64) <= {eq['tolerance']}")
    for key in ("fastpaths", "compile"):
        fps = _get(res, key, "fastpaths")
        if fps:
            for name, v in fps.items():
                extra = ""
                if "speedup_vs_fp32" in v:
                    d = _get(v, "vs_fp32", "losses_max_rel_diff")
                    extra = (f"  x{v['speedup_vs_fp32']:.2f} vs fp32 (fastest iterations: "
                             f"x{v.get('speedup_vs_fp32_of_min', 0):.2f})") + (
                        f", losses rel diff {d:.1e}" if d is not None else "")
                rows.append(f"  {v['label']:<44} {v['images_per_s']:>7.2f} images/s{extra}")
        elif key in res:
            rows.append(f"  {key}: {res[key].get('status')}")
    lay = res.get("layers", {})
    if lay.get("top_layers"):
        rows.append(f"slowest layers (posenet-euler time, batch {lay['batch']}; fwd+bwd "
                    f"{lay['forward_backward_ms']:.0f} ms):")
        for l in lay["top_layers"]:
            rows.append(f"  {l['name']:<28} {l['type']:<12} fwd {l['forward_ms']:>8.1f} ms  bwd "
                        f"{l['backward_ms']:>8.1f} ms  ({100 * l['share_of_layer_sum']:.1f}%)")
    mem = res.get("memory", {})
    if _get(mem, "lmdb_build", "runs"):
        for r in mem["lmdb_build"]["runs"]:
            rows.append(f"LMDB build {r['frames']:>5} frames: writer peak RSS "
                        f"{r['writer_peak_rss_mib']} MiB (own {r.get('writer_peak_anon_mib')}, "
                        f"LMDB pages mapped {r.get('writer_peak_file_mapped_mib')}), worker "
                        f"{r['worker_peak_rss_mib']} MiB")
        lb = mem["lmdb_build"]
        rows.append(f"  growth: writer's own memory {lb.get('writer_anon_growth_mib')} MiB (frame "
                    f"list {lb.get('scene_list_growth_mib')} MiB), RSS {lb.get('writer_growth_mib')}"
                    f" MiB, workers {lb.get('worker_growth_mib')} MiB -> flat: {lb.get('flat')}")
    if _get(mem, "training"):
        t = mem["training"]
        rows.append(f"training peak RSS, batch {t['ours']['batch']}: ours {t['ours']['peak_rss_mib']}"
                    f" MiB, hand-written {t['handwritten']['peak_rss_mib']} MiB")
    data = res.get("data", {})
    if data.get("status") == "ok":
        keys = [k for k in data if k.endswith("images_per_s") or k.startswith("data_wait")
                or k == "data_layer_vs_raw_read"]
        rows.append("data: " + ", ".join(f"{k} {data[k]}" for k in keys))
    else:
        rows.append(f"data: {data.get('status', 'not run')}")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--budget", type=float, default=600.0, help="seconds for everything (600)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--iters", type=int, default=5, help="timed iterations per runner (5)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--skip-compile", action="store_true")
    p.add_argument("--skip-data", action="store_true")
    p.add_argument("--quick", action="store_true", help="fewer iterations, tiny memory runs")
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args(argv)
    start = time.perf_counter()
    deadline = start + a.budget
    left = lambda reserve=0.0: deadline - time.perf_counter() - reserve  # noqa: E731
    iters, warm = (2, 1) if a.quick else (a.iters, a.warmup)
    out = Path(a.out)
    res = {"date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
           "caffe_reference": CAFFE_REFERENCE, "handwritten_reference": HANDWRITTEN_REFERENCE,
           "goals": GOALS, "budget_s": a.budget, "calibration_start": calibrate()}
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

    def step(key, cmd, cap, reserve, json_file=None):
        t = min(cap, left(reserve))
        if t < 20:
            res[key] = {"status": "skipped: time budget"}
        else:
            print(f"[bench] {key} (up to {t:.0f} s) ...", flush=True)
            res[key] = part(cmd, t, json_file)
            print(f"[bench] {key}: {res[key].get('status')} in {res[key]['_run']['wall_s']} s "
                  f"(CPU share {res[key]['_run']['cpu_share']})", flush=True)
        write(res, out)

    train_cmd = [bt, "--baseline", "--batch", str(a.batch), "--iters", str(iters), "--warmup",
                 str(warm)]
    step("train", train_cmd, 260, 240)
    # Other processes on a shared machine can take most of the cores for a minute; then the
    # headline figure is measured once more (if the budget allows) and the run that got the
    # larger CPU share is kept, the other recorded beside it.
    first = res["train"]
    if first.get("status") == "ok" and first["_run"]["cpu_share"] < 0.75 and left(330) > 60:
        print("[bench] train: the machine was busy, measuring once more", flush=True)
        step("train", train_cmd, 200, 330)
        second = res["train"]
        keep, other = ((second, first) if second.get("status") == "ok"
                       and second["_run"]["cpu_share"] > first["_run"]["cpu_share"]
                       else (first, second))
        res["train"], res["train_other_run"] = keep, other
        write(res, out)
    step("layers", [str(HERE / "bench_layers.py"), "--batch", str(a.batch), "--iterations",
                    "1" if a.quick else "2"], 90, 180)
    frames = "100,400" if a.quick else "1000,4000"
    step("memory", [str(HERE / "bench_memory.py"), "--frames", frames, "--train", "--batch",
                    str(a.batch)], 150, 120)
    data_script = HERE / "bench_data.py"
    if a.skip_data:
        res["data"] = {"status": "skipped (--skip-data)"}
    elif not data_script.is_file():
        res["data"] = {"status": "not available (bench/bench_data.py missing)"}
    else:
        with tempfile.TemporaryDirectory() as tmp:
            jf = Path(tmp) / "data.json"
            args = [str(data_script), "--json", str(jf)]
            if a.quick:
                args += ["--images", "64", "--iters", "5"]
            step("data", args, 150, 100, jf)
    step("fastpaths", [bt, "--variants", "channels_last,bf16,channels_last_bf16", "--batch",
                       str(a.batch), "--iters", str(max(2, iters - 2)), "--warmup", "1"], 200, 0)
    if a.skip_compile:
        res["compile"] = {"status": "skipped (--skip-compile)"}
    else:
        step("compile", [bt, "--variants", "compile", "--batch", str(a.batch), "--iters",
                         str(max(2, iters - 1)), "--warmup", "2"], 600, 0)
    res["calibration_end"] = calibrate()
    res["summary"] = summary(res)
    res["total_s"] = round(time.perf_counter() - start, 1)
    write(res, out)
    print(table(res))
    print(f"[bench] wrote {out} in {res['total_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
