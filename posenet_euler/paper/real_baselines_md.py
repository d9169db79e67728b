"""The Markdown of ``runs/real_baselines.md``: the tables of :mod:`posenet_euler.paper.real_baselines`."""
from __future__ import annotations

from ..data.trainval import ASSUMPTION


def _pe(d: dict, stat: str) -> str:
    return f"{d[f'{stat}_position_m']:.2f} m, {d[f'{stat}_orientation_deg']:.1f}°"


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
            + ["| " + " | ".join(r) + " |" for r in rows])


def baseline_table(doc: dict) -> list[str]:
    cov = next(iter(doc.values()))["oracle"]["coverage"]
    head = (["scene", "train / test frames", "mean pose, median", "mean pose, mean",
             "nearest by position, median", "nearest by orientation, median"]
            + [f"test frames covered ({k.replace('deg', '°')})" for k in cov])
    rows = []
    for s, e in doc.items():
        o = e["oracle"]
        rows.append([s, f"{e['train_frames']} / {e['test_frames']}", _pe(e["mean_pose"], "median"),
                     _pe(e["mean_pose"], "mean"), _pe(o["nearest_position"], "median"),
                     _pe(o["nearest_orientation"], "median")]
                    + [_pct(v) for v in o["coverage"].values()])
    return _table(head, rows)


def euler_table(doc: dict) -> list[str]:
    head = ["scene", "ZYX spans (test): yaw / pitch / roll", "ZYX lock, train / test",
            "ZYX ±180° jumps, train / test", "ZYX lock margin", "best sequence",
            "its lock, train / test", "its jumps, train / test", "its lock margin"]
    rows = []
    for s, e in doc.items():
        seqs, best = e["euler"]["sequences"], e["euler"]["best_sequence"]
        z, b = seqs["ZYX"], seqs[best]
        spans = " / ".join(f"{a['circular_span']:.0f}°" for a in z["test"]["angles"].values())
        rows.append([s, spans, f"{_pct(z['train']['gimbal_share'])} / {_pct(z['test']['gimbal_share'])}",
                     f"{_pct(z['train']['wrap_share_any'])} / {_pct(z['test']['wrap_share_any'])}",
                     f"{z['lock_margin_deg']:.1f}°",
                     best, f"{_pct(b['train']['gimbal_share'])} / {_pct(b['test']['gimbal_share'])}",
                     f"{_pct(b['train']['wrap_share_any'])} / {_pct(b['test']['wrap_share_any'])}",
                     f"{b['lock_margin_deg']:.1f}°"])
    return _table(head, rows)


def exposure_table(doc: dict) -> list[str]:
    seqs = list(next(iter(doc.values()))["euler"]["sequences"])
    rows = [[s] + [f"{100 * e['euler']['sequences'][q]['exposure']:.1f}" for q in seqs]
            for s, e in doc.items()]
    return _table(["scene"] + seqs, rows)


def evidence_table(doc: dict) -> list[str]:
    hyps = [k for k in next(iter(doc.values()))["evidence"] if k != "quaternion_sign"]
    head = (["scene"] + [f"{h}: in front / depth / centre accel. / corr(step, turn)" for h in hyps]
            + ["largest component > 0", "w < 0", "sign flips"])
    rows = []
    for s, e in doc.items():
        ev = e["evidence"]
        sign = ev["quaternion_sign"]
        rows.append([s] + [f"{_pct(ev[h]['in_front_share'])} / {ev[h]['median_depth_m']:.2f} m / "
                           f"{ev[h]['median_accel_mm']:.1f} mm / {ev[h]['step_turn_corr']:+.2f}"
                           for h in hyps]
                    + [_pct(sign["largest_positive_share"]), str(sign["w_negative"]),
                       f"{sign['flips_within_sequences']} / {sign['pairs']}"])
    return _table(head, rows)


def markdown(doc: dict, command: str = "") -> str:
    g = next(iter(doc.values()))["euler"]["gimbal_deg"]
    out = ["# Real 7-Scenes baselines from poses alone (PoseNet's split files)", ""]
    if command:
        out += [f"Command: `{command}`", ""]
    out += [f"Assumed convention of the split files: {ASSUMPTION}", "",
            "## Mean pose and nearest training pose (errors on the test frames)", ""]
    out += baseline_table(doc)
    out += ["", "Nearest by position: the distance to the closest training camera and the angle "
            "to that camera; by orientation: the smallest angle and that camera's distance. "
            "Covered: a training pose within both thresholds.", "",
            f"## Euler labels (camera-to-world rotation; lock = middle angle within {g:g}° of "
            f"gimbal lock; jumps = consecutive pairs where an angle crosses ±180°; lock margin = "
            f"how close the middle angle comes to the lock, all frames)", ""]
    out += euler_table(doc)
    out += ["", "Exposure (lock share of all frames + jump share of all pairs, %) per intrinsic "
            "sequence (extrinsic and world-to-camera conventions repeat these, reversed):", ""]
    out += exposure_table(doc)
    out += ["", "## What the trajectories say about the convention", ""]
    out += evidence_table(doc)
    out += ["", "In front: frames whose optical axis has the point nearest to all axes ahead of "
            "the camera; depth: its median distance along the axis. Centre accel.: median "
            "|C[i+1] - 2 C[i] + C[i-1]| of the camera centres; corr(step, turn): correlation of "
            "the step length with the rotation between consecutive frames (a hand-held camera's "
            "centre moves smoothly and little when it turns). Sign: the largest-magnitude "
            "component is positive in every quaternion (Shepperd's method) while w < 0 in some."]
    return "\n".join(out) + "\n"


# The README's tables (tools/docs.py renders them from experiments/real_baselines/results.json,
# which `make baselines` writes): the same functions as runs/real_baselines.md and the terminal.
def _with_meta(lines: list[str], res: dict) -> str:
    from ..results import provenance_line
    return "\n".join(lines) + "\n\n" + provenance_line(res["meta"]) + "\n"


def baselines_md(res: dict) -> str:
    return _with_meta(baseline_table(res["scenes"]), res)


def euler_md(res: dict) -> str:
    return _with_meta(euler_table(res["scenes"]), res)


def exposure_md(res: dict) -> str:
    return _with_meta(exposure_table(res["scenes"]), res)


def evidence_md(res: dict) -> str:
    return _with_meta(evidence_table(res["scenes"]), res)
