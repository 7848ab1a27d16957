"""Run logs: every control cycle to HDF5, written off the loop thread (lockstep: by it, in blocks).

Layout (one file per run)::

    /                    attrs: table, specimen, device, profile (TOML text), software_version,
                                loop_rate_hz, started_utc, complete (bool), final_state, gains…
    /cycles/data         float64 (cycles × channels), chunks of ≈ 32 ms of cycles,
                         gzip-compressed, not shuffled (:func:`chunk_rows`); attribute
                         ``channels`` (JSON list) names the columns, ``units`` their units:
                         time (s), reference (m), command (valve command u, fraction of
                         full opening), table_displacement (m), table_acceleration (m/s²),
                         load_pressure (Pa), spool (measured spool position, fraction),
                         state (enum code)
    /events              fixed-length JSON rows {time, kind, message, …} (1024 bytes),
                         chunks of 8 rows

The writer is one of the run engine's listeners (:mod:`stsi_hil.run.listeners`): the
engine hands it each cycle (:meth:`RunLogWriter.on_cycle`) and each event
(:meth:`RunLogWriter.on_event`) and closes it when the run ends. The loop thread only
appends a tuple to a list (≈ 0.3 µs); a writer thread swaps the list
out every ``flush_interval`` (default 25 ms) and appends, in SWMR mode, every *whole*
chunk it holds, compressed, flushing each time; the last, partial chunk stays in memory
until it fills or the log is closed (then it is written once, partial). A SWMR writer
never reuses freed file space, so a compressed chunk rewritten at every flush would leave
each old copy behind; written once, whole, it stays near the size of a compact copy
(benchmarks/bench_runlog.py). A run killed with SIGKILL therefore leaves a readable file
that lacks at most the held-back chunk (< 32 ms of cycles at any loop rate) plus the last
flush interval. One 2-D dataset (not one per channel) keeps each flush to three HDF5 calls:
a busy loop thread hands the writer the GIL only every few milliseconds, so the number of
calls per flush, not the bytes, bounds how far the file can lag. Files are pinned to the HDF5 1.10 format so MATLAB and older h5py
read them. A finished run sets ``complete = True``. Logs written before the spool channel
got its name call it ``valve``; :func:`read_run` hands it out as ``spool``.

Three writers, one interface: :class:`RunLogWriter` writes from a thread of the caller's
process; :class:`RunLogProcess` from a writer process fed through a lock-free ring in
shared memory; :class:`RunLogInline` from the appending thread itself, a block of whole
chunks every 1,024 cycles (at 1 kHz) — the same file, the same chunks, the same failures.
h5py holds the GIL through each HDF5 call (0.6 ms median, 47 ms p99 on a busy host), which
a writer thread takes from the loop thread whenever it writes; a real-time run therefore
writes through the process and a lockstep run inline (the run engine's choice,
``RunEngine.log_writer``: no deadline there, so one cycle in 1,024 paying a block beats
every cycle risking a wait for the GIL), while a capture or a simulation keeps the thread.
A controller killed with SIGKILL loses nothing the ring held: the writer process sees
its pipe end, writes every row and marks the log ``end_reason = controller_lost``.

A failed write (a full disk: ENOSPC, a failing one: EIO) stops the writer at once: the
HDF5 file is closed with its descriptor pointed at ``/dev/null``, so the library frees
its state without writing again (a retried flush on a full disk is what crashed the
process). What is on disk is what the last successful flush left (whole chunks; the held-back
rows are lost with the disk) — a SWMR-consistent file
with ``complete = False``, like one cut short by SIGKILL; :attr:`RunLogWriter.failed`
holds the error and the engine trips the run (tapered) and reports it.

Reading a run back: :func:`read_run` gives a :class:`RunRecord` — channels, attributes,
events, and what every reader of a run needs: :meth:`RunRecord.running` (the cycles the
program ran in), :meth:`RunRecord.running_part` (those cycles about where the program
started, as a compensation or certification step compares them with its drive),
:attr:`RunRecord.gains`, :attr:`RunRecord.frf_settings`, :attr:`RunRecord.reference_meta`
and :attr:`RunRecord.final_state`.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import math
import mmap
import os
import re
import resource
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path

import h5py
import numpy as np

from stsi_hil import h5safe
from stsi_hil.errors import InputDataError, StsiError

__all__ = [
    "CHANNELS",
    "RunLogWriter",
    "RunLogInline",
    "RunLogProcess",
    "chunk_rows",
    "RunRecord",
    "RunningPart",
    "read_run",
    "free_run_path",
    "default_run_path",
]

CHANNELS = (
    "time",
    "reference",
    "command",
    "table_displacement",
    "table_acceleration",
    "load_pressure",
    "spool",
    "state",
)
#: channel names of older run logs -> their name now
_RENAMED = {"valve": "spool"}


UNITS = {
    "time": "s",
    "reference": "m",
    "command": "1",
    "table_displacement": "m",
    "table_acceleration": "m/s^2",
    "load_pressure": "Pa",
    "spool": "1",
    "state": "1",
}


class RunLogError(StsiError, OSError):
    """A run log cannot be created or written."""


#: the most time (s) of cycles held back in memory, short of a whole chunk: a SIGKILL
#: loses at most this plus one flush interval
HOLD_S = 0.032

#: loop rate (Hz) assumed for the chunk size when the attributes do not give one
DEFAULT_RATE_HZ = 1000.0

#: gzip level of the cycle chunks: on 2 KB chunks 1..9 differ by < 1 % in size; level 1
#: writes a block of 32 chunks in about half level 6's time (3 ms against 4.4–6.5 ms
#: here, a file 0.3 % larger), and every write is a cycle's (inline) or the GIL's (thread)
GZIP_LEVEL = 1


def chunk_rows(loop_rate_hz: float) -> int:
    """Rows of one cycle chunk: as many as fit in :data:`HOLD_S` at ``loop_rate_hz``
    (32 at 1 kHz, 3 at 100 Hz), at least 1.

    The writer appends only whole chunks while a run goes on, so the rows it holds back
    are at most one chunk less one row: ``(rows - 1) / loop_rate_hz`` < :data:`HOLD_S`.
    """
    rate = float(loop_rate_hz)
    if not np.isfinite(rate) or rate <= 0.0:
        raise ValueError(f"loop rate must be a positive number of Hz, not {loop_rate_hz!r}")
    return max(1, int(HOLD_S * rate + 1e-9))


#: bytes of one event row: an operator message (what happened, what the table did, what to
#: do) is a few hundred characters
EVENT_BYTES = 1024


def _reason(err: BaseException) -> str:
    """A write error in one line: the OS's words when it has them (HDF5 wraps them)."""
    text = " ".join(str(err).split())
    for code in (errno.ENOSPC, errno.EIO, errno.EFBIG, errno.EDQUOT):
        name = os.strerror(code)
        if getattr(err, "errno", None) == code or f"errno = {code}," in text:
            return f"{name} (errno {code})"
    return text or type(err).__name__


