"""The proxy study's tables and figure, from its ledger (experiments/proxy_study/results.json).

Per cell (scene x method x solver): the mean over seeds of the test median position and
orientation errors with the 95 % Student-t interval (:func:`.stats.t_interval`). A cell
whose seeds are not all there is reported as such (``2 of 3 seeds: 1 missing``), never averaged.
Per scene and solver, Euler − quaternion (and YZX − quaternion, each newer loss − quaternion, and
the learned-weighting Euler net − the fixed-weight one, :data:`AGAINST_OWN`): the paired t-test
over seeds (:func:`.stats.paired_t`; seed k of both methods shares its
initialisation and data order), *resolved* when p < 0.05. :func:`study_md` is the README block
(``tools/docs.py``), :func:`table1_md` the 1-seed Adam subset ``make table1-proxy`` shows.
"""
from __future__ import annotations

import statistics
from collections import Counter
from pathlib import Path

from .stats import paired_t, sign_test, t_interval
from .study import LOCK_SCENE, METHODS, SCENES, plan

FIGS = ("median_position_m", "median_orientation_deg")
PAPER_NAMES = {"chess": "Chess", "fire": "Fire", "heads": "Heads", "office": "Office",
               "pumpkin": "Pumpkin", "redkitchen": "RedKitchen", "stairs": "Stairs"}


def expected_cells(settings: dict):
    """Every cell of the full study these settings define (all scenes, methods, solvers and
    ``study_seeds`` seeds of the family)."""
    seeds = tuple(range(int(settings.get("study_seeds", 3))))
    return [c for _, cs in plan(SCENES, tuple(METHODS), tuple(settings.get("solvers_all",
                                                                           ("adam", "adagrad"))),
                                seeds, settings.get("family", "small")) for c in cs]


def groups(doc: dict) -> dict:
    """{(scene, method, solver): {"seeds": expected, "records": {seed: record}}} over the
    expected cells (a group with no record is there too, empty)."""
    recs = {r["key"]: r for r in doc.get("records", [])}
    out: dict = {}
    st = doc["meta"]["settings"]
    cells = expected_cells(st)
    known = {c.key for c in cells}
    seeds = tuple(range(int(st.get("study_seeds", 3))))
    for solver in sorted({r["solver"] for r in recs.values()} - set(st.get("solvers_all", ()))):
        cells += [c for _, cs in plan(SCENES, tuple(METHODS), (solver,), seeds,
                                      st.get("family", "small")) for c in cs if c.key not in known]
    for c in cells:
        g = out.setdefault((c.scene, c.method, c.solver), {"seeds": [], "records": {}})
        g["seeds"].append(c.seed)
        if c.key in recs:
            g["records"][c.seed] = recs[c.key]
    return out


# Besides every method − quaternion: learned weighting against the fixed w1 = w2 = 1 of the same
# Euler net, the test of the paper's claim that its loss needs no weighting tuned.
AGAINST_OWN = (("euler_learned", "euler"),)


def cell_stats(g: dict) -> dict | None:
    """{figure: t_interval} when every expected seed is there, else None (not averaged)."""
    if sorted(g["records"]) != sorted(g["seeds"]):
        return None
    return {f: t_interval([g["records"][s][f] for s in sorted(g["seeds"])]) for f in FIGS}


def missing_text(g: dict) -> str:
    have, want = len(g["records"]), len(g["seeds"])
    if not have:
        return "not yet run"
    gone = [str(s) for s in g["seeds"] if s not in g["records"]]
    return f"{have} of {want} seeds (seed{'s' if len(gone) > 1 else ''} {', '.join(gone)} missing)"


def difference(ga: dict, gb: dict) -> dict | None:
    """Paired t-tests of a − b over the seeds both have complete, per figure; None unless both
    groups are complete."""
    if cell_stats(ga) is None or cell_stats(gb) is None:
        return None
    seeds = sorted(ga["seeds"])
    return {f: paired_t([ga["records"][s][f] for s in seeds], [gb["records"][s][f] for s in seeds])
            for f in FIGS}


