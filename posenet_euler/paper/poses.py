"""How a scene's rotations look as Euler labels, per split (``posenet-euler poses``).

For every split: each angle's range, the share of consecutive frames that jump across the
+-180 deg wrap and the share of frames near gimbal lock (:mod:`posenet_euler.pose.report`), and a
histogram PNG of the three angles written beside the data, in the scene folder
(``poses_<SEQ>_<rotation>.png``), never into the working directory. Poses only: images are
neither decoded nor needed beyond what the scene reader checks.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import DataError
from ..files import atomic_write
from ..pose.conventions import for_dataset


@dataclass
class PosesReport:
    lines: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)


def load_scene_poses(name_or_path, data=None):
    """The scene with whichever split files it has (the LMDB build needs both; a report does not)."""
    from ..data import scenes
    name, kind, folder = scenes.locate_scene(name_or_path, data)
    files = ({"train": "TrainSplit.txt", "test": "TestSplit.txt"} if kind == "7scenes"
             else {"train": "dataset_train.txt", "test": "dataset_test.txt"})
    splits = tuple(s for s in scenes.SPLITS if (Path(folder) / files[s]).is_file())
    reader = scenes.read_7scenes if kind == "7scenes" else scenes.read_cambridge
    scene = reader(folder, splits=splits)
    scene.name = name
    return scene


def default_png(scene, conv) -> Path:
    """Beside the data: ``<scene folder>/poses_<SEQ>_<rotation>.png``."""
    return Path(scene.root) / f"poses_{conv.seq}_{conv.rotation}.png"


def scene_poses(scene_name, data=None, *, euler_seq: str = "ZYX", rotation: str | None = None,
                gimbal_deg: float = 15.0, png=None, json_path=None) -> PosesReport:
    """The report lines of every split, the histogram PNG and (``json_path``) the reports."""
    from ..data.scenes import scene_rotations
    from ..pose.report import format_report, plot_histograms, pose_report

    scene = load_scene_poses(scene_name, data)
    conv = for_dataset(scene.kind, seq=euler_seq, rotation=rotation)
    rots, seqs = scene_rotations(scene)
    if not rots:
        raise DataError(f"{scene.root}: no frames in any split")
    out, reports, angles = PosesReport(), {}, {}
    for split, R in rots.items():
        angles[split] = conv.label_from_matrix(R)
        reports[split] = pose_report(R, conv, gimbal_deg=gimbal_deg, sequences=seqs[split])
        out.lines += format_report(reports[split], title=f"{scene.name} {split}")
    from ..data.scene_checks import add_to_reports
    out.lines += [f"warning: {w}" for w in add_to_reports(scene, reports, say=None)]
    png = Path(png) if png else default_png(scene, conv)
    plot_histograms(angles, png, conv, title=f"{scene.name}: {conv.describe()}")
    out.written.append(png)
    if json_path:
        doc = {"scene": scene.name, "dataset": scene.kind, "source": str(Path(scene.root).resolve()),
               "splits": reports}
        atomic_write(Path(json_path), json.dumps(doc, indent=2) + "\n")
        out.written.append(Path(json_path))
    return out