def _event_row(event: dict) -> bytes:
    """One event as a valid JSON row of at most :data:`EVENT_BYTES` (a long message is
    shortened)."""
    row = json.dumps(event).encode()
    if len(row) <= EVENT_BYTES:
        return row
    cut = len(event["message"]) - (len(row) - EVENT_BYTES) - 3
    short = dict(event, message=event["message"][: max(0, cut)] + "...")
    row = json.dumps(short).encode()
    while len(row) > EVENT_BYTES:  # multi-byte characters: trim until it fits
        short["message"] = short["message"][:-4] + "..."
        row = json.dumps(short).encode()
    return row


class _RunLogLifecycle:
    """The lifecycle both run-log writers share: ``with``, :meth:`finish`, and a warning
    for a log that was never closed. Subclasses set ``path``, ``failure``, ``_closed`` and
    implement ``close(final_state=...)``."""

    def finish(self, *, final_state: str | None = None) -> str | None:
        """:meth:`close`, but a failed write is returned (one line), not raised: the run
        engine reports it in the run's summary."""
        try:
            self.close(final_state=final_state)
        except RunLogError:
            return self.failure
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        if not getattr(self, "_closed", True):
            warnings.warn(f"run log {self.path} was not closed", ResourceWarning, stacklevel=1)


