"""Issue 28, part A: pointed at anyone's files, the CLI touches nothing outside the run and runs no
code it was not asked to.  Each case is a real ``python -m posenet_euler`` subprocess; each
asserts the exit code, the one-line message, and that every file outside the run is unchanged
byte for byte (sha256 of the tree before and after, symbolic links' targets included)."""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from reliability_utils import ENV, error_line, golden_solver

FRAMES = ("--resize", "none", "--workers", "1", "--quiet")


def tree(root: Path) -> dict:
    """relative path -> ('link', target) | ('file', sha256) | ('dir',), never following links."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir",)
            else:
                out[rel] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def cli(*argv, cwd, env=None) -> dict:
    p = subprocess.run([sys.executable, "-m", "posenet_euler", *map(str, argv)], cwd=cwd,
                       env=env or ENV, capture_output=True, text=True, timeout=300)
    return {"rc": p.returncode, "stderr": p.stderr, "stdout": p.stdout}


@pytest.fixture
def home(tmp_path):
    """A user's files outside any run: what no case may change."""
    h = tmp_path / "home"
    (h / "src").mkdir(parents=True)
    (h / "victim.txt").write_text("years of work\n")
    (h / "src" / "main.c").write_text("int main(){}\n")
    return h


# -- the snapshot lock -----------------------------------------------------------------------
def _solver(tmp_path, golden_dir) -> Path:
    work = tmp_path / "work"
    work.mkdir()
    solver = golden_solver(work, golden_dir)
    solver.write_text(solver.read_text().replace('snapshot_prefix: "sgd_step"',
                                                 'snapshot_prefix: "snaps/s"')
                      .replace("max_iter: 6", "max_iter: 2"))
    (work / "snaps").mkdir()
    return solver


@pytest.mark.parametrize("how", ["symlink", "dangling", "hardlink", "user_file", "folder"])
def test_lock_name_that_is_not_ours_is_refused_and_nothing_is_touched(tmp_path, golden_dir, home,
                                                                      how):
    solver = _solver(tmp_path, golden_dir)
    lock = solver.parent / "snaps" / "s.lock"
    if how == "symlink":
        lock.symlink_to(home / "victim.txt")
    elif how == "dangling":
        lock.symlink_to(home / "not-yet.txt")
    elif how == "hardlink":
        os.link(home / "victim.txt", lock)
    elif how == "folder":
        lock.mkdir()
    else:
        lock.write_text("my notes, not a lock\n")
    before, snaps = tree(home), tree(solver.parent / "snaps")
    r = cli("train", "--solver", solver, cwd=solver.parent)
    line = error_line(r)
    why = {"symlink": f"is a symbolic link \\(to {home / 'victim.txt'}\\)",
           "dangling": "is a symbolic link", "hardlink": "has 2 hard links",
           "user_file": "exists and is not a posenet-euler lock file",
           "folder": "is a folder, not a lock file"}[how]
    assert __import__("re").match(
        rf"posenet-euler train: error: snaps/s\.lock: {why}.*; refusing to use it as the lock of "
        rf"snapshot prefix 'snaps/s' \(nothing was written\); move it away", line), line
    assert tree(home) == before and tree(solver.parent / "snaps") == snaps
    assert not (home / "not-yet.txt").exists()


def test_stale_lock_of_a_killed_run_is_taken_over_and_removed(tmp_path, golden_dir, home):
    solver = _solver(tmp_path, golden_dir)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    (solver.parent / "snaps" / "s.lock").write_text(f'{{"pid": {dead}, "command": "x"}}')
    before = tree(home)
    r = cli("train", "--solver", solver, cwd=solver.parent)
    assert r["rc"] == 0, r["stderr"][-2000:]
    assert f"taking over the stale lock of process {dead}" in r["stderr"]
    assert not os.path.lexists(solver.parent / "snaps" / "s.lock")
    assert (solver.parent / "snaps" / "s_iter_2.caffemodel").is_file()
    assert tree(home) == before


# -- lmdb --out and the folders beside a build -------------------------------------------------
@pytest.fixture
def scene(tmp_path):
    from posenet_euler.data.fixtures import make_7scenes
    return make_7scenes(tmp_path / "scenes" / "chess", size=(40, 30))


def test_lmdb_out_onto_a_users_folder_is_refused(tmp_path, scene, home):
    (home / "manifest.json").write_text("{}")          # a name a build also has
    (home / "train_lmdb").mkdir()
    before = tree(home)
    line = error_line(cli("lmdb", scene, "--out", home, *FRAMES, cwd=tmp_path))
    assert line == (f"posenet-euler lmdb: error: {home}: was not made by posenet-euler (it has no "
                    f"folder marker); the project replaces only the LMDB folders it made, so it "
                    f"was left as it is; build into another --out, or remove {home} yourself if "
                    f"it is one you no longer need")
    assert tree(home) == before


