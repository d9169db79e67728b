"""Checks on an LMDB before anything maps it: its structure, and whether another process has it open.

LMDB maps ``data.mdb`` and follows page numbers without bounds checks, so a truncated file ends in
SIGBUS and a damaged page pointer in SIGSEGV; no Python code can catch either.
:func:`check_lmdb` reads the file with ordinary reads instead (a short read is an error, never a
signal) and walks what a read-only cursor of the main database will touch: both meta pages
(LMDB's ``mdb_env_read_header`` / ``mdb_env_pick_meta``), every branch and leaf page of the
B-tree, and the first page of each overflow run (``mdb_node_read``), with every page number
inside the file.  Caffe's LMDBs hold one unnamed database without duplicate keys
(``db_lmdb.cpp``); named sub-databases and DUPSORT are refused, so their pages never need a walk.

Layout (lmdb.h / mdb.c, 64-bit builds): page header ``pgno u64, pad u16, flags u16,
lower u16, upper u16`` (overflow pages: ``pages u32`` in place of lower/upper); the meta at
offset 16: ``magic u32, version u32, address u64, mapsize u64, dbs[2], last_pg u64,
txnid u64`` with ``MDB_db = pad u32 (the page size in dbs[0]), flags u16, depth u16,
branch/leaf/overflow pages u64, entries u64, root u64``.  Nodes: ``lo u16, hi u16, flags
u16, ksize u16`` then the key; a branch node's child is ``lo | hi << 16 | flags << 32``, a
leaf's data size ``lo | hi << 16``.

:func:`lmdb_holder` tells whether another process has an LMDB open: every environment opened
with locking holds a shared ``fcntl`` lock on byte 0 of ``lock.mdb`` (``mdb_env_excl_lock``),
which ``F_GETLK`` reports with the holder's pid.
"""
from __future__ import annotations

import fcntl
import json
import os
import stat
import struct
from pathlib import Path

from ..errors import DataError, PosenetEulerError
from ..files import OutputError, describe_os_error, describe_process
from ..folders import MARKER, NotOursError, check_replaceable, folder_marker, foreign_entries, is_ours

MAGIC, VERSION = 0xBEEFC0DE, 1
P_BRANCH, P_LEAF, P_OVERFLOW, P_META, P_LEAF2 = 0x01, 0x02, 0x04, 0x08, 0x20
F_BIGDATA, F_SUBDATA, F_DUPDATA = 0x01, 0x02, 0x04
PAGEHDR, NODEHDR = 16, 8
P_INVALID = (1 << 64) - 1
_META = struct.Struct("<IIQQ")                 # magic, version, address, mapsize
_DB = struct.Struct("<IHHQQQQQ")               # MDB_db
_CURSOR_STACK = 32                             # LMDB's deepest tree

_checked: dict[tuple, None] = {}               # (dev, ino, size, mtime_ns) of LMDBs found sound


def _meta(fh, off: int, where: str, size: int) -> dict:
    fh.seek(off)
    raw = fh.read(PAGEHDR + 136)
    if len(raw) < PAGEHDR + 136:
        raise DataError(f"{where}: truncated ({size} bytes, too short for LMDB's meta pages)")
    magic, version, _, mapsize = _META.unpack_from(raw, PAGEHDR)
    if magic != MAGIC:
        raise DataError(f"{where}: not an LMDB data file (meta page at byte {off} has magic "
                        f"{magic:#x}, LMDB's is {MAGIC:#x})")
    if version != VERSION:
        raise DataError(f"{where}: LMDB data format version {version}, this reader knows "
                        f"{VERSION}")
    free, main = _DB.unpack_from(raw, PAGEHDR + 24), _DB.unpack_from(raw, PAGEHDR + 72)
    last_pg, txnid = struct.unpack_from("<QQ", raw, PAGEHDR + 120)
    return {"psize": free[0], "main": main, "last_pg": last_pg, "txnid": txnid}


def _page(fh, pgno: int, psize: int, where: str) -> bytes:
    fh.seek(pgno * psize)
    raw = fh.read(psize)
    if len(raw) != psize:
        raise DataError(f"{where}: page {pgno} lies past the end of the file (truncated)")
    got = struct.unpack_from("<Q", raw, 0)[0]
    if got != pgno:
        raise DataError(f"{where}: page {pgno} says it is page {got} (damaged)")
    return raw