def _iv(st: dict, unit: str, nd: int) -> str:
    if st["n"] < 2:
        return f"{st['mean']:.{nd}f}{unit}"
    return f"{st['mean']:.{nd}f}{unit} [{st['lo']:.{nd}f}, {st['hi']:.{nd}f}]"


def _diff(t: dict, unit: str, nd: int) -> str:
    mark = "**resolved**" if t["resolved"] else "not resolved"
    return (f"{t['mean_diff']:+.{nd}f}{unit} [{t['lo']:+.{nd}f}, {t['hi']:+.{nd}f}], "
            f"p = {t['p']:.3f}, {mark}")


def _solvers(doc) -> list[str]:
    """The study's solvers, then any other solver a record names (e.g. ``adagrad-lr0.01``)."""
    out = list(doc["meta"]["settings"].get("solvers_all", ("adam", "adagrad")))
    return out + sorted({r["solver"] for r in doc.get("records", [])} - set(out))


def _cost(doc: dict) -> str:
    """", a cell's wall time median X s (a–b) over the last run's cells (N at a time)": what the
    ledger's records measured, for the cells of the command that wrote it last."""
    meta = doc["meta"]
    jobs = meta["settings"].get("jobs") or 1
    walls = sorted(r["wall_s"] for r in doc.get("records", []) if r.get("wall_s"))
    if not walls:
        return ""
    mid = statistics.median(walls)
    done = {r["key"] for r in doc.get("records", [])}
    left = sum(1 for c in expected_cells(meta["settings"]) if c.key not in done)
    return (f"; a cell's wall time (training and evaluation, one thread) median {mid:.0f} s, "
            f"{walls[0]:.0f}–{walls[-1]:.0f} s over the {len(walls)} records, at the load of "
            f"the runs that made them (the last ran {jobs} at a time, load "
            f"{(meta.get('load') or {}).get('start')} → {(meta.get('load') or {}).get('end')})"
            + (f"; at that median the {left} cells not yet run take ≈ "
               f"{left * mid / jobs / 3600:.1f} h, {jobs} at a time" if left else ""))


def _cpus(doc: dict) -> str:
    """"; cells by CPU: A (n), B (m)": a cell's figures depend on the CPU's float rounding too
    (:mod:`.study`), so the table says which CPUs made them."""
    by = Counter(r.get("cpu_model") or "CPU not recorded" for r in doc.get("records", []))
    return ("; cells by CPU: " + ", ".join(f"{k} ({v})" for k, v in sorted(by.items()))
            if by else "")