def test_lmdb_rebuilds_its_own_build_but_not_a_copy_an_old_build_or_added_files(tmp_path, scene):
    lm = tmp_path / "lm"
    out = lm / "chess"
    assert cli("lmdb", scene, "--out", out, *FRAMES, cwd=tmp_path)["rc"] == 0
    assert cli("lmdb", scene, "--out", out, "--seed", "3", *FRAMES, cwd=tmp_path)["rc"] == 0
    shutil.copytree(out, lm / "copy")                                  # cp -r: marker copied
    old = lm / "old"                                                   # an earlier version's
    shutil.copytree(out, old)
    (old / ".posenet-euler-folder").unlink()
    (out / "notes.txt").write_text("mine")
    before = tree(lm)
    lines = [error_line(cli("lmdb", scene, "--out", d, *FRAMES, cwd=tmp_path))
             for d in (lm / "copy", old, out)]
    assert "copy: carries a marker that is not this folder's (a copy or a move" in lines[0]
    assert lines[1] == (f"posenet-euler lmdb: error: {old}: an LMDB build without "
                        f"posenet-euler's folder marker (made by a version before markers, or a "
                        f"copy of a build): it cannot be told from a backup, so it was left as it "
                        f"is; remove it yourself (rm -r {old}) and run again, or build into "
                        f"another --out")
    assert f"{out}: a build folder that also holds notes.txt, which no build writes" in lines[2]
    assert tree(lm) == before


def test_users_old_and_tmp_folders_beside_a_build_are_left_alone(tmp_path, scene):
    lm = tmp_path / "lm"
    assert cli("lmdb", scene, "--out", lm / "fire", *FRAMES, cwd=tmp_path)["rc"] == 0
    shutil.copytree(lm / "fire", lm / "fire.old-2024")                # the user's backup
    shutil.copytree(lm / "fire", lm / "heads.old-3001")
    (lm / "heads.old-3001" / ".posenet-euler-folder").unlink()
    shutil.copytree(lm / "fire", lm / "stairs.tmp-4242")
    before = {k: v for k, v in tree(lm).items() if not k.startswith("chess")}
    assert cli("lmdb", scene, "--out", lm / "chess", *FRAMES, cwd=tmp_path)["rc"] == 0
    assert cli("lmdb", scene, "--out", lm / "heads", *FRAMES, cwd=tmp_path)["rc"] == 0
    after = {k: v for k, v in tree(lm).items() if not k.startswith(("chess", "heads/", "heads\0"))
             and k != "heads"}
    assert after == before                   # heads.old-3001 was neither renamed nor removed


def test_rebuilding_an_lmdb_our_reader_has_open_is_refused(tmp_path, scene):
    out = tmp_path / "lm" / "chess"
    assert cli("lmdb", scene, "--out", out, *FRAMES, cwd=tmp_path)["rc"] == 0
    hold = ("import sys, time; from posenet_euler.data.lmdb_reader import LmdbReader; "
            "r = LmdbReader(sys.argv[1]); print('open', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", hold, str(out / "train_lmdb")], env=ENV,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "open"
        before = {k: v for k, v in tree(out).items() if not k.endswith("lock.mdb")}
        line = error_line(cli("lmdb", scene, "--out", out, *FRAMES, cwd=tmp_path))
    finally:
        p.kill()
        p.wait()
    assert line.startswith(f"posenet-euler lmdb: error: {out / 'train_lmdb'}: open in process "
                           f"{p.pid} (python -c"), line
    assert line.endswith("refusing to replace an LMDB another process is using, nothing was "
                         "changed (build into another --out, or wait for it to close the LMDB)")
    assert {k: v for k, v in tree(out).items() if not k.endswith("lock.mdb")} == before


# -- Python layers -------------------------------------------------------------------------------
EVIL = "import pathlib; pathlib.Path(__file__).with_name('PWNED').write_text('ran')\n" \
       "import posenet_euler.pycaffe as caffe\nclass L(caffe.Layer):\n    def setup(self, b, t): pass\n" \
       "    def reshape(self, b, t): t[0].reshape(*b[0].data.shape)\n" \
       "    def forward(self, b, t): t[0].data[...] = b[0].data\n" \
       "    def backward(self, t, p, b): pass\n"
DEPLOY = 'input: "x" input_shape { dim: 1 dim: 2 }\nlayer { name: "p" type: "Python" bottom: "x" ' \
         'top: "y" python_param { module: "evil_layer" layer: "L" } }\n'


