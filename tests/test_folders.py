"""posenet_euler.folders: folders built whole, removed or renamed only when their marker proves the
project made that very folder (a copy, a link, a moved or forged marker is never touched)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from posenet_euler import folders
from posenet_euler.folders import MARKER, NotOursError

KIND = "lmdb-build"


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_marker_names_the_folder_and_survives_a_rename_but_not_a_copy(tmp_path):
    a = tmp_path / "a"
    token = folders.make_folder(a, KIND)
    m = folders.folder_marker(a, KIND)
    st = os.lstat(a)
    assert (m["token"], m["dev"], m["ino"], m["kind"]) == (token, st.st_dev, st.st_ino, KIND)
    assert folders.folder_marker(a, "synth-render") is None           # another kind
    os.rename(a, tmp_path / "b")                                       # a rename keeps the inode
    assert folders.is_ours(tmp_path / "b", KIND)
    shutil.copytree(tmp_path / "b", tmp_path / "copy")                 # cp -r copies the marker
    assert (tmp_path / "copy" / MARKER).read_bytes() == (tmp_path / "b" / MARKER).read_bytes()
    assert not folders.is_ours(tmp_path / "copy", KIND)
    os.symlink(tmp_path / "b", tmp_path / "link")                      # a link to one of ours
    assert not folders.is_ours(tmp_path / "link", KIND)


def test_forged_markers_are_not_ours(tmp_path):
    f = tmp_path / "f"
    f.mkdir()
    st = os.lstat(f)
    good = {"made_by": "posenet-euler", "kind": KIND, "token": "0" * 32,
            "dev": st.st_dev, "ino": st.st_ino}
    for bad in ({**good, "ino": st.st_ino + 1}, {**good, "token": "not-hex"},
                {**good, "made_by": "x"}, {k: v for k, v in good.items() if k != "dev"}):
        (f / MARKER).write_text(json.dumps(bad))
        assert not folders.is_ours(f, KIND), bad
    (f / MARKER).unlink()
    os.symlink(tmp_path / "elsewhere", f / MARKER)                    # the marker as a link
    (tmp_path / "elsewhere").write_text(json.dumps(good))
    assert not folders.is_ours(f, KIND)


def test_replace_folder_swaps_ours_and_cleans_our_stale_builds(tmp_path):
    target = tmp_path / "lmdb"
    folders.make_folder(target, KIND)
    (target / "old").write_text("1")
    stale = tmp_path / f"lmdb.tmp-{_dead_pid()}"
    folders.make_folder(stale, KIND)
    assert folders.clean_stale_folders(target, KIND) == [stale]
    tmp = folders.temp_folder(target)
    folders.make_folder(tmp, KIND)
    (tmp / "new").write_text("2")
    folders.replace_folder(tmp, target, KIND)
    assert sorted(p.name for p in target.iterdir()) == [MARKER, "new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lmdb"]


def test_replace_folder_refuses_a_folder_it_did_not_make(tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "thesis.tex").write_text("years")
    tmp = folders.temp_folder(target)
    folders.make_folder(tmp, KIND)
    with pytest.raises(NotOursError, match=r"mine: was not made by posenet-euler \(it has no "
                                           r"folder marker\); .* left as it is"):
        folders.replace_folder(tmp, target, KIND)
    assert (target / "thesis.tex").read_text() == "years"
    link = tmp_path / "link"
    os.symlink(target, link)
    with pytest.raises(NotOursError, match=r"link: is a symbolic link"):
        folders.replace_folder(tmp, link, KIND)
    empty = tmp_path / "empty"
    empty.mkdir()
    folders.replace_folder(tmp, empty, KIND)                           # an empty folder: rmdir
    assert folders.is_ours(empty, KIND)


def test_clean_stale_folders_finishes_our_killed_swap_only(tmp_path):
    dead = _dead_pid()
    target = tmp_path / "lmdb"
    folders.make_folder(tmp_path / f"lmdb.old-{dead}", KIND)          # killed between renames
    new = tmp_path / f"lmdb.tmp-{dead}"
    folders.make_folder(new, KIND)
    (new / "manifest.json").write_text("{}")
    folders.clean_stale_folders(target, KIND)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lmdb"]
    assert (target / "manifest.json").is_file()


def test_users_old_and_tmp_folders_are_neither_removed_nor_renamed(tmp_path):
    """A user's cp -r backup 'fire.old-2024' (marker copied, another inode), 'heads.old-3001'
    without a marker and 'x.tmp-1' of another kind stay exactly as they are."""
    ours = tmp_path / "fire"
    folders.make_folder(ours, KIND)
    shutil.copytree(ours, tmp_path / "fire.old-2024")
    (tmp_path / "heads.old-3001").mkdir()
    (tmp_path / "heads.old-3001" / "manifest.json").write_text("{}")
    folders.make_folder(tmp_path / f"x.tmp-{_dead_pid()}", "synth-render")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert folders.clean_stale_folders(tmp_path / "heads", KIND) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_foreign_entries_are_named(tmp_path):
    folders.make_folder(tmp_path / "b", KIND)
    (tmp_path / "b" / "manifest.json").write_text("{}")
    (tmp_path / "b" / "notes.txt").write_text("")
    assert folders.foreign_entries(tmp_path / "b", [r"manifest\.json"]) == ["notes.txt"]
