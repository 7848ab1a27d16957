"""Reading a capture: python-can's reader for the file's format, every frame into arrays,
and the checks that the file is whole (a damaged or truncated file is one line naming the
frame where it breaks)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from drivers.link import EXTENDED_FLAG
from stsi_hil.errors import InputDataError

__all__ = ["FORMATS", "ERROR_FRAME", "REMOTE_FRAME", "CaptureError", "Capture", "read_capture"]

#: capture files python-can reads: suffix -> format
FORMATS = {
    ".asc": "Vector ASC",
    ".blf": "Vector BLF",
    ".log": "candump log (can-utils)",
    ".trc": "PCAN trace",
    ".csv": "python-can CSV",
}
#: identifiers the capture gives error frames and remote frames (never a protocol frame)
ERROR_FRAME = -1
REMOTE_FRAME = -2


class CaptureError(InputDataError):
    """A capture cannot be read, or holds no run that can be imported."""


@dataclass
class Capture:
    """A capture file as arrays, one entry per frame in time-stamp order.

    A logger on a real bus writes the frames in bus order with rising time stamps. A
    logger on python-can's ``virtual`` bus may write two frames sent at once by two
    threads the other way round (each sender delivers to the receivers one after the
    other): their time stamps, taken at sending, still say the bus order. So the frames
    are put in time-stamp order (stable: ties keep the file's order); messages name the
    frame's index in the file.

    Attributes
    ----------
    path : Path
    format : str
        One of :data:`FORMATS`.
    ids : numpy.ndarray
        11-bit identifiers; 29-bit ones carry :data:`drivers.link.EXTENDED_FLAG`, error
        frames are -1, remote frames -2.
    dlc : numpy.ndarray
        Data bytes of each frame.
    data : numpy.ndarray
        (frames, 8) uint8, zero-padded.
    time : numpy.ndarray
        Time stamps as the file gives them (s).
    file_index : numpy.ndarray
        Each frame's index in the file.
    """

    path: Path
    format: str
    ids: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    time: np.ndarray
    file_index: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)

    def where(self, i: int) -> str:
        """``FILE: frame i (t = … s, id 0x…)`` for messages (t from the first frame)."""
        t = float(self.time[i] - self.time[0])
        cid = int(self.ids[i])
        what = {ERROR_FRAME: "error frame", REMOTE_FRAME: "remote frame"}.get(cid)
        if what is None:
            what = (
                f"id 0x{cid & ~EXTENDED_FLAG:08X} (29-bit)"
                if cid & EXTENDED_FLAG
                else f"id 0x{cid:03X}"
            )
        return f"{self.path}: frame {int(self.file_index[i])} (t = {t:.6f} s, {what})"

    @property
    def words(self) -> np.ndarray:
        """The payload of every frame as a little-endian 64-bit integer."""
        return self.data.view("<u8").ravel()


def read_capture(path: str | Path) -> Capture:
    """Read a capture with python-can's reader for its format.

    Raises
    ------
    CaptureError
        Unknown format, a damaged or truncated file (naming the frame where it breaks).
    """
    path = Path(path)
    if path.is_dir():
        raise CaptureError(f"{path}: is a folder, not a capture file")
    if not path.is_file():
        raise CaptureError(f"{path}: no such capture file")
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise CaptureError(
            f"{path}: unknown capture format {path.suffix or '(no suffix)'!r} "
            f"(python-can's readers: {', '.join(FORMATS)})"
        )
    chunks: list[tuple] = []
    msgs: list = []
    done = 0  # frames converted
    first: float | None = None
    try:
        with can.LogReader(path) as reader:
            if isinstance(reader, can.BLFReader) and reader.file_size > path.stat().st_size:
                raise CaptureError(
                    f"{path}: truncated {fmt} file: its header says {reader.file_size} bytes, "
                    f"the file has {path.stat().st_size}"
                )
            for msg in reader:
                msgs.append(msg)
                if len(msgs) == _CHUNK:  # arrays as it goes: few message objects alive
                    first = msgs[0].timestamp if first is None else first
                    chunks.append(_arrays(path, fmt, msgs, done, first))
                    done += len(msgs)
                    msgs = []
    except CaptureError:
        raise
    except Exception as err:  # the readers raise ValueError, struct.error, zlib.error, ...
        n = done + len(msgs)
        last = msgs[-1] if msgs else None
        when = ""
        if last is not None or first is not None:
            t_last = last.timestamp if last is not None else chunks[-1][4][-1]
            t0 = first if first is not None else msgs[0].timestamp
            when = f" (the last good one at t = {t_last - t0:.6f} s)"
        raise CaptureError(
            f"{path}: damaged {fmt} file at frame {n}{when}: {type(err).__name__}: {err}"
        ) from None
    if msgs:
        first = msgs[0].timestamp if first is None else first
        chunks.append(_arrays(path, fmt, msgs, done, first))
    ids, lens, data, t = (
        (np.concatenate([c[k] for c in chunks]) for k in (0, 1, 2, 4))
        if chunks
        else (np.zeros(0, np.int64), np.zeros(0, np.int16), np.zeros((0, 8), np.uint8), np.zeros(0))
    )
    order = np.argsort(t, kind="stable")
    cap = Capture(path, fmt, ids[order], lens[order], data[order], t[order], order)
    _check_text_end(path, fmt, len(cap), cap.time)
    return cap


#: messages converted to arrays at a time
_CHUNK = 1 << 16


def _arrays(path: Path, fmt: str, msgs: list, offset: int, t0: float) -> tuple:
    """Messages as arrays ``(ids, lengths, data, dlc, times)``; a frame whose DLC is not
    its number of data bytes (a cut line) is a damaged file."""
    n = len(msgs)
    datas = [m.data for m in msgs]
    lens = np.fromiter(map(len, datas), dtype=np.int64, count=n)
    dlc = np.fromiter((m.dlc for m in msgs), dtype=np.int64, count=n)
    error = np.fromiter((m.is_error_frame for m in msgs), dtype=bool, count=n)
    remote = np.fromiter((m.is_remote_frame for m in msgs), dtype=bool, count=n)
    t = np.fromiter((m.timestamp for m in msgs), dtype=float, count=n)
    bad = np.nonzero((dlc != lens) & ~error & ~remote)[0]
    if bad.size:
        i = int(bad[0])
        raise CaptureError(
            f"{path}: frame {offset + i} (t = {t[i] - t0:.6f} s, id "
            f"0x{msgs[i].arbitration_id:03X}): damaged {fmt} file: DLC {dlc[i]} but {lens[i]} "
            "data bytes"
        )
    ids = np.fromiter((m.arbitration_id for m in msgs), dtype=np.int64, count=n)
    ext = np.fromiter((m.is_extended_id for m in msgs), dtype=bool, count=n)
    ids = np.where(ext, ids | EXTENDED_FLAG, ids)
    ids[remote] = REMOTE_FRAME
    ids[error] = ERROR_FRAME
    # payloads zero-padded to 8 bytes (longer CAN FD ones cut: no protocol frame is)
    flat = np.frombuffer(b"".join(datas), dtype=np.uint8)
    start = np.cumsum(lens) - lens
    row = np.repeat(np.arange(n), lens)
    col = np.arange(flat.size) - np.repeat(start, lens)
    keep = col < 8
    data = np.zeros((n, 8), dtype=np.uint8)
    data[row[keep], col[keep]] = flat[keep]
    return ids, lens.astype(np.int16), data, dlc, t


def _check_text_end(path: Path, fmt: str, n: int, times: np.ndarray) -> None:
    """A text capture ends with a whole line; an ASC file with its ``End TriggerBlock``."""
    if path.suffix.lower() == ".blf" or path.stat().st_size == 0:
        return
    with open(path, "rb") as fh:
        fh.seek(max(0, path.stat().st_size - 256))
        tail = fh.read()
    after = f"after frame {n - 1} at t = {times[-1] - times[0]:.6f} s" if n else "before any frame"
    if not tail.endswith(b"\n"):
        raise CaptureError(f"{path}: truncated {fmt} file: its last line is cut ({after})")
    lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
    if path.suffix.lower() == ".asc" and not (
        lines and lines[-1].lower().startswith(b"end trigger")
    ):
        raise CaptureError(f"{path}: truncated {fmt} file: no 'End TriggerBlock' ({after})")