class RunLogWriter(_RunLogLifecycle):
    """Append control cycles to an HDF5 run log from a background thread.

    Parameters
    ----------
    path : str or Path
        New file; an existing file is never overwritten.
    attrs : dict
        Root attributes (strings, numbers); dicts and lists are stored as JSON.
    channels : sequence of str
        Column names, in the order :meth:`append` receives them.
    flush_interval : float
        Seconds between writes to disk (with the held-back chunk, bounds what a SIGKILL
        can lose).
    loop_rate_hz : float, optional
        Cycles per second, which sets the chunk rows (:func:`chunk_rows`); default the
        ``loop_rate_hz`` attribute, else :data:`DEFAULT_RATE_HZ`.
    chunk : int, optional
        Rows per chunk, instead of the loop rate's.

    Examples
    --------
    >>> with RunLogWriter(path, attrs={"table": "nbut"}) as log:   # doctest: +SKIP
    ...     log.append((t, r, u, x, a, p, s, state))
    """

    def __init__(
        self,
        path: str | Path,
        *,
        attrs: dict | None = None,
        channels: tuple[str, ...] = CHANNELS,
        flush_interval: float = 0.025,
        loop_rate_hz: float | None = None,
        chunk: int | None = None,
    ) -> None:
        self._setup(path, attrs, channels, flush_interval, loop_rate_hz, chunk)
        self._create_file(attrs)
        self._thread: threading.Thread | None = threading.Thread(
            target=self._run, name="runlog-writer", daemon=True
        )
        self._thread.start()

    def _setup(
        self, path, attrs, channels, flush_interval, loop_rate_hz, chunk, *, new=True
    ) -> None:
        """Check the path (a ``new`` one) and the chunk, set up the queues (no file yet)."""
        self.path = Path(path)
        if new and self.path.exists():
            raise RunLogError(f"{self.path}: run log exists already; not overwriting it")
        try:
            if new:
                self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunLogError(
                f"{self.path}: cannot make its folder {self.path.parent}: {err.strerror or err}"
            ) from None
        self.channels = tuple(channels)
        if chunk is None:
            if loop_rate_hz is None:
                loop_rate_hz = (attrs or {}).get("loop_rate_hz", DEFAULT_RATE_HZ)
            chunk = chunk_rows(loop_rate_hz)
        elif int(chunk) < 1:
            raise ValueError(f"chunk must be at least 1 row, not {chunk!r}")
        #: rows per chunk of /cycles/data
        self.chunk = int(chunk)
        # rows the writer thread took from the queue, short of a whole chunk
        self._held: list = []
        # deque: append (loop thread) and popleft (writer) are atomic, no row can fall
        # between a swap and an append
        self._pending: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._events: list[dict] = []
        self._error: BaseException | None = None
        self._closed = False
        #: why the run ended early (``check``, ``time_s``, ``message``), set before closing:
        #: the log is then marked ``complete = False`` with ``end_reason``, ``end_time_s``
        #: and ``end_message`` (a trip, a fault, an e-stop)
        self.end_reason: dict | None = None
        self.flush_interval = float(flush_interval)
        self._abandoned = False
        self._thread = None
        #: more root attributes written when the log is closed (the writer process's
        #: counts of dropped cycles)
        self.close_attrs: dict = {}

    def _create_file(self, attrs: dict | None) -> None:
        """Create the file with its layout (SWMR on); nothing stays behind when it fails."""
        try:
            self._file = h5py.File(self.path, "w-", libver=("v110", "v110"))
        except OSError as err:
            if not isinstance(err, FileExistsError):  # a full disk: no 0-byte file stays
                with contextlib.suppress(OSError):
                    self.path.unlink()
            raise RunLogError(f"{self.path}: cannot create run log: {_reason(err)}") from None
        try:
            self._create(attrs, self.chunk)
        except Exception as err:
            # a full disk fails here, at the first flush: nothing half-written stays behind
            self._abandon()
            with contextlib.suppress(OSError):
                self.path.unlink()
            self._closed = True
            raise RunLogError(f"{self.path}: cannot create run log: {_reason(err)}") from None

    @classmethod
    def _attach(cls, path: str | Path, chunk: int, flush_interval: float) -> RunLogWriter:
        """The log another process created, opened again to append (SWMR), with no thread:
        the caller (:func:`_writer_process`) fills the queues and drains them."""
        self = cls.__new__(cls)
        with h5py.File(path, "r") as fh:
            channels = json.loads(fh["cycles/data"].attrs["channels"])
        self._setup(path, None, channels, flush_interval, None, chunk, new=False)
        self._file = h5py.File(self.path, "r+", libver=("v110", "v110"))
        self._ds = self._file["cycles/data"]
        self._ev_ds = self._file["events"]
        self._n = int(self._ds.shape[0])
        self._ev_written = int(self._ev_ds.shape[0])
        self._file.swmr_mode = True
        return self

    def _create(self, attrs: dict | None, chunk: int) -> None:
        for k, v in (attrs or {}).items():
            self._file.attrs[k] = json.dumps(v) if isinstance(v, (dict, list, tuple)) else v
        self._file.attrs["complete"] = False
        # fixed-length rows: SWMR can append to a dataset but not grow variable-length data
        # 8 rows a chunk: a chunk is allocated whole (64 rows were 64 KiB for the few
        # events of a run, 1 % of the demo's log); uncompressed, as an event row is
        # written at the flush after it happens, into a chunk a SWMR writer cannot reuse
        self._ev_ds = self._file.create_dataset(
            "events",
            shape=(0,),
            maxshape=(None,),
            dtype=f"S{EVENT_BYTES}",
            chunks=(8,),
            fletcher32=True,
        )
        self._ev_written = 0
        g = self._file.create_group("cycles")
        nc = len(self.channels)
        self._ds = g.create_dataset(
            "data",
            shape=(0, nc),
            maxshape=(None, nc),
            dtype="f8",
            # compressed, and written only whole (or once, partial, at the end): a SWMR
            # writer never reuses freed file space, so a compressed chunk rewritten at
            # every flush leaves each old copy behind (benchmarks/bench_runlog.py).
            # No shuffle filter: a chunk is row-major (a row holds every channel), so the
            # shuffle's byte planes mix channels of unlike magnitudes, while unshuffled
            # gzip finds each channel's sign/exponent bytes again one row (nc × 8 bytes)
            # later: on the demo's 128 s log, 1.52× -> 1.40× of a compact copy
            chunks=(chunk, nc),
            compression="gzip",
            compression_opts=GZIP_LEVEL,
            shuffle=False,
            # a checksum of each stored chunk, verified before it is decompressed: gzip's
            # own check misses damage that still decompresses (docs/reliability.md)
            fletcher32=True,
        )
        self._ds.attrs["channels"] = json.dumps(list(self.channels))
        self._ds.attrs["units"] = json.dumps([UNITS.get(c, "") for c in self.channels])
        self._file.swmr_mode = True
        self._n = 0

    # -- loop-thread side: cheap
    def append(self, row: tuple) -> None:
        """Queue one cycle (a tuple in channel order); never blocks on disk."""
        self._pending.append(row)

    def event(self, t: float, kind: str, message: str) -> None:
        """Record an event (state change, trip, overrun …)."""
        with self._lock:
            self._events.append({"time": float(t), "kind": kind, "message": message})

    # -- as a run listener (stsi_hil.run.listeners.Listener)
    on_cycle = append

    def on_event(self, event: dict) -> None:
        """Record an event dict ``{time, kind, message, …}`` (extra keys are kept)."""
        with self._lock:
            self._events.append(dict(event, time=float(event["time"])))

    def on_finish(self, final_state: str) -> None:
        """The run ended: flush, mark it complete with ``final_state``, close; a failed
        write stays in :attr:`failure` (never raised into the engine's disarm)."""
        self.finish(final_state=final_state)

    @property
    def events(self) -> list[dict]:
        """A copy of the events recorded so far (``time``, ``kind``, ``message``)."""
        with self._lock:
            return list(self._events)

    # -- writer thread
    def _drain(self, *, last: bool = False) -> None:
        """Append the whole chunks taken from the queue (every row when ``last``) and
        the new events, then flush."""
        q = self._pending
        held = self._held
        held.extend(q.popleft() for _ in range(len(q)))
        k = len(held) if last else len(held) - len(held) % self.chunk
        if k:
            block = np.asarray(held[:k], dtype=float).reshape(k, len(self.channels))
            n0, n1 = self._n, self._n + k
            self._ds.resize((n1, block.shape[1]))
            self._ds[n0:n1] = block
            self._ds.flush()
            del held[:k]
            self._n = n1
        with self._lock:
            new = self._events[self._ev_written :]
        if new:
            n0 = self._ev_written
            self._ev_ds.resize((n0 + len(new),))
            self._ev_ds[n0:] = [_event_row(e) for e in new]
            self._ev_ds.flush()
            self._ev_written += len(new)
        self._file.flush()

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.flush_interval):
                self._drain()
            self._drain(last=True)
        except BaseException as err:  # reported by close(); never kills the loop thread
            self._error = err
            self._abandon()

    def _abandon(self) -> None:
        """Close the HDF5 file without writing to the disk again: its descriptor is
        pointed at ``/dev/null`` first, so the library's last flushes go nowhere and it
        frees its state (retrying them on a full disk crashed the process)."""
        if self._abandoned:
            return
        self._abandoned = True
        with contextlib.suppress(Exception):
            fd = self._file.id.get_vfd_handle()
            if isinstance(fd, int) and fd >= 0:
                null = os.open(os.devnull, os.O_RDWR)
                try:
                    os.dup2(null, fd)
                finally:
                    os.close(null)
        with contextlib.suppress(Exception):
            self._file.close()

    @property
    def failed(self) -> BaseException | None:
        """The writer thread's error, if writing has failed (the loop checks it)."""
        return self._error

    @property
    def failure(self) -> str | None:
        """Why writing failed, in one line (None while it has not)."""
        return None if self._error is None else _reason(self._error)

    @property
    def samples(self) -> int:
        """Cycles written to disk so far."""
        return self._n

    def close(self, *, final_state: str | None = None) -> None:
        """Flush everything, mark the run complete, close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        try:
            if self._error is None:
                self._file.close()
                # attributes cannot be written in SWMR mode: reopen to mark completion
                with h5py.File(self.path, "r+", libver=("v110", "v110")) as fh:
                    why = self.end_reason
                    fh.attrs["complete"] = why is None
                    if final_state is not None:
                        fh.attrs["final_state"] = final_state
                    if why is not None:
                        fh.attrs["end_reason"] = str(why.get("check", ""))
                        fh.attrs["end_time_s"] = float(why.get("time_s", float("nan")))
                        fh.attrs["end_message"] = str(why.get("message", ""))
                    for k, v in self.close_attrs.items():
                        fh.attrs[k] = v
        except Exception as err:  # the last flush or the marking failed: same as mid-run
            self._error = err
            self._abandon()
        if self._error is not None:
            raise RunLogError(f"{self.path}: writing the run log failed: {self.failure}")


#: chunks the inline writer (:class:`RunLogInline`) writes at once: 1,024 rows at 1 kHz,
#: so at most one cycle in 1,024 (< 0.1 %) pays a write
INLINE_CHUNKS = 32


class RunLogInline(RunLogWriter):
    """The run log written by the loop thread itself, in blocks of whole chunks: no
    writer thread, so no HDF5 call ever holds the GIL while the loop runs (a lockstep
    run's default, ``RunEngine.log_writer``).

    :meth:`append` queues the row; every ``write_every`` rows (:data:`INLINE_CHUNKS`
    chunks) that same call writes them, with the new events, in one block of whole
    chunks and flushes: one cycle in ``write_every`` pays the write (about a millisecond),
    the others a list append. The file, its chunks, its failures and :meth:`close` are
    those of :class:`RunLogWriter`; a write error is kept in :attr:`failed` (never raised
    into the loop) and nothing is written after it. A SIGKILL loses at most the rows of
    one block (``write_every`` cycles, 1.024 s of cycles at 1 kHz): meant for a lockstep
    run, whose device is not a table in real time; a real-time loop keeps the writer
    process (:class:`RunLogProcess`).

    Parameters
    ----------
    path, attrs, channels, loop_rate_hz, chunk
        As :class:`RunLogWriter`.
    write_every : int, optional
        Rows per write, rounded up to whole chunks (default :data:`INLINE_CHUNKS` chunks).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        attrs: dict | None = None,
        channels: tuple[str, ...] = CHANNELS,
        loop_rate_hz: float | None = None,
        chunk: int | None = None,
        write_every: int | None = None,
    ) -> None:
        self._setup(path, attrs, channels, 0.0, loop_rate_hz, chunk)
        every = INLINE_CHUNKS * self.chunk if write_every is None else int(write_every)
        if every < 1:
            raise ValueError(f"write_every must be at least 1 row, not {write_every!r}")
        #: rows per write: whole chunks
        self.write_every = -(-every // self.chunk) * self.chunk
        self._create_file(attrs)

    def append(self, row: tuple) -> None:
        """Queue one cycle; every :attr:`write_every`-th call also writes the block."""
        q = self._pending
        q.append(row)
        if len(q) >= self.write_every:
            self._write()

    on_cycle = append

    def _write(self, *, last: bool = False) -> None:
        if self._error is not None:  # the disk failed: the engine trips; keep no rows
            self._pending.clear()
            return
        try:
            self._drain(last=last)
        except Exception as err:  # a disk error: reported by close() and failed
            self._error = err
            self._abandon()
        # A KeyboardInterrupt (or SystemExit) in the write is the caller's to handle: the
        # file stays open and the rows not yet written stay held, so close() writes them
        # (a block interrupted mid-write is rewritten at the same rows).

    def close(self, *, final_state: str | None = None) -> None:
        """Write the rows and events still queued (the partial last chunk too), then as
        :meth:`RunLogWriter.close` (idempotent)."""
        if not self._closed:
            self._write(last=True)
        super().close(final_state=final_state)


# ---------------------------------------------------------------- the writer process
#: seconds of cycles the shared-memory ring holds (at the loop rate) before it drops one:
#: room for a stalled disk, 3.8 MB at 1 kHz with 8 channels
RING_S = 60.0
#: event slots of the ring (events are rare: state changes, trips, warnings)
EVENT_SLOTS = 128
#: s the writer process may take to start (a fresh interpreter importing numpy and h5py)
START_TIMEOUT_S = 60.0
#: s the close waits for the writer process to write what the ring holds and exit
CLOSE_TIMEOUT_S = 120.0

# header of the shared block: int64 words, each written by one side only
_HEAD, _TAIL, _DROPPED, _STATUS, _WRITTEN, _EV_HEAD, _EV_TAIL, _EV_DROPPED = range(8)
_START_NS, _READY_NS = 8, 9
_HEADER_WORDS = 16
_REASON_BYTES = 512
_ROWS_OFF = 8 * _HEADER_WORDS + _REASON_BYTES
_EV_SLOT = 8 + EVENT_BYTES
# the writer process's state (_STATUS)
_STARTING, _WRITING, _FAILED, _DONE = 0, 1, 2, 3
#: the close message when the controller is gone (its pipe's end, its pid)
_LOST = {"lost": True}


class RunLogProcess(_RunLogLifecycle):
    """The run log written by a writer process fed through a lock-free shared-memory ring:
    the same interface as :class:`RunLogWriter` (the run engine's listener), no HDF5 call
    in the controller's process while it runs.

    h5py holds the GIL through every HDF5 call (a flush took 0.6 ms median, 47 ms p99 on
    a busy host), so a writer *thread* keeps the loop thread from its deadline. Here the
    loop thread packs each cycle into a ring in shared memory (one producer, one
    consumer: it writes the row, then publishes the head; the writer process copies rows
    up to the head, then publishes the tail: no lock, no system call, never a wait). A
    full ring drops the cycle and counts it (:attr:`failed` then says so: the run trips,
    the file gets ``dropped_cycles``; ``wait_when_full`` waits instead, for a lockstep
    loop). The writer process (a fresh interpreter, fork + exec as the ``spawn`` start
    method does, that imports only numpy, h5py and this module: not the device layer,
    not the caller's script) appends exactly as the writer thread does (:class:`RunLogWriter`'s whole chunks, SWMR, a flush per ``flush_interval``).
    Its errors (ENOSPC, EIO, EFBIG) come back through the shared status word with the
    same one-line reason; a writer process that dies is a failure too. The close sends
    ``final_state`` and :attr:`end_reason` through its pipe; the writer drains the ring,
    marks the file and exits. When the controller's process dies (SIGKILL), the pipe's
    end tells the writer, which writes everything the ring holds and marks the log
    ``complete = False``, ``end_reason = controller_lost``. The writer ignores SIGINT
    (Ctrl-C reaches the whole process group: it is the controller's to stop the run).

    The file is created (with its attributes) here, before the process starts, so a
    path that cannot be written is refused at once, as :class:`RunLogWriter` does; the
    constructor returns once the writer process has the file open (a fresh interpreter's
    imports then do not compete with the loop's first cycles for the CPU).
    The ring's stores are ordered on x86-64 (stores are not reordered with stores);
    events must come from one thread (the engine's loop thread) like the cycles.

    Parameters
    ----------
    path, attrs, channels, flush_interval, loop_rate_hz, chunk
        As :class:`RunLogWriter`.
    ring_seconds : float
        Cycles the ring holds, in s at the loop rate (:data:`RING_S`); under a file-size
        limit (``RLIMIT_FSIZE``, which binds the shared block too) fewer.
    wait_when_full : bool
        A full ring waits for room instead of dropping the cycle (a lockstep loop).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        attrs: dict | None = None,
        channels: tuple[str, ...] = CHANNELS,
        flush_interval: float = 0.025,
        loop_rate_hz: float | None = None,
        chunk: int | None = None,
        ring_seconds: float = RING_S,
        wait_when_full: bool = False,
    ) -> None:
        t0 = time.monotonic_ns()
        #: a full ring waits for room (a lockstep loop, which sets its own pace) instead
        #: of dropping the cycle (a real-time loop must never wait)
        self.wait_when_full = bool(wait_when_full)
        self._closed = True  # until the process runs
        made = RunLogWriter.__new__(RunLogWriter)
        made._setup(path, attrs, channels, flush_interval, loop_rate_hz, chunk)
        made._create_file(attrs)  # raises RunLogError, leaving nothing behind
        made._file.close()
        made._closed = True
        self.path, self.channels, self.chunk = made.path, made.channels, made.chunk
        self.flush_interval = made.flush_interval
        rate = (attrs or {}).get("loop_rate_hz", DEFAULT_RATE_HZ)
        rate = float(rate if loop_rate_hz is None else loop_rate_hz)
        nch = len(self.channels)
        cap = max(64 * self.chunk, int(math.ceil(float(ring_seconds) * rate)))
        # the shared block is a file (on /dev/shm), bound by the file-size limit too: a
        # smaller ring under a limit, within half of it
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:
            fit = (limit // 2 - _ROWS_OFF - EVENT_SLOTS * _EV_SLOT) // (8 * nch)
            cap = min(cap, max(4 * self.chunk, fit))
        #: cycles the ring holds
        self.capacity = int(cap)
        self._ring_s = self.capacity / rate
        self._events: list[dict] = []
        self._error: BaseException | None = None
        self._samples = 0
        self._dropped = 0
        self._ev_dropped = 0
        self._head = 0
        self._tail = 0
        self._ev_head = 0
        #: why the run ended early, as :attr:`RunLogWriter.end_reason`
        self.end_reason: dict | None = None
        size = _ROWS_OFF + self.capacity * nch * 8 + EVENT_SLOTS * _EV_SLOT
        try:
            self._shm = shared_memory.SharedMemory(create=True, size=size)
        except OSError as err:
            with contextlib.suppress(OSError):
                self.path.unlink()
            raise RunLogError(
                f"{self.path}: cannot make the writer's shared memory ({size} bytes): "
                f"{_reason(err)}"
            ) from None
        self._buf = self._shm.buf
        self._hq = self._buf[: 8 * _HEADER_WORDS].cast("q")
        self._hq[_START_NS] = t0
        self._pack_row = struct.Struct(f"<{nch}d").pack_into
        self._row_bytes = 8 * nch
        self._ev_off = _ROWS_OFF + self.capacity * self._row_bytes
        # a fresh interpreter (fork + exec: the spawn start method's way, never a fork of
        # this threaded process), started by hand rather than through multiprocessing's
        # spawn context: that one re-runs the parent's __main__ in the child, and a script
        # without the main guard would run its test on the table a second time
        reader, self._pipe = os.pipe()
        args = [str(self.path), self._shm.name, self.capacity, nch, self.chunk]
        args += [self.flush_interval, reader, os.getpid()]
        env = dict(os.environ)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")  # the writer needs no BLAS thread pool
        here = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [env.get("PYTHONPATH")])])
        code = "import sys, json; from stsi_hil.runlog import _writer_process as w; "
        code += "w(*json.loads(sys.argv[1]))"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, json.dumps(args)],
                pass_fds=(reader,),
                stdin=subprocess.DEVNULL,
                env=env,
            )
        except OSError as err:
            os.close(self._pipe)
            self._release()
            with contextlib.suppress(OSError):
                self.path.unlink()
            raise RunLogError(f"{self.path}: cannot start the writer process: {err}") from None
        finally:
            os.close(reader)
        self._closed = False
        self._wait_ready()

    def _wait_ready(self) -> None:
        """Until the writer process has the file open: the loop then starts without a
        new interpreter's imports competing for the CPU, and a writer that cannot start
        is refused before anything is armed (the file, still empty, removed)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._hq[_READY_NS] and self._proc.poll() is None:
            if time.monotonic() > deadline:
                break
            time.sleep(0.005)
        err = self._check() if self._hq[_READY_NS] else None
        if not self._hq[_READY_NS]:
            err = self._check() or RunLogError(
                f"the run-log writer process did not start within {START_TIMEOUT_S:g} s"
            )
        if err is None:
            return
        self._closed = True
        os.close(self._pipe)  # the writer, if it still runs, sees the end and exits
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(10.0)
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        self._release()
        with contextlib.suppress(OSError):
            self.path.unlink()
        raise RunLogError(f"{self.path}: cannot start the run log's writer process: {err}")

    # -- loop-thread side: a few stores into shared memory, no lock, no system call
    def append(self, row: tuple) -> None:
        """Put one cycle (a tuple in channel order) into the ring; a full ring drops it
        and counts it (never a wait)."""
        h = self._head
        if h - self._tail >= self.capacity and h - self._hq[_TAIL] >= self.capacity:
            if self.wait_when_full:
                while h - self._hq[_TAIL] >= self.capacity and self._check() is None:
                    time.sleep(self.flush_interval / 10)
                self._tail = self._hq[_TAIL]
                if h - self._tail < self.capacity:
                    return self.append(row)
            self._dropped += 1
            self._hq[_DROPPED] = self._dropped
            return
        self._pack_row(self._buf, _ROWS_OFF + (h % self.capacity) * self._row_bytes, *row)
        self._head = h = h + 1
        self._hq[_HEAD] = h  # published after the row is in place
        if h - self._tail >= self.capacity:  # the tail as last read, refreshed when needed
            self._tail = self._hq[_TAIL]

    on_cycle = append

    def on_event(self, event: dict) -> None:
        """Record an event dict ``{time, kind, message, …}`` (extra keys are kept)."""
        ev = dict(event, time=float(event["time"]))
        self._events.append(ev)
        if self._closed:
            return
        h = self._ev_head
        if h - self._hq[_EV_TAIL] >= EVENT_SLOTS:
            self._ev_dropped += 1
            self._hq[_EV_DROPPED] = self._ev_dropped
            return
        row = _event_row(ev)
        off = self._ev_off + (h % EVENT_SLOTS) * _EV_SLOT
        struct.pack_into(f"<q{len(row)}s", self._buf, off, len(row), row)
        self._ev_head = h = h + 1
        self._hq[_EV_HEAD] = h

    def event(self, t: float, kind: str, message: str) -> None:
        """Record an event (state change, trip, overrun …)."""
        self.on_event({"time": t, "kind": kind, "message": message})

    def on_finish(self, final_state: str) -> None:
        """As :meth:`RunLogWriter.on_finish`."""
        self.finish(final_state=final_state)

    @property
    def events(self) -> list[dict]:
        """A copy of the events recorded so far."""
        return list(self._events)

    # -- status, read through the shared words
    def _check(self) -> BaseException | None:
        hq = self._hq
        status = hq[_STATUS]
        if status == _FAILED:
            raw = bytes(self._buf[8 * _HEADER_WORDS : _ROWS_OFF])
            return RunLogError(raw.split(b"\0", 1)[0].decode("utf-8", "replace"))
        if self._dropped:
            return RunLogError(
                f"the writer process fell behind: {self._dropped} cycles dropped, its ring "
                f"of {self.capacity} cycles ({self._ring_s:.3g} s) was full"
            )
        if status != _DONE and self._proc.poll() is not None:
            code = self._proc.returncode
            how = f"killed by signal {-code}" if code is not None and code < 0 else code
            return RunLogError(f"the run-log writer process ended ({how}) before the run did")
        return None

    @property
    def failed(self) -> BaseException | None:
        """Why writing failed (the writer's error, a dropped cycle, the writer process
        gone), else None; the loop checks it."""
        if self._error is None and not self._closed:
            self._error = self._check()
        return self._error

    @property
    def failure(self) -> str | None:
        """Why writing failed, in one line (None while it has not)."""
        err = self.failed
        return None if err is None else str(err)

    @property
    def samples(self) -> int:
        """Cycles written to disk so far."""
        return self._samples if self._closed else int(self._hq[_WRITTEN])

    @property
    def dropped(self) -> int:
        """Cycles the full ring dropped."""
        return self._dropped

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid."""
        return self._proc.pid

    @property
    def start_cost_s(self) -> float | None:
        """s from this writer's creation to its process having the file open (None
        while it has not yet)."""
        if self._closed:
            return getattr(self, "_start_cost", None)
        ready = self._hq[_READY_NS]
        return (ready - self._hq[_START_NS]) / 1e9 if ready else None

    def close(self, *, final_state: str | None = None) -> None:
        """Send the end (``final_state``, :attr:`end_reason`), wait for the writer to
        write what the ring holds, mark the file and exit (idempotent)."""
        if self._closed:
            return
        _ = self.failed  # a drop or a dead writer, seen before the end
        end = {"final_state": final_state, "end_reason": self.end_reason}
        with contextlib.suppress(OSError):
            os.write(self._pipe, json.dumps(end).encode() + b"\n")
        os.close(self._pipe)
        try:
            self._proc.wait(CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(10.0)
            if self._error is None:
                self._error = RunLogError(
                    f"the run-log writer process did not finish within {CLOSE_TIMEOUT_S:g} s"
                )
        if self._error is None:
            self._error = self._check()
        self._samples = int(self._hq[_WRITTEN])
        self._start_cost = self.start_cost_s
        self._closed = True
        self._release()
        if self._error is not None:
            raise RunLogError(f"{self.path}: writing the run log failed: {self.failure}")

    def _release(self) -> None:
        with contextlib.suppress(Exception):
            self._hq.release()
        self._buf = None
        with contextlib.suppress(Exception):
            self._shm.close()
        with contextlib.suppress(Exception):
            self._shm.unlink()


def _writer_process(
    path: str,
    shm_name: str,
    capacity: int,
    nch: int,
    chunk: int,
    flush_interval: float,
    pipe: int,
    parent_pid: int,
) -> None:
    """The writer process of :class:`RunLogProcess`: take the ring's rows and events into
    a :class:`RunLogWriter` attached to the file, write whole chunks every
    ``flush_interval``, finish on the close message or when the controller is gone."""
    # Ctrl-C is the operator's stop for the controller, which then closes the log
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    term: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: term.append(1))
    shm = _attach_shared(shm_name)
    buf = memoryview(shm)
    hq = buf[: 8 * _HEADER_WORDS].cast("q")
    rows = np.ndarray((capacity, nch), dtype="<f8", buffer=buf, offset=_ROWS_OFF)
    ev_off = _ROWS_OFF + capacity * nch * 8
    slots = np.ndarray((EVENT_SLOTS, _EV_SLOT), dtype=np.uint8, buffer=buf, offset=ev_off)
    log: RunLogWriter | None = None

    def fail(err: BaseException) -> None:
        text = _reason(err).encode("utf-8")[: _REASON_BYTES - 1]
        buf[8 * _HEADER_WORDS : 8 * _HEADER_WORDS + len(text) + 1] = text + b"\0"
        hq[_STATUS] = _FAILED

    def take() -> None:
        """Rows and events from the ring into the log's queues (discarded when the log
        failed), then the slots handed back."""
        head, tail = hq[_HEAD], hq[_TAIL]
        if head > tail:
            idx = np.arange(tail, head) % capacity
            block = rows[idx]  # a copy: the slots may be reused once the tail moves
            hq[_TAIL] = head
            if log is not None and log._error is None:
                log._pending.extend(block.tolist())
        head, tail = hq[_EV_HEAD], hq[_EV_TAIL]
        for i in range(tail, head):
            slot = slots[i % EVENT_SLOTS]
            n = int(slot[:8].view("<i8")[0])
            raw = slot[8 : 8 + n].tobytes()
            if log is not None:
                with contextlib.suppress(ValueError):
                    log._events.append(json.loads(raw))
        hq[_EV_TAIL] = head

    try:
        log = RunLogWriter._attach(path, chunk, flush_interval)
        hq[_STATUS] = _WRITING
    except Exception as err:
        fail(err)
    hq[_READY_NS] = time.monotonic_ns()
    msg = None
    got = b""
    while msg is None:
        if select.select([pipe], [], [], flush_interval)[0]:
            part = os.read(pipe, 65536)
            got += part
            if not part:  # the pipe's end: the close message, or the controller is gone
                line = got.split(b"\n", 1)[0]
                try:
                    msg = json.loads(line) if got.endswith(b"\n") else _LOST
                except ValueError:
                    msg = _LOST
        elif term or os.getppid() != parent_pid:
            msg = _LOST
        take()
        if log is not None and log._error is None and msg is None:
            try:
                log._drain()
            except Exception as err:
                log._error = err
                log._abandon()
                fail(err)
            hq[_WRITTEN] = log._n
    take()
    if log is not None:
        if msg is _LOST:
            last = log._pending[-1][0] if log._pending else float("nan")
            log.end_reason = {
                "check": "controller_lost",
                "time_s": last,
                "message": "the controller process ended without closing the run log "
                "(killed?); the writer process wrote every cycle it had been handed",
            }
            final = None
        else:
            log.end_reason = msg.get("end_reason")
            final = msg.get("final_state")
        dropped = hq[_DROPPED] + hq[_EV_DROPPED]
        if dropped:
            log.close_attrs = {
                "dropped_cycles": int(hq[_DROPPED]),
                "dropped_events": int(hq[_EV_DROPPED]),
            }
        if log._error is None:
            try:
                log._drain(last=True)  # the held-back rows too, the partial last chunk
            except Exception as err:
                log._error = err
                log._abandon()
                fail(err)
        failed_before = log._error is not None
        try:
            log.close(final_state=final)
        except RunLogError:
            if not failed_before:
                fail(log._error)
        hq[_WRITTEN] = log._n
        if hq[_STATUS] != _FAILED:
            hq[_STATUS] = _DONE
    rows = slots = None  # the views go before the mapping
    hq.release()
    buf.release()
    shm.close()


def _attach_shared(name: str) -> mmap.mmap:
    """The controller's shared block, mapped without registering it with a resource
    tracker of this process (which would unlink it when this process exits): on Linux
    the POSIX shared-memory object is the file /dev/shm/NAME."""
    fd = os.open(f"/dev/shm/{name}", os.O_RDWR)
    try:
        return mmap.mmap(fd, os.fstat(fd).st_size)
    finally:
        os.close(fd)


def _json_attr(attrs: dict, key: str) -> dict:
    v = attrs.get(key)
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except ValueError:
            return {}
    return dict(v) if isinstance(v, dict) else {}


@dataclass
class RunningPart:
    """The cycles a program ran in, about where it started on the table.

    Attributes
    ----------
    time : numpy.ndarray
        s from the program's first cycle.
    reference, table_displacement : numpy.ndarray
        m, about :attr:`origin` (the program's own frame: its first sample is the drive's).
    table_acceleration : numpy.ndarray
        m/s².
    command, spool : numpy.ndarray
        Fractions of full opening.
    load_pressure : numpy.ndarray
        Pa.
    origin : float
        Where the table stood when the program started (m).
    fs : float
        Loop rate (Hz).
    cycles : slice
        The cycles of the run log.
    """

    time: np.ndarray
    reference: np.ndarray
    table_displacement: np.ndarray
    table_acceleration: np.ndarray
    command: np.ndarray
    spool: np.ndarray
    load_pressure: np.ndarray
    origin: float
    fs: float
    cycles: slice

    def __len__(self) -> int:
        return int(self.time.size)


@dataclass
class RunRecord:
    """A run log read back: channels in SI, root attributes, events, and the running part.

    The one reader of a run for everything that uses one (``stsi run``'s summary, the FRF
    measurement, compensation, certification, calibration).
    """

    path: Path
    channels: dict[str, np.ndarray]
    attrs: dict
    events: list = field(default_factory=list)

    @property
    def fs(self) -> float:
        """Sample (loop) rate (Hz), from the attribute or the time channel."""
        if "loop_rate_hz" in self.attrs:
            return float(self.attrs["loop_rate_hz"])
        t = self.channels["time"]
        return float(1.0 / np.median(np.diff(t)))

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("complete", False))

    @property
    def end_reason(self) -> dict | None:
        """Why a run that tripped or was e-stopped ended: ``check`` (the check's name or
        the fault code), ``time_s`` (run time), ``message``; None for a run that ended as
        planned (or was cut short before it could say)."""
        if "end_reason" not in self.attrs:
            return None
        return {
            "check": str(self.attrs["end_reason"]),
            "time_s": float(self.attrs.get("end_time_s", float("nan"))),
            "message": str(self.attrs.get("end_message", "")),
        }

    @property
    def final_state(self) -> str | None:
        """How the run ended (COMPLETE, ABORTED, TRIPPED, ESTOPPED), None if cut short."""
        v = self.attrs.get("final_state")
        return None if v is None else str(v)

    @property
    def gains(self) -> dict:
        """The controller gains the run used (``Gp``, ``CF``, ``Ki`` …)."""
        return _json_attr(self.attrs, "gains")

    @property
    def frf_settings(self) -> dict:
        """The test profile's ``[frf]`` settings (SI)."""
        return _json_attr(self.attrs, "frf")

    @property
    def reference_meta(self) -> dict:
        """Facts about the reference (multisine ``period_samples``, ``lines`` …)."""
        return _json_attr(self.attrs, "reference_meta")

    def __len__(self) -> int:
        return len(self.channels.get("time", ()))

    def running(self, *, min_cycles: int = 1, purpose: str = "for this") -> slice:
        """The cycles the program ran in (state RUNNING), first to last; the whole record
        when it has no ``state`` channel.

        Raises
        ------
        InputDataError
            Fewer than ``min_cycles`` such cycles (``purpose`` says for what).
        """
        # local: the writer process imports this module, and stsi_hil.safety pulls in the
        # device layer (≈ 0.3 s of imports a writer never needs)
        from stsi_hil.safety import State

        ch = self.channels
        if "state" not in ch:
            idx = np.arange(len(self))
        else:
            idx = np.flatnonzero(ch["state"] == float(State.RUNNING))
        if idx.size < min_cycles:
            raise InputDataError(
                f"{self.path}: the run holds {idx.size} running cycles; too few {purpose}"
            )
        return slice(int(idx[0]), int(idx[-1]) + 1)

    @property
    def origin(self) -> float:
        """Where the table stood when the program started (m): recorded with the RUNNING
        event, else the reference at the first running cycle (a program starts at rest)."""
        for e in self.events:
            if e.get("kind") == "state" and e.get("message") == "RUNNING" and "origin_m" in e:
                return float(e["origin_m"])
        sl = self.running()
        return float(self.channels["reference"][sl.start])

    def running_part(self, length: int | None = None, *, purpose: str = "for this") -> RunningPart:
        """The running cycles about :attr:`origin`, the first ``length`` of them (the
        drive's length) when given.

        Raises
        ------
        InputDataError
            No running cycle, or fewer than ``length``.
        """
        sl = self.running(purpose=purpose)
        n = sl.stop - sl.start if length is None else int(length)
        if sl.stop - sl.start < n:
            raise InputDataError(
                f"{self.path}: the run holds {sl.stop - sl.start} running cycles, not the "
                f"{n} of its drive (stopped early?)"
            )
        sl = slice(sl.start, sl.start + n)
        ch = self.channels
        x0 = self.origin
        zeros = np.zeros(n)

        def get(name):
            return np.asarray(ch[name][sl], dtype=float) if name in ch else zeros.copy()

        return RunningPart(
            time=np.arange(n) / self.fs,
            reference=get("reference") - x0,
            table_displacement=get("table_displacement") - x0,
            table_acceleration=get("table_acceleration"),
            command=get("command"),
            spool=get("spool"),
            load_pressure=get("load_pressure"),
            origin=x0,
            fs=self.fs,
            cycles=sl,
        )


