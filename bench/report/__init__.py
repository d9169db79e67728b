"""The table ``make bench`` prints, and the summary it stores, from bench/results.json's parts
(the Markdown of the documents: :mod:`.markdown`).

Every ratio printed is between two figures of the same run. Caffe's figures were measured
elsewhere (issue 19); they are printed as a dated reference row, never divided into ours.
"""
from __future__ import annotations

# Real BVLC Caffe 1.0 (CPU, OpenBLAS), `caffe time` on the same full PoseNet-Euler GoogLeNet
# prototxt, this machine type (2 cores), peak RSS from /usr/bin/time -v (kbytes / 1024: the
# issue writes MB). Not measured by `make bench`: a reference, never a ratio's denominator.
CAFFE_REFERENCE = {
    "source": "issue 19 (2026-12), measured elsewhere: BVLC Caffe 1.0 CPU OpenBLAS, `caffe time`, "
              "same prototxt and machine type, peak RSS from /usr/bin/time -v",
    "forward_backward_ms": {"8": "1688-1852", "32": 5458, "64": 9312},
    "peak_rss_mib": {"32": 2595, "64": 4986},
}
GOALS = {"fwd_bwd_ms_batch64_at_most": 6208, "fwd_bwd_ms_batch32_at_most": 3639,
         "peak_rss_mib_batch64_at_most": 4986, "deploy_latency_vs_handwritten_at_most": 1.0,
         "ours_vs_handwritten": 0.97, "gpu_h100_amp_images_per_s": 4000.0,
         "lmdb_build_images_per_s": 150.0, "data_layer_images_per_s": 1000.0,
         "data_layer_vs_raw_read": 0.5}


