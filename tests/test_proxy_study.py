"""The proxy study's bookkeeping: the order of its cells, the ledger and resume (with a fake
trainer), refusing a ledger of other settings, a missing seed reported and not averaged, the
paired differences, the solver and data-order edits of a cell, and the command on a tiny split."""
from __future__ import annotations

import json

import pytest

from posenet_euler.errors import ConfigError, UsageError
from posenet_euler.paper.proxy import study as st
from posenet_euler.paper.proxy import study_report as rep
from posenet_euler.results import Provenance, read_results

SETTINGS = {"family": "small", "every": 2, "iterations": 10, "beta": 500.0,
            "render_size": [85, 64], "study_seeds": 3, "solvers_all": ["adam", "adagrad"]}


class Fake:
    """A trainer whose errors are a function of the cell: Euler 0.2 m worse, 1° better."""

    def __init__(self):
        self.calls = []

    def __call__(self, cell):
        self.calls.append(cell.key)
        e = cell.method.startswith("euler")
        return {"median_position_m": 0.5 + 0.2 * e + 0.01 * cell.seed,
                "median_orientation_deg": 7.0 - 1.0 * e + 0.1 * cell.seed * (1 + e),
                "mean_position_m": 0.6, "mean_orientation_deg": 8.0, "iterations": 10,
                "solver_type": "Adam", "base_lr": 0.002, "weight_decay": 1e-4}


def test_plan_puts_office_first_and_seed_0_of_every_cell_first():
    stages = st.plan()
    names = [n for n, _ in stages]
    assert names == ["office, adam", "other scenes, adam", "all scenes, adagrad-lr0.01",
                     "newer losses, adam", "newer losses, adagrad-lr0.01"]
    office = [c.key for c in stages[0][1]]
    assert office[:3] == ["office/euler/adam/s0", "office/euler_yzx/adam/s0",
                          "office/quaternion/adam/s0"] and len(office) == 9
    other = stages[1][1]
    assert {c.scene for c in other} == set(st.SCENES) - {"office"}
    assert [c.seed for c in other[:12]] == [0] * 12 and "euler_yzx" not in {c.method for c in other}
    cells = [c for _, cs in stages for c in cs]
    assert len(cells) == len({c.key for c in cells}) == 2 * (7 * 2 + 1 + 7 * 3) * 3
    paper = [c for _, cs in st.plan(solvers=("adagrad",), family="paper") for c in cs]
    assert {c.method for c in paper} == {"euler", "euler_yzx", "quaternion"}
    with pytest.raises(UsageError, match="unknown method 'eulr'"):
        st.plan(methods=("eulr",))


def test_run_study_writes_the_ledger_and_resume_skips_complete_cells(tmp_path):
    ledger = tmp_path / "results.json"
    stages = st.plan(scenes=("office", "heads"), methods=("euler", "quaternion"),
                     solvers=("adam",), seeds=(0, 1))
    prov = Provenance(["posenet-euler", "proxy-study", "DIR"], SETTINGS)
    fake = Fake()
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=fake,
                 stop_after=3)
    assert fake.calls == ["office/euler/adam/s0", "office/quaternion/adam/s0",
                          "office/euler/adam/s1"]
    doc = read_results(ledger)                    # the meta block is there
    assert doc["meta"]["settings"] == SETTINGS and len(doc["records"]) == 3
    rec = doc["records"][0]
    assert {"scene", "method", "solver", "seed", "median_position_m", "mean_orientation_deg",
            "iterations", "wall_s"} <= set(rec)
    fake2 = Fake()
    prepared = []
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=fake2,
                 prepare=prepared.append)
    assert fake2.calls == ["office/quaternion/adam/s1", "heads/euler/adam/s0",
                           "heads/quaternion/adam/s0", "heads/euler/adam/s1",
                           "heads/quaternion/adam/s1"]
    assert prepared == ["office", "heads"]
    fake3 = Fake()
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=fake3)
    assert fake3.calls == [] and len(read_results(ledger)["records"]) == 8


