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
    ids: list[int] = []
    dlc: list[int] = []
    times: list[float] = []
    raw = bytearray()
    n = 0
    try:
        with can.LogReader(path) as reader:
            if isinstance(reader, can.BLFReader) and reader.file_size > path.stat().st_size:
                raise CaptureError(
                    f"{path}: truncated {fmt} file: its header says {reader.file_size} bytes, "
                    f"the file has {path.stat().st_size}"
                )
            for msg in reader:
                data = bytes(msg.data)
                if not msg.is_error_frame and not msg.is_remote_frame and msg.dlc != len(data):
                    raise CaptureError(
                        f"{_where(path, n, times, msg)}: damaged {fmt} file: DLC {msg.dlc} but "
                        f"{len(data)} data bytes"
                    )
                if msg.is_error_frame:
                    ids.append(ERROR_FRAME)
                elif msg.is_remote_frame:
                    ids.append(REMOTE_FRAME)
                else:
                    ids.append(msg.arbitration_id | (EXTENDED_FLAG if msg.is_extended_id else 0))
                dlc.append(len(data))
                raw += data[:8].ljust(8, b"\0")
                times.append(float(msg.timestamp))
                n += 1
    except CaptureError:
        raise
    except Exception as err:  # the readers raise ValueError, struct.error, zlib.error, ...
        last = f" (the last good one at t = {times[-1] - times[0]:.6f} s)" if times else ""
        raise CaptureError(
            f"{path}: damaged {fmt} file at frame {n}{last}: {type(err).__name__}: {err}"
        ) from None
    _check_text_end(path, fmt, n, times)
    t = np.array(times, dtype=float)
    order = np.argsort(t, kind="stable")
    return Capture(
        path,
        fmt,
        np.array(ids, dtype=np.int64)[order],
        np.array(dlc, dtype=np.int16)[order],
        np.frombuffer(bytes(raw), dtype=np.uint8).reshape(n, 8)[order],
        t[order],
        order,
    )


def _where(path: Path, n: int, times: list[float], msg) -> str:
    t = float(msg.timestamp) - (times[0] if times else float(msg.timestamp))
    return f"{path}: frame {n} (t = {t:.6f} s, id 0x{msg.arbitration_id:03X})"


def _check_text_end(path: Path, fmt: str, n: int, times: list[float]) -> None:
    """A text capture ends with a whole line; an ASC file with its ``End TriggerBlock``."""
    if path.suffix.lower() == ".blf" or path.stat().st_size == 0:
        return
    with open(path, "rb") as fh:
        fh.seek(max(0, path.stat().st_size - 256))
        tail = fh.read()
    after = (
        f"after frame {n - 1} at t = {times[-1] - times[0]:.6f} s" if times else "before any frame"
    )
    if not tail.endswith(b"\n"):
        raise CaptureError(f"{path}: truncated {fmt} file: its last line is cut ({after})")
    lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
    if path.suffix.lower() == ".asc" and not (
        lines and lines[-1].lower().startswith(b"end trigger")
    ):
        raise CaptureError(f"{path}: truncated {fmt} file: no 'End TriggerBlock' ({after})")
