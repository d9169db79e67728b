"""The proxy Table 1 (:mod:`posenet_euler.paper.proxy`) beside the paper's, and its figures.

The paper's claim per scene, read off its Table 1: the Euler loss beats PoseNet's quaternion loss
in orientation and loses to it in position. The table says, for the paper and for the proxy,
whether each half holds (median and mean), beside the mean-pose baseline of the same test frames
and the share of those frames within 15° of gimbal lock under the labels' convention (ZYX of the
camera-to-world rotation), the exposure that :mod:`posenet_euler.paper.real_baselines` measures.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data import trainval
from ..data.scenes import scene_rotations
from ..pose import geometry
from ..pose.conventions import DEFAULT, EulerConvention
from ..pose.report import pose_report
from .baseline import mean_pose_errors
from .table1 import load_paper

STATS = ("median", "mean")


def _arrays(frames) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([f.position for f in frames]), np.stack([f.quat for f in frames])


def context(scene: str, trainval_dir, every: int = 1, seq: str | None = None) -> dict:
    """The mean-pose baseline and the ZYX gimbal-lock share of the (subsampled) test frames (and
    the share under sequence ``seq``)."""
    sc = trainval.load_trainval_scene(scene, trainval_dir, images=False, every=every)
    s, _, _ = mean_pose_errors(*_arrays(sc.frames["train"]), *_arrays(sc.frames["test"]))
    rots, seqs = scene_rotations(sc)
    rep = pose_report(rots["test"], DEFAULT, sequences=seqs["test"])
    out = {"mean_pose": s, "test_gimbal_share": rep["gimbal_share"],
           "test_wrap_share": rep["wrap_share_any"]}
    if seq:
        other = pose_report(rots["test"], EulerConvention(seq=seq), sequences=seqs["test"])
        out["seq_check"] = {"seq": seq, "test_gimbal_share": other["gimbal_share"],
                            "test_wrap_share": other["wrap_share_any"]}
    return out


def _paper_rows() -> dict:
    return {r.leaf.lower(): r for r in load_paper().rows}


def pattern(quat: tuple, euler: tuple) -> tuple[bool, bool]:
    """(Euler better in orientation, Euler worse in position) from (position, orientation)."""
    return euler[1] < quat[1], euler[0] > quat[0]


def _yn(b: bool) -> str:
    return "yes" if b else "no"


def rows(results: dict) -> list[dict]:
    """One dict per scene: the paper's and the proxy's numbers and patterns."""
    paper = _paper_rows()
    out = []
    for scene, r in results.items():
        p = paper.get(scene.lower())
        row = {"scene": p.scene if p else scene, "key": scene,
               "frames": r["render"]["frames"], "every": r["render"]["every"],
               "gimbal": r["context"]["test_gimbal_share"]}
        for stat in STATS:
            q = (r["quaternion"][f"{stat}_position_m"], r["quaternion"][f"{stat}_orientation_deg"])
            e = (r["euler"][f"{stat}_position_m"], r["euler"][f"{stat}_orientation_deg"])
            b = r["context"]["mean_pose"]
            row[stat] = {"proxy_quaternion": q, "proxy_euler": e,
                         "mean_pose": (b[f"{stat}_position_m"], b[f"{stat}_orientation_deg"]),
                         "proxy_pattern": pattern(q, e)}
            if p:
                pq, pe = p.number("posenet", stat), p.number("euler", stat)
                row[stat].update(paper_posenet=pq, paper_euler=pe, paper_pattern=pattern(pq, pe))
        out.append(row)
    return out


def _cell(v: tuple, digits=(2, 1)) -> str:
    return f"{v[0]:.{digits[0]}f} m, {v[1]:.{digits[1]}f}°"


def markdown(results: dict, note: str = "") -> str:
    rs = rows(results)
    lines = ["# Table 1 proxy: synthetic appearance, real 7-Scenes motion (NOT the paper's images)",
             ""]
    if note:
        lines += [note, ""]
    for stat in STATS:
        head = ["scene", "train / test frames", "ZYX lock (test)", "paper PoseNet",
                "paper Euler", "proxy quaternion", "proxy Euler", "mean pose (proxy test)",
                "Euler better ori. / worse pos.: paper", "proxy"]
        lines += [f"## {stat.capitalize()} errors", "", "| " + " | ".join(head) + " |",
                  "|" + "|".join("---" for _ in head) + "|"]
        agree = [0, 0]
        for r in rs:
            d = r[stat]
            pp = d.get("paper_pattern")
            xp = d["proxy_pattern"]
            if pp:
                agree[0] += pp[0] == xp[0]
                agree[1] += pp[1] == xp[1]
            lines.append("| " + " | ".join([
                r["scene"], f"{r['frames']['train']} / {r['frames']['test']}",
                f"{100 * r['gimbal']:.1f} %",
                _cell(d["paper_posenet"]) if pp else "—", _cell(d["paper_euler"]) if pp else "—",
                _cell(d["proxy_quaternion"]), _cell(d["proxy_euler"]), _cell(d["mean_pose"]),
                f"{_yn(pp[0])} / {_yn(pp[1])}" if pp else "—",
                f"{_yn(xp[0])} / {_yn(xp[1])}"]) + " |")
        n = sum(1 for r in rs if r[stat].get("paper_pattern"))
        lines += ["", f"The proxy agrees with the paper on 'Euler better in orientation' in "
                      f"{agree[0]} of {n} scenes and on 'Euler worse in position' in {agree[1]} "
                      f"of {n} ({stat}s).", ""]
    lines += seq_check_lines(results)
    return "\n".join(lines)


def seq_check_lines(results: dict) -> list[str]:
    """The convention check: the Euler net on the most exposed scene with ZYX and with the other
    sequence's labels (same images, poses and budget)."""
    out = []
    for scene, r in results.items():
        for key in [k for k in r if k.startswith("euler_")]:
            seq, c = key[len("euler_"):], r["context"]
            head = ["labels", "test frames near lock", "median", "mean"]
            out += [f"## Convention check on {scene}: the Euler net with {seq} instead of ZYX "
                    f"labels (same images, poses, budget)", "",
                    "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
            for name, s, g in (("ZYX (default)", r["euler"], c["test_gimbal_share"]),
                               (seq, r[key], c["seq_check"]["test_gimbal_share"]),
                               ("quaternion net", r["quaternion"], None)):
                out.append(f"| {name} | {'—' if g is None else f'{100 * g:.1f} %'} | "
                           f"{_cell((s['median_position_m'], s['median_orientation_deg']))} | "
                           f"{_cell((s['mean_position_m'], s['mean_orientation_deg']))} |")
            out.append("")
    return out


def per_frame(runs, scene: str, model: str) -> dict | None:
    from .eval_results import read_per_frame

    p = Path(runs) / scene / model / "per_frame.csv"
    return read_per_frame(p) if p.is_file() else None


def lock_distance(per_frame_columns: dict) -> np.ndarray:
    """Degrees between each frame's true rotation and ZYX gimbal lock (90 - |pitch|), from the
    per_frame.csv quaternion (so it does not depend on the run's own label convention)."""
    q = np.stack([per_frame_columns[f"true_q{c}"] for c in "wxyz"], axis=1)
    return 90.0 - np.abs(DEFAULT.label_from_matrix(geometry.quat_to_matrix(q), tol=None)[:, 1])


def plot(results: dict, runs, path) -> Path:
    """Three panels: median errors per scene (proxy bars, paper markers); the Euler − quaternion
    median orientation difference against the scene's ZYX lock share (and the sequence check);
    on the most exposed scene, the median orientation error by the test frame's distance from
    ZYX gimbal lock for the quaternion net, the Euler net and the Euler net on the check's labels."""
    from ..plots import new_figure, save_figure

    rs = rows(results)
    fig, axes = new_figure(1, 3, size=(16.0, 4.6))
    ax_pos, ax_gim, ax_frm = axes[0]
    x = np.arange(len(rs))
    names = [r["scene"] for r in rs]
    ax_ori = ax_pos.twinx()
    for k, (key, colour) in enumerate((("quaternion", "tab:blue"), ("euler", "tab:orange"))):
        med = np.array([r["median"][f"proxy_{key}"] for r in rs])
        ax_pos.bar(x - 0.3 + 0.2 * k, med[:, 0], 0.2, color=colour, label=f"proxy {key}: position")
        ax_ori.bar(x + 0.1 + 0.2 * k, med[:, 1], 0.2, color=colour, alpha=0.5, hatch="//",
                   label=f"proxy {key}: orientation")
        paper_key = "paper_posenet" if key == "quaternion" else "paper_euler"
        pap = np.array([r["median"].get(paper_key, (np.nan, np.nan)) for r in rs])
        ax_pos.plot(x - 0.3 + 0.2 * k, pap[:, 0], "k_", ms=12)
        ax_ori.plot(x + 0.1 + 0.2 * k, pap[:, 1], "kx", ms=6)
    ax_pos.set_xticks(x, names, rotation=30)
    ax_pos.set_ylabel("median position error (m); solid bars, paper: —")
    ax_ori.set_ylabel("median orientation error (°); hatched bars, paper: x")
    ax_pos.legend(fontsize=7, loc="upper left")
    ax_pos.set_title("proxy medians (paper's as black marks)", fontsize=9)
    g = np.array([100 * r["gimbal"] for r in rs])
    for key, mark in (("proxy", "o"), ("paper", "s")):
        if key == "paper" and not all("paper_euler" in r["median"] for r in rs):
            continue
        e = np.array([r["median"][f"{key}_euler"][1] for r in rs])
        q = np.array([r["median"][f"{key}_{'quaternion' if key == 'proxy' else 'posenet'}"][1]
                      for r in rs])
        ax_gim.scatter(g, e - q, marker=mark, label=f"{key}: Euler − quaternion")
        for gi, di, n in zip(g, e - q, names):
            ax_gim.annotate(n, (gi, di), fontsize=7)
    for r in rs:
        res = results[r["key"]]
        for key in [k for k in res if k.startswith("euler_")]:
            gs = 100 * res["context"]["seq_check"]["test_gimbal_share"]
            d = res[key]["median_orientation_deg"] - res["quaternion"]["median_orientation_deg"]
            ax_gim.scatter([gs], [d], marker="*", s=120, color="tab:red",
                           label=f"proxy {r['scene']}, Euler net on {key[6:]} labels")
            ax_gim.annotate("", (gs, d), (100 * r["gimbal"], r["median"]["proxy_euler"][1]
                                          - r["median"]["proxy_quaternion"][1]),
                            arrowprops={"arrowstyle": "->", "color": "tab:red"})
    ax_gim.axhline(0, color="grey", lw=0.5)
    ax_gim.set_xlabel("test frames within 15° of ZYX gimbal lock (%)")
    ax_gim.set_ylabel("median orientation error difference (°)")
    ax_gim.legend(fontsize=7)
    worst = max(rs, key=lambda r: r["gimbal"])
    runs_of = [("quaternion net", "posenet_quaternion_small", "tab:blue"),
               ("Euler net, ZYX labels", "posenet_euler_small", "tab:orange")]
    runs_of += [(f"Euler net, {k[6:]} labels", f"posenet_euler_small-seq{k[6:]}", "tab:red")
                for k in results[worst["key"]] if k.startswith("euler_")]
    edges = np.array([0, 5, 10, 15, 20, 30, 45, 60, 90])
    for label, folder, colour in runs_of:
        d = per_frame(runs, worst["key"], folder)
        if d is None:
            continue
        dist, err = lock_distance(d), d["orientation_error_deg"]
        idx = np.clip(np.digitize(dist, edges) - 1, 0, len(edges) - 2)
        med = [np.median(err[idx == b]) if np.any(idx == b) else np.nan
               for b in range(len(edges) - 1)]
        ax_frm.plot((edges[:-1] + edges[1:]) / 2, med, "o-", color=colour, label=label)
    ax_frm.set_xlabel("test frame's distance from ZYX gimbal lock, 90° − |pitch| (°)")
    ax_frm.set_ylabel("median orientation error (°)")
    ax_frm.set_title(f"{worst['scene']} ({100 * worst['gimbal']:.1f} % of its test frames "
                     f"within 15° of the lock)", fontsize=9)
    ax_frm.set_ylim(bottom=0)
    ax_frm.legend(fontsize=7)
    return save_figure(fig, path)
