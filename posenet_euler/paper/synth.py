"""A synthetic textured hall (a room scaled 4x) rendered in the exact Microsoft 7-Scenes layout (nothing to download).

Default scene: 4 train x 300 + 2 test x 200 = 1600 frames (seq-01..04 train, seq-05..06 test);
``include_spin`` adds seq-07 (360 frames), listed in no split file unless ``spin_split`` says so.

The room (geometry and textures) is fixed; ``seed`` only drives the trajectories.  Output is
deterministic: the same seed, sizes and generator version give byte-identical files.

The poses and frames are :mod:`.synth_poses`, the room and its renderer :mod:`.synth_room`; this
module writes the scene folder (:func:`render_scene`) and re-exports what other modules use.
"""
from __future__ import annotations

import json
import multiprocessing
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError
from ..image_size import MAX_IMAGE_PIXELS
from ..folders import check_replaceable, clean_stale_folders, is_ours, make_folder, replace_folder, temp_folder

RENDER_KIND = "synth-render"     # the kind in a render folder's marker (posenet_euler.folders)
from .synth_poses import (DEFAULT_FRAMES, HEADING_HALF, PITCH_HALF, REGION_CENTER, REGION_HALF,
                          ROLL_HALF, ROOM_MAX, ROOM_MIN, SCALE, WORLDS, Y_DOWN,
                          _WORLD_TEXT, camera_height, from_world, pose_angles, pose_matrix,
                          to_world, trajectory, world_rotation)
from .synth_room import KINECT, intrinsics, render_frame, scene_description

__all__ = ["render_scene", "render_frame", "intrinsics", "scene_description", "pose_matrix",
           "pose_angles", "trajectory", "camera_height", "world_rotation", "to_world",
           "from_world", "GENERATOR_VERSION", "SCALE", "ROOM_MIN", "ROOM_MAX", "REGION_CENTER",
           "REGION_HALF", "HEADING_HALF", "PITCH_HALF", "ROLL_HALF", "KINECT", "DEFAULT_FRAMES",
           "WORLDS", "Y_DOWN"]

GENERATOR_VERSION = 2

# ----------------------------------------------------------------------------- scene writer

def _pose_text(T) -> str:
    """7-Scenes' pose.txt form: 4 rows of %.7e values, each followed by a tab."""
    return "".join("".join(f"{v:.7e}\t" for v in row) + "\n" for row in T)


def _as_written(T) -> np.ndarray:
    """The pose exactly as its text reads back, so a frame is rendered from its own pose file."""
    return np.array([[float(f"{v:.7e}") for v in row] for row in T])


def _render_task(task):
    path, pose, width, height, scale = task
    img = render_frame(pose, width, height, scale=scale)
    if not cv2.imwrite(path, img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"synth: could not write {path}")
    return path


def _worker_init():
    cv2.setNumThreads(1)     # one frame per process: threads inside would only contend


def _exists(out):
    return ConfigError(f"synth: {out} exists (pass overwrite=True / --overwrite to replace it)")


def _frame_counts(frames_per_sequence):
    counts = dict(DEFAULT_FRAMES)
    if isinstance(frames_per_sequence, int):
        counts = {k: frames_per_sequence for k in counts}
    elif frames_per_sequence is not None:
        unknown = set(frames_per_sequence) - set(counts)
        if unknown:
            raise ConfigError(f"synth: frames_per_sequence has unknown kinds {sorted(unknown)}")
        counts.update(frames_per_sequence)
    if any(int(v) < 1 for v in counts.values()):
        raise ConfigError(f"synth: frames per sequence must be >= 1 (got {counts})")
    return {k: int(v) for k, v in counts.items()}