def test_a_second_study_on_one_ledger_is_refused_and_loses_nothing(tmp_path):
    """table1-proxy and proxy-study write one ledger; a second writer would rewrite it from its
    own records. The holder is another process (one process may re-enter its own lock)."""
    import subprocess
    import sys

    from posenet_euler.errors import SolverError

    ledger = tmp_path / "results.json"
    stages = st.plan(scenes=("heads",), methods=("euler",), solvers=("adam",), seeds=(0,))
    prov = Provenance(["posenet-euler", "proxy-study", "DIR"], SETTINGS)
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=Fake())
    before = ledger.read_bytes()
    code = ("import sys, time; from posenet_euler.solver import lock; "
            f"lock.acquire_ledger({str(ledger)!r}); print('held', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        more = st.plan(scenes=("heads",), methods=("euler",), solvers=("adam",), seeds=(0, 1))
        fake = Fake()
        with pytest.raises(SolverError) as exc:
            st.run_study(more, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=fake)
    finally:
        p.kill()
        p.wait()
    msg = str(exc.value)
    assert msg.startswith(f"ledger '{ledger}' is in use by process {p.pid} (")
    assert "Two studies on one ledger would lose each other's cells" in msg
    assert fake.calls == [] and ledger.read_bytes() == before
    fake = Fake()          # the holder gone (SIGKILL): its lock is stale, the study runs
    st.run_study(more, ledger=ledger, settings=SETTINGS, provenance=prov, trainer=fake)
    assert fake.calls == ["heads/euler/adam/s1"] and not (tmp_path / "results.json.lock").exists()


def test_a_ledger_of_other_settings_is_refused(tmp_path):
    ledger = tmp_path / "results.json"
    stages = st.plan(scenes=("heads",), methods=("euler",), solvers=("adam",), seeds=(0,))
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=Provenance([], SETTINGS),
                 trainer=Fake())
    other = {**SETTINGS, "iterations": 20}
    with pytest.raises(ConfigError, match="iterations 10 there, 20 here"):
        st.run_study(stages, ledger=ledger, settings=other, provenance=Provenance([], other),
                     trainer=Fake())


def _doc(tmp_path, seeds_of):
    """A ledger with Office's euler and quaternion Adam cells at the given seeds."""
    ledger = tmp_path / "results.json"
    fake = Fake()
    for method, seeds in seeds_of.items():
        stages = st.plan(scenes=("office",), methods=(method,), solvers=("adam",), seeds=seeds)
        st.run_study(stages, ledger=ledger, settings=SETTINGS,
                     provenance=Provenance([], SETTINGS), trainer=fake)
    return read_results(ledger)


def test_a_missing_seed_is_reported_not_averaged(tmp_path):
    doc = _doc(tmp_path, {"euler": (0, 1), "quaternion": (0, 1, 2)})
    g = rep.groups(doc)
    assert rep.cell_stats(g[("office", "euler", "adam")]) is None
    assert rep.missing_text(g[("office", "euler", "adam")]) == "2 of 3 seeds (seed 2 missing)"
    assert rep.difference(g[("office", "euler", "adam")], g[("office", "quaternion", "adam")]) \
        is None
    md = rep.study_md(doc)
    assert "| Office | Euler ZYX | — | — | 2 of 3 seeds (seed 2 missing) |" in md
    assert "0.710" not in md                        # the mean of the two seeds is never shown
    q = rep.cell_stats(g[("office", "quaternion", "adam")])
    assert q["median_position_m"]["mean"] == pytest.approx(0.51)
    assert "| Office | quaternion β 500 | 0.510 m [" in md
    assert "| Chess | Euler ZYX |" not in md                  # no seed: listed as not run
    assert "Euler ZYX (Chess, Fire, Heads, Pumpkin, RedKitchen, Stairs)" in md
    assert "6-D (Gram–Schmidt) (7 scenes)" in md
    assert "| Office | adam | Euler ZYX − quaternion | — | 2 of 3 seeds (seed 2 missing) |" in md
    assert "| Office | adam | 6-D (Gram–Schmidt) − quaternion |" not in md   # not run: no row
    # the figure draws the two seeds' mean without an interval (hollow), not nothing
    assert rep.plot(doc, tmp_path / "partial.png").stat().st_size > 1000


