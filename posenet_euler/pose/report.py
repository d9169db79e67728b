"""How a scene's rotations look as Euler labels: ranges, gimbal lock, jumps across the wrap.

Two things make an Euler label hard to regress and neither shows in the loss: frames near gimbal
lock (the first and third angles are then ill-defined and swing by large amounts for a small
rotation) and trajectories that cross the +-180 deg wrap (a smooth turn becomes a 360 deg jump of
the label). Both depend on the scene's world frame and the chosen convention, so they are measured
per scene and split from the poses alone, before any LMDB is built.
"""
from __future__ import annotations

import numpy as np

from .conventions import DEFAULT, EulerConvention

GIMBAL_DEG = 15.0


def _circular_span(a: np.ndarray, period: float) -> float:
    """Smallest arc holding every angle: the period minus the widest empty gap."""
    if a.size < 2:
        return 0.0
    s = np.sort(np.mod(a, period))
    gaps = np.diff(np.concatenate([s, s[:1] + period]))
    return float(period - gaps.max())


def _pairs_mask(n: int, sequences) -> np.ndarray:
    """Which consecutive pairs (i, i + 1) belong to one trajectory."""
    if sequences is None:
        return np.ones(max(n - 1, 0), dtype=bool)
    seq = np.asarray(sequences)
    if seq.shape != (n,):
        raise ValueError(f"pose_report: sequences must have one id per frame ({n}), got shape "
                         f"{seq.shape}")
    return seq[1:] == seq[:-1]


def gimbal_mask(middle: np.ndarray, convention: EulerConvention,
                gimbal_deg: float = GIMBAL_DEG) -> np.ndarray:
    """Frames whose middle angle is within ``gimbal_deg`` of the lock: |b| > 90 - g for
    Tait-Bryan, b < g or b > 180 - g for proper Euler sequences (b in [0, 180])."""
    b = np.asarray(middle, dtype=np.float64)
    if not convention.degrees:
        b = np.degrees(b)
    if convention.proper:
        return (b < gimbal_deg) | (b > 180.0 - gimbal_deg)
    return np.abs(b) > 90.0 - gimbal_deg


def report_from_angles(angles, convention: EulerConvention = DEFAULT,
                       gimbal_deg: float = GIMBAL_DEG, sequences=None) -> dict:
    """The report of label angles (N, 3) in trajectory order (see :func:`pose_report`)."""
    a = np.asarray(angles, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"pose_report: expected angles of shape (N, 3), got {a.shape}")
    n = a.shape[0]
    period = convention.period
    keep = _pairs_mask(n, sequences)
    pairs = int(keep.sum())
    jumps = np.abs(np.diff(a, axis=0)) > period / 2 if n > 1 else np.zeros((0, 3), bool)
    jumps = jumps[keep]
    lock = gimbal_mask(a[:, 1], convention, gimbal_deg) if n else np.zeros(0, bool)
    out_angles = {}
    for k, name in enumerate(convention.angle_names()):
        col = a[:, k]
        nj = int(jumps[:, k].sum())
        out_angles[name] = {
            "axis": convention.seq[k],
            "min": float(col.min()) if n else float("nan"),
            "max": float(col.max()) if n else float("nan"),
            "range": float(col.max() - col.min()) if n else float("nan"),
            "circular_span": _circular_span(col, period),
            "wrap_jumps": nj,
            "wrap_share": nj / pairs if pairs else 0.0,
        }
    nl = int(lock.sum())
    n_any = int(jumps.any(axis=1).sum()) if pairs else 0
    return {
        "convention": convention.to_dict(),
        "frames": n,
        "pairs": pairs,
        "gimbal_deg": float(gimbal_deg),
        "gimbal_frames": nl,
        "gimbal_share": nl / n if n else 0.0,
        "angles": out_angles,
        # pairs where any of the three angles jumps across the wrap
        "wrap_jumps_any": n_any,
        "wrap_share_any": n_any / pairs if pairs else 0.0,
    }


def pose_report(R_world_cam, convention: EulerConvention = DEFAULT,
                gimbal_deg: float = GIMBAL_DEG, sequences=None) -> dict:
    """Report on camera-to-world rotations (N, 3, 3) in trajectory order under ``convention``.

    Per angle (keyed by :meth:`EulerConvention.angle_names`): min, max, range (max - min),
    circular_span (the smallest arc holding every value: a large range with a small span means the
    values straddle the wrap), and the share of consecutive frame pairs whose naive difference
    exceeds half a turn, i.e. that jump across the wrap. ``gimbal_share``: frames whose middle
    angle is within ``gimbal_deg`` of the lock. ``sequences`` (one id per frame) drops the pairs
    that join two trajectories.
    """
    R = np.asarray(R_world_cam, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"pose_report: expected rotations of shape (N, 3, 3), got {R.shape}")
    angles = convention.label_from_matrix(R) if len(R) else np.zeros((0, 3))
    return report_from_angles(angles, convention, gimbal_deg, sequences)


