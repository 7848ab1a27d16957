"""What both protocols' decoders share: the run as rows (:class:`BusRun`), signal
decoding over many frames at once, counter unwrapping, and finding the armed stretch and
its loop commands."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stsi_hil.capture.files import Capture, CaptureError

__all__ = [
    "BusRun",
    "signal_values",
    "decode_signals",
    "unwrap_counters",
    "latest_before",
    "armed_stretches",
    "pick_stretch",
    "loop_commands",
    "newest_of_cycle",
    "enum_name",
]


@dataclass
class BusRun:
    """One armed stretch of a capture, a row per loop cycle, in SI.

    Attributes
    ----------
    protocol : str
        ``"stsi"`` (own protocol) or ``"canopen"``.
    description : str
        What was decoded (``own protocol node 1``, ``CANopen node 32``).
    period : float
        Loop period (s).
    lockstep : bool or None
        The device's clock (own protocol heartbeats), None where the bus does not say.
    cycle : numpy.ndarray
        The device cycle (CANopen: SYNC count) of the feedback each row's command answers.
    command : numpy.ndarray
        Valve command u as sent (fraction of full opening, the wire's quantization).
    command_step : float
        That quantization (own protocol 1e-6, CANopen 1/(weight·spool 100 %)).
    command_raw : numpy.ndarray
        The command in wire increments.
    raw_range : tuple of int
        The increments the wire carries (a command beyond saturates).
    table_displacement, table_acceleration, load_pressure, spool : numpy.ndarray
        The row's feedback.
    device_state : numpy.ndarray
        :class:`~drivers.device.DeviceState` of the row's feedback.
    frame : numpy.ndarray
        Capture frame index of each row's command.
    events : list of (int, str, str)
        ``(row, kind, message)``: device faults and other findings, at the first row after
        them.
    """

    protocol: str
    description: str
    period: float
    lockstep: bool | None
    cycle: np.ndarray
    command: np.ndarray
    command_step: float
    command_raw: np.ndarray
    raw_range: tuple[int, int]
    table_displacement: np.ndarray
    table_acceleration: np.ndarray
    load_pressure: np.ndarray
    spool: np.ndarray
    device_state: np.ndarray
    frame: np.ndarray
    events: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.cycle.size)


def signal_values(words: np.ndarray, sig, *, raw: bool = False) -> np.ndarray:
    """One DBC signal (a :class:`drivers.protocol.SignalLayout`) of many frames' payloads:
    what ``MessageLayout.unpack`` gives frame by frame, bit for bit (``raw``: the
    integer before scaling)."""
    value = ((words >> np.uint64(sig.start)) & np.uint64(sig.mask)).astype(np.int64)
    if sig.signed:
        half = 1 << (sig.length - 1)
        value = np.where(value >= half, value - (half << 1), value)
    if raw or sig.is_integer:
        return value
    return value * sig.scale + sig.offset


def decode_signals(cap: Capture, idx: np.ndarray, layout) -> dict[str, np.ndarray]:
    words = cap.words[idx]
    return {name: signal_values(words, sig) for name, sig in layout.signals.items()}


def unwrap_counters(values: np.ndarray, bits: int) -> np.ndarray:
    """A sequence of ``bits``-bit counters unwrapped to the nearest neighbour each step."""
    if values.size == 0:
        return values.astype(np.int64)
    span = 1 << bits
    d = (np.diff(values.astype(np.int64)) + span // 2) % span - span // 2
    return np.concatenate(([int(values[0])], int(values[0]) + np.cumsum(d)))


def latest_before(sorted_idx: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Position in ``sorted_idx`` of the last entry before each of ``idx`` (-1: none)."""
    return np.searchsorted(sorted_idx, idx) - 1


def armed_stretches(n: int, arm: np.ndarray, stop: np.ndarray) -> list[tuple[int, int]]:
    """Frame ranges ``[start, end)`` between an arm and the next stop: from each arm
    request (or the capture's start: it may begin armed) to the next stop or arm.
    Repeated arm requests while armed (retransmissions) open no new stretch."""
    marks = sorted([(int(i), "arm") for i in arm] + [(int(i), "stop") for i in stop])
    out: list[tuple[int, int]] = []
    start: int | None = 0
    by_arm = False
    for i, kind in marks:
        if kind == "arm":
            if start is not None and by_arm:
                continue
            if start is not None:
                out.append((start, i))
            start, by_arm = i, True
        elif start is not None:
            out.append((start, i))
            start, by_arm = None, False
    if start is not None:
        out.append((start, n))
    return [(a, b) for a, b in out if b > a]


def pick_stretch(cap: Capture, stretches, rows_of, run: int | None):
    """The armed stretch with loop cycles in it (``run``: the run-th of them, 1-based):
    ``(rows, start, end)``; ``rows_of(start, end)`` gives a stretch's rows or None."""
    found = [(rows, a, b) for a, b in stretches if (rows := rows_of(a, b)) is not None]
    if not found:
        raise CaptureError(
            f"{cap.path}: no loop cycles: no command answers feedback of an armed device"
        )
    if run is not None:
        if not 1 <= run <= len(found):
            raise CaptureError(
                f"{cap.path}: --run {run}: the capture holds {len(found)} armed run(s)"
            )
        return found[run - 1]
    if len(found) > 1:
        where = ", ".join(
            f"{k} at t = {cap.time[a] - cap.time[0]:.3f} s ({rows.size} cycles)"
            for k, (rows, a, _) in enumerate(found, start=1)
        )
        raise CaptureError(f"{cap.path}: {len(found)} armed runs ({where}): choose one with --run")
    return found[0]


def loop_commands(answered: np.ndarray, value: np.ndarray, *, retransmissions: bool) -> np.ndarray:
    """Which commands of a stretch are loop cycles (a mask). A repeat of the previous
    command (same cycle, same value) is a lockstep driver's retransmission (``retransmissions``),
    not a cycle; the
    last command, when it answers a cycle already answered, is the controller's closing
    command (a zero before disarming)."""
    keep = np.ones(answered.size, bool)
    if retransmissions and answered.size > 1:
        keep[1:] = (answered[1:] != answered[:-1]) | (value[1:] != value[:-1])
    sel = np.nonzero(keep)[0]
    if sel.size >= 2 and answered[sel[-1]] == answered[sel[-2]]:
        keep[sel[-1]] = False
    return keep


def newest_of_cycle(fb_cycle, fb_idx, cycles, before, n_all) -> np.ndarray:
    """For each (cycle, frame) pair: the position of the newest feedback frame of that
    cycle before that frame, else -1."""
    key = fb_cycle.astype(np.int64) * n_all + fb_idx
    order = np.argsort(key, kind="stable")
    pos = np.searchsorted(key[order], cycles.astype(np.int64) * n_all + before) - 1
    found = np.where(pos >= 0, order[np.maximum(pos, 0)], 0)
    ok = (pos >= 0) & (fb_cycle[found] == cycles)
    return np.where(ok, found, -1)


def enum_name(enum_cls, value: int) -> str:
    try:
        return enum_cls(value).name
    except ValueError:
        return f"CODE_{value}"