def read_run(path: str | Path) -> RunRecord:
    """Read a run log, complete or cut short by a crash.

    Raises
    ------
    InputDataError
        If the file is not a run log (one line naming the file and what is missing).
    """
    path = Path(path)
    if path.is_dir():
        raise InputDataError(f"{path}: is a folder, not a run log file")
    if not path.is_file():
        raise InputDataError(f"{path}: no such run log file")
    h5safe.precheck(path, "HDF5 run log")
    names, data, attrs, events = h5safe.guarded(path, _read_log)
    _check_attrs(path, attrs)
    ch = {_RENAMED.get(k, k): data[:, j] for j, k in enumerate(names)}
    missing = [c for c in ("time", "reference", "table_displacement") if c not in ch]
    if missing:
        raise InputDataError(f"{path}: /cycles lacks {', '.join(missing)}")
    return RunRecord(path=path, channels=ch, attrs=attrs, events=events)


def _read_log(path: Path) -> tuple[list[str], np.ndarray, dict, list[dict]]:
    """The channel names, the cycles, the root attributes and the events of a run log,
    each checked for its shape and type (run by :func:`stsi_hil.h5safe.guarded`)."""
    with h5safe.open_file(path) as fh:
        g = fh.get("cycles")
        if not isinstance(g, h5py.Group):
            raise InputDataError(f"{path}: not a run log: no /cycles group")
        d = g.get("data")
        if not isinstance(d, h5py.Dataset) or "channels" not in d.attrs:
            raise InputDataError(f"{path}: not a run log: no /cycles/data with channel names")
        names = _channel_names(path, d.attrs["channels"])
        if d.ndim != 2 or d.shape[1] != len(names) or d.dtype.kind not in "fiu":
            raise InputDataError(
                f"{path}: /cycles/data is {d.dtype} of shape {d.shape}; a run log holds "
                f"numbers, one column per channel ({len(names)} channels named)"
            )
        data = np.asarray(d[()], dtype=float)
        if not fh.attrs.get("complete", False) and len(data) > 1:
            # a write cut short (SIGKILL, a full disk) can leave the extent ahead of the
            # rows: trailing all-zero rows were never written (a cycle's time is > 0)
            written = np.flatnonzero(np.any(data != 0.0, axis=1))
            data = data[: max(1, int(written[-1]) + 1 if written.size else 1)]
        attrs = {}
        for k, v in fh.attrs.items():
            if isinstance(v, bytes):
                v = v.decode("utf-8", errors="replace")
            if isinstance(v, np.generic):
                v = v.item()
            attrs[k] = v
        events = _events(path, fh["events"]) if "events" in fh else []
    return names, data, attrs, events