def render_scene(out_dir, seed: int = 0, train_sequences: int = 4, test_sequences: int = 2,
                 frames_per_sequence=None, width: int = 640, height: int = 480, workers: int = 2,
                 include_spin: bool = False, spin_split: str | None = None, overwrite: bool = False,
                 progress=None, scale: float = 0.5, world: str = "z-up") -> dict:
    """Render the synthetic room as a 7-Scenes scene folder at ``out_dir``; returns a summary.

    ``frames_per_sequence``: an int for every sequence or a dict by kind (default train 300, test
    200, spin 360).  Sequences are numbered train first, then test, then spin (seq-01, ...); the
    spin sequence is listed in no split file unless ``spin_split`` is 'train' or 'test'.
    ``world``: the pose files' world frame, "z-up" (the room's) or "y-down" (``W @ T``, see the
    module text); each frame is rendered from its pose file's text taken back to the room frame.
    Rendering goes to ``<out_dir>.tmp-<pid>`` beside it and is renamed into place only when
    complete; an existing ``out_dir`` is replaced only with ``overwrite=True``.
    ``progress(done, total)`` is called after each frame; an exception raised there (or anywhere)
    aborts and removes the partial render.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    counts = _frame_counts(frames_per_sequence)
    if spin_split not in (None, "train", "test"):
        raise ConfigError(f"synth: spin_split must be None, 'train' or 'test' (got {spin_split!r})")
    W = world_rotation(world)
    if train_sequences < 1 or test_sequences < 0 or width < 1 or height < 1:
        raise ConfigError("synth: need train_sequences >= 1, test_sequences >= 0, a positive size")
    if max(width, height) > 16384 or width * height > MAX_IMAGE_PIXELS:
        raise ConfigError(f"synth: {width} x {height} frames: at most 16384 pixels a side and "
                          f"{MAX_IMAGE_PIXELS:,} in all (the renderer holds a frame in memory; "
                          f"7-Scenes' frames are 640 x 480)")
    if seed < 0 or seed >= 2 ** 63:
        raise ConfigError(f"synth: --seed {seed}: use 0 to 2**63 - 1")
    if out.exists() and not overwrite:
        raise _exists(out)
    check_replaceable(out, RENDER_KIND, "renders", "render into another folder, or remove it "
                                                   "yourself if you no longer need it")
    seqs = ([("train", i) for i in range(train_sequences)]
            + [("test", i) for i in range(test_sequences)])
    if include_spin:
        seqs.append(("spin", 0))
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_folders(out, RENDER_KIND)          # others' killed renders too (markers say so)
    tmp = temp_folder(out)
    make_folder(tmp, RENDER_KIND)
    try:
        tasks, meta = [], []
        splits = {"train": [], "test": []}
        for number, (kind, index) in enumerate(seqs, 1):
            poses = trajectory(kind, counts[kind], seed, index)
            seq_dir = tmp / f"seq-{number:02d}"
            seq_dir.mkdir()
            for f, T in enumerate(poses):
                T = _as_written(to_world(T, world))
                (seq_dir / f"frame-{f:06d}.pose.txt").write_text(_pose_text(T))
                tasks.append((str(seq_dir / f"frame-{f:06d}.color.png"), from_world(T, world),
                              width, height, scale))
            split = kind if kind != "spin" else spin_split
            if split:
                splits[split].append(f"sequence{number}")
            meta.append({"name": seq_dir.name, "kind": kind, "index": index,
                         "frames": len(poses), "split": split})
        for split, names in splits.items():
            (tmp / f"{split.capitalize()}Split.txt").write_text("".join(n + "\n" for n in names))
        total = len(tasks)
        if workers <= 1:
            for done, task in enumerate(tasks, 1):
                _render_task(task)
                if progress:
                    progress(done, total)
        else:
            ctx = multiprocessing.get_context("spawn")   # fork under torch/cv2 threads can hang
            with ctx.Pool(workers, initializer=_worker_init) as pool:
                for done, _ in enumerate(pool.imap_unordered(_render_task, tasks, chunksize=4), 1):
                    if progress:
                        progress(done, total)
        summary = {
            "generator": "posenet_euler.synth", "version": GENERATOR_VERSION, "seed": seed,
            "width": width, "height": height, "render_scale": scale,
            "intrinsics": intrinsics(width, height),
            "world": world, "world_frame": _WORLD_TEXT[world],
            # room coordinates (those of "room" and "region") -> pose-file world coordinates
            "world_rotation": W.tolist(),
            "camera_frame": "x right, y down, z forward (7-Scenes/OpenCV); pose = camera-to-world",
            "region": {"center": REGION_CENTER.tolist(), "half_xy": REGION_HALF.tolist(),
                       "heading_half_deg": HEADING_HALF, "pitch_half_deg": PITCH_HALF,
                       "roll_half_deg": ROLL_HALF},
            "room": scene_description(), "sequences": meta,
            "train_split": splits["train"], "test_split": splits["test"],
            "frames": total,
        }
        (tmp / "scene.json").write_text(json.dumps(summary, indent=2) + "\n")
        if out.exists() and not overwrite:      # appeared while rendering
            raise _exists(out)
        replace_folder(tmp, out, RENDER_KIND)
    except BaseException:
        if is_ours(tmp, RENDER_KIND):
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.update(out_dir=str(out), seconds=time.perf_counter() - t0,
                   train_sequences=len(splits["train"]), test_sequences=len(splits["test"]))
    return summary

