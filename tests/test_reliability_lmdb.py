"""Reliability of LMDBs: a damaged data.mdb is one error naming it (never SIGBUS or SIGSEGV, never
an lmdb traceback); an LMDB another process has open is not replaced; a build that cannot write
(disk full, read-only) is one line, leaves the earlier LMDBs as they were and no partial build;
builds a kill -9 left are cleaned by the next build; LMDB files follow the umask."""
from __future__ import annotations

import errno
import json
import os
import re
import resource
import signal
import subprocess
import sys
from pathlib import Path

import lmdb
import pytest

from posenet_euler.caffe import caffe_pb2
from posenet_euler.data import lmdb_writer, scenes
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.data.lmdb_check import BUILD_KIND, check_lmdb
from posenet_euler.data.lmdb_reader import LmdbReader
from posenet_euler.errors import DataError
from posenet_euler.files import OutputError
from posenet_euler.folders import make_folder

from reliability_utils import ENV, ROOT, cli_cases, error_line

PSIZE = 4096


def _write_db(path: Path, n: int = 40, size: int = 3 * 16 * 16) -> Path:
    env = lmdb.open(str(path), map_size=1 << 24)
    with env.begin(write=True) as txn:
        for i in range(n):
            d = caffe_pb2.Datum(channels=3, height=16, width=16, data=bytes(size))
            d.float_data.extend([0.0] * 6)
            txn.put(b"%08d" % i, d.SerializeToString())
    env.close()
    return path


