"""Scene → LMDB of Caffe Datums, the mean image and a manifest, built atomically.

One Datum per frame, keys ``%010d``, uint8 BGR CHW pixels resized like PoseNet's
create_posenet_lmdb_dataset.py (``cv2.resize`` to 455x256, bilinear), the pose in ``float_data``.
Decoding and resizing run in a process pool (ordered, a bounded window of chunks so memory does not
grow with the scene); the main process writes the LMDB and keeps a float64 running sum for the mean.
Everything is built in ``<target>.tmp-<pid>`` and renamed onto the target only when complete.
"""
from __future__ import annotations

import collections
import ctypes
import datetime as _dt
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import lmdb
import numpy as np

from ..caffe import caffe_pb2
from ..errors import ConfigError, DataError
from . import labels as _labels
from .scenes import Frame, Scene

DEFAULT_RESIZE = (455, 256)        # (width, height), PoseNet's cv2.resize(X, (455, 256))
KEY_FORMAT = "%010d"
_INITIAL_MAP_SIZE = 64 << 20


# -- options ------------------------------------------------------------------------------------

def parse_resize(text) -> tuple | int | None:
    """'455x256' → (455, 256) (width, height); '256' → 256 (shorter side); 'none' or '0' → None."""
    if text is None or isinstance(text, (tuple, int)):
        return None if text == 0 else text
    s = str(text).strip().lower()
    if s in ("", "none", "0", "no", "off"):
        return None
    try:
        if "x" in s:
            w, h = (int(v) for v in s.split("x", 1))
            if w > 0 and h > 0:
                return (w, h)
        else:
            v = int(s)
            if v > 0:
                return v
    except ValueError:
        pass
    raise ConfigError(f"--resize '{text}': use WIDTHxHEIGHT (e.g. 455x256), the shorter side "
                      f"(e.g. 256) or 'none'")


def resize_text(spec) -> str:
    if spec is None:
        return "none"
    if isinstance(spec, tuple):
        return f"{spec[0]}x{spec[1]}"
    return f"shorter side {spec}"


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

    def check(self) -> "BuildOptions":
        self.layout = _labels.canonical_layout(self.layout)
        self.resize = parse_resize(self.resize)
        if self.encoded is not None:
            self.encoded = str(self.encoded).lower().lstrip(".")
            if self.encoded == "jpeg":
                self.encoded = "jpg"
            if self.encoded not in ("png", "jpg"):
                raise ConfigError(f"--encoded '{self.encoded}': use png or jpg")
        if self.workers is None:
            self.workers = os.cpu_count() or 1
        return self


# -- progress -----------------------------------------------------------------------------------

class Progress:
    """One stderr line: '\\r' updates on a terminal, a line every few seconds otherwise."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self.t0 = self._last = time.perf_counter()

    def _line(self) -> str:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        return f"{self.label}: {self.done}/{self.total} frames ({self.done / dt:.0f}/s)"

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last >= (0.2 if self.tty else 5.0):
            self._last = now
            self.stream.write(("\r" + self._line()) if self.tty else (self._line() + "\n"))
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write(("\r" if self.tty else "") + self._line() + "\n")
            self.stream.flush()


# -- worker side --------------------------------------------------------------------------------

def _die_with_parent() -> None:
    """Pool workers must not outlive a build killed with SIGKILL. Their parent is the forkserver
    (which exits when the build dies) or, with spawn, the build itself."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True).start()


def _worker_init() -> None:
    cv2.setNumThreads(1)
    _die_with_parent()


def _process_chunk(task):
    """Decode, resize, serialize. Returns (Datum bytes list, uint32 pixel sum or None, shapes)."""
    items, resize, encoded, want_sum = task
    out, shapes, total = [], [], None
    for path, label in items:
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
        d.float_data.extend(label)
        out.append(d.SerializeToString())
        shapes.append(chw.shape)
        if want_sum:
            if total is None:
                total = chw.astype(np.uint32)
            elif chw.shape == total.shape:
                total += chw
            # a size mismatch is reported by the main process from ``shapes``
    return out, total, shapes


# -- main side ----------------------------------------------------------------------------------

def make_pool(workers: int):
    """A process pool for decode/resize, or None for ``workers <= 1`` (work in this process).

    forkserver: children are forked from a clean single-threaded server, never from a process that
    may hold OpenCV / torch thread pools; the server preloads this module once.
    """
    if workers <= 1:
        return None
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
    else:
        ctx = mp.get_context("spawn")
    return ctx.Pool(workers, initializer=_worker_init)


def close_pool(pool) -> None:
    if pool is not None:
        pool.terminate()
        pool.join()


def _results(tasks, pool, workers: int):
    """Chunk results in task order; at most ~2 chunks per worker in flight."""
    if pool is None:
        for t in tasks:
            yield _process_chunk(t)
        return
    window = collections.deque()
    it = iter(tasks)
    for t in it:
        window.append(pool.apply_async(_process_chunk, (t,)))
        if len(window) >= 2 * workers + 1:
            break
    while window:
        res = window.popleft().get()
        for t in it:
            window.append(pool.apply_async(_process_chunk, (t,)))
            break
        yield res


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