def test_complete_cells_get_paired_differences(tmp_path):
    doc = _doc(tmp_path, {"euler": (0, 1, 2), "quaternion": (0, 1, 2)})
    g = rep.groups(doc)
    d = rep.difference(g[("office", "euler", "adam")], g[("office", "quaternion", "adam")])
    # position: +0.2 m every seed (constant, resolved); orientation: -1.0, -0.9, -0.8
    assert d["median_position_m"]["mean_diff"] == pytest.approx(0.2)
    assert d["median_position_m"]["resolved"]
    assert d["median_orientation_deg"]["mean_diff"] == pytest.approx(-0.9)
    assert d["median_orientation_deg"]["resolved"]
    md = rep.study_md(doc)
    assert "| Office | adam | Euler ZYX − quaternion | +0.200 m [+0.200, +0.200], p = 0.000, " \
           "**resolved** |" in md
    t1 = rep.table1_md(doc)
    assert "| Office | 0.48 m, 3.8° | 0.74 m, 9.9° | 0.50 m, 7.0° | 0.70 m, 6.0° | no / yes | " \
           "yes / yes |" in t1                     # the paper's Table 1 medians beside
    assert "| Chess | 0.32 m, 8.1° | 0.56 m, 5.8° | not yet run | not yet run | yes / yes | — |" in t1
    assert rep.plot(doc, tmp_path / "f.png").stat().st_size > 1000
    rows = rep.records_md(doc)
    assert "| Office | Euler ZYX | adam (lr 0.002, wd 0.0001) | 2 | 10 | 0.72 m | 6.4° |" in rows


def test_office_zyx_against_yzx_is_tested_directly(tmp_path):
    doc = _doc(tmp_path, {"euler": (0, 1, 2), "euler_yzx": (0, 1, 2), "quaternion": (0, 1)})
    md = rep.study_md(doc)
    assert ("| Office | adam | Euler ZYX − Euler YZX | +0.000 m [+0.000, +0.000], p = 1.000, not "
            "resolved | +0.00° [+0.00, +0.00], p = 1.000, not resolved |") in md
    doc = _doc(tmp_path / "b", {"euler": (0, 1), "euler_yzx": (0, 1, 2)}) \
        if (tmp_path / "b").mkdir() is None else None
    assert "| Office | adam | Euler ZYX − Euler YZX | — | 2 of 3 seeds (seed 2 missing) |" in \
        rep.study_md(doc)


def test_answers_count_scenes_with_a_sign_test_and_the_resolved_ones(tmp_path):
    """Office at 3 seeds, Heads and Chess at seed 0 only: the counts use the seeds both cells
    have (stated per scene), the paired tests only where 3 seeds are complete."""
    ledger = tmp_path / "results.json"
    fake = Fake()
    for scenes, seeds in ((("office",), (0, 1, 2)), (("heads", "chess"), (0,))):
        stages = st.plan(scenes=scenes, methods=("euler", "quaternion"), solvers=("adam",),
                         seeds=seeds)
        st.run_study(stages, ledger=ledger, settings=SETTINGS,
                     provenance=Provenance([], SETTINGS), trainer=fake)
    doc = read_results(ledger)
    rows = rep.scene_differences(rep.groups(doc), "euler", "adam")
    assert [(r["scene"], r["seeds"]) for r in rows] == [("chess", [0]), ("heads", [0]),
                                                         ("office", [0, 1, 2])]
    assert rows[2]["mean"]["median_orientation_deg"] == pytest.approx(-0.9)
    assert rows[0]["paired"] is None and rows[2]["paired"] is not None
    md = rep.answers_md(doc)
    assert ("| adam | Euler ZYX − quaternion | 3 (seed 0 in 2 scenes; seeds 0, 1, 2 in 1 scene) "
            "| 3/3, Δ +0.20 to +0.20 m (sign test p = 0.250; resolved in 1 of 1 with 3 seeds) | "
            "3/3, Δ -1.00 to -0.90° (sign test p = 0.250; resolved in 1 of 1 with 3 seeds) |") in md
    empty = _doc(tmp_path / "e", {"quaternion": (0,)}) if (tmp_path / "e").mkdir() is None else 0
    assert rep.answers_md(empty) == "No method has a record beside the quaternion net's yet.\n"


