"""Listeners: what receives the run's cycles and events.

The engine hands every cycle to each listener's :meth:`Listener.on_cycle` as one tuple in
run-log channel order (:data:`stsi_hil.runlog.CHANNELS`), and every event (state change,
trip, abort, hold, level, return, refusal …) to :meth:`Listener.on_event` as a dict
``{time, kind, message, …}``. Both run on the loop thread: a listener takes the tuple and
returns (no disk, no screen, no lock). The run log (:class:`stsi_hil.runlog.RunLogWriter`)
is one; the console reads :class:`RecentCycles` and :class:`EventLog`; the loop's timing
goes to :class:`LoopTiming`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Listener", "RecentCycles", "EventLog", "LoopTiming"]


class Listener:
    """Base of the run's listeners: override what you need."""

    def on_cycle(self, row: tuple) -> None:
        """One cycle (run-log channel order)."""

    def on_event(self, event: dict) -> None:
        """One event ``{time, kind, message, …}``."""

    def on_finish(self, final_state: str) -> None:
        """The run has ended (device disarmed) in ``final_state``."""


class RecentCycles(Listener):
    """The last ``size`` cycles, for statistics over the last period or second.

    The loop thread writes one slot of a list allocated once; :meth:`window` (any thread)
    copies the slots out in order.
    """

    __slots__ = ("_ring", "_i", "size", "count")

    def __init__(self, size: int):
        self.size = max(2, int(size))
        self._ring: list = [None] * self.size
        self._i = 0
        self.count = 0

    def on_cycle(self, row: tuple) -> None:
        i = self._i
        self._ring[i] = row
        i += 1
        self._i = 0 if i == self.size else i
        self.count += 1

    def window(self, n: int | None = None) -> np.ndarray:
        """The last ``n`` cycles (default all kept) as an array (cycles × channels)."""
        i, ring, count = self._i, self._ring[:], self.count
        n = min(self.size if n is None else int(n), count, self.size)
        if n <= 0:
            return np.empty((0, 0))
        rows = ring[i:] + ring[:i] if count >= self.size else ring[:i]
        rows = [r for r in rows[-n:] if r is not None]
        return np.asarray(rows, dtype=float)


class EventLog(Listener):
    """Every event of the run, in order (the console's event pane)."""

    def __init__(self):
        self.events: list[dict] = []

    def on_event(self, event: dict) -> None:
        self.events.append(event)

    def recent(self, n: int) -> list[dict]:
        return self.events[-n:]


class LoopTiming:
    """Histograms (1 µs bins up to ``max_us``) of the loop's work per cycle, response time
    (device-paced), lateness (host-paced) and the CPU an in-process device's tick took
    inside the loop's send (``device``, not in ``work``): constant memory whatever the
    run's length.
    """

    __slots__ = ("_h", "_max", "_n", "_sum", "max_us", "_work_h", "_device_h")

    def __init__(self, max_us: int = 50_000):
        self.max_us = int(max_us)
        self._h = {k: [0] * (self.max_us + 1) for k in ("work", "response", "late", "device")}
        self._max = {k: 0.0 for k in self._h}
        self._n = {k: 0 for k in self._h}
        self._sum = {k: 0.0 for k in self._h}  # µs, for the mean
        self._work_h = self._h["work"]
        self._device_h = self._h["device"]

    def add(self, kind: str, seconds: float) -> None:
        """One sample (s) of ``kind`` (``work``, ``response``, ``late``, ``device``)."""
        us = seconds * 1e6
        i = int(us) if us > 0 else 0
        h = self._h[kind]
        h[i if i < self.max_us else self.max_us] += 1
        if us > self._max[kind]:
            self._max[kind] = us
        self._n[kind] += 1
        self._sum[kind] += us

    def work(self, seconds: float, device: float = 0.0) -> None:
        """One cycle's work (s) and, when > 0, the in-process device's CPU in it
        (``device``, s): :meth:`add` for both, in one call, without the lookups."""
        top, mx, n = self.max_us, self._max, self._n
        us = seconds * 1e6
        i = int(us) if us > 0 else 0
        self._work_h[i if i < top else top] += 1
        if us > mx["work"]:
            mx["work"] = us
        n["work"] += 1
        sm = self._sum
        sm["work"] += us
        if device > 0.0:
            us = device * 1e6
            i = int(us)
            self._device_h[i if i < top else top] += 1
            if us > mx["device"]:
                mx["device"] = us
            n["device"] += 1
            sm["device"] += us

    def count(self, kind: str) -> int:
        return self._n[kind]

    def percentile(self, kind: str, q: float) -> float:
        """The ``q``-th percentile (µs, bin centre; nearest rank)."""
        n = self._n[kind]
        if n == 0:
            return float("nan")
        c = np.cumsum(self._h[kind])
        i = int(np.searchsorted(c, max(1, int(np.ceil(q / 100.0 * n)))))
        return min(i + 0.5, self._max[kind]) if i < self.max_us else self._max[kind]

    def maximum(self, kind: str) -> float:
        return self._max[kind]

    def mean(self, kind: str) -> float:
        """The mean (µs): what the rare slow cycles cost on average, which no percentile
        below them shows."""
        n = self._n[kind]
        return self._sum[kind] / n if n else float("nan")

    def fraction_below(self, kind: str, us: float) -> float:
        """Share of samples below ``us`` µs (to the bin)."""
        n = self._n[kind]
        if n == 0:
            return float("nan")
        return float(sum(self._h[kind][: int(us)])) / n

    def count_above(self, kind: str, us: float) -> int:
        return int(sum(self._h[kind][int(us) + 1 :]))