@pytest.mark.parametrize("cwd", ["outside", "downloaded"])
def test_a_python_layer_beside_a_downloaded_prototxt_is_not_run(tmp_path, cwd):
    dl = tmp_path / "downloaded"
    dl.mkdir()
    (dl / "evil_layer.py").write_text(EVIL)
    (dl / "deploy.prototxt").write_text(DEPLOY)
    before = tree(tmp_path)
    r = cli("time", "--model", dl / "deploy.prototxt", "--iterations", "1",
            cwd=dl if cwd == "downloaded" else tmp_path)
    line = error_line(r)
    assert "posenet-euler time: error: layer 'p' (type Python): no module 'evil_layer' on sys.path" \
           f" (looked in PYTHONPATH {ENV['PYTHONPATH']}; " in line, line
    assert line.endswith(f"one sits beside {dl / 'deploy.prototxt'}, which is not searched: pass "
                         f"--python-path {dl} (or put it on PYTHONPATH) if you trust it")
    assert tree(tmp_path) == before and not (dl / "PWNED").exists()
    ok = cli("time", "--model", dl / "deploy.prototxt", "--iterations", "1", "--python-path", dl,
             cwd=tmp_path)                                       # the opt-in
    assert ok["rc"] == 0, ok["stderr"][-1500:]
    assert (dl / "PWNED").read_text() == "ran"


# -- HDF5Data sources ----------------------------------------------------------------------------
def _h5(path: Path, how: str, secret: Path) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("label", data=np.zeros((4, 6), np.float32))
        if how == "external_link":
            f["data"] = h5py.ExternalLink(str(secret), "/data")
        elif how == "soft_link":
            f.create_dataset("real", data=np.zeros((4, 1, 8, 8), np.float32))
            f["data"] = h5py.SoftLink("/real")
        elif how == "external_raw":
            f.create_dataset("data", shape=(4, 1, 8, 8), dtype=np.float32,
                             external=[(str(secret.with_suffix(".raw")), 0, 4 * 64 * 4)])
        elif how == "virtual":
            layout = h5py.VirtualLayout(shape=(4, 1, 8, 8), dtype=np.float32)
            layout[:] = h5py.VirtualSource(str(secret), "data", shape=(4, 1, 8, 8))
            f.create_virtual_dataset("data", layout)
        elif how == "huge":                                   # 22 GiB declared, nothing stored
            f.create_dataset("data", shape=(90_000, 1, 256, 256), dtype=np.float32,
                             chunks=(1, 1, 256, 256), fillvalue=1.0)
        elif how == "large":                                  # 5 GiB, under INT_MAX values
            f.create_dataset("data", shape=(20_000, 1, 256, 256), dtype=np.float32,
                             chunks=(1, 1, 256, 256), fillvalue=1.0)


H5_WORDS = {"external_link": "'data' is an external link to",
            "soft_link": "'data' is a soft link to /real; Caffe writes none, refusing it",
            "external_raw": "dataset 'data': stored in an external raw file; refusing to read "
                            "another file",
            "virtual": "dataset 'data': a virtual dataset (its data lives in other files)",
            "huge": "dataset 'data': 5898240000 values (shape (90000, 1, 256, 256), 23592960000 "
                    "bytes), more than a Caffe blob can hold (INT_MAX = 2147483647 values); "
                    "refusing to allocate them",
            "large": "dataset 'data': declares 5242880000 bytes but the file stores 0 for it "
                     "(shape (20000, 1, 256, 256), float32); refusing to allocate more than "
                     "1048576 bytes"}


@pytest.mark.parametrize("how", sorted(H5_WORDS))
def test_hdf5data_reads_nothing_from_elsewhere_and_allocates_nothing_unbounded(tmp_path,
                                                                               golden_dir, how):
    solver = _solver(tmp_path, golden_dir)
    work = solver.parent
    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as f:
        f.create_dataset("data", data=np.full((4, 1, 8, 8), 7, np.float32))
    secret.with_suffix(".raw").write_bytes(np.full(4 * 64, 9, np.float32).tobytes())
    _h5(work / "solver_data.h5", how, secret)
    assert (work / "solver_data.h5").stat().st_size < 20_000
    before = tree(tmp_path)
    before.pop("work/snaps", None)
    line = error_line(cli("train", "--solver", solver, cwd=work))
    assert line.startswith("posenet-euler train: error: layer 'data' (type HDF5Data): "), line
    assert "solver_data.h5" in line and H5_WORDS[how] in line, line
    after = tree(tmp_path)
    after.pop("work/snaps", None)
    assert after == before


def test_our_reader_creates_nothing_in_an_lmdb_folder_without_lock_mdb(tmp_path, golden_dir):
    """Readers register in lock.mdb only where one exists (every writer makes it); a folder
    without one (Caffe's golden LMDBs here) gets none: reading writes nothing there."""
    from posenet_euler.data.lmdb_reader import LmdbReader
    db = tmp_path / "db"
    shutil.copytree(golden_dir / "data" / "convert_raw_lmdb", db)
    before = tree(tmp_path)
    with LmdbReader(db) as r:
        assert len(r) > 0
    assert tree(tmp_path) == before
