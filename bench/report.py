"""The table ``make bench`` prints, and the summary it stores, from bench/results.json's parts.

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
    lim = limits(res)
    rows += _peak_md(res, lim) + _load_md(res)
    for name, v in lim.get("fast_path_of_peak", {}).items():
        rows.append(f"  {name}: {v['gflops']} GFLOP/s = {v['of_peak']} of the {v['peak']} peak")
    return "\n".join(rows)


# -- rendered blocks of README.md and docs/benchmarks.md (tools/docs.py) ----------------------------

def _n(v, fmt="{:,.0f}"):
    return "—" if v is None else fmt.format(v)


def _provenance(res: dict) -> str:
    meta = res.get("meta") or {}
    m = res.get("machine") or {}
    load = meta.get("load") or {}
    commit = (meta.get("commit") or "?")[:7] + ("+dirty" if meta.get("dirty") else "")
    return (f"`make bench` run of {meta.get('date', res.get('date'))} (commit {commit}, "
            f"{meta.get('wall_s')} s): {m.get('cpu_model')}, {m.get('logical_cpus')} logical CPUs "
            f"({', '.join(m.get('cpu_flags') or []) or 'no AVX-512'}), torch {m.get('torch')} "
            f"({m.get('torch_threads')} threads); 1-minute load {load.get('start')} at the start, "
            f"{load.get('end')} at the end (each part's own load is in bench/results.json). "
            "Every ratio is between two figures of this run."
            + (f" **Warning:** {res['warning']}." if res.get("warning") else ""))


def _steps_md(res: dict, lim: dict) -> list[str]:
    steps = res.get("steps") or {}
    if not steps:
        return []
    bs = list(steps)
    rows = ["| full PoseNet-Euler GoogLeNet, fp32, forward + backward (`caffe time`'s measure), "
            "fresh process each | " + " | ".join(f"batch {b}" for b in bs) + " |",
            "|---|" + "---:|" * len(bs)]

    def cell(who, b):
        v = steps[b].get(who, {})
        return (f"{v['median_ms']:,.0f} ms, {v['peak_rss_mib']:,} MiB" if "median_ms" in v
                else str(v.get("status", "not run")))
    rows.append("| ours: the prototxt → `Net` | " + " | ".join(cell("ours", b) for b in bs) + " |")
    rows.append("| hand-written `nn.Module`, same weights, outputs checked equal | "
                + " | ".join(cell("handwritten", b) for b in bs) + " |")
    ratio = []
    for b in bs:
        o, h = steps[b].get("ours", {}), steps[b].get("handwritten", {})
        ratio.append(f"{h['median_ms'] / o['median_ms']:.2f}" if "median_ms" in o
                     and "median_ms" in h else "—")
    rows.append("| hand-written ÷ ours, time | " + " | ".join(ratio) + " |")
    if lim.get("peak_fp32_gflops"):
        rows.append("| ours, achieved GFLOP/s (fraction of the fp32 GEMM peak) | " + " | ".join(
            f"{lim[f'fwd_bwd_batch{b}_gflops']:.0f} ({lim[f'fwd_bwd_batch{b}_of_fp32_peak']:.2f})"
            if f"fwd_bwd_batch{b}_gflops" in lim else "—" for b in bs) + " |")
    ref = CAFFE_REFERENCE
    rows.append("| *reference, not measured in this run:* BVLC Caffe 1.0 CPU (OpenBLAS), same "
                "prototxt and machine type (issue 19) | " + " | ".join(
                    f"{ref['forward_backward_ms'][b]:,} ms" if isinstance(
                        ref["forward_backward_ms"].get(b), int) else
                    f"{ref['forward_backward_ms'].get(b, '—')} ms" for b in bs) + " |")
    return rows


def _peak_md(res: dict, lim: dict) -> list[str]:
    peak = res.get("peak") or {}
    if "peak_fp32_gflops" not in peak:
        return [f"GEMM peak: {peak.get('status', 'not run')}."]
    net = peak.get("net", {})
    return [f"The limit, measured in the same run: the best of square GEMMs "
            f"({', '.join(map(str, peak['sizes']))}; bf16 timed at "
            f"{', '.join(k for k, v in peak.get('gemm_bf16_gflops', {}).items() if v) or '-'}) "
            f"on the same {peak['threads']} threads, "
            f"fp32 {peak['peak_fp32_gflops']:,.1f} GFLOP/s, bf16 {peak['peak_bf16_gflops']:,.1f} "
            f"GFLOP/s (load {peak.get('load_start')}–{peak.get('load_end')}). One training pass "
            f"of the full net is {net.get('forward_gflop_per_image')} GFLOP forward + "
            f"{net.get('backward_gflop_per_image')} backward per image "
            f"(posenet_euler/flops.py; convolutions and inner products "
            f"{100 * net.get('conv_ip_share', 0):.1f} % of it)."]


def _load_md(res: dict) -> list[str]:
    ld = res.get("load") or {}
    if not ld.get("workloads"):
        return [f"Training beside busy processes: {ld.get('status', 'not run')}."]
    names = {"default": "default policy", "omp1": "OMP_NUM_THREADS=1",
             "torch": "torch's defaults (before issue 26)"}
    rows = [f"| `posenet-euler train` beside {ld['hogs']} busy processes (`{ld['hog_command']}`, "
            "started and killed by the bench), training-loop seconds | idle | loaded | kept "
            f"(goal ≥ {LOAD_TARGET}) | load idle / loaded |", "|---|---:|---:|---:|---|"]
    for wl, w in ld["workloads"].items():
        for pol, row in w["policies"].items():
            i, l_ = row.get("idle", {}), row.get("loaded", {})
            rows.append(f"| {w['label']}, {w['iterations']} iterations, {names.get(pol, pol)} | "
                        f"{_n(i.get('train_s'), '{:.2f}')} | "
                        f"{_n(l_.get('train_s'), '{:.2f}') if 'train_s' in l_ else l_.get('status')}"
                        f" | {_n(row.get('kept'), '{:.2f}')} | {i.get('load_start')} / "
                        f"{l_.get('load_start')} |")
    lines = {row.get("idle", {}).get("threads_line") for w in ld["workloads"].values()
             for pol, row in w["policies"].items() if pol == "default"}
    lines |= {row.get("loaded", {}).get("threads_line") for w in ld["workloads"].values()
              for pol, row in w["policies"].items() if pol == "default"}
    rows.append("")
    rows.append("What the default policy chose (the command's log): "
                + "; ".join(f"`{x}`" for x in sorted(x for x in lines if x)) + ".")
    return rows


def _fast_md(res: dict, lim: dict) -> list[str]:
    fps = _get(res, "fastpaths", "fastpaths") or {}
    if not fps:
        return [f"Fast paths: {_get(res, 'fastpaths', 'status', default='not run')}."]
    of = lim.get("fast_path_of_peak", {})
    rows = [f"| fast path, training iteration at batch {res['fastpaths'].get('batch')}, "
            "round-robin | images/s | × fp32 | GFLOP/s (fraction of its GEMM peak) | losses rel. "
            "diff |", "|---|---:|---:|---:|---:|"]
    for name, v in fps.items():
        d = _get(v, "vs_fp32", "losses_max_rel_diff")
        o = of.get(name, {})
        rows.append(f"| {v['label']} | {v['images_per_s']:.2f} | "
                    f"{_n(v.get('speedup_vs_fp32', 1.0), '{:.2f}')} | "
                    f"{_n(o.get('gflops'), '{:.0f}')} ({_n(o.get('of_peak'), '{:.2f}')} of "
                    f"{o.get('peak', 'fp32')}) | {_n(d, '{:.1e}') if name != 'fp32' else '0'} |")
    if res.get("bf16_skipped"):
        rows += ["", f"bf16: {res['bf16_skipped']}."]
    return rows


def _data_md(res: dict) -> list[str]:
    d = res.get("data") or {}
    if d.get("status") != "ok":
        return [f"Data pipeline: {d.get('status', 'not run')}."]
    return [f"Data pipeline (batch {d['batch']}, crop {d['crop']}, {d['image_size']} records, "
            f"{d['rounds']} alternating rounds, prefetch threads {d['prefetch_threads']}, load "
            f"{_get(d, '_run', 'loadavg_1min_before')}–{_get(d, '_run', 'loadavg_1min_after')}): "
            f"LMDB build {d['lmdb_build_images_per_s']:,.0f} images/s; raw LMDB read "
            f"{d['raw_cursor_read_images_per_s']:,.0f}; Data layer "
            f"{d['data_layer_images_per_s']:,.0f} images/s = {d['data_layer_vs_raw_read']:.2f} of "
            f"the raw read (rounds {d['data_layer_vs_raw_read_range'][0]:.2f}–"
            f"{d['data_layer_vs_raw_read_range'][1]:.2f}; goal ≥ 0.6); CPU per image "
            f"{d['data_layer_cpu_us_per_image']:.0f} µs in the Data layer, "
            f"{d['raw_cursor_read_cpu_us_per_image']:.0f} µs in the raw read."]


def readme_md(res: dict) -> str:
    """README's Benchmarks block: provenance and load, forward + backward against the peak,
    training under load, the fast paths, the data layer."""
    lim = limits(res)
    parts = [_provenance(res), "", *_steps_md(res, lim), "", *_peak_md(res, lim), "",
             *_load_md(res), "", *_fast_md(res, lim), "", *_data_md(res)]
    return "\n".join(parts) + "\n"


def _layers_md(res: dict) -> list[str]:
    lay = res.get("layers") or {}
    g = lay.get("gflops_by_type") or {}
    if not lay.get("by_type"):
        return [f"Per layer type: {lay.get('status', 'not run')}."]
    p32 = _get(res, "peak", "peak_fp32_gflops")
    rows = [f"`posenet-euler time` per layer type, batch {lay['batch']}, fp32 (fwd + bwd "
            f"{lay['forward_backward_ms']:,.0f} ms; {lay.get('forward_gflop')} + "
            f"{lay.get('backward_gflop')} GFLOP counted; backward replayed layer by layer):", "",
            "| type | layers | ms fwd / bwd | share | GFLOP fwd / bwd | GFLOP/s fwd / bwd | "
            "of the fp32 peak |", "|---|---:|---:|---:|---:|---:|---:|"]
    for t, v in lay["by_type"].items():
        c = g.get(t, {})
        rate = (f"{_n(c.get('forward_gflops'), '{:.1f}')} / {_n(c.get('backward_gflops'), '{:.1f}')}"
                if c.get("counted") else "not counted")
        frac = (f"{c['forward_gflops'] / p32:.2f} / {_n((c.get('backward_gflops') or 0) / p32, '{:.2f}')}"
                if p32 and c.get("forward_gflops") else "—")
        rows.append(f"| {t} | {v['count']} | {v['forward_ms']:,.1f} / {v['backward_ms']:,.1f} | "
                    f"{100 * v['share_of_layer_sum']:.1f} % | {c.get('forward_gflop', '—')} / "
                    f"{c.get('backward_gflop', '—')} | {rate} | {frac} |")
    return rows


def benchmarks_md(res: dict) -> str:
    """docs/benchmarks.md's block: README's, plus per layer type and the other parts."""
    lim = limits(res)
    extra = ["", *_layers_md(res)]
    base = _get(res, "train", "baseline")
    if base:
        extra += ["", f"Training iteration, batch {res['train']['batch']} (forward, backward, SGD "
                  f"update), round-robin: ours {base['ours']['images_per_s']:.2f} images/s, "
                  f"hand-written {base['handwritten']['images_per_s']:.2f} "
                  f"(ours / hand-written {base['ratio_ours_vs_handwritten']:.2f}; with our LRN in "
                  f"both {base.get('ratio_ours_vs_handwritten_same_kernels')}); losses equal to "
                  f"{base['equality_check']['float32_losses_max_rel_diff']:.1e} (fp32)."]
    for name, v in (_get(res, "infer", "variants") or {}).items():
        extra.append(f"- deploy, batch 1, {v['label']}: ours {v['ours']['median_ms']:.1f} / "
                     f"{v['ours']['p90_ms']:.1f} ms (median / p90), hand-written "
                     f"{v['handwritten']['median_ms']:.1f} / {v['handwritten']['p90_ms']:.1f} ms")
    return readme_md(res) + "\n".join(extra) + "\n"
