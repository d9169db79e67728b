"""Scene → LMDB of Caffe Datums, the mean image and a manifest, built atomically.

One Datum per frame, keys ``%010d``, uint8 BGR CHW pixels resized like PoseNet's
create_posenet_lmdb_dataset.py (``cv2.resize`` to 455x256, bilinear), the pose in ``float_data``.
Decoding and resizing run in a process pool (ordered, a bounded window of chunks so memory does not
grow with the scene); the main process writes the LMDB and keeps a float64 running sum for the mean.
Everything is built in ``<target>.tmp-<pid>`` and renamed onto the target only when complete.

Euler labels follow an :class:`~posenet_euler.pose.conventions.EulerConvention` (default: the paper's,
Z-Y'-X'' of the dataset's own rotation in degrees), recorded in the manifest
(:class:`~posenet_euler.data.manifest.Manifest`) with a pose report per split (angle ranges, wrap
jumps, gimbal lock; also logged) and ``pose_angles.png``.

:func:`build_layouts` writes several label layouts of one scene from one decode of each image (the
Datum's pixels are shared, only ``float_data`` differs): ``make lmdb`` builds the Euler and the
quaternion LMDBs that way.
"""
from __future__ import annotations

import collections
import datetime as _dt
import os
import shutil
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import cv2
import lmdb
import numpy as np

from .. import log
from ..caffe import caffe_pb2
from ..pose.conventions import EulerConvention, for_dataset
from ..errors import ConfigError, DataError
from ..image_size import check_image_pixels
from ..processes import importing_main_in_worker
from ..pose.report import format_report, plot_histograms, pose_report
from .scene_checks import add_to_reports
from . import labels as _labels
from ..files import atomic_write
from ..folders import clean_stale_folders, is_ours, make_folder, replace_folder, temp_folder
from .lmdb_check import BUILD_KIND, build_error, refuse_if_in_use, refuse_unless_ours
from .manifest import DEFAULT_RESIZE, Manifest, parse_resize, read_frames_txt, resize_text
from .lmdb_pool import close_pool, dead_workers_error, make_pool
from .progress import Progress
from .scenes import Frame, Scene, manifest_source, scene_rotations

__all__ = ["BuildOptions", "Progress", "build_scene", "build_layouts", "write_split", "write_mean",
           "mean_blob", "parse_resize", "resize_text", "resize_image", "read_frames_txt",
           "DEFAULT_RESIZE"]

KEY_FORMAT = "%010d"
POSE_PLOT = "pose_angles.png"
_INITIAL_MAP_SIZE = 64 << 20


# -- options ------------------------------------------------------------------------------------

def resize_image(img: np.ndarray, spec) -> np.ndarray:
    if spec is None:
        return img
    h, w = img.shape[:2]
    if isinstance(spec, tuple):
        size = spec
    else:
        s = int(spec)
        size = (s, int(h * s / w + 0.5)) if w < h else (int(w * s / h + 0.5), s)
    if size == (w, h):
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)


@dataclass
class BuildOptions:
    layout: str = "euler"
    resize: tuple | int | None = DEFAULT_RESIZE
    encoded: str | None = None       # None (raw), "png" or "jpg"
    workers: int | None = None       # None: all cores; <= 1: in this process
    seed: int = 0
    chunk: int = 8                   # frames per worker task and per write transaction
    map_size: int = _INITIAL_MAP_SIZE
    progress: bool = True
    euler_seq: str = "ZYX"           # any of conventions.SEQUENCES
    rotation: str | None = None      # None: the dataset's own (conventions.for_dataset)
    pose_plot: bool = True           # write POSE_PLOT, the histogram of the Euler labels

    def check(self) -> "BuildOptions":
        self.layout = _labels.canonical_layout(self.layout)
        self.convention("7scenes")       # ConfigError now for a bad --euler-seq / --rotation
        self.resize = parse_resize(self.resize)
        if self.encoded is not None:
            self.encoded = str(self.encoded).lower().lstrip(".")
            if self.encoded == "jpeg":
                self.encoded = "jpg"
            if self.encoded not in ("png", "jpg"):
                raise ConfigError(f"--encoded '{self.encoded}': use png or jpg")
        if self.workers is None:
            self.workers = os.cpu_count() or 1
        if not 0 <= int(self.seed) < 2 ** 63:
            raise ConfigError(f"--seed {self.seed}: the shuffle seed is 0 to 2**63 - 1")
        return self

    def convention(self, kind: str) -> EulerConvention:
        """The Euler convention of a scene of dataset ``kind``'s labels under these options."""
        return for_dataset(kind, seq=self.euler_seq, rotation=self.rotation)


# -- worker side --------------------------------------------------------------------------------

