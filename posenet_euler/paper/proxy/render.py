"""A Table 1 proxy: synthetic appearance, real motion.

7-Scenes' images cannot be had here, its camera trajectories can (PoseNet's split files). For each
scene the synthetic room of :mod:`posenet_euler.paper.synth` is rendered along that scene's real
train and test trajectories, the small Euler and quaternion nets are trained on the renders with
the same budget, and their errors go beside the paper's Table 1. The labels are the real poses
(7-Scenes' world frame, real metres, the paper's Euler convention), so a scene's gimbal-lock
exposure and its ±180° crossings are the real ones; only the images are synthetic.

Placement (:func:`placement`): the trajectory's mean "up" (minus the mean camera y axis, 7-Scenes'
cameras being held upright) is turned onto the room's +z, and of 12 headings x a grid of floor
offsets the one that leaves the fewest cameras outside the room or inside a box (both with a
0.3 m margin) is kept, nearest to the room's middle on ties; the median camera height is 1.3 m.
Scale: the renderer's room is the synthetic hall (``scene_description()``, 30 x 28 x 12 m); every
length of the trajectory is multiplied by :data:`HALL_SCALE` = 4 before rendering, which gives the
images of the hall's room at a quarter of its size (7.5 x 7 x 3 m, a 7-Scenes-sized room) seen
along the real trajectory in real metres: the renderer has no absolute length but its depth
shading, which is in the hall's units either way.

Each proxy scene is a complete 7-Scenes folder (``seq-NN/frame-NNNNNN.color.png`` at the split
files' names and ``pose.txt`` files written from them by the assumed conversion, see
:mod:`posenet_euler.data.trainval`), built atomically; its LMDBs are built with
``--labels posenet-trainval`` (so the manifest's ``pose_txt_check`` round-trips the conversion).
"""
from __future__ import annotations

import json
import multiprocessing
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from ... import log
from ...data import trainval
from ...files import atomic_write
from ...folders import check_replaceable, clean_stale_folders, is_ours, make_folder, replace_folder, temp_folder

RENDER_KIND = "proxy-render"     # the kind in a render folder's marker (posenet_euler.folders)
from ..synth import render_frame, scene_description

HALL_SCALE = 4.0            # hall metres per real metre (see the module text)
MARGIN_M = 0.3              # real metres kept from walls and boxes
EYE_HEIGHT_M = 1.3          # median camera height over the floor, real metres
SIZE = (85, 64)             # the small nets' LMDB size (caffe_models/*_small)
RENDER_SCALE = 2.0          # ray-cast at 170x128, then downsampled: no aliasing at 85x64
_YAWS = np.radians(np.arange(0, 360, 30))
_GRID_M = 0.25


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b (Rodrigues)."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _bad(P: np.ndarray, room: dict, margin: float) -> np.ndarray:
    """(..., N) points (hall metres) outside the room shrunk by margin or in a box grown by it."""
    lo, hi = np.array(room["room_min"]) + margin, np.array(room["room_max"]) - margin
    bad = np.any((P < lo) | (P > hi), axis=-1)
    for box in room["objects"]:
        blo, bhi = np.array(box["min"]) - margin, np.array(box["max"]) + margin
        bad |= np.all((P > blo) & (P < bhi), axis=-1)
    return bad