def report_for_poses(poses: dict, convention: EulerConvention = DEFAULT,
                     gimbal_deg: float = GIMBAL_DEG, sequences: dict | None = None) -> dict:
    """{split: report} for {split: (N, 4, 4) T_world_cam (or (N, 3, 3) rotations)}; ``sequences``
    maps a split to its per-frame trajectory ids."""
    out = {}
    for split, T in poses.items():
        T = np.asarray(T, dtype=np.float64)
        R = T[..., :3, :3] if T.shape[-2:] == (4, 4) else T
        seq = None if sequences is None else sequences.get(split)
        out[split] = pose_report(R, convention, gimbal_deg, seq)
    return out


def _lock_text(conv: EulerConvention, middle: str, g: float) -> str:
    if conv.proper:
        return f"{middle} within {g:g} of 0 or 180"
    return f"|{middle}| > {90 - g:g}"


def format_report(report: dict, title: str | None = None) -> list[str]:
    """A few printable lines of one report."""
    conv = EulerConvention.from_dict(report["convention"], where="report")
    names = list(report["angles"])
    unit = "deg" if conv.degrees else "rad"
    head = f"{title}: " if title else ""
    lines = [f"{head}{report['frames']} frames, Euler {conv.describe()}"]
    width = max(len(n) for n in names)
    for name, st in report["angles"].items():
        lines.append(
            f"  {name:<{width}}  min {st['min']:8.2f}  max {st['max']:8.2f}  range "
            f"{st['range']:7.2f}  circular span {st['circular_span']:7.2f} {unit}  wrap jumps "
            f"{st['wrap_jumps']}/{report['pairs']} ({100 * st['wrap_share']:.2f}%)")
    lines.append(f"  gimbal lock ({_lock_text(conv, names[1], report['gimbal_deg'])} deg): "
                 f"{report['gimbal_frames']}/{report['frames']} frames "
                 f"({100 * report['gimbal_share']:.2f}%)")
    return lines


def histogram_edges(values, domain=(-180.0, 180.0), bins_deg: float = 5.0) -> np.ndarray:
    """Bin edges (degrees) spanning ``values`` plus one bin each side, within ``domain``: at
    least 20 bins, none wider than ``bins_deg``."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else domain
    width = max(min(bins_deg, (hi - lo) / 20.0), 1e-3)
    lo, hi = max(domain[0], lo - width), min(domain[1], hi + width)
    return np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / width)) + 1))


def plot_histograms(angles, path, convention: EulerConvention = DEFAULT,
                    title: str | None = None, bins_deg: float = 5.0):
    """PNG histogram of the three label angles, one panel each; ``angles`` is (N, 3) or
    {label: (N, 3)} (e.g. per split, drawn over each other). Each panel spans the data's range
    (within the angle's domain), in at least 20 bins of at most ``bins_deg``. Written atomically."""
    from ..plots import new_figure, save_figure

    sets = angles if isinstance(angles, dict) else {None: angles}
    names = convention.angle_names()
    fig, axes = new_figure(1, 3, size=(12.0, 3.6))
    scale = 1.0 if convention.degrees else np.pi / 180.0
    middle = (0.0, 180.0) if convention.proper else (-90.0, 90.0)
    for k, ax in enumerate(axes[0]):
        dom_lo, dom_hi = middle if k == 1 else (-180.0, 180.0)
        vals = np.concatenate([np.asarray(a, np.float64).reshape(-1, 3)[:, k]
                               for a in sets.values()]) / scale
        edges = histogram_edges(vals, (dom_lo, dom_hi), bins_deg) * scale
        lo, hi = edges[0] / scale, edges[-1] / scale
        for label, a in sets.items():
            a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
            ax.hist(a[:, k], bins=edges, alpha=0.6 if len(sets) > 1 else 0.9, label=label)
        ax.set_xlim(lo * scale, hi * scale)
        ax.set_xlabel(f"{names[k]} ({convention.seq[k]}) [{'deg' if convention.degrees else 'rad'}]")
        ax.set_ylabel("frames")
        if len(sets) > 1:
            ax.legend(fontsize=8, loc="upper right")
    fig.suptitle(title or f"Euler labels: {convention.describe()}", fontsize=9)
    return save_figure(fig, path)
