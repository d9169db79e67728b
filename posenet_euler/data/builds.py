"""Which LMDB folders a scene gets, checked against their manifests, built in one decode.

``posenet-euler lmdb``, ``make lmdb`` and the experiment driver (``run`` / ``make train``) all go
through :func:`ensure_builds`: each label layout's folder is named by
:func:`~posenet_euler.data.manifest.lmdb_name`; a folder that already holds a build is reused only
when its manifest says it has the layout, size and Euler convention asked for (otherwise an error
naming both), and every layout still missing is written from one decode of each image.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .. import log
from ..errors import ConfigError, UsageError
from ..pose.conventions import for_dataset
from .labels import canonical_layout
from .manifest import FILENAME, Manifest, lmdb_dir, resize_text


@dataclass
class Build:
    layout: str
    folder: Path
    manifest: dict
    built: bool            # False: an existing, matching build was kept


def check_build(folder, layout: str, resize, convention, needed_by: str) -> Manifest:
    """The manifest of an existing build, if it has what ``needed_by`` needs; else ConfigError
    naming what the folder holds and what is wanted."""
    m = Manifest.read(folder)
    bad = m.mismatches(layout=layout, resize=resize, convention=convention)
    if bad:
        raise ConfigError(f"{folder} holds {'; '.join(bad)}, but {needed_by} needs that; "
                          f"move the folder away or rebuild it with `posenet-euler lmdb --out "
                          f"{folder}` and the matching --layout / --resize / --euler-seq")
    return m


def ensure_builds(scene, data_root, layouts, opts, *, out=None, rebuild: bool = False,
                  command: str | None = None, needed_by: str = "this build") -> list[Build]:
    """One :class:`Build` per layout of ``layouts`` for ``scene`` (a :class:`~.scenes.Scene`):
    existing matching builds kept unless ``rebuild``, the others written in one pass
    (:func:`~.lmdb_writer.build_layouts`). ``out`` names the folder of a single layout."""
    from .lmdb_writer import build_layouts

    layouts = [canonical_layout(x) for x in layouts]
    if out is not None and len(layouts) != 1:
        raise UsageError(f"--out names one folder, but {len(layouts)} label layouts were asked "
                          f"for ({', '.join(layouts)}); leave --out out to get one folder each")
    opts = opts.check()
    conv = opts.convention(scene.kind)
    # The dataset's own rotation is the default and gets no suffix, however it was asked for.
    own = opts.rotation is None or opts.rotation == for_dataset(scene.kind).rotation
    folders = {lay: Path(out) if out is not None else lmdb_dir(
        data_root, scene.name, lay, opts.resize, opts.euler_seq,
        None if own else opts.rotation) for lay in layouts}
    result, missing = {}, {}
    for lay, folder in folders.items():
        if not rebuild and (folder / FILENAME).is_file():
            m = check_build(folder, lay, opts.resize, conv, needed_by)
            log.info(f"Using the existing {folder} ({lay} labels, {m.resize})")
            result[lay] = Build(lay, folder, m.to_dict(), False)
        else:
            missing[lay] = folder
    if missing:
        log.info(f"Building {', '.join(map(str, missing.values()))} from scene '{scene.name}' "
                 f"({resize_text(opts.resize)}, {' and '.join(missing)} labels, one decode)")
        made = build_layouts(scene, missing, opts, command=command)
        for lay, folder in missing.items():
            result[lay] = Build(lay, folder, made[lay], True)
    return [result[lay] for lay in layouts]

