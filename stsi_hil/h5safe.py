"""Reading untrusted HDF5 files without hanging: a superblock pre-check, one metadata read
attempt, and the read done in a forked child under a deadline.

Why each guard (issue 14, a run log cut to its first 2,000 bytes hung ``stsi frf``):

* A file opened for SWMR reading skips HDF5's own truncation check (a writer may still be
  growing it), and a metadata block whose checksum fails is re-read up to 100 times with a
  growing sleep, holding the GIL: minutes per object, with no Python thread able to run.
  :func:`precheck` compares the file's size with the end-of-file address its superblock
  declares, and :func:`open_file` allows one read attempt (a file whose writer has ended,
  the only kind read here, reads the same the second time).
* Other damage can still make the HDF5 library loop or crash. :func:`guarded` runs the read
  in a child forked from this process and waits for it with a deadline; a child that dies
  or does not answer becomes one line naming the file, not a hang or a core dump.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import pickle
import select
import signal
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import h5py
import h5py.h5f
import h5py.h5p

from stsi_hil.errors import InputDataError

__all__ = ["precheck", "open_file", "guarded", "DEADLINE_S"]

T = TypeVar("T")

SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: seconds a read may take, plus :data:`DEADLINE_PER_MB` per megabyte of file
DEADLINE_S = 30.0
DEADLINE_PER_MB = 0.5

_UNDEFINED = (1 << 64) - 1
#: h5py's process-wide lock (every h5py call takes it); not public API, hence the fallback
_H5PY_LOCK = getattr(getattr(h5py, "_objects", None), "phil", None) or contextlib.nullcontext()


def _superblock(path: Path, size: int, what: str) -> tuple[int, int, int]:
    """(offset of the signature, base address, end-of-file address) from the superblock."""
    with open(path, "rb") as fh:
        where = 0
        while where + 8 <= size:  # the signature sits at 0, 512, 1024, 2048, …
            fh.seek(where)
            if fh.read(8) == SIGNATURE:
                break
            where = 512 if where == 0 else where * 2
        else:
            raise InputDataError(f"{path}: not a readable {what} (no HDF5 signature)")
        head = fh.read(96)
    if len(head) < 4:
        raise InputDataError(f"{path}: HDF5 superblock cut short ({size} bytes)")
    version = head[0]
    if version in (2, 3):
        o, fixed = head[1], 4  # offsets' size; version, sizes, flags
    elif version in (0, 1):
        o, fixed = head[5], 16 + (4 if version == 1 else 0)
    else:
        raise InputDataError(f"{path}: HDF5 superblock version {version} is unknown")
    if o not in (2, 4, 8):
        raise InputDataError(f"{path}: HDF5 superblock is damaged (offset size {o})")
    fmt = {2: "<H", 4: "<I", 8: "<Q"}[o]
    # v2/3: base, extension, EOF; v0/1: base, free space, EOF
    need = fixed + 3 * o
    if len(head) < need:
        raise InputDataError(f"{path}: HDF5 superblock cut short ({size} bytes)")
    base = struct.unpack_from(fmt, head, fixed)[0]
    eof = struct.unpack_from(fmt, head, fixed + 2 * o)[0]
    return where, base, eof


def precheck(path: str | Path, what: str = "HDF5 file") -> None:
    """Refuse a file that is no HDF5 file or is shorter than its superblock says.

    Raises
    ------
    InputDataError
        One line naming the file (and ``what`` it should be): no signature, an unknown or
        damaged superblock, or the file truncated (its size and the size the superblock declares).
    """
    path = Path(path)
    size = path.stat().st_size
    _, _, eof = _superblock(path, size, what)
    if eof in (_UNDEFINED, 0) or eof > 1 << 50:
        raise InputDataError(f"{path}: HDF5 superblock is damaged (end of file at {eof})")
    # the library writes the end of file counted from the file's start, a user block
    # included (its own truncation check compares the same two numbers)
    if size < eof:
        raise InputDataError(
            f"{path}: HDF5 file is truncated: {size} bytes of the {eof} its superblock declares"
        )


def _set_read_attempts(fapl: h5py.h5p.PropFAID, n: int) -> None:
    # H5Pset_metadata_read_attempts is not wrapped by h5py; the HDF5 library h5py links
    # is reached through the extension module's own handle (wherever that library lives).
    try:
        fn = ctypes.CDLL(h5py.h5p.__file__).H5Pset_metadata_read_attempts
    except (OSError, AttributeError):  # pragma: no cover - the deadline still holds
        return
    fn.argtypes = (ctypes.c_int64, ctypes.c_uint)
    fn.restype = ctypes.c_int
    fn(fapl.id, n)


def open_file(path: str | Path) -> h5py.File:
    """Open an HDF5 file for reading, as an SWMR reader (a log whose writer was killed
    still opens) with one metadata read attempt (a damaged block fails at once)."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_V110, h5py.h5f.LIBVER_V110)
    _set_read_attempts(fapl, 1)
    flags = h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ
    fid = h5py.h5f.open(os.fsencode(str(path)), flags, fapl=fapl)
    return h5py.File(fid)