def placement(T: np.ndarray, room: dict | None = None, step: int = 10) -> dict:
    """Where the real poses ``T`` (N, 4, 4, camera-to-world, metres) go in the hall: the 4x4
    ``A`` with ``render pose = A @ T`` (lengths in hall metres), and how many of every
    ``step``-th camera it leaves outside the room or in a box (``violations``)."""
    room = room or scene_description()
    R, C = T[:, :3, :3], T[:, :3, 3]
    up = -R[:, :, 1].mean(axis=0)
    G = _rotation_onto(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
    lo, hi = np.array(room["room_min"]), np.array(room["room_max"])
    mid = (lo + hi) / 2
    k, m = HALL_SCALE, HALL_SCALE * MARGIN_M
    sample = C[::step]
    gx = np.arange(lo[0] + m, hi[0] - m + 1e-9, k * _GRID_M)
    gy = np.arange(lo[1] + m, hi[1] - m + 1e-9, k * _GRID_M)
    offsets = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    offsets = np.concatenate([offsets, np.zeros((len(offsets), 1))], axis=1)
    best = None
    for yaw in _YAWS:
        M = _yaw(yaw) @ G
        P = k * sample @ M.T
        base = np.array([0.0, 0.0, k * EYE_HEIGHT_M]) - np.median(P, axis=0)
        cand = (P + base)[None] + offsets[:, None]            # (offsets, cameras, 3)
        n_bad = _bad(cand, room, m).sum(axis=1)
        far = np.linalg.norm(cand[:, :, :2].mean(axis=1) - mid[:2], axis=1)
        i = int(np.lexsort((far, n_bad))[0])
        key = (int(n_bad[i]), float(far[i]))
        if best is None or key < best[0]:
            best = (key, M, base + offsets[i])
    (n_bad, _), M, shift = best
    A = np.eye(4)
    A[:3, :3] = M
    A[:3, 3] = shift
    return {"A": A, "violations": n_bad, "checked": int(len(sample)), "hall_scale": k}


def render_pose(A: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The hall pose to render for real pose(s) T: rotation A R, centre k (A_R t) + A_t."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, :3] = A[:3, :3] @ out[..., :3, :3]
    out[..., :3, 3] = HALL_SCALE * out[..., :3, 3] @ A[:3, :3].T + A[:3, 3]
    return out


def _pose_text(T) -> str:
    """7-Scenes' pose.txt form: 4 rows of %.7e values, each followed by a tab."""
    return "".join("".join(f"{v:.7e}\t" for v in row) + "\n" for row in T)


def _render_task(task):
    path, pose, size, scale = task
    img = render_frame(pose, size[0], size[1], scale=scale)
    if not cv2.imwrite(path, img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"proxy: could not write {path}")


def _worker_init():
    cv2.setNumThreads(1)


def render_proxy_scene(scene: str, trainval_dir, out, every: int = 1, workers: int = 2,
                       size: tuple[int, int] = SIZE, render_scale: float = RENDER_SCALE) -> dict:
    """Render ``scene``'s real trajectories (every ``every``-th frame of each split file) into
    the 7-Scenes folder ``out`` at ``size`` (width, height; ray-cast at ``render_scale`` times
    that); returns (and writes as ``proxy.json``) what was done."""
    t0 = time.perf_counter()
    out = Path(out)
    sc = trainval.load_trainval_scene(scene, trainval_dir, images=False, every=every)
    frames = [f for split in ("train", "test") for f in sc.frames[split]]
    T = trainval.pose_from_trainval(np.stack([f.position for f in frames]),
                                    np.stack([f.quat for f in frames]))
    place = placement(T)
    if place["violations"]:
        log.warning(f"proxy {scene}: {place['violations']} of {place['checked']} sampled cameras "
                    f"are outside the room or inside a box")
    hall = render_pose(place["A"], T)
    check_replaceable(out, RENDER_KIND, "renders", "give the proxy another data folder, or "
                                                   "remove it yourself if you no longer need it")
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_folders(out, RENDER_KIND)
    tmp = temp_folder(out)
    make_folder(tmp, RENDER_KIND)
    try:
        tasks = []
        for f, Tw, Th in zip(frames, T, hall):
            img = tmp / f.name
            img.parent.mkdir(exist_ok=True)
            img.with_name(img.name.replace(".color.png", ".pose.txt")).write_text(_pose_text(Tw))
            tasks.append((str(img), Th, tuple(size), render_scale))
        for split, name in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
            seqs = sorted({f.name.split("/")[0] for f in sc.frames[split]})
            (tmp / name).write_text("".join(f"sequence{int(s[4:])}\n" for s in seqs))
        from ...data.progress import Progress
        log.info(f"proxy {scene}: rendering {len(tasks)} frames at {size[0]}x{size[1]} "
                 f"(1 in {every} of the split files, {workers} process(es))")
        prog = Progress(len(tasks), f"Rendering {scene}")
        if workers <= 1:
            for t in tasks:
                _render_task(t)
                prog.update()
        else:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init) as pool:
                for _ in pool.imap_unordered(_render_task, tasks, chunksize=16):
                    prog.update()
        prog.close()
        info = {"scene": scene, "every": every, "frames": {s: len(sc.frames[s]) for s in sc.frames},
                "size": list(size), "render_scale": render_scale, "hall_scale": HALL_SCALE,
                "placement_A": place["A"].tolist(), "violations": place["violations"],
                "checked": place["checked"], "split_files": {k: str(v) for k, v in
                                                             sc.split_files.items()},
                "seconds": round(time.perf_counter() - t0, 1)}
        (tmp / "proxy.json").write_text(json.dumps(info, indent=2) + "\n")
        replace_folder(tmp, out, RENDER_KIND)
    except BaseException:
        if is_ours(tmp, RENDER_KIND):
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


MODELS = (("euler", "posenet_euler_small"), ("quaternion", "posenet_quaternion_small"))


def prepare_scene(scene: str, trainval_dir, *, data, every: int = 1, workers: int = 2,
                  euler_seqs=("ZYX",), builds=None, size: tuple[int, int] = SIZE,
                  render_scale: float = RENDER_SCALE) -> dict:
    """Render ``scene`` (unless rendered with the same ``every`` and ``size``) and build the
    LMDBs from the split files (``--labels posenet-trainval``): ``builds`` [(model, Euler
    sequence)], default both small nets (the Euler net's in each of ``euler_seqs``); an LMDB
    whose manifest exists is kept. Returns proxy.json."""
    from ...data.lmdb_check import BUILD_KIND
    from ...data.lmdb_writer import BuildOptions, build_scene
    from .. import experiment

    folder = Path(data) / "7scenes" / scene
    info_path = folder / "proxy.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else None
    if info is None or info.get("every") != every or info.get("size", list(SIZE)) != list(size):
        info = render_proxy_scene(scene, trainval_dir, folder, every=every, workers=workers,
                                  size=size, render_scale=render_scale)
        for old in (Path(data) / "lmdb").glob(f"{scene}_*"):      # LMDBs of an earlier render
            if is_ours(old, BUILD_KIND):                          # only builds we made
                shutil.rmtree(old, ignore_errors=True)
    if builds is None:
        builds = [(MODELS[0][1], seq) for seq in euler_seqs] + [(MODELS[1][1], "ZYX")]
    for model, seq in builds:
        spec = experiment.model_spec(model)
        db = experiment.lmdb_dir(data, scene, spec, seq)
        if not (db / "manifest.json").is_file():
            log.info(f"proxy {scene}: building {db} ({spec.layout} labels, {seq}, "
                     f"{spec.resize})")
            sc = trainval.load_trainval_scene(scene, trainval_dir, data=data, every=every)
            build_scene(sc, db, BuildOptions(layout=spec.layout, resize=spec.resize,
                                             workers=workers, progress=False, euler_seq=seq),
                        command=f"posenet-euler lmdb {scene} --data {data} --labels "
                                f"{trainval.SOURCE} {trainval_dir} --layout {spec.layout} "
                                f"--euler-seq {seq} --resize {spec.resize} --out {db}")
    return info


def scale_schedule(solver_path, shipped_path) -> None:
    """Scale a resolved solver's multistep ``stepvalue``s by its ``max_iter`` over that of the
    model's shipped solver, so a shorter run keeps the shipped schedule's shape (the small nets
    drop the rate at 1/2 and 3/4 of 2400 iterations; the second drop steadies the last tests)."""
    from google.protobuf import text_format

    from ...caffe.io import read_solver_param

    sp, shipped = read_solver_param(solver_path), read_solver_param(shipped_path)
    if sp.lr_policy != "multistep" or sp.max_iter == shipped.max_iter:
        return
    steps = [max(1, round(v * sp.max_iter / shipped.max_iter)) for v in shipped.stepvalue]
    del sp.stepvalue[:]
    sp.stepvalue.extend(steps)
    atomic_write(solver_path, text_format.MessageToString(sp))


def write_json(path, doc) -> None:
    atomic_write(path, json.dumps(doc, indent=2) + "\n")