def check_lmdb(folder: str | os.PathLike) -> None:
    """Raise :class:`DataError` naming ``folder``/data.mdb unless a read-only cursor of its main
    database stays inside the file.  Results are cached per file version (inode, size, mtime)."""
    data = Path(folder) / "data.mdb"
    where = str(data)
    try:
        st = os.stat(data)
    except FileNotFoundError:
        raise DataError(f"{folder}: no LMDB here (expected the folder holding data.mdb)") from None
    except OSError as exc:
        raise DataError(f"{where}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise DataError(f"{where}: not a regular file; an LMDB's data.mdb is one")
    key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    if key in _checked:
        return
    try:
        fd = os.open(data, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise DataError(f"{where}: cannot read: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as fh:
        _walk(fh, st.st_size, where)
    _checked[key] = None


def _walk(fh, size: int, where: str) -> None:
    m0 = _meta(fh, 0, where, size)
    psize = m0["psize"]
    if psize < 512 or psize > 65536 or psize & (psize - 1):
        raise DataError(f"{where}: damaged meta page (page size {psize})")
    m1 = _meta(fh, psize, where, size)
    meta = m1 if m1["txnid"] > m0["txnid"] else m0       # mdb_env_pick_meta
    npages = meta["last_pg"] + 1
    if npages < 2 or npages * psize > size:
        raise DataError(f"{where}: truncated or damaged: the database needs {npages} pages of "
                        f"{psize} bytes ({npages * psize} bytes), the file has {size}")
    _pad, flags, depth, _b, _l, _o, entries, root = meta["main"]
    if flags & 0x04:                                    # MDB_DUPSORT
        raise DataError(f"{where}: a database with duplicate keys (DUPSORT), not a Caffe LMDB")
    if root == P_INVALID:
        if entries:
            raise DataError(f"{where}: damaged: {entries} records but no root page")
        return
    if not 2 <= root < npages or not 1 <= depth <= _CURSOR_STACK:
        raise DataError(f"{where}: damaged main database (root page {root}, depth {depth}, "
                        f"{npages} pages)")
    seen, found = set(), 0
    stack = [(root, 1)]
    while stack:
        pgno, level = stack.pop()
        if pgno in seen:
            raise DataError(f"{where}: damaged: page {pgno} is reached twice")
        seen.add(pgno)
        raw = _page(fh, pgno, psize, where)
        pflags, lower, upper = struct.unpack_from("<HHH", raw, 10)
        leaf = bool(pflags & P_LEAF)
        if pflags & P_LEAF2 or not (pflags & (P_BRANCH | P_LEAF)) or (leaf != (level == depth)):
            raise DataError(f"{where}: page {pgno} is not the {'leaf' if level == depth else 'branch'}"
                            f" page the tree needs there (flags {pflags:#x}, damaged)")
        if not PAGEHDR <= lower <= upper <= psize or (lower - PAGEHDR) % 2:
            raise DataError(f"{where}: page {pgno} has a damaged header")
        n = (lower - PAGEHDR) // 2
        for i in range(n):
            off = struct.unpack_from("<H", raw, PAGEHDR + 2 * i)[0]
            if not upper <= off <= psize - NODEHDR:
                raise DataError(f"{where}: page {pgno} node {i} lies outside the page")
            lo, hi, nflags, ksize = struct.unpack_from("<HHHH", raw, off)
            if off + NODEHDR + ksize > psize:
                raise DataError(f"{where}: page {pgno} node {i}: key runs past the page")
            if not leaf:
                child = lo | hi << 16 | nflags << 32
                if not 2 <= child < npages:
                    raise DataError(f"{where}: page {pgno} points to page {child}, past the "
                                    f"{npages} pages of the file")
                stack.append((child, level + 1))
                continue
            found += 1
            dsize = lo | hi << 16
            if nflags & (F_SUBDATA | F_DUPDATA):
                raise DataError(f"{where}: holds named databases or duplicate keys, not a Caffe "
                                f"LMDB")
            data_off = off + NODEHDR + ksize
            if not nflags & F_BIGDATA:
                if data_off + dsize > psize:
                    raise DataError(f"{where}: page {pgno} node {i}: value runs past the page")
                continue
            if data_off + 8 > psize:
                raise DataError(f"{where}: page {pgno} node {i}: damaged overflow pointer")
            ov = struct.unpack_from("<Q", raw, data_off)[0]
            need = (PAGEHDR - 1 + dsize) // psize + 1          # LMDB's OVPAGES
            if not 2 <= ov or ov + need > npages:
                raise DataError(f"{where}: page {pgno} node {i}: value of {dsize} bytes at page "
                                f"{ov} runs past the {npages} pages of the file (truncated?)")
            fh.seek(ov * psize)
            head = fh.read(PAGEHDR)
            if len(head) != PAGEHDR or struct.unpack_from("<Q", head, 0)[0] != ov \
                    or not struct.unpack_from("<H", head, 10)[0] & P_OVERFLOW \
                    or struct.unpack_from("<I", head, 12)[0] < need:
                raise DataError(f"{where}: overflow page {ov} (a value of {dsize} bytes) is "
                                f"damaged")
    if found != entries:
        raise DataError(f"{where}: damaged: the meta page counts {entries} records, the tree "
                        f"holds {found}")


def lmdb_holder(folder: str | os.PathLike) -> int | None:
    """The pid of another process that has the LMDB in ``folder`` open (with locking, as Caffe and
    any writer open it), or None."""
    lock = Path(folder) / "lock.mdb"
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        # struct flock: l_type, l_whence, l_start, l_len, l_pid (native layout and padding)
        query = struct.pack("hhqqi4x", fcntl.F_WRLCK, os.SEEK_SET, 0, 1, 0)
        res = fcntl.fcntl(fd, fcntl.F_GETLK, query)
        l_type, _, _, _, pid = struct.unpack("hhqqi4x", res)
        return pid if l_type != fcntl.F_UNLCK else None
    except OSError:
        return None
    finally:
        os.close(fd)


# -- builds: what lmdb_writer.build_scene refuses, recognises and says ---------------------------


BUILD_KIND = "lmdb-build"        # the kind in a build folder's marker (posenet_euler.folders)
# What build_scene writes in its folder (and an LMDB subfolder holds): anything else there is a
# user's, which a rebuild would delete, so such a folder is not replaced.
BUILD_ENTRIES = (r"train_lmdb|test_lmdb", r"manifest\.json", r"mean\.binaryproto",
                 r"pose_angles\.png", r"(train|test)_frames\.txt",
                 r"\.(manifest\.json|mean\.binaryproto|pose_angles\.png|(train|test)_frames\.txt)"
                 r"\.tmp-\d+-\d+")
LMDB_ENTRIES = (r"data\.mdb", r"lock\.mdb")


def refuse_unless_ours(target: Path) -> None:
    """``--out`` may name an absent or empty folder, or a build this project made (its marker
    proves it, :mod:`posenet_euler.folders`) that holds nothing but what a build writes; anything
    else is refused with one line naming it and what to do.  A build without a marker (made by a
    version before markers, or a copy of a build) is refused too: it cannot be told from a
    user's backup."""
    remedy = (f"build into another --out, or remove {target} yourself if it is one you no "
              f"longer need")
    if os.path.lexists(target) and not os.path.islink(target) and target.is_dir() \
            and not is_ours(target, BUILD_KIND) and any(target.iterdir()) \
            and not (target / MARKER).exists() and not foreign_entries(target, BUILD_ENTRIES):
        raise NotOursError(f"{target}: an LMDB build without posenet-euler's folder marker (made "
                           f"by a version before markers, or a copy of a build): it cannot be "
                           f"told from a backup, so it was left as it is; remove it yourself "
                           f"(rm -r {target}) and run again, or build into another --out",
                           target, "LMDB folder")
    check_replaceable(target, BUILD_KIND, "LMDB folders", remedy)
    if not is_ours(target, BUILD_KIND):
        return
    extra = foreign_entries(target, BUILD_ENTRIES) + [
        f"{sub}/{n}" for sub in ("train_lmdb", "test_lmdb") if (target / sub).is_dir()
        for n in foreign_entries(target / sub, LMDB_ENTRIES)]
    if extra:
        raise NotOursError(f"{target}: a build folder that also holds {', '.join(extra[:5])}"
                           f"{' …' if len(extra) > 5 else ''}, which no build writes; a rebuild "
                           f"would delete them, so nothing was changed; move them out of "
                           f"{target} or build into another --out", target, "LMDB folder")
    token = folder_marker(target, BUILD_KIND)["token"]
    try:
        recorded = json.loads((target / "manifest.json").read_text()).get("folder_token", token)
    except (OSError, ValueError, AttributeError):
        recorded = token
    if recorded != token:
        raise NotOursError(f"{target}: its folder marker's token does not match the one its "
                           f"manifest.json records (a forged or mixed-up marker); it was left as "
                           f"it is; {remedy}", target, "LMDB folder")


def refuse_if_in_use(target: Path) -> None:
    """An LMDB of ``target`` that another process has open (Caffe and every writer lock
    lock.mdb) is not replaced underneath it: a writer would go on writing into a deleted file."""
    for sub in ("train_lmdb", "test_lmdb"):
        pid = lmdb_holder(target / sub)
        if pid:
            raise DataError(f"{target / sub}: open in process {describe_process(pid)}; refusing "
                            f"to replace an LMDB another process is using, nothing was changed "
                            f"(build into another --out, or wait for it to close the LMDB)")


def build_error(target: Path, exc: BaseException) -> BaseException:
    """A build that could not write (disk full, read-only folder) as one line: the target, the
    reason, and that the earlier LMDBs are still there.  Any other exception comes back as is."""
    import lmdb

    if isinstance(exc, NotOursError):
        return exc
    if not (isinstance(exc, OutputError) or (isinstance(exc, (OSError, lmdb.Error))
                                             and not isinstance(exc, PosenetEulerError))):
        return exc
    reason = getattr(exc, "reason", "") or (describe_os_error(exc) if isinstance(exc, OSError)
                                           else str(exc).split(": ", 1)[-1])
    kept = (f"the earlier LMDB folder {target} is unchanged" if target.exists()
            else "nothing was written")
    return OutputError(f"{target}: cannot build the LMDB: {reason}; the partial build was "
                       f"removed and {kept}", target, "LMDB", reason)

__all__ = ["check_lmdb", "lmdb_holder", "refuse_if_in_use", "refuse_unless_ours", "BUILD_KIND", "build_error"]
