"""posenet_euler.files: atomic writes, stale temporaries, umask, resolve_near."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from posenet_euler import files
from posenet_euler.errors import PosenetEulerError


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_atomic_write_replaces_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    files.atomic_write(target, "old\n")
    files.atomic_write(target, b"new\r\n")
    assert target.read_bytes() == b"new\r\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_follow_the_umask_like_caffe(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        files.atomic_write(tmp_path / "w.caffemodel", b"x")
        with files.atomic_path(tmp_path / "p.png") as tmp:
            Path(tmp).write_bytes(b"y")
    finally:
        os.umask(old)
    assert (tmp_path / "w.caffemodel").stat().st_mode & 0o777 == mode
    assert (tmp_path / "p.png").stat().st_mode & 0o777 == mode


def test_failed_write_keeps_the_old_file_and_says_so(tmp_path, monkeypatch):
    target = tmp_path / "s.solverstate"
    files.atomic_write(target, b"good")

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(files.OutputError) as exc:
        files.atomic_write(target, b"bad", what="solverstate")
    monkeypatch.undo()
    assert str(exc.value) == (f"{target}: cannot write solverstate: No space left on device; "
                              f"the earlier file there is unchanged")
    assert "\n" not in str(exc.value)
    assert isinstance(exc.value, PosenetEulerError)
    assert target.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["s.solverstate"]


def test_read_only_folder_is_one_error_naming_the_path(tmp_path):
    if os.geteuid() == 0:
        folder = Path("/proc/self")          # not writable even for root
        target = folder / "posenet_euler_test.json"
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
        target = folder / "x.json"
    with pytest.raises(files.OutputError, match=rf"^{target}: cannot write file: .*; nothing was "
                                                rf"written$"):
        files.atomic_write(target, "{}")


def test_stale_temporaries_of_dead_writers_are_removed_live_ones_kept(tmp_path):
    target = tmp_path / "m.caffemodel"
    dead = tmp_path / f".m.caffemodel.tmp-{_dead_pid()}-3"
    old_style = tmp_path / f".m.caffemodel.tmp-{_dead_pid()}"
    live = tmp_path / f".m.caffemodel.tmp-{os.getppid()}-0"
    other = tmp_path / f".n.caffemodel.tmp-{_dead_pid()}-0"
    for p in (dead, old_style, live, other):
        p.write_bytes(b"partial")
    files.atomic_write(target, b"w")
    names = {p.name for p in tmp_path.iterdir()}
    assert dead.name not in names and old_style.name not in names
    assert live.name in names and other.name in names


def test_exception_inside_atomic_path_removes_the_temporary(tmp_path):
    target = tmp_path / "t.txt"
    with pytest.raises(RuntimeError):
        with files.atomic_path(target) as tmp:
            Path(tmp).write_text("half")
            raise RuntimeError("writer failed")
    assert list(tmp_path.iterdir()) == []


def test_resolve_near_order_and_error(tmp_path, monkeypatch):
    work, model = tmp_path / "work", tmp_path / "model"
    work.mkdir()
    model.mkdir()
    proto = model / "net.prototxt"
    proto.write_text("")
    (model / "mean.binaryproto").write_text("")
    monkeypatch.chdir(work)
    assert files.resolve_near("mean.binaryproto", proto) == model.resolve() / "mean.binaryproto"
    (work / "mean.binaryproto").write_text("")      # the working directory wins, as in Caffe
    assert files.resolve_near("mean.binaryproto", proto) == Path("mean.binaryproto")
    assert files.resolve_near("nowhere.bin", proto) == Path("nowhere.bin")
    with pytest.raises(PosenetEulerError, match=r"weights 'nowhere.bin' not found; tried .*work/"
                                                r"nowhere.bin \(the working directory, as Caffe\)"
                                                r" and .*model/nowhere.bin \(the folder of "):
        files.resolve_near("nowhere.bin", proto, what="weights")


def test_atomic_group_renames_all_or_none(tmp_path):
    a, b = tmp_path / "a.caffemodel", tmp_path / "a.solverstate"
    files.atomic_write(a, b"old a")
    with files.atomic_group([a, b]) as (ta, tb):
        ta.write_bytes(b"new a")
        tb.write_bytes(b"new b")
    assert (a.read_bytes(), b.read_bytes()) == (b"new a", b"new b")
    with pytest.raises(files.OutputError, match=r"a\.solverstate: cannot write state: No space "
                                                r"left on device; kept$"):
        with files.atomic_group([a, b], kept="kept", what=["model", "state"]) as (ta, tb):
            ta.write_bytes(b"newer a")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert (a.read_bytes(), b.read_bytes()) == (b"new a", b"new b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.caffemodel", "a.solverstate"]


def test_describe_process_is_one_line():
    p = subprocess.Popen([sys.executable, "-c", "print('up', flush=True)\nimport time\n"
                                             "time.sleep(30)"], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "up"        # exec'd: /proc shows its command line
        text = files.describe_process(p.pid)
    finally:
        p.kill()
        p.wait()
    assert text.startswith(f"{p.pid} (python") and "\n" not in text and "time.sleep(30)" in text