def _process_chunk(task):
    """Decode, resize, serialize. Returns (per label layout a Datum bytes list, uint32 pixel sum or
    None, shapes, CPU seconds spent)."""
    t0 = time.process_time()
    items, resize, encoded, want_sum = task
    out, shapes, total = [[] for _ in (items[0][1] if items else ())], [], None
    for path, labels in items:
        check_image_pixels(path, DataError)
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: cannot read image (missing, truncated or not an image)")
        img = resize_image(img, resize)
        chw = np.ascontiguousarray(img.transpose(2, 0, 1))
        d = caffe_pb2.Datum()
        if encoded:
            ok, buf = cv2.imencode("." + encoded, img)
            if not ok:
                raise DataError(f"{path}: cannot encode as {encoded}")
            d.data = buf.tobytes()
            d.encoded = True
            if encoded == "jpg" and want_sum:   # the mean is of what the LMDB holds, decoded
                chw = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).transpose(2, 0, 1))
        else:
            d.channels, d.height, d.width = chw.shape
            d.data = chw.tobytes()
        for k, label in enumerate(labels):     # one decode, one Datum per label layout
            d.ClearField("float_data")
            d.float_data.extend(label)
            out[k].append(d.SerializeToString())
        shapes.append(chw.shape)
        if want_sum:
            if total is None:
                # uint16 holds 257 images' sums and halves what goes back through the pipe
                total = chw.astype(np.uint16 if len(items) <= 257 else np.uint32)
            elif chw.shape == total.shape:
                total += chw
            # a size mismatch is reported by the main process from ``shapes``
    return out, total, shapes, time.process_time() - t0


# -- main side (the pool: lmdb_pool.py) ------------------------------------------------------------

def _results(tasks, pool, workers: int):
    """Chunk results in task order; at most ~2 chunks per worker in flight."""
    if pool is None:
        for t in tasks:
            yield _process_chunk(t)
        return
    window = collections.deque()
    it = iter(tasks)
    try:
        for t in it:
            window.append(pool.submit(_process_chunk, t))
            if len(window) >= 2 * workers + 1:
                break
        while window:
            res = window.popleft().result()
            for t in it:
                window.append(pool.submit(_process_chunk, t))
                break
            yield res
    except BrokenProcessPool as exc:
        raise dead_workers_error(exc) from None


def _put_chunk(env, start: int, values: list[bytes]) -> None:
    """One transaction per chunk; on a full map the transaction is retried with twice the map."""
    while True:
        txn = env.begin(write=True)
        try:
            for j, v in enumerate(values):
                txn.put((KEY_FORMAT % (start + j)).encode("ascii"), v, append=True)
            txn.commit()
            return
        except lmdb.MapFullError:
            txn.abort()
            env.set_mapsize(env.info()["map_size"] * 2)
        except BaseException:
            txn.abort()
            raise