def study_md(doc: dict) -> str:
    """The README block: per solver, every cell's mean median errors over seeds with 95 %
    t-intervals (or what is missing), then every method − quaternion difference, paired."""
    st = doc["meta"]["settings"]
    gs = groups(doc)
    lines = [f"Settings: {st.get('iterations')} iterations a cell, 1 frame in {st.get('every')} "
             f"of PoseNet's split files, {st.get('study_seeds', 3)} seeds a cell, "
             f"family `{st.get('family')}`; {len(doc.get('records', []))} of "
             f"{len(expected_cells(st))} cells complete{_cost(doc)}{_cpus(doc)}. Mean over "
             f"seeds of the "
             f"test medians [95 % Student-t interval]; a cell with a seed missing is shown as "
             f"missing, not averaged.", ""]
    for solver in _solvers(doc):
        lines += [f"Solver `{solver}`:", "", "| scene | method | median position | "
                  "median orientation | seeds |", "|---|---|---|---|---|"]
        empty = []
        for (scene, method, sv), g in gs.items():
            if sv != solver:
                continue
            if not g["records"]:
                empty.append((method, scene))
                continue
            s = cell_stats(g)
            name = f"| {PAPER_NAMES[scene]} | {METHODS[method].label} |"
            if s is None:
                lines.append(f"{name} — | — | {missing_text(g)} |")
            else:
                lines.append(f"{name} {_iv(s[FIGS[0]], ' m', 3)} | {_iv(s[FIGS[1]], '°', 2)} | "
                             f"{s[FIGS[0]]['n']} |")
        if empty:
            by: dict = {}
            for method, scene in empty:
                by.setdefault(method, []).append(PAPER_NAMES[scene])
            lines += ["", f"Not yet run under `{solver}` (no seed of {len(empty)} cells): "
                          + "; ".join(f"{METHODS[m].label} ({len(v)} scenes)" if len(v) == 7
                                      else f"{METHODS[m].label} ({', '.join(v)})"
                                      for m, v in by.items()) + "."]
        lines.append("")
    lines += ["Differences to the quaternion net of the same scene and solver, paired over seeds "
              "(paired t-test, two-sided; resolved: p < 0.05, i.e. the 95 % interval of the "
              "paired differences excludes 0):", "",
              "| scene | solver | difference | Δ median position | Δ median orientation |",
              "|---|---|---|---|---|"]
    for (scene, method, solver), g in gs.items():
        if method == "quaternion":
            continue
        q = gs.get((scene, "quaternion", solver))
        if q is None or not g["records"]:       # a method not yet run: the line above says so
            continue
        d = difference(g, q)
        name = f"| {PAPER_NAMES[scene]} | {solver} | {METHODS[method].label} − quaternion |"
        if d is None:
            why = missing_text(g) if cell_stats(g) is None else "quaternion: " + missing_text(q)
            lines.append(f"{name} — | {why} |")
        else:
            lines.append(f"{name} {_diff(d[FIGS[0]], ' m', 3)} | {_diff(d[FIGS[1]], '°', 2)} |")
    # Office's gimbal-lock finding directly: the same net and renders, ZYX against YZX labels;
    # then learned against fixed weighting of the same representation
    pairs = [(LOCK_SCENE, "euler", "euler_yzx", solver) for solver in _solvers(doc)]
    pairs += [(scene, a, b, solver) for a, b in AGAINST_OWN for scene in SCENES
              for solver in _solvers(doc)]
    for scene, a, b, solver in pairs:
        ga, gb = gs.get((scene, a, solver)), gs.get((scene, b, solver))
        if not ga or not gb or not (ga["records"] and gb["records"]):
            continue
        d = difference(ga, gb)
        name = (f"| {PAPER_NAMES[scene]} | {solver} | {METHODS[a].label} − "
                f"{METHODS[b].label} |")
        lines.append(f"{name} {_diff(d[FIGS[0]], ' m', 3)} | {_diff(d[FIGS[1]], '°', 2)} |"
                     if d else f"{name} — | {missing_text(ga if cell_stats(ga) is None else gb)} |")
    return "\n".join(lines) + "\n"


def scene_differences(gs: dict, method: str, solver: str, base: str = "quaternion"
                      ) -> list[dict]:
    """Per scene where both ``method`` and ``base`` (the quaternion net) have records under
    ``solver``: the seeds both have, the mean over them of method − base per figure, and the
    paired test where both cells are complete (else None)."""
    out = []
    for scene in SCENES:
        a, q = gs.get((scene, method, solver)), gs.get((scene, base, solver))
        if not a or not q:
            continue
        seeds = sorted(set(a["records"]) & set(q["records"]))
        if not seeds:
            continue
        mean = {f: sum(a["records"][s][f] - q["records"][s][f] for s in seeds) / len(seeds)
                for f in FIGS}
        out.append({"scene": scene, "seeds": seeds, "mean": mean, "paired": difference(a, q)})
    return out


def _seed_text(rows) -> str:
    sets: dict = {}
    for r in rows:
        sets.setdefault(tuple(r["seeds"]), []).append(r["scene"])
    return "; ".join(f"seed{'s' if len(k) > 1 else ''} {', '.join(map(str, k))} in "
                     f"{len(v)} scene{'s' if len(v) > 1 else ''}" for k, v in sets.items())