def write_split(path: Path, frames: list[Frame], opts: BuildOptions, *, shuffle: bool,
                want_mean: bool, frames_txt: Path | None = None, label: str = "",
                pool=None) -> dict:
    """Write one LMDB (decoding in ``pool`` when given). Returns {'count', 'shape', 'mean' (or
    None), 'order'}."""
    order = (np.random.default_rng(opts.seed).permutation(len(frames)) if shuffle
             else np.arange(len(frames)))
    vecs = [_labels.label_vector(f.position, f.quat, opts.layout).tolist() for f in frames]
    tasks = (([(str(frames[i].image), vecs[i]) for i in order[s:s + opts.chunk]],
              opts.resize, opts.encoded, want_mean) for s in range(0, len(order), opts.chunk))
    path.mkdir(parents=True, exist_ok=True)
    env = lmdb.open(str(path), map_size=int(opts.map_size), subdir=True, meminit=False,
                    sync=False, map_async=True)
    prog = Progress(len(frames), label or path.name, enabled=opts.progress)
    total, shape, written = None, None, 0
    ftxt = open(frames_txt, "w") if frames_txt else None
    try:
        for values, part, shapes in _results(tasks, pool, int(opts.workers)):
            for j, s in enumerate(shapes):
                if shape is None:
                    shape = s
                elif s != shape and want_mean:
                    f = frames[order[written + j]]
                    raise DataError(f"{f.image}: image is {'x'.join(map(str, s))} (CxHxW) after "
                                    f"resizing but earlier frames are {'x'.join(map(str, shape))}; "
                                    f"the mean image needs one size (use --resize WxH)")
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
            if ftxt:
                for j in range(len(values)):
                    ftxt.write(f"{KEY_FORMAT % (written + j)} {frames[order[written + j]].name}\n")
            written += len(values)
            prog.update(len(values))
        env.sync(True)
    finally:
        env.close()
        if ftxt:
            ftxt.close()
    prog.close()
    mean = (total / written).astype(np.float32)[None] if (want_mean and written) else None
    return {"count": written, "shape": list(shape) if shape else None, "mean": mean,
            "order": order}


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
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(mean_blob(mean).SerializeToString())
    os.replace(tmp, path)


# -- atomic output folder -----------------------------------------------------------------------

def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(target: Path) -> list[Path]:
    """Remove ``<target>.tmp-<pid>`` / ``.old-<pid>`` folders left by builds that died."""
    removed = []
    if not target.parent.is_dir():
        return removed
    for p in target.parent.iterdir():
        for tag in (".tmp-", ".old-"):
            prefix = target.name + tag
            if p.name.startswith(prefix) and p.name[len(prefix):].isdigit():
                pid = int(p.name[len(prefix):])
                if pid == os.getpid() or not _pid_alive(pid):
                    shutil.rmtree(p, ignore_errors=True)
                    removed.append(p)
    return removed


def _looks_like_output(target: Path) -> bool:
    if not target.exists():
        return True
    if not target.is_dir():
        return False
    names = {p.name for p in target.iterdir()}
    return not names or bool(names & {"manifest.json", "train_lmdb", "test_lmdb"})


def _commit(tmp: Path, target: Path) -> None:
    if target.exists():
        old = target.with_name(f"{target.name}.old-{os.getpid()}")
        os.rename(target, old)
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, target)


def build_scene(scene: Scene, out, opts: BuildOptions | None = None, command: str | None = None
                ) -> dict:
    """Write ``out/{train,test}_lmdb``, ``{train,test}_frames.txt``, ``mean.binaryproto`` and
    ``manifest.json``. Returns the manifest."""
    opts = (opts or BuildOptions()).check()
    target = Path(out)
    if not _looks_like_output(target):
        raise DataError(f"{target}: exists and is not an LMDB output folder (no manifest.json, "
                        f"train_lmdb or test_lmdb); refusing to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(target)
    tmp = target.with_name(f"{target.name}.tmp-{os.getpid()}")
    tmp.mkdir()
    pool = None
    try:
        n_chunks = sum(-(-len(f) // opts.chunk) for f in scene.frames.values())
        if n_chunks > 2:          # a pool costs ~0.5 s to start; tiny scenes are done sooner
            pool = make_pool(int(opts.workers))
        splits = {}
        shape = None
        for split in ("train", "test"):
            if split not in scene.frames:
                continue
            res = write_split(tmp / f"{split}_lmdb", scene.frames[split], opts,
                              shuffle=(split == "train"), want_mean=(split == "train"),
                              frames_txt=tmp / f"{split}_frames.txt",
                              label=f"{scene.name} {split}", pool=pool)
            if split == "train" and res["mean"] is not None:
                write_mean(tmp / "mean.binaryproto", res["mean"])
                shape = res["shape"]
            splits[split] = {"lmdb": f"{split}_lmdb", "frames": f"{split}_frames.txt",
                             "count": res["count"], "image_shape_chw": res["shape"],
                             "order": "shuffled (seed %d)" % opts.seed if split == "train"
                             else "sequence order",
                             "split_file": str(scene.split_files.get(split, ""))}
        layout = opts.layout
        manifest = {
            "scene": scene.name,
            "dataset": scene.kind,
            "source": str(Path(scene.root).resolve()),
            "created": _dt.datetime.now().isoformat(timespec="seconds"),
            "command": command or f"build_scene({scene.name!r})",
            "label_layout": layout,
            "label_fields": list(_labels.LAYOUTS[layout]),
            "euler_convention": _labels.EULER_CONVENTION,
            "quaternion_convention": _labels.QUATERNION_CONVENTION,
            "rotation_source": ("pose.txt 3x3 block (camera-to-world)" if scene.kind == "7scenes"
                                else "dataset_*.txt W P Q R as given"),
            "resize": resize_text(opts.resize),
            "image_shape_chw": shape,
            "encoded": opts.encoded or "raw",
            "key_format": KEY_FORMAT,
            "mean_file": "mean.binaryproto" if shape is not None else None,
            "seed": opts.seed,
            "splits": splits,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        close_pool(pool)
        pool = None
        _commit(tmp, target)
    except BaseException:
        close_pool(pool)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def read_frames_txt(path) -> list[tuple[str, str]]:
    """(key, image path relative to the scene) pairs of a ``*_frames.txt``."""
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            k, name = line.split(" ", 1)
            out.append((k, name))
    return out
