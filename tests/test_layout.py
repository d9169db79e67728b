"""The shape of the package (docs/DEVELOPING.md): what may import what, one home per small job."""
from __future__ import annotations

import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "posenet_euler"


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        if p.name != "caffe_pb2.py":
            yield p


def _imports(path: Path) -> set[str]:
    """Absolute names of the posenet_euler modules ``path`` imports (relative ones resolved)."""
    rel = path.relative_to(PKG.parent).with_suffix("")
    package = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("posenet_euler")}


def test_engine_and_pose_do_not_import_the_paper_half():
    engine = [PKG / "net.py", *(PKG / "caffe").glob("*.py"), *(PKG / "layers").glob("*.py"),
              *(PKG / "solver").glob("*.py"), *(PKG / "data").glob("*.py"),
              *(PKG / "pose").glob("*.py")]
    bad = [(str(p.relative_to(PKG)), m) for p in engine for m in _imports(p)
           if m.startswith("posenet_euler.paper")]
    assert not bad, bad


def test_geometry_imports_nothing_of_model_or_data():
    assert _imports(PKG / "pose" / "geometry.py") <= {"posenet_euler.errors"}


def test_every_layer_family_and_command_is_imported_by_name():
    init = (PKG / "layers" / "__init__.py").read_text()
    families = {p.stem for p in (PKG / "layers").glob("*.py")} - {"__init__", "base", "fillers"}
    listed = set(re.findall(r"^\s+(\w+),$", init, re.M))
    assert families <= listed, f"layer families not imported in layers/__init__.py: {families - listed}"
    from posenet_euler import cli
    commands = {p.stem for p in (PKG / "commands").glob("*.py")} - {"__init__"}
    assert {m.__name__.rsplit(".", 1)[1] for m in cli.COMMANDS} == commands


def test_one_home_for_atomic_writes():
    bad = [str(p.relative_to(PKG)) for p in _modules()
           if p.name != "files.py" and re.search(r"\bos\.replace\(|\bmkstemp\(", p.read_text())]
    assert not bad, f"atomic writes outside posenet_euler/files.py: {bad}"


def test_library_never_imports_the_cli():
    cli_side = {PKG / "cli.py", PKG / "__main__.py", *(PKG / "commands").glob("*.py")}
    bad = [(str(p.relative_to(PKG)), m) for p in _modules() if p not in cli_side
           for m in _imports(p)
           if m in ("posenet_euler.cli", "posenet_euler.__main__")
           or m.startswith(("posenet_euler.cli.", "posenet_euler.commands"))]
    assert not bad, f"library modules importing the CLI: {bad}"


def test_commands_are_thin():
    long = {p.name: n for p in (PKG / "commands").glob("*.py")
            if (n := len(p.read_text().splitlines())) > 120}
    assert not long, f"command modules over 120 lines (parse arguments, call one function): {long}"


def test_no_file_over_450_lines():
    files = [*_modules(), *PKG.parent.glob("tests/*.py"), *PKG.parent.glob("bench/*.py"),
             *PKG.parent.glob("converters/*.py")]
    long = {str(p.relative_to(PKG.parent)): n for p in files
            if (n := len(p.read_text().splitlines())) > 450}
    assert not long, f"files over the 450-line limit (docs/DEVELOPING.md): {long}"


def test_the_package_never_imports_the_converters():
    bad = [str(p.relative_to(PKG)) for p in _modules()
           if re.search(r"^\s*(from|import)\s+converters\b", p.read_text(), re.M)]
    assert not bad, f"package modules importing converters/: {bad}"