def answers_md(doc: dict) -> str:
    """The study's two questions as counts over scenes, from the ledger: per solver and method,
    in how many scenes the method is worse than the quaternion net (or, for :data:`AGAINST_OWN`,
    its own fixed-weight net) in position and better in orientation (mean over the seeds both cells have), the sign test over scenes (scenes as
    the units; :func:`.stats.sign_test`), and how many scenes' paired tests over 3 seeds
    resolve it."""
    gs = groups(doc)
    lines = ["| solver | difference | scenes (seeds) | worse in position | "
             "better in orientation |", "|---|---|---|---|---|"]
    for solver in _solvers(doc):
        for method, base in ([(m, "quaternion") for m in METHODS if m != "quaternion"]
                             + list(AGAINST_OWN)):
            rows = scene_differences(gs, method, solver, base)
            if not rows:
                continue
            cells = []
            for f, sign, unit in ((FIGS[0], 1, " m"), (FIGS[1], -1, "°")):
                t = sign_test([sign * r["mean"][f] for r in rows])
                tested = [r for r in rows if r["paired"]]
                res = sum(1 for r in tested if r["paired"][f]["resolved"]
                          and sign * r["paired"][f]["mean_diff"] > 0)
                vals = [r["mean"][f] for r in rows]
                span = (f"Δ {min(vals):+.2f}{unit}" if len(vals) == 1 else
                        f"Δ {min(vals):+.2f} to {max(vals):+.2f}{unit}")
                cells.append(f"{t['positive']}/{len(rows)}, {span} (sign test p = {t['p']:.3f}"
                             + (f"; resolved in {res} of {len(tested)} with 3 seeds)" if tested
                                else "; no scene with 3 seeds)"))
            vs = "quaternion" if base == "quaternion" else METHODS[base].label
            lines.append(f"| {solver} | {METHODS[method].label} − {vs} | {len(rows)} "
                         f"({_seed_text(rows)}) | {cells[0]} | {cells[1]} |")
    if len(lines) == 2:
        return "No method has a record beside the quaternion net's yet.\n"
    return "\n".join(lines) + "\n"


def table1_md(doc: dict) -> str:
    """``make table1-proxy``'s table: seed 0, Adam, the paper's two losses beside the paper's
    Table 1 medians, and Office's YZX labels, from the same ledger (a cell not yet run says so)."""
    from ..table1 import load_paper

    paper = {r.leaf.lower(): r for r in load_paper().rows}
    recs = {r["key"]: r for r in doc.get("records", [])}
    lines = ["| scene | paper PoseNet | paper Euler | proxy quaternion (seed 0) | "
             "proxy Euler ZYX (seed 0) | Euler better ori. / worse pos.: paper | proxy |",
             "|---|---|---|---|---|---|---|"]

    def fmt(r):
        return f"{r['median_position_m']:.2f} m, {r['median_orientation_deg']:.1f}°" if r else \
            "not yet run"

    def pat(q, e):
        return (f"{'yes' if e[1] < q[1] else 'no'} / {'yes' if e[0] > q[0] else 'no'}")

    for scene in SCENES:
        q, e = recs.get(f"{scene}/quaternion/adam/s0"), recs.get(f"{scene}/euler/adam/s0")
        p = paper.get(scene)
        pq, pe = (p.number("posenet", "median"), p.number("euler", "median")) if p else (None,
                                                                                          None)
        proxy = pat(*[(r["median_position_m"], r["median_orientation_deg"]) for r in (q, e)]) \
            if q and e else "—"
        lines.append(f"| {PAPER_NAMES[scene]} | {pq[0]:.2f} m, {pq[1]:.1f}° | "
                     f"{pe[0]:.2f} m, {pe[1]:.1f}° | {fmt(q)} | {fmt(e)} | {pat(pq, pe)} | "
                     f"{proxy} |")
    y = recs.get("office/euler_yzx/adam/s0")
    lines += ["", f"Office with YZX labels (Euler net, seed 0): {fmt(y)}."]
    return "\n".join(lines) + "\n"


