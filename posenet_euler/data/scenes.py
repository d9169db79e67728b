"""Readers of the two dataset layouts the paper trains on: 7-Scenes and Cambridge Landmarks.

A scene becomes a :class:`Scene` holding, per split, a list of :class:`Frame` (image path, the name
relative to the scene folder, position and quaternion, and the ``file:line`` the pose came from).
Nothing here decodes images; the LMDB writer does that in its worker processes.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from ..pose import geometry
from ..errors import DataError
from ..inputs import check_input, read_input

SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs", "synthetic")
CAMBRIDGE = ("KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "GreatCourt", "Street")

SEVEN_SCENES_LAYOUT = """\
  <scene>/TrainSplit.txt       lines 'sequence1', 'sequence2', ...
  <scene>/TestSplit.txt
  <scene>/seq-01/frame-000000.color.png   (640x480)
  <scene>/seq-01/frame-000000.pose.txt    (4x4 camera-to-world matrix, metres)"""
CAMBRIDGE_LAYOUT = """\
  <scene>/dataset_train.txt    3 header lines, then 'seqN/frameNNNNN.png X Y Z W P Q R'
  <scene>/dataset_test.txt
  <scene>/seqN/frameNNNNN.png"""
SEVEN_SCENES_SOURCE = ("https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/ "
                       "(Microsoft Research; unzip each scene and its seq-NN.zip files)")
CAMBRIDGE_SOURCE = ("http://mi.eng.cam.ac.uk/projects/relocalisation/ (University of Cambridge; "
                    "King's College: https://www.repository.cam.ac.uk/handle/1810/251342)")

SPLITS = ("train", "test")
_SEQ_RE = re.compile(r"^sequence\s*(\d+)$", re.IGNORECASE)
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.png$")
_POSE_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")
# A pose.txt is 4 lines of 4 numbers (~200 bytes); a split file lists sequences or frames.
POSE_LIMIT, SPLIT_LIMIT = 1 << 20, 64 << 20
# Same loose tolerance as geometry's dataset checks: the files hold 7-8 significant digits.
_ROT_TOL = 1e-3


@dataclass(frozen=True)
class Frame:
    image: Path                 # absolute path of the colour image
    name: str                   # path relative to the scene folder, '/'-separated
    position: np.ndarray        # (3,) metres
    quat: np.ndarray            # (4,) w x y z; Cambridge: as given in the file
    source: str                 # "file:line" of the pose, for messages


@dataclass
class Scene:
    name: str
    kind: str                   # "7scenes" or "cambridge"
    root: Path
    frames: dict[str, list[Frame]] = field(default_factory=dict)
    split_files: dict[str, Path] = field(default_factory=dict)
    label_source: dict | None = None    # where the poses came from, if not the dataset's own files

    def split(self, name: str) -> list[Frame]:
        return self.frames[name]


# -- locating a scene ---------------------------------------------------------------------------

def data_root(override: str | os.PathLike | None = None) -> Path:
    """The data folder: ``override``, else env ``POSENET_EULER_DATA``, else ``./data``."""
    if override:
        return Path(override)
    env = os.environ.get("POSENET_EULER_DATA")
    return Path(env) if env else Path("data")


def detect_kind(folder: Path) -> str | None:
    if (folder / "TrainSplit.txt").is_file() or (folder / "TestSplit.txt").is_file():
        return "7scenes"
    if (folder / "dataset_train.txt").is_file() or (folder / "dataset_test.txt").is_file():
        return "cambridge"
    return None


def _missing_message(name: str, looked: list[Path], root: Path | None = None) -> str:
    import difflib
    known = set(SEVEN_SCENES + CAMBRIDGE)
    for sub in ("7scenes", "cambridge"):
        if root is not None and (root / sub).is_dir():
            known |= {p.name for p in (root / sub).iterdir() if p.is_dir()}
    # A dataset's own scene name is simply not downloaded yet: no other name is suggested.
    close = [] if name in SEVEN_SCENES + CAMBRIDGE else difflib.get_close_matches(
        name, sorted(known - {name}), n=1, cutoff=0.7)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    where = ", ".join(str(p) for p in looked)
    seven = name in SEVEN_SCENES or name not in CAMBRIDGE
    cam = name in CAMBRIDGE or name not in SEVEN_SCENES
    sources = []
    if seven:
        sources.append("the synthetic scene is rendered by `posenet-euler synth`" if name == "synthetic"
                       else f"7-Scenes is published at {SEVEN_SCENES_SOURCE}")
    if cam:
        sources.append(f"Cambridge Landmarks is published at {CAMBRIDGE_SOURCE}")
    # The first line is the error (where it looked, a close name, where to get the data); the
    # layouts follow for reference.
    parts = [f"scene '{name}' not found (looked in {where}){hint}; " + "; ".join(sources)
             + " (the data folder: --data or POSENET_EULER_DATA)"]
    if seven:
        parts.append(f"  7-Scenes layout expected under <data>/7scenes/:\n{SEVEN_SCENES_LAYOUT}")
    if cam:
        parts.append(f"  Cambridge layout expected under <data>/cambridge/:\n{CAMBRIDGE_LAYOUT}")
    return "\n".join(parts)


def locate_scene(name_or_path: str | os.PathLike, data: str | os.PathLike | None = None
                 ) -> tuple[str, str, Path]:
    """(scene name, kind, folder) for a scene name or a folder path."""
    text = str(name_or_path)
    p = Path(text)
    looked: list[Path] = []
    if p.is_dir():
        kind = detect_kind(p)
        if kind is None:
            raise DataError(
                f"{p}: neither a 7-Scenes folder (no TrainSplit.txt/TestSplit.txt) nor a Cambridge "
                f"folder (no dataset_train.txt/dataset_test.txt). Expected one of:\n"
                f"{SEVEN_SCENES_LAYOUT}\n{CAMBRIDGE_LAYOUT}")
        return p.resolve().name, kind, p
    looked.append(p)
    root = data_root(data)
    for kind, sub in (("7scenes", "7scenes"), ("cambridge", "cambridge")):
        cand = root / sub / text
        looked.append(cand)
        if cand.is_dir():
            found = detect_kind(cand)
            if found is None:
                raise DataError(
                    f"{cand}: scene folder without its split files. Expected:\n"
                    + (SEVEN_SCENES_LAYOUT if kind == "7scenes" else CAMBRIDGE_LAYOUT))
            return text, found, cand
    raise DataError(_missing_message(p.name or text, looked, root))


def load_scene(name_or_path: str | os.PathLike, data: str | os.PathLike | None = None,
               splits=SPLITS) -> Scene:
    name, kind, folder = locate_scene(name_or_path, data)
    reader = read_7scenes if kind == "7scenes" else read_cambridge
    scene = reader(folder, splits=splits)
    scene.name = name
    return scene


# -- 7-Scenes -----------------------------------------------------------------------------------

def read_pose_matrix(path: Path) -> np.ndarray:
    """A frame-*.pose.txt as a (4, 4) float64 matrix; DataError names the file and line."""
    if not os.path.lexists(path):
        raise DataError(f"{path}: pose file missing")
    try:
        text = read_input(path, "pose", POSE_LIMIT, DataError).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: cannot read pose file (not text: {exc.reason})") from None
    rows, lines = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        toks = line.split()
        if len(toks) != 4:
            raise DataError(f"{path}:{lineno}: expected 4 numbers per row of the 4x4 pose matrix, "
                            f"got {len(toks)}: '{line.strip()}'")
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            raise DataError(f"{path}:{lineno}: not a number in '{line.strip()}'") from None
        if not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}:{lineno}: non-finite value (NaN or inf) in the pose matrix: "
                            f"'{line.strip()}'")
        _check_float32(vals, f"{path}:{lineno}", line)
        rows.append(vals)
        lines.append(lineno)
    if len(rows) != 4:
        raise DataError(f"{path}: expected a 4x4 pose matrix, got {len(rows)} rows")
    T = np.array(rows, dtype=np.float64)
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > _ROT_TOL:
        raise DataError(f"{path}:{lines[3]}: last row of the pose matrix must be 0 0 0 1, got "
                        f"{' '.join(f'{v:g}' for v in T[3])}")
    if not geometry.is_rotation_matrix(T[:3, :3], _ROT_TOL):
        det = float(np.linalg.det(T[:3, :3]))
        raise DataError(f"{path}:{lines[0]}-{lines[2]}: the 3x3 block is not a rotation matrix "
                        f"(det {det:.6g}, orthonormal within {_ROT_TOL:g} required)")
    return T


def _read_split_7scenes(folder: Path, split_file: Path) -> list[tuple[int, Path, int]]:
    """(sequence number, folder, line number) for each line of TrainSplit.txt / TestSplit.txt."""
    text = _read_split(split_file, SEVEN_SCENES_LAYOUT)
    out = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        m = _SEQ_RE.match(s)
        if not m:
            raise DataError(f"{split_file}:{lineno}: expected a line like 'sequence1', got '{s}'")
        n = int(m.group(1))
        seq = folder / f"seq-{n:02d}"
        if not seq.is_dir():
            raise DataError(f"{split_file}:{lineno}: names {s} but the folder {seq} does not exist")
        out.append((n, seq, lineno))
    if not out:
        raise DataError(f"{split_file}: no sequences listed")
    return out


def _read_split(split_file: Path, layout: str) -> str:
    if not os.path.lexists(split_file):
        raise DataError(f"{split_file}: split file missing. Expected:\n{layout}")
    try:
        return read_input(split_file, "split", SPLIT_LIMIT, DataError).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{split_file}: not a text file ({exc.reason})") from None


def _frames_of(seq: Path, where: str) -> list[tuple[int, str]]:
    """(frame number, image name) of a 7-Scenes sequence folder.  A pose without its image is an
    error, as an image without its pose is (read_pose_matrix): a frame is never dropped
    silently; an image that is not a regular file (a FIFO, a folder) is named too."""
    images, poses = {}, {}
    for entry in os.scandir(seq):
        m = _FRAME_RE.match(entry.name)
        if m:
            if not entry.is_file():
                check_input(seq / entry.name, "image", None, DataError)
            images[int(m.group(1))] = entry.name
        elif _POSE_RE.match(entry.name):
            poses[int(_POSE_RE.match(entry.name).group(1))] = entry.name
    orphans = sorted(set(poses) - set(images))
    if orphans:
        more = f" (and {len(orphans) - 1} more frames without images)" if len(orphans) > 1 else ""
        first = orphans[0]
        raise DataError(f"{seq / poses[first]}: pose file without its image "
                        f"{seq / poses[first].replace('.pose.txt', '.color.png')}{more}; "
                        f"sequence listed at {where}")
    if not images:
        raise DataError(f"{where}: {seq} holds no frame-NNNNNN.color.png images")
    return list(images.items())


def read_7scenes(folder: str | os.PathLike, splits=SPLITS) -> Scene:
    folder = Path(folder)
    scene = Scene(name=folder.resolve().name, kind="7scenes", root=folder)
    files = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
    for split in splits:
        split_file = folder / files[split]
        frames: list[Frame] = []
        for _, seq, lineno in _read_split_7scenes(folder, split_file):
            found = _frames_of(seq, f"{split_file}:{lineno}")
            for _, fname in sorted(found):
                image = seq / fname
                pose_path = seq / fname.replace(".color.png", ".pose.txt")
                T = read_pose_matrix(pose_path)
                pos, quat = geometry.pose_from_7scenes(T)
                frames.append(Frame(image=image, name=f"{seq.name}/{fname}", position=pos,
                                    quat=quat, source=str(pose_path)))
        scene.frames[split] = frames
        scene.split_files[split] = split_file
    return scene


# -- Cambridge Landmarks ------------------------------------------------------------------------

def read_cambridge(folder: str | os.PathLike, splits=SPLITS) -> Scene:
    folder = Path(folder)
    scene = Scene(name=folder.resolve().name, kind="cambridge", root=folder)
    for split in splits:
        split_file = folder / f"dataset_{split}.txt"
        text = _read_split(split_file, CAMBRIDGE_LAYOUT)
        frames: list[Frame] = []
        for line in posenet_pose_lines(text, split_file):
            where = line.where
            if np.linalg.norm(line.quat) < 1e-6:
                raise DataError(f"{where}: zero quaternion '{' '.join(line.fields[4:])}'")
            image = folder / line.fields[0]
            if not image.is_file():
                if not os.path.lexists(image):
                    raise DataError(f"{where}: image {image} not found")
                check_input(image, "image", None, DataError)       # a FIFO, a folder: named
            frames.append(Frame(image=image, name=line.fields[0], position=line.position,
                                quat=line.quat, source=where))
        if not frames:
            raise DataError(f"{split_file}: no frames listed after the 3 header lines")
        scene.frames[split] = frames
        scene.split_files[split] = split_file
    return scene


class PoseLine(NamedTuple):
    lineno: int
    where: str                  # "file:line"
    fields: list[str]           # the 8 fields as written: image X Y Z W P Q R
    position: np.ndarray        # (3,)
    quat: np.ndarray            # (4,) w x y z as written


def posenet_pose_lines(text: str, path) -> Iterator[PoseLine]:
    """PoseNet's pose-list format (Cambridge Landmarks' ``dataset_*.txt``, PoseNet's 7-Scenes
    split files): 3 header lines, then ``image X Y Z W P Q R`` per frame, each field checked
    (count, numbers, finite); the caller checks the quaternion as its dataset needs."""
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if lineno <= 3 and _is_pose_line(s):
            raise DataError(f"{path}:{lineno}: a pose line where PoseNet's format has its 3 "
                            f"header lines (they are skipped, so this frame would be lost); put "
                            f"the 3 header lines back, e.g. 'Visual Landmark Dataset V1', "
                            f"'ImageFile, Camera Position [X Y Z W P Q R]' and an empty line")
        if lineno <= 3 or not s:        # the 3 header lines, skipped as PoseNet's script does
            continue
        toks = s.split()
        where = f"{path}:{lineno}"
        if len(toks) != 8:
            raise DataError(f"{where}: expected 'image X Y Z W P Q R' (8 fields), got "
                            f"{len(toks)}: '{s}'")
        try:
            vals = [float(t) for t in toks[1:]]
        except ValueError:
            raise DataError(f"{where}: not a number in '{s}'") from None
        if not all(math.isfinite(v) for v in vals):
            raise DataError(f"{where}: non-finite value (NaN or inf) in the pose: '{s}'")
        _check_float32(vals, where, s)
        yield PoseLine(lineno, where, toks, np.array(vals[:3]), np.array(vals[3:], dtype=np.float64))


_F32_MAX = float(np.finfo(np.float32).max)


def _check_float32(vals, where: str, line: str) -> None:
    """Labels are float32 (Caffe's Datum.float_data): a value past 3.4e38 would be stored as inf
    (1e39), and one that large overflows the quaternion's norm (1e300 1e300 0 0)."""
    big = [v for v in vals if abs(v) > _F32_MAX]
    if big:
        raise DataError(f"{where}: {big[0]:g} is beyond what a float32 label holds "
                        f"(|x| <= {_F32_MAX:.7g}): '{line.strip()}'")


def _is_pose_line(s: str) -> bool:
    toks = s.split()
    if len(toks) != 8:
        return False
    try:
        [float(t) for t in toks[1:]]
    except ValueError:
        return False
    return True


# -- rotations ----------------------------------------------------------------------------------

def rotation_world_cam(quat, kind: str) -> np.ndarray:
    """(..., 3, 3) camera-to-world rotation of frame quaternions (w, x, y, z) of a dataset kind.

    7-Scenes frames carry the quaternion of the pose.txt camera-to-world block; Cambridge frames
    carry the file's quaternion, which is world-to-camera (see :func:`geometry.pose_from_cambridge`),
    so its matrix is transposed."""
    R = geometry.quat_to_matrix(geometry.normalize_quat(np.asarray(quat, dtype=np.float64)))
    return np.swapaxes(R, -1, -2) if kind == "cambridge" else R


def manifest_source(scene: Scene) -> dict:
    """The manifest's record of where a scene's poses came from (the dataset's own files, or
    ``scene.label_source``, e.g. PoseNet's split files with their assumed convention)."""
    own = ("pose.txt 3x3 block (camera-to-world)" if scene.kind == "7scenes"
           else "dataset_*.txt W P Q R as given")
    src = scene.label_source or {"name": "pose.txt" if scene.kind == "7scenes" else "dataset_txt"}
    rot = (f"{src['name']}: {src['rotation']}" if scene.label_source and "rotation" in src else own)
    return {"rotation_source": rot, "label_source": src}


def sequence_id(frame: Frame) -> str:
    """The trajectory a frame belongs to: the first folder of its name ('seq-01', 'seq3')."""
    return frame.name.split("/", 1)[0] if "/" in frame.name else ""


def scene_rotations(scene: Scene) -> tuple[dict, dict]:
    """({split: (N, 3, 3) R_world_cam}, {split: per-frame sequence ids}) of a :class:`Scene`,
    frames in file order (the order of the trajectories, which a pose report needs)."""
    rots, seqs = {}, {}
    for split, frames in scene.frames.items():
        if not frames:
            continue
        rots[split] = rotation_world_cam(np.stack([f.quat for f in frames]), scene.kind)
        seqs[split] = np.array([sequence_id(f) for f in frames])
    return rots, seqs
