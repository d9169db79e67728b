"""The Markdown of ``make bench``'s figures (README's Benchmarks block, docs/benchmarks.md), from
bench/results.json: rendered by ``python tools/docs.py`` (``bench.report.markdown:readme_md``)."""
from __future__ import annotations

from . import CAFFE_REFERENCE, LOAD_TARGET, _get, limits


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
            f"{load.get('end')} at the end (each part's own load is in bench/results.json)."
            + (f" {res['allocator']}." if res.get("allocator") else "")
            + " Every ratio is between two figures of this run."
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
            f"fp32 {peak['peak_fp32_gflops']:,.1f} GFLOP/s, bf16 "
            f"{_n(peak.get('peak_bf16_gflops'), '{:,.1f}')} GFLOP/s (load {peak.get('load_start')}–{peak.get('load_end')}). One training pass "
            f"of the full net is {net.get('forward_gflop_per_image')} GFLOP forward + "
            f"{net.get('backward_gflop_per_image')} backward per image "
            f"(posenet_euler/flops.py; convolutions and inner products "
            f"{100 * net.get('conv_ip_share', 0):.1f} % of it)."]


def _load_md(res: dict) -> list[str]:
    ld = res.get("load") or {}
    if not ld.get("workloads"):
        return [f"Training beside busy processes: {ld.get('status', 'not run')}."]
    names = {"default": "default policy", "omp1": "OMP_NUM_THREADS=1",
             "torch": "torch's defaults (before issue 26)",
             "glibc": "default threads, glibc's malloc defaults"}
    rows = [f"| `posenet-euler train` beside {ld['hogs']} busy processes (`{ld['hog_command']}`, "
            "started and killed by the bench), training-loop seconds | idle | loaded | kept "
            f"(goal ≥ {LOAD_TARGET}) | arriving mid-run: seconds, kept | load idle / loaded |",
            "|---|---:|---:|---:|---:|---|"]

    def secs(d):
        return _n(d.get("train_s"), "{:.2f}") if "train_s" in d else str(d.get("status", "—"))

    for wl, w in ld["workloads"].items():
        for pol, row in w["policies"].items():
            i, l_, late = row.get("idle", {}), row.get("loaded", {}), row.get("late")
            mid = (f"{secs(late)} (after {late.get('hogs_after_s')} s), "
                   f"{_n(row.get('kept_late'), '{:.2f}')}" if late else "—")
            rows.append(f"| {w['label']}, {w['iterations']} iterations, {names.get(pol, pol)} | "
                        f"{secs(i)} | {secs(l_)} | {_n(row.get('kept'), '{:.2f}')} | {mid} | "
                        f"{i.get('load_start')} / {l_.get('load_start')} |")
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