def plot(doc: dict, out) -> Path | None:
    """Per scene, each method − quaternion difference of the median orientation and position
    (mean over seeds with its paired 95 % interval where both cells are complete; a hollow
    marker, no interval, for the mean over the seeds both have otherwise), one panel per figure
    and solver; None when there is no difference to draw."""
    from ...plots import new_figure, save_figure

    gs = groups(doc)
    solvers = _solvers(doc)
    fig, axes = new_figure(2, len(solvers), size=(5.5 * len(solvers), 6.5))
    drawn = 0
    methods = [m for m in METHODS if m != "quaternion"]
    for j, solver in enumerate(solvers):
        for i, f in enumerate(FIGS):
            ax = axes[i][j]
            for k, m in enumerate(methods):
                xs, ys, lo, hi, px, py = [], [], [], [], [], []
                partial = {r["scene"]: r for r in scene_differences(gs, m, solver)}
                for n, scene in enumerate(SCENES):
                    a, q = gs.get((scene, m, solver)), gs.get((scene, "quaternion", solver))
                    d = difference(a, q) if a and q else None
                    x = n + 0.12 * (k - len(methods) / 2)
                    if d:
                        t = d[f]
                        xs.append(x)
                        ys.append(t["mean_diff"])
                        lo.append(t["mean_diff"] - t["lo"])
                        hi.append(t["hi"] - t["mean_diff"])
                    elif scene in partial:      # seeds missing: the mean of those both have
                        px.append(x)
                        py.append(partial[scene]["mean"][f])
                if xs:
                    line = ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o", ms=4, capsize=2,
                                       label=METHODS[m].label)
                    drawn += 1
                if px:
                    color = line[0].get_color() if xs else None
                    ax.plot(px, py, "o", ms=5, mfc="none", color=color,
                            label=f"{METHODS[m].label} (seeds missing: no interval)")
                    drawn += 1
            ax.axhline(0, color="k", lw=0.6)
            ax.set_xticks(range(len(SCENES)))
            ax.set_xticklabels([PAPER_NAMES[s] for s in SCENES], fontsize=8)
            unit = "m" if f.endswith("_m") else "°"
            ax.set_ylabel(f"Δ median {'position' if unit == 'm' else 'orientation'} ({unit}) "
                          f"vs quaternion")
            ax.set_title(f"{solver}: mean over seeds, paired 95 % interval", fontsize=9)
            if ax.get_legend_handles_labels()[0]:
                # headroom for the legend, so that no marker is drawn under it
                n = len(ax.get_legend_handles_labels()[0])
                lo, hi = ax.get_ylim()
                ax.set_ylim(lo, hi + (0.12 * ((n + 1) // 2) + 0.05) * (hi - lo))
                ax.legend(fontsize=7, loc="upper center", ncol=2)
    if not drawn:
        return None
    return save_figure(fig, out)


def records_md(doc: dict) -> str:
    """One row per record of a ledger (a probe's: no intervals, no averaging)."""
    lines = ["| scene | method | solver | seed | iterations | median position | "
             "median orientation | mean position | mean orientation |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in doc.get("records", []):
        lines.append(f"| {PAPER_NAMES[r['scene']]} | {METHODS[r['method']].label} | "
                     f"{r['solver']} (lr {r.get('base_lr', float('nan')):g}, wd "
                     f"{r.get('weight_decay', float('nan')):g}) | {r['seed']} | "
                     f"{r['iterations']} | {r['median_position_m']:.2f} m | "
                     f"{r['median_orientation_deg']:.1f}° | {r['mean_position_m']:.2f} m | "
                     f"{r['mean_orientation_deg']:.1f}° |")
    return "\n".join(lines) + "\n"