#: root attributes holding a JSON object, and those whose values are all numbers
_JSON_ATTRS = ("gains", "frf", "reference_meta")
_NUMERIC_JSON = ("gains",)


def _check_attrs(path: Path, attrs: dict) -> None:
    """Refuse root attributes the readers interpret when they do not hold what the writer
    writes (one line naming the attribute)."""
    if "loop_rate_hz" in attrs:
        v = attrs["loop_rate_hz"]
        ok = isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) and v > 0
        if not ok:
            raise InputDataError(f"{path}: attribute loop_rate_hz is {v!r}, not a rate in Hz")
    for key in ("table", "specimen"):
        if key in attrs and not isinstance(attrs[key], str):
            raise InputDataError(f"{path}: attribute {key} is {attrs[key]!r}, not a name")
    for key in _JSON_ATTRS:
        if key not in attrs:
            continue
        try:
            obj = json.loads(attrs[key]) if isinstance(attrs[key], str) else None
        except ValueError:
            obj = None
        if not isinstance(obj, dict):
            raise InputDataError(f"{path}: attribute {key} is not a JSON object")
        if key in _NUMERIC_JSON:
            for k, v in obj.items():
                if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                    raise InputDataError(f"{path}: attribute {key}: {k} is {v!r}, not a number")


def _channel_names(path: Path, raw) -> list[str]:
    where = f"{path}: /cycles/data attribute channels"
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", errors="replace")
    try:
        names = json.loads(raw) if isinstance(raw, str) else None
    except ValueError:
        names = None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputDataError(f"{where} is not a JSON list of channel names")
    if len(set(names)) != len(names):
        raise InputDataError(f"{where} names a channel twice")
    return names