def _damage(path: Path, how: str) -> None:
    data = bytearray((path / "data.mdb").read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "bad_magic":
        data[16:20] = b"\0\0\0\0"
    elif how == "zeroed_root":           # the root page of the main tree, from the newest meta
        root = int.from_bytes(data[PSIZE + 16 + 72 + 40: PSIZE + 16 + 72 + 48], "little")
        data[root * PSIZE:(root + 1) * PSIZE] = bytes(PSIZE)
    elif how == "pointer_past_end":      # the newest meta's last page, far past the file
        data[PSIZE + 136: PSIZE + 144] = (10 ** 6).to_bytes(8, "little")
    (path / "data.mdb").write_bytes(bytes(data))


@pytest.mark.parametrize("how, words", [
    ("truncated", "truncated or damaged: the database needs"),
    ("bad_magic", "not an LMDB data file"),
    ("zeroed_root", "page"),
    ("pointer_past_end", "truncated or damaged"),
])
def test_damaged_data_mdb_is_one_error_naming_it(tmp_path, how, words):
    db = _write_db(tmp_path / "db")
    _damage(db, how)
    with pytest.raises(DataError) as exc:
        LmdbReader(db)
    assert str(exc.value).startswith(f"{db / 'data.mdb'}: ") and words in str(exc.value)


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_data_mdb_that_is_not_a_file(tmp_path, kind):
    db = tmp_path / "db"
    db.mkdir()
    os.mkfifo(db / "data.mdb") if kind == "fifo" else (db / "data.mdb").mkdir()
    with pytest.raises(DataError, match=r"data\.mdb: not a regular file"):
        LmdbReader(db)


FUZZ = r"""
import random, shutil, sys, lmdb
from pathlib import Path
from posenet_euler.data.lmdb_check import check_lmdb
from posenet_euler.errors import DataError
src, rounds = Path(sys.argv[1]), int(sys.argv[2])
rng, seen = random.Random(0), {"refused": 0, "read": 0}
raw = (src / "data.mdb").read_bytes()
for r in range(rounds):
    d = src.with_name(f"case{r}")
    d.mkdir()
    b = bytearray(raw)
    for _ in range(rng.randint(1, 40)):
        i = rng.randrange(min(len(b), 4 * 4096))   # metas, tree and first values
        b[i] = rng.randrange(256)
    if rng.random() < 0.3:
        b = b[: rng.randrange(len(b))]
    (d / "data.mdb").write_bytes(bytes(b))
    try:
        check_lmdb(d)
    except DataError:
        seen["refused"] += 1
        continue
    env = lmdb.open(str(d), readonly=True, lock=False)
    try:
        with env.begin() as txn:
            for k, v in txn.cursor():
                pass
    except lmdb.Error:
        pass
    env.close()
    seen["read"] += 1
print(seen)
"""


def test_fuzzed_data_mdb_never_ends_in_a_signal(tmp_path):
    """Bytes of the meta pages, the tree and the first values overwritten at random, some files
    cut: every one is refused or reads without SIGBUS/SIGSEGV (a signal kills the child)."""
    db = _write_db(tmp_path / "db", n=300, size=20)        # small values: many tree pages
    p = subprocess.run([sys.executable, "-c", FUZZ, str(db), "60"], env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, (p.returncode, p.stderr[-2000:])
    seen = eval(p.stdout.strip().splitlines()[-1])
    assert seen["refused"] + seen["read"] == 60 and seen["refused"] >= 20, seen


def test_cli_on_truncated_lmdb_exits_2_without_sigbus(tmp_path):
    db = _write_db(tmp_path / "db", n=60, size=3 * 64 * 64)        # values in overflow pages
    _damage(db, "truncated")
    (tmp_path / "net.prototxt").write_text(
        'layer { name: "data" type: "Data" top: "data" top: "label" '
        'data_param { source: "db" batch_size: 8 backend: LMDB } }\n'
        'layer { name: "ip" type: "InnerProduct" bottom: "data" top: "ip" '
        'inner_product_param { num_output: 6 } }\n'
        'layer { name: "loss" type: "EuclideanLoss" bottom: "ip" bottom: "label" top: "loss" }\n')
    (r,) = cli_cases([["time", "--model", "net.prototxt", "--iterations", 1]], tmp_path)
    assert "data_param.source: db/data.mdb: truncated or damaged" in error_line(r)


# -- builds -----------------------------------------------------------------------------------
def _opts(**kw):
    return lmdb_writer.BuildOptions(resize=(20, 16), workers=1, progress=False, pose_plot=False,
                                    **kw)


@pytest.fixture
def built(tmp_path):
    scene = scenes.load_scene(str(make_7scenes(tmp_path / "src" / "chess", size=(40, 30))))
    out = tmp_path / "lmdb" / "chess"
    lmdb_writer.build_scene(scene, out, _opts())
    return scene, out


def _snapshot(out: Path) -> dict:
    """Every file of a build but lock.mdb (LMDB's reader table, which any open process writes)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "lock.mdb"}


HOLD = "import lmdb, sys, time; e = lmdb.open(sys.argv[1]); print('open', flush=True); time.sleep(60)"


def test_lmdb_open_in_another_process_is_not_replaced(built):
    scene, out = built
    before = _snapshot(out)
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out / "train_lmdb")],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "open"
        with pytest.raises(DataError) as exc:
            lmdb_writer.build_scene(scene, out, _opts(seed=5))
    finally:
        p.kill()
        p.wait()
    assert str(exc.value).startswith(f"{out / 'train_lmdb'}: open in process {p.pid} (python -c")
    assert "refusing to replace an LMDB another process is using, nothing was changed" in str(exc.value)
    assert _snapshot(out) == before
    lmdb_writer.build_scene(scene, out, _opts(seed=5))      # once it is closed, it is rebuilt
    assert _snapshot(out) != before


def test_read_only_output_is_one_line_and_keeps_the_lmdb(built, monkeypatch):
    scene, out = built
    before = _snapshot(out)
    real = os.mkdir

    def read_only(path, *a, **k):
        if ".tmp-" in os.path.basename(path):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real(path, *a, **k)
    monkeypatch.setattr(os, "mkdir", read_only)
    with pytest.raises(OutputError) as exc:
        lmdb_writer.build_scene(scene, out, _opts(seed=3))
    assert str(exc.value) == (f"{out}: cannot build the LMDB: Read-only file system; the partial "
                              f"build was removed and the earlier LMDB folder {out} is unchanged")
    assert _snapshot(out) == before


def test_disk_full_during_build_is_one_line_and_keeps_the_lmdb(built, tmp_path):
    """A real write failure inside LMDB's C code: the file size limit (EFBIG, as ENOSPC would)."""
    _, out = built
    before = _snapshot(out)

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    argv = ["lmdb", str(tmp_path / "src" / "chess"), "--out", str(out), "--resize", "320x240",
            "--workers", "1", "--quiet"]
    p = subprocess.run([sys.executable, "-m", "posenet_euler", *argv], env=ENV, cwd=tmp_path,
                       capture_output=True, text=True, timeout=120, preexec_fn=limit)
    line = error_line({"rc": p.returncode, "stderr": p.stderr})
    # LMDB reports its failed page write as EIO; the mean or a text file as EFBIG.
    assert re.fullmatch(rf"posenet-euler lmdb: error: {re.escape(str(out))}: cannot build the "
                        rf"LMDB: (Input/output error|File too large); the partial build was "
                        rf"removed and the earlier LMDB folder {re.escape(str(out))} is unchanged",
                        line), line
    assert _snapshot(out) == before
    assert sorted(q.name for q in out.parent.iterdir()) == ["chess"]


def test_builds_killed_earlier_are_cleaned_and_a_killed_swap_is_finished(built, tmp_path):
    scene, out = built
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    other = out.parent / f"fire.tmp-{dead}"                   # another scene's killed build
    make_folder(other, BUILD_KIND)
    (other / "train_lmdb").mkdir(parents=True)
    foreign = out.parent / f"photos.tmp-{dead}"               # not a build (no marker): kept
    foreign.mkdir()
    (foreign / "img.png").write_bytes(b"x")
    # A build of 'stairs' killed between its two renames: no target, old and new beside it.
    make_folder(out.parent / f"stairs.old-{dead}", BUILD_KIND)
    new = out.parent / f"stairs.tmp-{dead}"
    make_folder(new, BUILD_KIND)
    (new / "train_lmdb").mkdir(parents=True)
    (new / "manifest.json").write_text("{}")
    lmdb_writer.build_scene(scene, out, _opts(seed=1))
    assert sorted(q.name for q in out.parent.iterdir()) == ["chess", foreign.name, "stairs"]
    assert (out.parent / "stairs" / "manifest.json").read_text() == "{}"


@pytest.mark.parametrize("umask, mode", [(0o002, 0o664), (0o027, 0o640)])
def test_lmdb_files_follow_the_umask(tmp_path, umask, mode):
    scene = scenes.load_scene(str(make_7scenes(tmp_path / "src" / "chess", size=(40, 30))))
    old = os.umask(umask)
    try:
        lmdb_writer.build_scene(scene, tmp_path / "out", _opts())
    finally:
        os.umask(old)
    for name in ("train_lmdb/data.mdb", "test_lmdb/data.mdb", "mean.binaryproto",
                 "manifest.json"):
        assert (tmp_path / "out" / name).stat().st_mode & 0o777 == mode, name
