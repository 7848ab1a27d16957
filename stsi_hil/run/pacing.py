"""Host pacing of the real-time loop: a deadline scheduler on the monotonic clock.

When the host paces the loop (``realtime=True`` with a lockstep device), each cycle
starts at a deadline of the grid ``t0 + j·T``. :class:`DeadlinePacer` waits for it the way
a real-time engineer would on a general-purpose kernel:

* **hybrid wait**: sleep with ``time.sleep`` (``clock_nanosleep``, GIL released) to
  ``deadline − margin``, then spin on the clock to the deadline holding the GIL, so the
  GIL is the loop's when the deadline comes. The margin adapts to the oversleep the host
  shows (mean + 4 mean deviations of the sleep's own lateness, exponentially weighted),
  bounded by ``max_margin`` so the spin costs at most ``max_margin / T`` of a CPU; what it
  cost is reported (``spin_cpu_share``);
* the thread's **timer slack** is set to 1 ns (Linux gives every SCHED_OTHER thread 50 µs
  of slack by default: each wake-up could come that late by design);
* measured and kept as options, off by default because they did not pay here: the whole
  wait in the compiled helper of ``stsi rt-check`` with the GIL released (another thread
  then holds the GIL at the deadline), a short interpreter switch interval, pinning to a
  CPU;
* the lockstep device's answer to the command just sent is read **before** the wait, in
  the cycle's slack, so the cycle's work starts at the deadline with its feedback in hand;
* **missed deadlines are skipped**, as cyclictest and ``stsi rt-check`` do: after a stall
  longer than a period the next cycle starts at the next grid point ahead, not in a burst
  of catch-up cycles that would each start late. Skipped deadlines count as missed in
  :meth:`DeadlinePacer.stats` (``within_100us`` is the share of *all* deadlines met, the
  figure ``stsi rt-check`` reports as "deadlines within"). The device being lockstep,
  skipping a deadline skips no sample of the test: it runs one period later.

Every choice is one field of :class:`PacingOptions`, so a benchmark can measure each
step's effect in the same run (:data:`LEGACY` is the scheduler before these steps).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import sys
import time
from dataclasses import dataclass

from stsi_hil import rtcheck

__all__ = ["PacingOptions", "DeadlinePacer", "LEGACY", "DEFAULT"]


@dataclass(frozen=True)
class PacingOptions:
    """How the host paces the real-time loop.

    Attributes
    ----------
    margin : float or None
        s before the deadline the sleep ends (then a spin); None: adaptive, from the
        measured oversleep, within ``min_margin`` … ``max_margin``.
    min_margin, max_margin : float
        Bounds of the adaptive margin, s (the spin's CPU cost is at most max_margin / T).
    skip_missed : bool
        After a stall longer than a period, start at the next grid point ahead (the
        skipped deadlines count as missed); False: run the late cycles back to back.
    compiled_wait : bool
        Sleep *and spin* in the compiled helper with the GIL released; False (default), or
        no C compiler: time.sleep (the same clock_nanosleep, GIL released) and a Python
        spin that holds the GIL — which keeps another thread (the run log's writer inside
        an HDF5 call, which holds the GIL for milliseconds) from taking it just before the
        deadline. Measured: the compiled spin loses more deadlines than it saves.
    timer_slack_ns : int or None
        The loop thread's timer slack for the run (None: leave it).
    switch_interval : float or None
        ``sys.setswitchinterval`` for the run, s (None, default: leave it; Python's 5 ms,
        longer than the spin, so a thread that asks for the GIL during the spin gets it only
        after the deadline; a short one hands it over mid-spin).
    pin_cpu : bool
        Pin the loop thread to the last CPU (on a shared machine this keeps it off an idle
        CPU when its own one is busy: off by default).
    freeze_gc : bool
        Freeze and disable the garbage collector while the loop runs (a collection is a
        pause of milliseconds); collected at the end.
    feedback_first : bool
        Take the lockstep device's answer to the command just sent *before* waiting for
        the next deadline (in the cycle's slack), so the work starts at the deadline; False:
        wait, then read it (its transport's cost then lands after the deadline).
    """

    margin: float | None = None
    min_margin: float = 30e-6
    max_margin: float = 300e-6
    skip_missed: bool = True
    compiled_wait: bool = False
    timer_slack_ns: int | None = 1
    switch_interval: float | None = None
    pin_cpu: bool = False
    freeze_gc: bool = True
    feedback_first: bool = True

    def with_(self, **changes) -> PacingOptions:
        return PacingOptions(**{**self.__dict__, **changes})


#: the scheduler before the steps above: time.sleep to 400 µs before the deadline, a
#: Python spin, late cycles run back to back, pinned to the last CPU, GC frozen
LEGACY = PacingOptions(
    margin=400e-6,
    skip_missed=False,
    compiled_wait=False,
    timer_slack_ns=None,
    switch_interval=None,
    pin_cpu=True,
    feedback_first=False,
)
DEFAULT = PacingOptions()

_EWMA = 1.0 / 64.0  # weight of one oversleep sample in the adaptive margin


class DeadlinePacer:
    """Waits for the deadlines ``t0 + j·period`` (s, :func:`time.monotonic`) of one run.

    Parameters
    ----------
    period : float
        s.
    options : PacingOptions
    max_us : int
        Lateness histogram range (1 µs bins), µs.
    """

    __slots__ = (
        "T",
        "opt",
        "_next",
        "_margin",
        "_mean",
        "_dev",
        "_wait",
        "_woke",
        "_woke_p",
        "_lib",
        "hist",
        "max_us",
        "late_max",
        "wakeups",
        "skipped",
        "spin_s",
        "margin_sum",
        "_t_start",
        "_woke_at",
        "granted",
        "feedback_waits",
    )

    def __init__(self, period: float, options: PacingOptions = DEFAULT, *, max_us: int = 50_000):
        self.T = float(period)
        self.opt = options
        self.max_us = int(max_us)
        self.hist = [0] * (self.max_us + 1)
        self.late_max = 0.0
        self.wakeups = self.skipped = self.feedback_waits = 0
        self._woke_at = 0.0
        self.spin_s = self.margin_sum = 0.0
        self._next = math.inf
        self._t_start = 0.0
        m = options.margin
        self._margin = float(options.max_margin if m is None else m)
        self._mean, self._dev = 0.0, self._margin / 4.0
        self.granted: dict = {}
        self._lib = None
        self._wait = self._wait_python
        if options.compiled_wait:
            try:
                self._lib = rtcheck.load_helper()
                self._woke = ctypes.c_int64(0)
                self._woke_p = ctypes.pointer(self._woke)
                self._wait = self._wait_compiled
                self.granted["wait"] = "compiled (clock_nanosleep + spin, GIL released)"
            except rtcheck.HelperUnavailable as err:
                self.granted["wait"] = f"time.sleep + Python spin (compiled helper: {err})"
        else:
            self.granted["wait"] = "time.sleep + Python spin"

    # ------------------------------------------------------------------ the run
    def start(self, t0: float | None = None) -> None:
        """The grid's origin (default now): the first deadline is one period after it."""
        t0 = time.monotonic() if t0 is None else float(t0)
        self._next = t0 + self.T
        self._t_start = t0

    @contextlib.contextmanager
    def session(self):
        """The run's thread and interpreter settings (timer slack, switch interval),
        restored on leaving; what was granted goes to :attr:`granted`."""
        opt = self.opt
        old_slack = old_switch = None
        if opt.timer_slack_ns is not None:
            old_slack = rtcheck.timer_slack(None)
            got = rtcheck.timer_slack(int(opt.timer_slack_ns))
            self.granted["timer_slack_ns"] = got
        if opt.switch_interval is not None:
            old_switch = sys.getswitchinterval()
            sys.setswitchinterval(float(opt.switch_interval))
            self.granted["switch_interval_us"] = sys.getswitchinterval() * 1e6
        try:
            yield self
        finally:
            if old_slack is not None:
                rtcheck.timer_slack(old_slack)
            if old_switch is not None:
                sys.setswitchinterval(old_switch)

    def wait(self) -> float:
        """Wait for the next deadline; returns how late the wait ended (s, ≥ 0 unless the
        clock is coarse). Deadlines passed meanwhile are skipped (``skip_missed``)."""
        d = self._next
        margin = self._margin
        t = self._wait(d, margin)
        late = t - d
        us = late * 1e6
        i = int(us) if us > 0 else 0
        self.hist[i if i < self.max_us else self.max_us] += 1
        if late > self.late_max:
            self.late_max = late
        self.wakeups += 1
        self.margin_sum += margin
        T = self.T
        nxt = d + T
        if self.opt.skip_missed and t >= nxt:
            m = int((t - d) // T)
            self.skipped += m
            nxt = d + (m + 1) * T
        self._next = nxt
        self._woke_at = t
        return late

    def feedback_received(self) -> None:
        """The cycle's feedback is in: count it when it came more than 100 µs after the
        deadline of the cycle it serves (the device or its link, not the host, was late)."""
        due = self._next if self.opt.feedback_first else self._woke_at
        if time.monotonic() - due > 100e-6:
            self.feedback_waits += 1

    def _adapt(self, oversleep: float) -> None:
        """The adaptive margin from one sleep's lateness (s)."""
        if self.opt.margin is not None:
            return
        err = oversleep - self._mean
        self._mean += _EWMA * err
        self._dev += _EWMA * (abs(err) - self._dev)
        m = self._mean + 4.0 * self._dev + 10e-6
        lo, hi = self.opt.min_margin, self.opt.max_margin
        self._margin = lo if m < lo else hi if m > hi else m

    def _wait_compiled(self, d: float, margin: float) -> float:
        d_ns = int(d * 1e9)
        t_ns = self._lib.rtc_wait_until(d_ns, int(margin * 1e9), self._woke_p)
        if t_ns < 0:
            raise OSError(-t_ns, f"clock call failed in the loop's wait: {t_ns}")
        woke = self._woke.value
        if woke:
            self._adapt((woke - (d_ns - int(margin * 1e9))) * 1e-9)
            self.spin_s += max(0, t_ns - woke) * 1e-9
        return time.monotonic()  # after the GIL is back: when the cycle can start

    def _wait_python(self, d: float, margin: float) -> float:
        mono = time.monotonic
        now = mono()
        wake = d - margin
        if wake > now:
            time.sleep(wake - now)
            woke = mono()
            self._adapt(woke - wake)
            t = woke
            while t < d:
                t = mono()
            self.spin_s += max(0.0, t - woke)
            return t
        while now < d:
            now = mono()
        return now

    # ------------------------------------------------------------------ figures
    def fraction_within(self, seconds: float) -> float:
        """Share of all deadlines (skipped ones count as missed) met within ``seconds``."""
        n = self.wakeups + self.skipped
        if n == 0:
            return math.nan
        return sum(self.hist[: int(round(seconds * 1e6))]) / n

    def stats(self) -> dict:
        """The run's pacing figures (µs unless named otherwise)."""
        n = self.wakeups
        if n == 0:
            return {}
        elapsed = max(time.monotonic() - self._t_start, 1e-9)
        out = {
            "within_100us": self.fraction_within(100e-6),
            "wakeups_within_100us": sum(self.hist[:100]) / n,
            "wakeups": n,
            "deadlines": n + self.skipped,
            "skipped_deadlines": self.skipped,
            "late_p50_us": self._percentile(50),
            "late_p99_us": self._percentile(99),
            "late_max_us": self.late_max * 1e6,
            "overruns": sum(self.hist[int(self.T * 1e6) + 1 :]) + self.skipped,
            "margin_mean_us": self.margin_sum / n * 1e6,
            "spin_cpu_share": self.spin_s / elapsed,
            "feedback_waits_over_100us": self.feedback_waits,
        }
        return out

    def _percentile(self, q: float) -> float:
        n = self.wakeups
        rank = max(1, int(math.ceil(q / 100.0 * n)))
        c = 0
        for i, v in enumerate(self.hist):
            c += v
            if c >= rank:
                return min(i + 0.5, self.late_max * 1e6) if i < self.max_us else self.late_max * 1e6
        return self.late_max * 1e6