def write_split(path, frames: list[Frame], opts: BuildOptions, *, shuffle: bool,
                want_mean: bool, frames_txt=None, label: str = "", pool=None,
                kind: str = "7scenes", layouts=None) -> dict:
    """Write one LMDB per label layout (``path`` one folder, or a list of folders, one per entry
    of ``layouts``; default ``opts.layout``) of frames of a dataset ``kind``, decoding each image
    once (in ``pool`` when given). Returns {'count', 'shape', 'mean' (or None), 'order',
    'seconds', 'decode_cpu_s'}."""
    t_start = time.perf_counter()
    layouts = list(layouts or [opts.layout])
    paths = [Path(p) for p in (path if isinstance(path, (list, tuple)) else [path])]
    texts = [Path(p) for p in (frames_txt if isinstance(frames_txt, (list, tuple))
                               else ([frames_txt] if frames_txt else []))]
    if len(paths) != len(layouts):
        raise ConfigError(f"{len(paths)} LMDB folders for {len(layouts)} label layouts")
    order = (np.random.default_rng(opts.seed).permutation(len(frames)) if shuffle
             else np.arange(len(frames)))
    conv = opts.convention(kind)
    vecs = [[_labels.label_vector(f.position, f.quat, lay, conv, kind).tolist() for lay in layouts]
            for f in frames]
    tasks = (([(str(frames[i].image), vecs[i]) for i in order[s:s + opts.chunk]],
              opts.resize, opts.encoded, want_mean) for s in range(0, len(order), opts.chunk))
    envs = []
    for p in paths:
        p.mkdir(parents=True, exist_ok=True)
        envs.append(lmdb.open(str(p), map_size=int(opts.map_size), subdir=True, meminit=False,
                              sync=False, map_async=True, mode=0o664))   # minus the umask, as Caffe
    prog = Progress(len(frames), label or paths[0].name, enabled=opts.progress)
    total, shape, written, cpu = None, None, 0, 0.0
    ftxts = [open(t, "w") for t in texts]
    try:
        for per_layout, part, shapes, chunk_cpu in _results(tasks, pool, int(opts.workers)):
            cpu += chunk_cpu
            for j, s in enumerate(shapes):
                if shape is None:
                    shape = s
                elif s != shape and want_mean:
                    f = frames[order[written + j]]
                    raise DataError(f"{f.image}: image is {'x'.join(map(str, s))} (CxHxW) after "
                                    f"resizing but earlier frames are {'x'.join(map(str, shape))}; "
                                    f"the mean image needs one size (use --resize WxH)")
            for env, values in zip(envs, per_layout):
                if written == 0 and values:
                    # Size the map from the first chunk; doubling on MapFullError covers the rest.
                    est = int(sum(map(len, values)) / len(values) * len(frames) * 1.25) + (16 << 20)
                    if est > env.info()["map_size"]:
                        env.set_mapsize(est)
                _put_chunk(env, written, values)
            if part is not None:
                if total is None:
                    total = np.zeros(part.shape, np.float64)
                total += part
            for ftxt in ftxts:
                for j in range(len(shapes)):
                    ftxt.write(f"{KEY_FORMAT % (written + j)} {frames[order[written + j]].name}\n")
            written += len(shapes)
            prog.update(len(shapes))
        for env in envs:
            env.sync(True)
    finally:
        for env in envs:
            env.close()
        for ftxt in ftxts:
            ftxt.close()
    prog.close()
    mean = (total / written).astype(np.float32)[None] if (want_mean and written) else None
    return {"count": written, "shape": list(shape) if shape else None, "mean": mean,
            "order": order, "seconds": time.perf_counter() - t_start, "decode_cpu_s": cpu}


def mean_blob(mean: np.ndarray) -> caffe_pb2.BlobProto:
    """The BlobProto compute_image_mean writes: legacy num/channels/height/width fields."""
    m = np.asarray(mean, np.float32)
    if m.ndim == 3:
        m = m[None]
    b = caffe_pb2.BlobProto()
    b.num, b.channels, b.height, b.width = m.shape
    b.data.extend(m.ravel().tolist())
    return b


def write_mean(path, mean: np.ndarray) -> None:
    atomic_write(path, mean_blob(mean).SerializeToString(), what="mean image")


def pose_reports(scene: Scene, conv: EulerConvention) -> tuple[dict, dict]:
    """({split: pose report}, {split: (N, 3) label angles}) of a scene's frames in file order
    (trajectory order, whatever order an LMDB stores them in); each report line is logged."""
    rots, seqs = scene_rotations(scene)
    reports, angles = {}, {}
    for split, R in rots.items():
        angles[split] = conv.label_from_matrix(R)
        reports[split] = pose_report(R, conv, sequences=seqs[split])
        for line in format_report(reports[split], title=f"{scene.name} {split}"):
            log.info(line)
    add_to_reports(scene, reports)
    return reports, angles


def build_scene(scene: Scene, out, opts: BuildOptions | None = None, command: str | None = None
                ) -> dict:
    """Write ``out/{train,test}_lmdb``, ``{train,test}_frames.txt``, ``mean.binaryproto``,
    ``pose_angles.png`` and ``manifest.json`` of ``opts.layout``. Returns the manifest (a dict).

    With ``workers > 1`` the decoding runs in a multiprocessing (forkserver) pool, so a script
    calling this must do so under ``if __name__ == "__main__":`` (or pass ``workers=1``); one that
    does not stops with a :class:`DataError` saying so, its workers refusing to build again.
    """
    opts = (opts or BuildOptions()).check()
    return build_layouts(scene, {opts.layout: out}, opts, command)[opts.layout]