def test_adagrad_solver_and_seeded_data_order(tmp_path):
    from posenet_euler.caffe.io import read_net_param, read_solver_param
    from posenet_euler.paper.experiment import model_spec
    from posenet_euler.paper.proxy.train import adagrad_solver, seed_data_order

    sp = read_solver_param(model_spec("posenet_euler_small").solver)
    adagrad_solver(sp)
    assert (sp.type, sp.lr_policy, sp.weight_decay) == ("AdaGrad", "step", 0.5)
    assert sp.base_lr == pytest.approx(1e-3)
    assert not sp.HasField("momentum") and not len(sp.stepvalue) and sp.gamma == 1.0
    adagrad_solver(sp, lr=0.01, wd=1e-4)
    assert (sp.base_lr, sp.weight_decay) == (pytest.approx(0.01), pytest.approx(1e-4))
    tv = tmp_path / "train_val.prototxt"
    tv.write_text(model_spec("posenet_euler_small").train_val.read_text())
    seed_data_order(tv, 123)
    skips = [(lp.include[0].phase, lp.data_param.rand_skip)
             for lp in read_net_param(tv).layer if lp.type == "Data"]
    assert skips == [(0, 123), (1, 0)]


def test_two_jobs_run_every_cell_once_and_resume(tmp_path):
    ledger = tmp_path / "results.json"
    stages = st.plan(scenes=("office", "heads"), methods=("euler", "quaternion"),
                     solvers=("adam",), seeds=(0,))
    fake = Fake()
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=Provenance([], SETTINGS),
                 trainer=fake, jobs=2, stop_after=3)
    assert sorted(fake.calls) == sorted(["office/euler/adam/s0", "office/quaternion/adam/s0",
                                         "heads/euler/adam/s0"])
    fake2 = Fake()
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=Provenance([], SETTINGS),
                 trainer=fake2, jobs=2)
    assert fake2.calls == ["heads/quaternion/adam/s0"]
    assert len(read_results(ledger)["records"]) == 4


def test_forward_macs_closed_form_and_gpu_estimate(tmp_path):
    from posenet_euler.paper.proxy.paper_nets import forward_macs, gpu_estimate

    p = tmp_path / "net.prototxt"
    p.write_text('layer { name: "in" type: "Input" top: "data" input_param { shape { dim: 1 '
                 'dim: 3 dim: 8 dim: 8 } } }\n'
                 'layer { name: "c" type: "Convolution" bottom: "data" top: "c" '
                 'convolution_param { num_output: 4 kernel_size: 3 pad: 1 } }\n'
                 'layer { name: "f" type: "InnerProduct" bottom: "c" top: "f" '
                 'inner_product_param { num_output: 5 } }\n')
    r = forward_macs(p)
    assert r["by_type"] == {"Convolution": 4 * 3 * 9 * 8 * 8, "InnerProduct": 4 * 8 * 8 * 5}
    g = gpu_estimate(1e9, batch=10, iterations=100, cells=2, tflops=1.0)
    assert g["flop_per_iteration"] == 6e10 and g["s_per_iteration"] == pytest.approx(0.06)
    assert g["hours"] == pytest.approx(2 * 100 * 0.06 / 3600)


def test_solver_variants_name_their_adagrad_settings():
    assert st.solver_overrides("adam") == {} and st.solver_overrides("adagrad") == {}
    assert st.solver_overrides("adagrad-lr0.01") == {"lr": 0.01}
    assert st.solver_overrides("adagrad-lr0.01-wd1e-4") == {"lr": 0.01, "wd": 1e-4}
    with pytest.raises(UsageError, match="unknown solver 'sgd'"):
        st.solver_overrides("sgd")
    cells = [c for _, cs in st.plan(scenes=("heads",), methods=("euler",),
                                    solvers=("adam", "adagrad-lr0.01"), seeds=(0,)) for c in cs]
    assert [c.key for c in cells] == ["heads/euler/adam/s0", "heads/euler/adagrad-lr0.01/s0"]


