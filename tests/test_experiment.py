"""The experiment driver: run / baseline / demo / sweep / predict on a tiny 7-Scenes-layout scene."""
import json
import os
import shlex
import signal

import numpy as np
import pytest

from posenet_euler.paper import experiment
from posenet_euler.paper.baseline import mean_pose_baseline, mean_quaternion
from posenet_euler.cli import main
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.pose.metrics import summarize_errors
from reliability_utils import signal_when


@pytest.fixture()
def tiny(tmp_path, monkeypatch):
    data, runs = tmp_path / "data", tmp_path / "runs"
    make_7scenes(data / "7scenes" / "synthetic", train=((1, 8), (2, 8)), test=((3, 5),),
                 size=(96, 72))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    return data, runs


def _small(tiny, model="posenet_euler_small", *extra):
    data, runs = tiny
    argv = ["run", "synthetic", "--model", model, "--data", str(data), "--runs", str(runs),
            "--iterations", "3", "--workers", "1", *extra]
    assert main(argv) == 0
    return runs / "synthetic" / (model + ("-" + extra[-1] if "--tag" in extra else ""))


def test_run_trains_evaluates_and_records(tiny):
    folder = _small(tiny)
    info = json.loads((folder / "run.json").read_text())
    assert info["model"] == "posenet_euler_small" and info["max_iter"] == 3
    assert info["lmdb"].endswith("synthetic_85x64")
    log_text = (folder / "train.log").read_text()
    assert "Iteration 0, lr = 0.002" in log_text and "Optimization Done." in log_text
    assert (folder / "snapshots" / "posenet_euler_small_iter_3.caffemodel").is_file()
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["frames"] == 5
    # The resolved solver points into the run folder, the net at the scene's LMDB.
    assert str(folder) in (folder / "solver.prototxt").read_text()
    assert "synthetic_85x64/train_lmdb" in (folder / "train_val.prototxt").read_text()


def test_run_passes_fast_paths_to_train(tiny):
    folder = _small(tiny, "posenet_euler_small", "--channels-last", "--amp", "bf16",
                    "--tag", "fast")
    log_text = (folder / "train.log").read_text()
    assert "channels_last memory format" in log_text and "amp bf16 autocast" in log_text
    assert "Optimization Done." in log_text
    plain = (_small(tiny, "posenet_euler_small", "--tag", "plain") / "train.log").read_text()
    assert "Fast paths: none" in plain and "channels_last" not in plain


def _logged_losses(log_text):
    """(iteration, loss) of Caffe's display lines, in order."""
    import re
    return [(int(i), float(v)) for i, v in
            re.findall(r"\] Iteration (\d+)(?: \([^)]*\))?, loss = ([-+0-9.eE]+)", log_text)]


@pytest.mark.parametrize("model", ["posenet_euler_small", "posenet_quaternion_small"])
def test_a_few_solver_steps_lower_the_small_nets_loss(tiny, model):
    folder = _small(tiny, model, "--iterations", "40", "--tag", "steps")
    losses = _logged_losses((folder / "train.log").read_text())
    assert losses[0][0] == 0 and losses[-1][0] == 40, losses
    assert losses[-1][1] < 0.5 * losses[0][1], losses


def test_quaternion_run_with_beta(tiny):
    folder = _small(tiny, "posenet_quaternion_small", "--beta", "10", "--tag", "b10")
    net = (folder / "train_val.prototxt").read_text()
    assert "loss_weight: 10" in net and "loss_weight: 3" in net   # β and 0.3·β
    assert json.loads((folder / "run.json").read_text())["orientation_weight"] == 10
    assert json.loads((folder / "summary.json").read_text())["label_layout"] == "quaternion"


def test_mean_pose_baseline_matches_direct_computation(tiny):
    data, runs = tiny
    spec = experiment.model_spec("posenet_euler_small")
    db = experiment.ensure_lmdb("synthetic", spec, data, workers=1)
    s = mean_pose_baseline(db, runs / "b")
    from posenet_euler.paper.baseline import poses_of, read_labels
    from posenet_euler.data.manifest import Manifest
    manifest = Manifest.read(db)
    tp, tq = poses_of(read_labels(db / "train_lmdb"), "euler", manifest)
    sp, sq = poses_of(read_labels(db / "test_lmdb"), "euler", manifest)
    from posenet_euler.pose import geometry
    want = summarize_errors(np.linalg.norm(sp - tp.mean(0), axis=1),
                            geometry.orientation_error_deg(np.broadcast_to(mean_quaternion(tq), sq.shape), sq))
    for k in ("median_position_m", "mean_position_m", "median_orientation_deg", "mean_orientation_deg"):
        assert s[k] == pytest.approx(want[k], rel=1e-9)
    assert json.loads((runs / "b" / "summary.json").read_text())["frames"] == 5