def build_layouts(scene: Scene, outs: dict, opts: BuildOptions | None = None,
                  command: str | None = None) -> dict:
    """:func:`build_scene` for several label layouts at once, ``outs`` = {layout: folder}: each
    image is decoded and resized once, the pixels go into every layout's LMDBs, the mean is
    computed once. Each folder is built in its own temporary folder and replaces its target only
    when every one is complete. Returns {layout: manifest dict}."""
    if importing_main_in_worker():
        # before anything touches a folder: this is a decode worker running the user's
        # unguarded script again, and the build that started it is the one to keep
        raise ConfigError("LMDB build called while a worker process imports the main program: "
                          "put the call under `if __name__ == \"__main__\":`, or pass workers=1")
    opts = (opts or BuildOptions()).check()
    layouts = [_labels.canonical_layout(k) for k in outs]
    targets = [Path(outs[k]) for k in outs]
    if len(set(layouts)) != len(layouts) or len({t.resolve() for t in targets}) != len(targets):
        raise ConfigError(f"one folder per label layout, each layout once: {dict(outs)}")
    for target in targets:
        refuse_unless_ours(target)
        refuse_if_in_use(target)
    tmps, tokens, pool, conv = [], [], None, opts.convention(scene.kind)
    try:
        for target in targets:
            target.parent.mkdir(parents=True, exist_ok=True)
            clean_stale_folders(target, BUILD_KIND)
            tmps.append(temp_folder(target))
            tokens.append(make_folder(tmps[-1], BUILD_KIND))
        reports, angles = pose_reports(scene, conv)
        n_chunks = sum(-(-len(f) // opts.chunk) for f in scene.frames.values())
        if n_chunks > 2:          # a pool costs ~0.5 s to start; tiny scenes are done sooner
            pool = make_pool(int(opts.workers))
        splits, shape, decode_cpu = {}, None, 0.0
        t_start = time.perf_counter()
        for split in ("train", "test"):
            if split not in scene.frames:
                continue
            res = write_split([t / f"{split}_lmdb" for t in tmps], scene.frames[split], opts,
                              shuffle=(split == "train"), want_mean=(split == "train"),
                              frames_txt=[t / f"{split}_frames.txt" for t in tmps],
                              label=f"{scene.name} {split}", pool=pool, kind=scene.kind,
                              layouts=layouts)
            decode_cpu += res["decode_cpu_s"]
            if split == "train" and res["mean"] is not None:
                for t in tmps:
                    write_mean(t / "mean.binaryproto", res["mean"])
                shape = res["shape"]
            splits[split] = {"lmdb": f"{split}_lmdb", "frames": f"{split}_frames.txt",
                             "count": res["count"], "image_shape_chw": res["shape"],
                             "order": "shuffled (seed %d)" % opts.seed if split == "train"
                             else "sequence order",
                             "split_file": str(scene.split_files.get(split, ""))}
        n_all = sum(v["count"] for v in splits.values())
        secs = time.perf_counter() - t_start
        build = {
            "workers": int(opts.workers), "seconds": round(secs, 3),
            "frames_per_s": round(n_all / secs, 1) if secs > 0 else None,
            # CPU time of decode + resize + serialize, per frame: what one free core would need.
            "decode_cpu_ms_per_frame": round(1e3 * decode_cpu / n_all, 3) if n_all else None,
            "label_layouts_from_one_decode": layouts,
        }
        manifests = {}
        for layout, target, tmp, token in zip(layouts, targets, tmps, tokens):
            m = _manifest(scene, target, layout, conv, opts, splits, shape, reports, build,
                          command)
            m.extra["folder_token"] = token       # the marker's, so both must agree
            if opts.pose_plot and angles:
                plot_histograms(angles, tmp / POSE_PLOT, conv,
                                title=f"{scene.name}: {conv.describe()}")
                m.extra["pose_plot"] = POSE_PLOT
            m.write(tmp)
            manifests[layout] = m.to_dict()
        close_pool(pool)
        pool = None
        for tmp, target in zip(tmps, targets):
            refuse_unless_ours(target)    # again: it may have changed while we built
            refuse_if_in_use(target)      # and a reader or writer may have opened it
            replace_folder(tmp, target, BUILD_KIND)
    except BaseException as exc:
        close_pool(pool)
        for tmp in tmps:
            if is_ours(tmp, BUILD_KIND):
                shutil.rmtree(tmp, ignore_errors=True)
        raise build_error(targets[0], exc) from None  # disk full, read-only: one line; else exc
    return manifests


def _manifest(scene, target, layout, conv, opts, splits, shape, reports, build, command
              ) -> Manifest:
    return Manifest(
        lmdb_dir=Path(target), scene=scene.name, dataset=scene.kind, label_layout=layout,
        # The convention of the Euler labels (and of the pose report, whatever the layout).
        convention=conv, resize=resize_text(opts.resize),
        mean_file="mean.binaryproto" if shape is not None else None, splits=splits,
        extra={"source": str(Path(scene.root).resolve()),
               "created": _dt.datetime.now().isoformat(timespec="seconds"),
               "command": command or f"build_scene({scene.name!r})",
               "label_fields": _labels.label_fields(layout, conv),
               "quaternion_convention": _labels.QUATERNION_CONVENTION,
               **manifest_source(scene),      # rotation_source, label_source
               "image_shape_chw": shape, "encoded": opts.encoded or "raw",
               "key_format": KEY_FORMAT, "seed": opts.seed, "pose_report": reports,
               "pose_plot": None, "build": build})