def _get(d, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def summary(res: dict) -> dict:
    out: dict = {}
    for b, step in (res.get("steps") or {}).items():
        ours, hand = step.get("ours", {}), step.get("handwritten", {})
        if "median_ms" in ours:
            out[f"fwd_bwd_ms_batch{b}"] = ours["median_ms"]
            out[f"peak_rss_mib_batch{b}"] = ours["peak_rss_mib"]
            if "median_ms" in hand:
                out[f"ours_vs_handwritten_speed_batch{b}"] = round(hand["median_ms"]
                                                                   / ours["median_ms"], 3)
            for goal in ("fwd_bwd_ms", "peak_rss_mib"):
                limit = GOALS.get(f"{goal}_batch{b}_at_most")
                if limit is not None:
                    out[f"goal_{goal}_batch{b}_met"] = out[f"{goal}_batch{b}"] <= limit
    base = _get(res, "train", "baseline")
    if base:
        out["train_iteration_batch8_images_per_s"] = base["ours"]["images_per_s"]
        out["train_iteration_ours_vs_handwritten"] = base["ratio_ours_vs_handwritten"]
    for name, v in (_get(res, "infer", "variants") or {}).items():
        out[f"deploy_latency_ms_{name}"] = v["ours"]["median_ms"]
        out[f"deploy_latency_vs_handwritten_{name}"] = v["ours_vs_handwritten_latency"]
    fast = {}
    for key in ("fastpaths", "compile"):
        for name, v in (_get(res, key, "fastpaths") or {}).items():
            if name != "fp32" and isinstance(v, dict) and "speedup_vs_fp32" in v:
                fast[name] = {"images_per_s": v["images_per_s"],
                              "speedup_vs_fp32": v["speedup_vs_fp32"],
                              "losses_max_rel_diff": _get(v, "vs_fp32", "losses_max_rel_diff")}
    if fast:
        out["fast_paths"] = fast
    data = res.get("data", {})
    if data.get("status") == "ok":
        for key in ("lmdb_build_images_per_s", "data_layer_images_per_s", "data_layer_vs_raw_read"):
            out[key] = data[key]
    out.update(limits(res))
    out.update(under_load(res))
    return out


LOAD_TARGET = 0.45     # issue 26: beside two busy processes, at least this share of idle speed


def limits(res: dict) -> dict:
    """Achieved GFLOP/s against the GEMM peak of the same run (bench_peak.py): the full net's
    forward + backward per batch, the training iteration of each fast path, each layer type."""
    peak = res.get("peak") or {}
    p32, p16 = peak.get("peak_fp32_gflops"), peak.get("peak_bf16_gflops")
    gpi = _get(peak, "net", "forward_backward_gflop_per_image")
    if not p32 or not gpi:
        return {}
    out = {"peak_fp32_gflops": p32, "peak_bf16_gflops": p16,
           "net_forward_backward_gflop_per_image": gpi}
    for b, step in (res.get("steps") or {}).items():
        ms = _get(step, "ours", "median_ms")
        if ms:
            g = gpi * int(b) / (ms / 1e3)
            out[f"fwd_bwd_batch{b}_gflops"] = round(g, 1)
            out[f"fwd_bwd_batch{b}_of_fp32_peak"] = round(g / p32, 3)
    batch = _get(res, "fastpaths", "batch")
    for name, v in (_get(res, "fastpaths", "fastpaths") or {}).items():
        if "images_per_s" in v and batch:
            g = gpi * v["images_per_s"]
            ref = p16 if "bf16" in name else p32
            out.setdefault("fast_path_of_peak", {})[name] = {
                "gflops": round(g, 1), "peak": "bf16" if "bf16" in name else "fp32",
                "of_peak": round(g / ref, 3) if ref else None}
    for t, v in (_get(res, "layers", "gflops_by_type") or {}).items():
        if v.get("counted") and (v.get("forward_gflops") or v.get("backward_gflops")):
            out.setdefault("layer_types_of_fp32_peak", {})[t] = {
                w: (round(v[f"{w}_gflops"] / p32, 3) if v.get(f"{w}_gflops") else None)
                for w in ("forward", "backward")}
    return out


def under_load(res: dict) -> dict:
    """Per workload and thread policy: the share of idle speed kept beside the busy processes,
    and whether the default policy holds LOAD_TARGET."""
    out = {}
    for wl, w in (_get(res, "load", "workloads") or {}).items():
        for pol, row in w.get("policies", {}).items():
            if row.get("kept") is not None:
                out[f"under_load_{wl}_{pol}_kept"] = row["kept"]
            if row.get("kept_late") is not None:
                out[f"under_load_{wl}_{pol}_kept_late"] = row["kept_late"]
        kept = _get(w, "policies", "default", "kept")
        if kept is not None:
            out[f"under_load_{wl}_target_met"] = kept >= LOAD_TARGET
    return out


def _steps_rows(res: dict) -> list[str]:
    steps = res.get("steps") or {}
    if not steps:
        return []
    rows = ["full PoseNet-Euler GoogLeNet, forward + backward (what `caffe time` measures), each "
            "in a fresh process; peak RSS in MiB:",
            f"  {'batch':>5} | {'ours ms':>9} {'ours MiB':>9} | {'hand-written ms':>15} "
            f"{'MiB':>6} | hand-written / ours time"]
    for b, step in steps.items():
        o, h = step.get("ours", {}), step.get("handwritten", {})
        if "median_ms" not in o:
            rows.append(f"  {b:>5} | ours: {o.get('status', 'not run')}")
            continue
        hand = (f"{h['median_ms']:>15,.0f} {h['peak_rss_mib']:>6,}" if "median_ms" in h
                else f"{h.get('status', 'not run'):>22}")
        ratio = f"{h['median_ms'] / o['median_ms']:.2f}" if "median_ms" in h else "-"
        rows.append(f"  {b:>5} | {o['median_ms']:>9,.0f} {o['peak_rss_mib']:>9,} | {hand} | "
                    f"{ratio}   (load {o.get('loadavg_1min')})")
    ref = CAFFE_REFERENCE
    rows.append(f"  Caffe 1.0 CPU OpenBLAS, MEASURED ELSEWHERE (issue 19, 2026-12, not in this run): "
                + "; ".join(f"batch {b} {ms} ms" + (f" / {ref['peak_rss_mib'][b]} MiB"
                                                    if b in ref["peak_rss_mib"] else "")
                            for b, ms in ref["forward_backward_ms"].items()))
    return rows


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
    rows += _steps_rows(res)
    base = _get(res, "train", "baseline")
    if base:
        rows.append(f"training iteration, batch {res['train']['batch']} (fwd+bwd+SGD update), "
                    f"round-robin, CPU share {_get(res, 'train', '_run', 'cpu_share')}:")
        for k in ("ours", "handwritten", "handwritten_project_lrn"):
            if k in base:
                rows.append(f"  {base[k]['label']:<44} {base[k]['images_per_s']:>7.2f} images/s "
                            f"(median {base[k]['median_s']:.2f} s/iter)")
        rows.append(f"  ours / hand-written = {base['ratio_ours_vs_handwritten']:.3f} (same kernels: "
                    f"{base.get('ratio_ours_vs_handwritten_same_kernels')})")
        eq = base["equality_check"]
        rows.append(f"  equality: losses rel {eq['float32_losses_max_rel_diff']:.1e} (fp32), grads "
                    f"rel {eq['float64_grads_max_rel_diff']:.1e} (fp64) <= {eq['tolerance']}")
    variants = _get(res, "infer", "variants") or {}
    if variants:
        rows.append("deploy net, batch 1, per frame (ms; median / p90; frames/s), both in turns:")
        for name, v in variants.items():
            o, h = v["ours"], v["handwritten"]
            rows.append(f"  {v['label']:<32} ours {o['median_ms']:6.1f} / {o['p90_ms']:6.1f} "
                        f"({o['frames_per_s']:5.1f}/s)  hand-written {h['median_ms']:6.1f} / "
                        f"{h['p90_ms']:6.1f} ({h['frames_per_s']:5.1f}/s)  ours/hand-written "
                        f"{v['ours_vs_handwritten_latency']:.2f}")
    st = res.get("startup", {})
    if "deploy" in st:
        for kind in ("deploy", "train"):
            o, h = st[kind]["ours"], st[kind]["handwritten"]
            what = "batch 1 forward" if kind == "deploy" else f"batch {st['train_batch']} fwd+bwd"
            rows.append(f"start-up, {kind} ({what}), s: ours build {o['build_s']}, first "
                        f"{o['first_s']}, second {o['second_s']}; hand-written build "
                        f"{h['build_s']}, first {h['first_s']}, second {h['second_s']}")
    for key in ("fastpaths", "compile"):
        fps = _get(res, key, "fastpaths")
        if fps:
            rows.append(f"{key} (batch {res[key].get('batch')}, training iteration, round-robin):")
            for name, v in fps.items():
                extra = ""
                if "speedup_vs_fp32" in v:
                    d = _get(v, "vs_fp32", "losses_max_rel_diff")
                    extra = f"  x{v['speedup_vs_fp32']:.2f} vs fp32" + (
                        f", losses rel diff {d:.1e}" if d is not None else "")
                rows.append(f"  {v['label']:<44} {v['images_per_s']:>7.2f} images/s{extra}")
        elif key in res:
            rows.append(f"{key}: {res[key].get('status')}")
    lay = res.get("layers", {})
    if lay.get("by_type"):
        rows.append(f"per layer type (posenet-euler time, batch {lay['batch']}; fwd+bwd "
                    f"{lay['forward_backward_ms']:.0f} ms; share of the per-layer sum):")
        rows.append("  " + ", ".join(f"{t} {100 * v['share_of_layer_sum']:.0f}%"
                                     for t, v in lay["by_type"].items()))
    lb = _get(res, "memory", "lmdb_build")
    if _get(lb, "runs"):
        for r in lb["runs"]:
            rows.append(f"LMDB build {r['frames']:>5} frames: writer peak RSS "
                        f"{r['writer_peak_rss_mib']} MiB (own {r.get('writer_peak_anon_mib')}), "
                        f"worker {r['worker_peak_rss_mib']} MiB")
        rows.append(f"  writer's own memory grows {lb.get('writer_anon_growth_mib')} MiB -> flat: "
                    f"{lb.get('flat')}")
    data = res.get("data", {})
    if data.get("status") == "ok":
        keys = [k for k in data if k.endswith("images_per_s") or k == "data_layer_vs_raw_read"]
        rows.append("data: " + ", ".join(f"{k} {data[k]}" for k in keys))
    elif "data" in res:
        rows.append(f"data: {data.get('status', 'not run')}")
    from .markdown import _load_md, _peak_md

    lim = limits(res)
    rows += _peak_md(res, lim) + _load_md(res)
    for name, v in lim.get("fast_path_of_peak", {}).items():
        rows.append(f"  {name}: {v['gflops']} GFLOP/s = {v['of_peak']} of the {v['peak']} peak")
    return "\n".join(rows)
