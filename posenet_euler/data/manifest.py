"""The manifest of an LMDB build: what its labels are, how its images were sized, where its files are.

``<data>/lmdb/<name>/manifest.json`` sits beside ``train_lmdb/``, ``test_lmdb/``, their
``*_frames.txt`` (key -> image of the scene) and ``mean.binaryproto``. :class:`Manifest` is the one
reader and writer of that file (the LMDB writer, the evaluation, the baseline and ``predict`` use
it), and :func:`lmdb_name` the one rule naming the folder, so that builds with other label layouts,
sizes or Euler conventions never land on one another (``fire``, ``fire_quaternion``,
``synthetic_85x64``, ``fire_YXZ``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError, DataError
from ..files import atomic_write
from ..inputs import read_input
from ..pose.conventions import EulerConvention, for_dataset, from_manifest
from .labels import canonical_layout

MANIFEST_LIMIT = 64 << 20          # bytes; a manifest is a few KB
FILENAME = "manifest.json"
DEFAULT_RESIZE = (455, 256)        # (width, height), PoseNet's cv2.resize(X, (455, 256))


# -- sizes ------------------------------------------------------------------------------------

RESIZE_MAX_PIXELS = 1 << 24


def _check_resize_size(text, w: int, h: int) -> None:
    """The resized frames, their mean and its uint32 sums are held in memory: at most 8,192 a
    side and 2**24 pixels (4096 x 4096; 16384 x 16384 had the build killed by the OOM killer
    with 20 GiB available: a uint32 sum of 3 x 2**28 values per chunk is 3 GiB)."""
    if max(w, h) > 8192 or w * h > RESIZE_MAX_PIXELS:
        raise ConfigError(f"--resize '{text}': at most 8192 pixels a side and "
                          f"{RESIZE_MAX_PIXELS:,} pixels in all (455x256 is PoseNet's)")


def parse_resize(text) -> tuple | int | None:
    """'455x256' → (455, 256) (width, height); '256' → 256 (shorter side); 'none' or '0' → None."""
    if text is None or isinstance(text, (tuple, int)):
        return None if text == 0 else text
    s = str(text).strip().lower()
    if s.startswith("shorter side "):
        s = s[len("shorter side "):]
    if s in ("", "none", "0", "no", "off"):
        return None
    try:
        if "x" in s:
            w, h = (int(v) for v in s.split("x", 1))
            if w > 0 and h > 0:
                _check_resize_size(text, w, h)
                return (w, h)
        else:
            v = int(s)
            if v > 0:
                _check_resize_size(text, v, v)
                return v
    except ValueError:
        pass
    raise ConfigError(f"--resize '{text}': use WIDTHxHEIGHT (e.g. 455x256), the shorter side "
                      f"(e.g. 256) or 'none'")


def resize_text(spec) -> str:
    """The manifest's spelling of a resize: '455x256', 'shorter side 256' or 'none'."""
    spec = parse_resize(spec)
    if spec is None:
        return "none"
    if isinstance(spec, tuple):
        return f"{spec[0]}x{spec[1]}"
    return f"shorter side {spec}"


# -- folder names -----------------------------------------------------------------------------

def lmdb_name(scene: str, layout: str = "euler", resize="455x256", euler_seq: str = "ZYX",
              rotation: str | None = None) -> str:
    """The folder name of a scene's LMDB build: the scene for the paper's 455×256 ZYX Euler
    labels, a suffix for anything else (``_85x64``, ``_quaternion``, ``_YXZ``,
    ``_world-to-camera``), so no two builds share a folder."""
    name = scene
    size = resize_text(resize)
    if size != resize_text(DEFAULT_RESIZE):
        name += "_" + size.replace("shorter side ", "short")
    if canonical_layout(layout) != "euler":
        return name + "_quaternion"
    if euler_seq != "ZYX":
        name += f"_{euler_seq}"
    if rotation is not None:
        name += f"_{rotation}"
    return name


def lmdb_dir(data_root, scene: str, layout: str = "euler", resize="455x256",
             euler_seq: str = "ZYX", rotation: str | None = None) -> Path:
    """``<data>/lmdb/<lmdb_name(...)>``."""
    return Path(data_root) / "lmdb" / lmdb_name(scene, layout, resize, euler_seq, rotation)


# -- the manifest -----------------------------------------------------------------------------