def test_mean_quaternion_ignores_sign_and_recovers_rotation():
    from posenet_euler.pose import geometry
    q = geometry.euler_to_quat(np.array([30.0, 10.0, -5.0]))
    jitter = geometry.euler_to_quat(np.array([[31, 10, -5], [29, 10, -5], [30, 11, -5], [30, 9, -5.0]]))
    qs = np.vstack([jitter[:2], -jitter[2:]])
    assert geometry.orientation_error_deg(mean_quaternion(qs), q) < 0.1


def test_demo_prints_both_losses_and_the_baseline(tiny, capsys):
    data, runs = tiny
    assert main(["demo", "--data", str(data), "--runs", str(runs), "--iterations", "2",
                 "--workers", "1", "--beta", "7"]) == 0
    out = capsys.readouterr().out
    assert "Euler loss" in out and "PoseNet quaternion loss" in out and "mean training pose" in out
    for model in ("posenet_euler_small", "posenet_quaternion_small", "mean_pose_baseline"):
        assert (runs / "synthetic" / model / "summary.json").is_file()
    # --beta reaches the quaternion net only; the Euler net keeps w2 = 1
    q = json.loads((runs / "synthetic" / "posenet_quaternion_small" / "run.json").read_text())
    e = json.loads((runs / "synthetic" / "posenet_euler_small" / "run.json").read_text())
    assert q["orientation_weight"] == 7.0 and e["orientation_weight"] is None
    net = (runs / "synthetic" / "posenet_quaternion_small" / "train_val.prototxt").read_text()
    assert "loss_weight: 7" in net and "loss_weight: 2.1" in net
    assert (runs / "synthetic" / "demo.md").read_text().count("\n") == 5


def test_sweep_writes_table_json_and_plot(tiny):
    data, runs = tiny
    assert main(["sweep", "synthetic", "--data", str(data), "--runs", str(runs), "--iterations", "1",
                 "--betas", "1,10", "--w2", "1", "--workers", "1",
                 "--results", str(runs / "sweep_results.json")]) == 0
    res = json.loads((runs / "synthetic" / "sweep.json").read_text())
    from posenet_euler.paper.sweep import sweep_md
    from posenet_euler.results import read_results
    kept = read_results(runs / "sweep_results.json")
    assert kept["runs"] == res and kept["meta"]["command"][:3] == ["posenet-euler", "sweep", "synthetic"]
    assert sweep_md(kept).startswith((runs / "synthetic" / "sweep.md").read_text())
    assert [(r["weight"], r["value"]) for r in res] == [
        ("beta", 1.0), ("beta", 10.0), ("w2", 1.0), ("Euler sequence YXZ", 1.0),
        ("EulerLoss (wrapped)", 1.0)]
    yxz = json.loads((runs / "synthetic" / "posenet_euler_small-seqYXZ" / "summary.json").read_text())
    assert yxz["euler_convention"]["euler_seq"] == "YXZ"
    net = (runs / "synthetic" / "posenet_euler_small-eulerloss" / "train_val.prototxt").read_text()
    assert net.count('type: "EulerLoss"') == 3 and net.count('type: "EuclideanLoss"') == 3
    assert (runs / "synthetic" / "sweep.png").stat().st_size > 1000
    assert "beta = 10" in (runs / "synthetic" / "sweep.md").read_text()