def _events(path: Path, ds) -> list[dict]:
    if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.dtype.kind != "S":
        raise InputDataError(f"{path}: /events is not a list of JSON rows")
    out = []
    for i, row in enumerate(ds[()]):
        try:
            ev = json.loads(row.decode("utf-8"))
        except ValueError:
            ev = None
        if not isinstance(ev, dict):
            raise InputDataError(f"{path}: /events row {i} is not a JSON object")
        out.append(ev)
    return out


# what a run-log name may hold as it is; anything else becomes "_"
_UNSAFE = re.compile(r"[^\w.,+=@()-]")


def free_run_path(folder: str | Path, stem: str) -> Path:
    """The first unused run-log name ``folder/stem.h5``, ``folder/stem-1.h5``, …: runs never
    overwrite a log, and the log lands in ``folder``.

    ``stem`` (a test's or a step's name) is one file name, not a path: a stem holding a
    path separator, a control character or NUL, or one that is empty or starts with a
    dot is refused; any other character but letters, digits and ``. , + = @ ( ) - _``
    (spaces, ``%``, ``:``, quotes…) is written as ``_``.

    Raises
    ------
    RunLogError
        The stem is path-like.
    """
    problem = _path_like(stem)
    if problem:
        raise RunLogError(f"run-log name {stem[:60]!r}: {problem}; give the log a plain name")
    safe = _UNSAFE.sub("_", stem)
    folder = Path(folder)
    p = folder / f"{safe}.h5"
    k = 1
    while p.exists():
        p = folder / f"{safe}-{k}.h5"
        k += 1
    return p


def _path_like(stem: str) -> str | None:
    if not stem:
        return "is empty"
    if stem.startswith("."):
        return "starts with a dot"
    if "/" in stem or "\\" in stem or os.sep in stem or (os.altsep and os.altsep in stem):
        return "holds a path separator"
    if any(ord(c) < 32 or ord(c) == 127 for c in stem):
        return "holds a control character"
    if len(stem) > 200:
        return "is longer than 200 characters"
    return None


def default_run_path(folder: str | Path = "runs", stem: str = "run") -> Path:
    """A new, unused file name ``runs/run-YYYYmmdd-HHMMSS[-n].h5`` (the stem is not a
    time format: a ``%`` in it stays text)."""
    return free_run_path(folder, f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}")