@dataclass
class Manifest:
    """One build's manifest.json. ``extra`` keeps every other key (pose report, build figures,
    commands) so a manifest read and written again is unchanged."""

    lmdb_dir: Path                          # the folder holding manifest.json
    scene: str | None = None
    dataset: str = "7scenes"                # "7scenes" or "cambridge"
    label_layout: str | None = None         # "euler" or "quaternion"
    convention: EulerConvention | None = None   # of the Euler labels (and the pose report)
    resize: str | None = None               # resize_text of the build
    mean_file: str | None = "mean.binaryproto"
    splits: dict = field(default_factory=dict)   # split -> {lmdb, frames, count, ...}
    extra: dict = field(default_factory=dict)

    KEYS = ("scene", "dataset", "label_layout", "euler_convention", "resize", "mean_file",
            "splits")

    # -- reading --------------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return Path(self.lmdb_dir) / FILENAME

    @classmethod
    def from_dict(cls, doc: dict, lmdb_dir, where: str | None = None) -> "Manifest":
        where = where or str(Path(lmdb_dir) / FILENAME)
        if not isinstance(doc, dict):
            raise DataError(f"{where}: not a manifest (a JSON object expected)")
        layout = doc.get("label_layout")
        try:
            layout = canonical_layout(layout) if layout else None
        except ConfigError as exc:
            raise DataError(f"{where}: {exc}") from None
        return cls(lmdb_dir=Path(lmdb_dir), scene=doc.get("scene"),
                   dataset=str(doc.get("dataset") or "7scenes"), label_layout=layout,
                   convention=from_manifest(doc, where=where), resize=doc.get("resize"),
                   mean_file=doc.get("mean_file"), splits=dict(doc.get("splits") or {}),
                   extra={k: v for k, v in doc.items() if k not in cls.KEYS})

    @classmethod
    def read(cls, lmdb_dir) -> "Manifest":
        """The manifest of a build folder; DataError naming the file when it is missing or bad."""
        path = Path(lmdb_dir) / FILENAME
        if not path.exists():
            raise DataError(f"{path}: no manifest (build the folder with `posenet-euler lmdb`)")
        try:        # bounded and regular-only (a FIFO or a folder is named, never opened)
            doc = json.loads(read_input(path, "manifest", MANIFEST_LIMIT, DataError))
        except RecursionError:      # '[[[[...' deeper than the interpreter's stack
            raise DataError(f"{path}: cannot read the manifest (nested too deeply)") from None
        except ValueError as exc:
            raise DataError(f"{path}: cannot read the manifest ({exc})") from None
        return cls.from_dict(doc, lmdb_dir, str(path))

    @classmethod
    def find(cls, path) -> "Manifest | None":
        """The manifest of a build folder or of one of its LMDBs (the folder above), or None."""
        p = Path(path).resolve()
        for folder in (p, p.parent):
            if (folder / FILENAME).is_file():
                return cls.read(folder)
        return None

    # -- writing --------------------------------------------------------------------------------
    ORDER = ("scene", "dataset", "source", "created", "command", "label_layout", "label_fields",
             "euler_convention", "quaternion_convention", "rotation_source", "resize",
             "image_shape_chw", "encoded", "key_format", "mean_file", "seed", "splits",
             "pose_report", "pose_plot", "build")

    def to_dict(self) -> dict:
        own = {"scene": self.scene, "dataset": self.dataset, "label_layout": self.label_layout,
               "euler_convention": self.convention.to_dict() if self.convention else None,
               "resize": self.resize, "mean_file": self.mean_file, "splits": self.splits}
        merged = {**self.extra, **own}
        doc = {k: merged[k] for k in self.ORDER if k in merged}
        doc.update({k: v for k, v in merged.items() if k not in doc})
        return doc

    def write(self, folder=None) -> Path:
        """``manifest.json`` into ``folder`` (default: its own), atomically."""
        path = Path(folder or self.lmdb_dir) / FILENAME
        atomic_write(path, json.dumps(self.to_dict(), indent=2) + "\n", what="manifest")
        return path

    # -- what it says ---------------------------------------------------------------------------
    def euler_convention(self) -> EulerConvention:
        """The labels' convention; a manifest without one was built with the dataset's own."""
        return self.convention or for_dataset(self.dataset)

    def lmdb(self, split: str) -> Path:
        entry = self.splits.get(split) or {}
        return Path(self.lmdb_dir) / entry.get("lmdb", f"{split}_lmdb")

    def mean_path(self) -> Path | None:
        """The mean image beside the LMDBs, when there is one."""
        for name in ([self.mean_file] if self.mean_file else []) + ["mean.binaryproto"]:
            p = Path(self.lmdb_dir) / name
            if p.is_file():
                return p
        return None

    def frames(self, lmdb) -> tuple[dict[str, str], Path | None]:
        """key -> image path (relative to the scene) of one of its LMDBs, from its frames file."""
        lmdb = Path(lmdb)
        cands = [Path(self.lmdb_dir) / s["frames"] for s in self.splits.values()
                 if s.get("lmdb") == lmdb.name and s.get("frames")]
        stem = lmdb.name[:-5] if lmdb.name.endswith("_lmdb") else lmdb.name
        cands += [Path(self.lmdb_dir) / f"{stem}_frames.txt", Path(self.lmdb_dir) / "frames.txt"]
        return read_frames_file(cands)

    def mismatches(self, layout: str | None = None, resize=None,
                   convention: EulerConvention | None = None) -> list[str]:
        """What of ``layout`` / ``resize`` / ``convention`` this build does not have, as
        'what: here X, wanted Y' phrases (empty when everything asked for matches)."""
        out = []
        if layout is not None and self.label_layout != canonical_layout(layout):
            out.append(f"label layout {self.label_layout} (wanted {canonical_layout(layout)})")
        if resize is not None and self.resize != resize_text(resize):
            out.append(f"resize {self.resize} (wanted {resize_text(resize)})")
        if convention is not None and (self.label_layout or "euler") == "euler" \
                and self.euler_convention() != convention:
            out.append(f"Euler convention {self.euler_convention().describe()} (wanted "
                       f"{convention.describe()})")
        return out


def read_frames_file(candidates) -> tuple[dict[str, str], Path | None]:
    """The first existing ``<key> <image>`` list of ``candidates`` as a dict, and its path."""
    for p in candidates:
        p = Path(p)
        if p.is_file():
            try:
                return dict(read_frames_txt(p)), p
            except ValueError as exc:
                raise DataError(f"{p}: not a '<key> <image>' list ({exc})") from None
    return {}, None


def read_frames_txt(path) -> list[tuple[str, str]]:
    """(key, image path relative to the scene) pairs of a ``*_frames.txt``."""
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            k, name = line.split(" ", 1)
            out.append((k, name))
    return out