def test_predict_prints_a_pose_per_image(tiny, capsys):
    data, runs = tiny
    folder = _small(tiny)
    img = next((data / "7scenes" / "synthetic" / "seq-03").glob("*.color.png"))
    capsys.readouterr()
    assert main(["predict", str(img), "--model", str(folder / "deploy.prototxt"), "--weights",
                 str(folder / "snapshots" / "posenet_euler_small_iter_3.caffemodel"),
                 "--lmdb", str(data / "lmdb" / "synthetic_85x64")]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(str(img)) and "position" in line and "yaw" in line and "quaternion" in line


def test_unknown_model_lists_the_known_ones(tiny):
    from posenet_euler.errors import ConfigError
    with pytest.raises(ConfigError, match="posenet_euler_small"):
        experiment.model_spec("no_such_model")


@pytest.mark.parametrize("model", ["posenet_euler_small", "posenet_quaternion_small"])
def test_predict_and_eval_state_the_same_camera_to_world_pose_on_cambridge(tmp_path, capsys,
                                                                           model):
    """Cambridge stores world-to-camera quaternions; predict and eval both print the
    camera-to-world one, for an Euler and for a quaternion net alike."""
    from posenet_euler.data.fixtures import make_cambridge
    from posenet_euler.paper.eval_results import read_per_frame
    data, runs = tmp_path / "data", tmp_path / "runs"
    make_cambridge(data / "cambridge" / "shop", train=((1, 6),), test=((2, 3),), size=(96, 72))
    assert main(["run", "shop", "--model", model, "--data", str(data), "--runs", str(runs),
                 "--iterations", "2", "--workers", "1"]) == 0
    folder = runs / "shop" / model
    assert json.loads((folder / "summary.json").read_text())["quaternion_rotation"] == \
        "camera-to-world"
    cols = read_per_frame(folder / "per_frame.csv")
    lmdb = json.loads((folder / "run.json").read_text())["lmdb"]
    capsys.readouterr()
    images = [str(data / "cambridge" / "shop" / name) for name in cols["image"]]
    assert main(["predict", *images, "--model", str(folder / "deploy.prototxt"), "--weights",
                 str(folder / "snapshots" / f"{model}_iter_2.caffemodel"), "--lmdb", lmdb]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and all("quaternion wxyz (camera-to-world)" in l for l in lines)
    printed = np.array([[float(v) for v in l.split(")")[-1].split()] for l in lines])
    want = np.stack([cols[f"pred_q{c}"] for c in "wxyz"], 1)
    np.testing.assert_allclose(printed, want, atol=2e-5)


def _env():
    import os
    from pathlib import Path
    env = {k: v for k, v in os.environ.items() if k != "MAKELEVEL"}
    repo = str(Path(__file__).resolve().parent.parent)
    env.update(OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="",
               PYTHONPATH=repo + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def test_ctrl_c_says_where_it_stopped_and_resume_continues_bitwise(tiny):
    """SIGINT during `run`: one message (iteration, snapshot, the command that resumes), exit 130,
    no usage, no evaluation; the printed command continues to the same weights, bit for bit, as
    an uninterrupted run, then evaluates."""
    import re
    import signal
    import subprocess
    import sys
    import time
    data, runs = tiny
    base = [sys.executable, "-m", "posenet_euler", "run", "synthetic", "--model",
            "posenet_euler_small", "--data", str(data), "--runs", str(runs), "--iterations", "6",
            "--workers", "1"]
    r = subprocess.run(base + ["--tag", "whole", "--no-eval"], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    proc = subprocess.Popen(base + ["--tag", "cut"], env=_env(), stderr=subprocess.PIPE, text=True)
    err = signal_when(proc, "] Iteration 0 (", within=200, wait=120)
    assert proc.returncode == 130, err[-2000:]
    assert "usage:" not in err and "error:" not in err
    last = err.strip().splitlines()[-1]
    m = re.match(r"posenet-euler run: Stopped at iteration (\d+) of 6; snapshot (\S+); resume "
                 r"with: (posenet-euler run .* --resume) \(log: ", last)
    assert m, last
    cut = runs / "synthetic" / "posenet_euler_small-cut"
    assert int(m.group(1)) < 6 and m.group(2).endswith(f"_iter_{m.group(1)}.solverstate")
    assert (cut / "snapshots").is_dir() and not (cut / "summary.json").exists()
    again = m.group(3).split()[1:]
    assert again[:4] == ["run", "synthetic", "--model", "posenet_euler_small"] and "--tag" in again
    r = subprocess.run([sys.executable, "-m", "posenet_euler", *again, "--workers", "1"],
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"Resuming from {m.group(2)}" in r.stderr
    whole = runs / "synthetic" / "posenet_euler_small-whole"
    name = "snapshots/posenet_euler_small_iter_6.caffemodel"
    assert (cut / name).read_bytes() == (whole / name).read_bytes()
    assert json.loads((cut / "summary.json").read_text())["run"]["iterations"] == 6
    assert (cut / "train.part1.log").is_file() and "Resuming from" in (cut / "train.log").read_text()
    assert json.loads((cut / "run.json").read_text())["resumed"][0]["from"] == m.group(2)


def test_resume_command_names_make_when_make_started_the_run(monkeypatch):
    monkeypatch.setattr(experiment, "run_by_make", lambda target: target == "train")
    assert experiment.resume_command("fire", "posenet_euler", iterations=500) == \
        "make train SCENE=fire MODEL=posenet_euler ITERS=500 RESUME=1"
    monkeypatch.setattr(experiment, "run_by_make", lambda target: False)
    assert experiment.resume_command("fire", "posenet_euler", runs="r") == \
        "posenet-euler run fire --model posenet_euler --runs r --resume"


def test_a_new_run_sets_the_earlier_one_aside(tiny):
    folder = _small(tiny)
    old = json.loads((folder / "summary.json").read_text())["created"]
    folder = _small(tiny)
    log_text = (folder / "train.log").read_text()
    assert log_text.count("Starting Optimization") == 1           # not appended to the last
    previous = list((folder / "previous").iterdir())
    assert len(previous) == 1
    kept = previous[0]
    assert {"summary.json", "train.log", "run.json", "snapshots"} <= {p.name for p in kept.iterdir()}
    assert json.loads((kept / "summary.json").read_text())["created"] == old
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["run"] == {"model": "posenet_euler_small", "iterations": 3,
                              "data": "unknown", "weights": None}   # no scene.json, no depth


def test_demo_ctrl_c_names_make_demo_resume_and_resume_reaches_the_table(tiny, monkeypatch):
    """SIGINT to a `demo` child during its first training: exit 130 and the command that goes on
    (`make demo … RESUME=1` under make); `--resume` keeps nothing half-done, continues the
    interrupted net from its snapshot, trains the other and prints the comparison; a second
    `--resume` keeps both trainings and retrains nothing. Also the results file."""
    import re
    import signal
    import subprocess
    import sys
    import time
    from posenet_euler.paper.demo import demo_resume_command
    data, runs = tiny
    results = runs / "results.json"
    argv = ["demo", "--data", str(data), "--runs", str(runs), "--iterations", "6",
            "--workers", "1", "--results", str(results)]
    # As `make demo ITERS=6` runs it (a Makefile of the test's own, the demo its recipe), stopped
    # as Ctrl-C stops it: SIGINT to the child's own process group (make and the demo), never to
    # the test process.
    (runs.parent / "Makefile").write_text(
        "demo:\n\texec " + " ".join(shlex.quote(a) for a in
                                     [sys.executable, "-m", "posenet_euler", *argv]) + "\n")
    proc = subprocess.Popen(["make", "-s", "demo", "ITERS=6"], env=_env(), cwd=runs.parent,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    err = signal_when(proc, "] Iteration 0 (", within=200, wait=120,
                      send=lambda: os.killpg(proc.pid, signal.SIGINT),   # the child's group only
                      stop=lambda: os.killpg(proc.pid, signal.SIGKILL))
    assert proc.returncode != 0, err[-2000:]         # make reports the interrupted recipe
    last = next(ln for ln in err.splitlines() if ln.startswith("posenet-euler demo: Stopped"))
    assert re.match(r"posenet-euler demo: Stopped at iteration \d of 6; snapshot \S+; resume with: "
                    r"make demo ITERS=6 RUNS=\S+ DATA=\S+ RESUME=1 \(log: ", last), last
    euler, quat = runs / "synthetic" / "posenet_euler_small", runs / "synthetic" / "posenet_quaternion_small"
    assert not (euler / "summary.json").exists() and not quat.exists() and not results.exists()

    monkeypatch.delenv("MAKELEVEL", raising=False)
    assert demo_resume_command(6, runs, data) == \
        f"posenet-euler demo --iterations 6 --runs {runs} --data {data} --resume"
    r = subprocess.run([sys.executable, "-m", "posenet_euler", *argv, "--resume"], env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"Resuming {euler} from " in r.stderr
    assert "| Euler loss (w1 = w2 = 1) [posenet_euler_small] |" in r.stdout
    assert "| PoseNet quaternion loss [posenet_quaternion_small] |" in r.stdout
    info = json.loads((euler / "run.json").read_text())
    assert len(info["resumed"]) == 1 and (euler / "train.part1.log").is_file()
    table = r.stdout[r.stdout.index("| method"):]
    got = json.loads(results.read_text())
    assert got["meta"]["command"][:2] == ["posenet-euler", "demo"] and "--resume" in got["meta"]["command"]
    assert [row["iterations"] for row in got["rows"]] == [6, 6]

    r = subprocess.run([sys.executable, "-m", "posenet_euler", *argv, "--resume"], env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("(6 iterations, evaluated); kept") == 2 and "Resuming" not in r.stderr
    assert r.stdout[r.stdout.index("| method"):] == table
    assert len(json.loads((euler / "run.json").read_text())["resumed"]) == 1