def _deadline(path: Path) -> float:
    try:
        mb = path.stat().st_size / 1e6
    except OSError:
        mb = 0.0
    return DEADLINE_S + DEADLINE_PER_MB * mb


def guarded(path: str | Path, read: Callable[[Path], T], *, deadline: float | None = None) -> T:
    """``read(path)`` in a forked child, its result (pickled) back within ``deadline``
    seconds (default :data:`DEADLINE_S` + :data:`DEADLINE_PER_MB` per MB).

    An :class:`InputDataError` the child raises is raised here; any other exception, the
    child's death or its silence past the deadline becomes an :class:`InputDataError`
    naming the file. Where ``os.fork`` is missing the read runs in this process.
    """
    path = Path(path)
    if not hasattr(os, "fork"):  # pragma: no cover - Windows: one read attempt only
        return _in_process(path, read)
    limit = _deadline(path) if deadline is None else deadline
    rfd, wfd = os.pipe()
    # fork while holding h5py's global lock: no other thread is inside an h5py call, so
    # the child never inherits that lock held by a thread it does not have
    with _H5PY_LOCK:
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child (coverage does not follow a fork)
        code = 0
        try:
            os.close(rfd)
            try:
                payload = pickle.dumps(("ok", _in_process(path, read)), protocol=5)
            except InputDataError as err:
                payload = pickle.dumps(("error", str(err)))
            with os.fdopen(wfd, "wb") as out:
                out.write(payload)
        except BaseException:
            code = 1
        finally:
            os._exit(code)
    os.close(wfd)
    chunks: list[bytes] = []
    t_end = time.monotonic() + limit
    timed_out = False
    try:
        with os.fdopen(rfd, "rb", buffering=0) as pipe:
            while True:
                left = t_end - time.monotonic()
                if left <= 0:
                    timed_out = True
                    break
                ready, _, _ = select.select([pipe], [], [], min(left, 1.0))
                if ready:
                    block = pipe.read(1 << 20)
                    if not block:
                        break
                    chunks.append(block)
    except BaseException:  # Ctrl-C while waiting: leave no child behind
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        raise
    if timed_out:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if timed_out:
        raise InputDataError(
            f"{path}: reading the HDF5 file did not finish in {limit:.0f} s (damaged file?)"
        )
    rc = os.waitstatus_to_exitcode(status)
    try:
        kind, value = pickle.loads(b"".join(chunks)) if chunks else (None, None)
    except (pickle.UnpicklingError, EOFError, ValueError):
        kind, value = None, None
    if kind == "ok":
        return value
    if kind == "error":
        raise InputDataError(value)
    how = f"signal {-rc}" if rc < 0 else f"status {rc}"
    raise InputDataError(f"{path}: the HDF5 library failed reading the file ({how}; damaged?)")


def _in_process(path: Path, read: Callable[[Path], T]) -> T:
    try:
        return read(path)
    except InputDataError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError) as err:
        msg = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        where = _filter_failure(path) if "filter returned failure" in msg else None
        if where is not None:
            raise InputDataError(f"{path}: {where}") from None
        raise InputDataError(f"{path}: HDF5 file is damaged ({msg})") from None


def _filter_failure(path: Path) -> str | None:
    """Which dataset and chunk of ``path`` its filter pipeline refuses, in words (None
    when no chunk fails on its own: the failure was elsewhere).

    HDF5 says only "filter returned failure during read". A dataset written with the
    fletcher32 filter verifies the checksum of the stored (compressed) bytes before it
    decompresses them, so a chunk that fails there was changed after it was written."""
    found: list[str] = []

    def visit(name: str, obj) -> None:
        if found or not isinstance(obj, h5py.Dataset) or obj.chunks is None:
            return
        if not (obj.compression or obj.fletcher32):
            return
        for i in range(obj.id.get_num_chunks()):
            start = obj.id.get_chunk_info(i).chunk_offset
            sel = tuple(slice(o, o + c) for o, c in zip(start, obj.chunks, strict=True))
            try:
                obj[sel]
            except OSError:
                rows = f"rows {start[0]}–{min(start[0] + obj.chunks[0], obj.shape[0]) - 1}"
                if obj.fletcher32:
                    what = (
                        f"checksum failure: the chunk of {rows} does not match its "
                        "fletcher32 checksum (the file was damaged after it was written)"
                    )
                else:
                    what = (
                        f"the chunk of {rows} does not decompress ({obj.compression}): "
                        "the file is damaged"
                    )
                found.append(f"/{name}: {what}")
                return

    try:
        with open_file(path) as fh:
            fh.visititems(visit)
    except (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError):
        return None
    return found[0] if found else None
