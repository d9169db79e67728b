"""The LMDB build's decode pool (data/lmdb_pool.py) as a user's program meets it: a program read
from stdin decodes in process; a script without a __main__ guard stops at once, saying why."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from posenet_euler.data import lmdb_writer, scenes
from posenet_euler.data.fixtures import make_7scenes


@pytest.fixture
def seven(tmp_path):
    return make_7scenes(tmp_path / "src" / "chess", train=((1, 4), (2, 3)), test=((3, 3),),
                        size=(40, 30))


def test_a_build_from_a_stdin_program_decodes_in_process(tmp_path, seven):
    """`python - <<EOF` with workers > 1: the pool's workers could not import the program and
    would be restarted forever; the build decodes in its own process instead."""
    script = (f"from posenet_euler.data import lmdb_writer, scenes\n"
              f"lmdb_writer.build_scene(scenes.load_scene({str(seven)!r}), {str(tmp_path / 'o')!r},"
              f" lmdb_writer.BuildOptions(resize=(8, 6), workers=2, chunk=1, progress=False))\n")
    r = subprocess.run([sys.executable, "-"], input=script, cwd=tmp_path, text=True,
                       capture_output=True, timeout=120)
    assert r.returncode == 0 and "decoding in this process" in r.stderr, r.stderr[-1500:]
    assert (tmp_path / "o" / "manifest.json").is_file()


def test_a_script_without_a_main_guard_stops_with_one_error(tmp_path, seven):
    """A script file that builds at its top level, workers > 1: each decode worker imports it and
    would run the build again. The workers refuse before touching a folder, the pool breaks, and
    the build stops at once with an error saying why; before, multiprocessing.Pool restarted the
    workers forever (1,218 tracebacks in 60 s). Nothing is left beside the target."""
    lmdb_writer.build_scene(scenes.load_scene(str(seven)), tmp_path / "o", lmdb_writer.BuildOptions(
        resize=(8, 6), workers=1, progress=False))                      # an earlier build
    before = (tmp_path / "o" / "manifest.json").read_bytes()
    prog = tmp_path / "build.py"
    prog.write_text(f"from posenet_euler.data import lmdb_writer, scenes\n"
                    f"lmdb_writer.build_scene(scenes.load_scene({str(seven)!r}), "
                    f"{str(tmp_path / 'o')!r}, lmdb_writer.BuildOptions(resize=(8, 6), workers=2, "
                    f"chunk=1, progress=False))\n")
    root = str(Path(__file__).resolve().parents[1])     # the workers' forkserver imports it too
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, str(prog)], cwd=tmp_path, text=True, capture_output=True,
                       timeout=120, env=env)
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert "LMDB build: the decode worker processes died" in last, r.stderr[-1500:]
    assert f'if {prog} calls the build at its top level, put the call under `if __name__ == ' \
           f'"__main__":`' in last
    assert "worker process imports the main program" in r.stderr     # the workers' refusal
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("o")] == ["o"]   # no o.tmp-*
    assert (tmp_path / "o" / "manifest.json").read_bytes() == before