def test_report_renders_the_ledger_and_the_loss_curves(tmp_path, capsys):
    from posenet_euler.cli import main

    run = tmp_path / "run"
    run.mkdir()
    (run / "train.log").write_text("".join(
        f"I1221 15:00:00.000000 1 base.py:287] Iteration {i} (1 iter/s, 20s/20 iters), "
        f"loss = {100 / (1 + i)}\n" for i in range(0, 200, 20)))

    class WithRun(Fake):
        def __call__(self, cell):
            return {**super().__call__(cell), "run": str(run)}

    ledger = tmp_path / "study" / "results.json"
    stages = st.plan(scenes=("heads",), methods=("euler",), solvers=("adam",), seeds=(0,))
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=Provenance([], SETTINGS),
                 trainer=WithRun())
    png = tmp_path / "figs" / "loss.png"
    assert main(["proxy-study", "DIR", "--out", str(ledger), "--report", "--loss-curves",
                 str(png), "--with", str(ledger)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {png}" in out and png.stat().st_size > 1000
    assert "| Heads | Euler ZYX | — | — | 1 of 3 seeds (seeds 1, 2 missing) |" in out
    assert (tmp_path / "study" / "table.md").read_text() in out


def test_the_settings_line_states_measured_cell_times_and_the_time_left(tmp_path):
    doc = _doc(tmp_path, {"euler": (0, 1, 2), "quaternion": (0, 1, 2)})
    for r, wall in zip(doc["records"], (200, 300, 300, 300, 400, 900)):
        r["wall_s"] = wall
    doc["meta"]["settings"]["jobs"] = 2
    left = len(rep.expected_cells(doc["meta"]["settings"])) - 6
    md = rep.study_md(doc)
    assert "median 300 s, 200–900 s over the 6 records" in md
    assert f"; at that median the {left} cells not yet run take ≈ {left * 300 / 2 / 3600:.1f} h, " \
           "2 at a time; cells by CPU: " in md


def test_every_record_names_its_cpu_and_the_table_counts_them(tmp_path):
    from posenet_euler.results import machine

    doc = _doc(tmp_path, {"euler": (0, 1), "quaternion": (0,)})
    cpu = machine().get("cpu_model")
    assert {r["cpu_model"] for r in doc["records"]} == {cpu}
    doc["records"][0].pop("cpu_model")
    assert f"; cells by CPU: CPU not recorded (1), {cpu} (2)." in rep.study_md(doc) or \
        f"; cells by CPU: {cpu} (2), CPU not recorded (1)." in rep.study_md(doc)


def test_learned_weighting_is_also_tested_against_its_own_fixed_weights(tmp_path):
    """Euler, learned weighting − Euler ZYX (w1 = w2 = 1), paired over seeds: the test of the
    paper's claim that its loss needs no weighting tuned, beside the − quaternion rows."""
    class Learned(Fake):
        def __call__(self, cell):
            r = super().__call__(cell)
            if cell.method.endswith("_learned"):       # 0.1 m better, 0.5° + 0.1°·seed worse
                r["median_position_m"] -= 0.1
                r["median_orientation_deg"] += 0.5 + 0.1 * cell.seed
            return r
    ledger = tmp_path / "results.json"
    stages = st.plan(scenes=("office",), methods=("euler", "quaternion", "euler_learned"),
                     solvers=("adam",), seeds=(0, 1, 2))
    st.run_study(stages, ledger=ledger, settings=SETTINGS, provenance=Provenance([], SETTINGS),
                 trainer=Learned())
    doc = read_results(ledger)
    md = rep.study_md(doc)
    assert ("| Office | adam | Euler ZYX, learned weighting − Euler ZYX | -0.100 m [-0.100, -0.100]"
            ", p = 0.000, **resolved** | +0.60° [+0.35, +0.85], p = 0.009, **resolved** |") in md
    assert "| Office | adam | Euler ZYX, learned weighting − quaternion |" in md
    ans = rep.answers_md(doc)
    assert ("| adam | Euler ZYX, learned weighting − Euler ZYX | 1 (seeds 0, 1, 2 in 1 scene) | "
            "0/1, Δ -0.10 m (sign test p = 1.000; resolved in 0 of 1 with 3 seeds) | "
            "0/1, Δ +0.60° (sign test p = 1.000; resolved in 0 of 1 with 3 seeds) |") in ans
