"""Wake-up latency of this host: a cyclictest-like check of what the OS grants a loop.

Before claiming what the controller's real-time loop does, measure what the machine
allows: a thread sleeps to each deadline of a grid ``start + k·period`` on the monotonic
clock and records how late it woke. The distribution of those latencies is the floor no
loop on this host can beat; :func:`host_latency` returns it with the raw samples, so a
benchmark can put it next to the loop's own deadline misses in the same run.

The measuring loop is a small C function (``rtcheck.c``, shipped with the package),
compiled at first use with the system C compiler into a cache directory and called through
:mod:`ctypes`. Why C and not numba or a Python loop: ``ctypes`` releases the GIL for the
whole call, so the loop runs at C speed with no interpreter in it (no GIL hand-offs, no
garbage collector, no allocation per wake-up), and ``clock_nanosleep(TIMER_ABSTIME)`` is
called directly — numba can reach libc only through ctypes function pointers and struct
shims, and its cold compile costs seconds where ``cc -O2`` of 100 lines costs ~0.1 s once.
Without a compiler the measurement falls back, with one warning line, to the pure-Python
``time.sleep`` loop, which is also what ``baseline=True`` runs alongside for comparison.

Semantics are cyclictest's: after a wake-up later than one period the deadlines already
past are skipped and counted (``skipped_deadlines``), so one stall is one sample; the
share of *all* deadlines met (``deadlines_within_threshold``) counts skipped ones as missed,
which is what a loop that must serve every deadline can at best achieve.

Percentiles are nearest-rank order statistics: ``p99`` is the smallest measured latency
that at least 99 % of the wake-ups do not exceed.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path

import numpy as np

from stsi_hil.errors import StsiError

__all__ = [
    "RtCheckError",
    "RtHelperWarning",
    "host_latency",
    "summarize",
    "histogram",
    "host_info",
    "load_helper",
    "timer_slack",
    "without_samples",
    "MAX_WAKEUPS",
]

#: Most wake-ups one measurement records (16 bytes each: 320 MB of samples).
MAX_WAKEUPS = 20_000_000
#: Shortest period accepted, s: below it the loop mostly measures its own overhead.
MIN_PERIOD_S = 10e-6
#: Longest period accepted, s.
MAX_PERIOD_S = 10.0

_ABI = 2  # must match RTC_ABI in rtcheck.c
_CFLAGS = ("-O2", "-fPIC", "-shared", "-Wall")
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30  # <linux/prctl.h>, the same on every arch
_POLICIES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR")
    if hasattr(os, name)
}
_PERCENTILES = (("p50", 1, 2), ("p99", 99, 100), ("p99.9", 999, 1000))


class RtCheckError(StsiError, ValueError):
    """A latency measurement was asked with invalid parameters."""


class RtHelperWarning(UserWarning):
    """The compiled helper is unavailable; the pure-Python loop measures instead."""


class HelperUnavailable(RuntimeError):
    """The C helper cannot be built or loaded (the message says why, in one line)."""


# --------------------------------------------------------------------------------------
# the compiled helper


def _cache_dir() -> Path:
    """Where the compiled helper is kept: ``$STSI_HIL_CACHE``, else the user cache dir."""
    if os.environ.get("STSI_HIL_CACHE"):
        return Path(os.environ["STSI_HIL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "stsi-hil"


def _compiler() -> list[str] | None:
    """``$CC`` (split like a shell would), else ``cc`` or ``gcc`` on the PATH."""
    if os.environ.get("CC"):
        return shlex.split(os.environ["CC"])
    for name in ("cc", "gcc"):
        path = shutil.which(name)
        if path:
            return [path]
    return None


_helper_lock = threading.Lock()
_helper: dict[Path, ctypes.CDLL] = {}


def load_helper() -> ctypes.CDLL:
    """The measuring loop, compiled on first use and cached (keyed by its source).

    Returns
    -------
    ctypes.CDLL
        The library with ``rtc_measure``, ``rtc_wait_until`` (the real-time loop's wait,
        :mod:`stsi_hil.run.pacing`) and ``rtc_mlockall`` typed.

    Raises
    ------
    HelperUnavailable
        No compiler, a failed compile, or an unwritable cache directory (one line).
    """
    with resources.as_file(resources.files("stsi_hil") / "rtcheck.c") as src:
        source = src.read_bytes()
        digest = hashlib.sha256(
            source + "\0".join([*_CFLAGS, platform.machine()]).encode()
        ).hexdigest()[:16]
        cache = _cache_dir()
        lib_path = cache / f"rtcheck-{digest}.so"
        with _helper_lock:
            if lib_path in _helper:
                return _helper[lib_path]
            if not lib_path.exists():
                cc = _compiler()
                if cc is None:
                    raise HelperUnavailable("no C compiler found (set CC or install cc or gcc)")
                _compile(cc, src, cache, lib_path)
            try:
                lib = ctypes.CDLL(str(lib_path))
            except OSError as err:
                raise HelperUnavailable(f"cannot load {lib_path}: {err}") from None
            if lib.rtc_abi() != _ABI:
                raise HelperUnavailable(f"{lib_path.name}: helper ABI {lib.rtc_abi()} != {_ABI}")
            i64, p64 = ctypes.c_int64, ctypes.POINTER(ctypes.c_int64)
            lib.rtc_measure.restype = i64
            lib.rtc_measure.argtypes = [
                i64,
                i64,
                i64,
                p64,
                p64,
                p64,
                p64,
                ctypes.POINTER(ctypes.c_int32),
            ]
            lib.rtc_wait_until.restype = i64
            lib.rtc_wait_until.argtypes = [i64, i64, p64]
            lib.rtc_mlockall.restype = ctypes.c_int
            lib.rtc_mlockall.argtypes = [ctypes.c_int]
            _helper[lib_path] = lib
            return lib


def _compile(cc: list[str], src: Path, cache: Path, lib_path: Path) -> None:
    try:
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".rtcheck-", suffix=".so", dir=cache)
        os.close(fd)
    except OSError as err:
        raise HelperUnavailable(f"cannot write the helper cache {cache}: {err.strerror}") from None
    try:
        try:
            proc = subprocess.run(
                [*cc, *_CFLAGS, "-o", tmp, str(src)], capture_output=True, text=True, timeout=120
            )
        except (OSError, subprocess.TimeoutExpired) as err:
            raise HelperUnavailable(f"C compiler {cc[0]} did not run: {err}") from None
        if proc.returncode != 0:
            first = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
            raise HelperUnavailable(f"C compiler {cc[0]} failed: {first}")
        os.replace(tmp, lib_path)  # atomic: concurrent first uses never load a partial file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# --------------------------------------------------------------------------------------
# what the OS is and what it granted


def _read(path: str) -> str | None:
    try:
        with open(path) as fh:
            return fh.read().strip()
    except OSError:
        return None


def host_info() -> dict:
    """The kernel and the CPU set-up that bear on wake-up latency.

    Returns
    -------
    dict
        ``kernel`` (``uname -r``), ``kernel_version`` (``uname -v``), ``preempt_rt`` (a
        PREEMPT_RT kernel: ``/sys/kernel/realtime`` is 1 or ``uname -v`` names it),
        ``preemption`` (the model ``uname -v`` names), ``cpu_count``, ``hypervisor`` (the
        CPU flags say it runs virtualised), ``isolated_cpus`` and ``nohz_full`` (kernel
        command line ``isolcpus=`` / ``nohz_full=``, as the kernel lists them, '' if none),
        ``smt_active`` and ``cpufreq_governors`` (per CPU, where the kernel exposes them).
    """
    version = platform.version()
    preemption = next(
        (m for m in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT") if m in version.split()),
        None,
    )
    flags = ""
    cpuinfo = _read("/proc/cpuinfo") or ""
    for line in cpuinfo.splitlines():
        if line.startswith(("flags", "Features")):
            flags = line
            break
    governors = {}
    for cpu in range(os.cpu_count() or 0):
        g = _read(f"/sys/devices/system/cpu/cpu{cpu}/cpufreq/scaling_governor")
        if g is not None:
            governors[cpu] = g
    smt = _read("/sys/devices/system/cpu/smt/active")
    return {
        "kernel": platform.release(),
        "kernel_version": version,
        "preempt_rt": _read("/sys/kernel/realtime") == "1" or "PREEMPT_RT" in version,
        "preemption": preemption,
        "cpu_count": os.cpu_count(),
        "hypervisor": " hypervisor" in f" {flags} ",
        "isolated_cpus": _read("/sys/devices/system/cpu/isolated") or "",
        "nohz_full": _read("/sys/devices/system/cpu/nohz_full") or "",
        "smt_active": None if smt is None else smt == "1",
        "cpufreq_governors": governors,
    }


# the process' own symbols, libc among them (find_library would run ldconfig at import)
_libc = ctypes.CDLL(None, use_errno=True)


def timer_slack(set_ns: int | None) -> int | None:
    """Set (if asked) and read the calling thread's timer slack, ns (None: not Linux)."""
    prctl = getattr(_libc, "prctl", None)
    if prctl is None or not sys.platform.startswith("linux"):
        return None
    prctl.restype = ctypes.c_int
    if set_ns is not None:
        prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(set_ns), 0, 0, 0)
    got = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if got < 0 else int(got)


def _vm_locked_kib() -> int | None:
    for line in (_read("/proc/self/status") or "").splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return None


def _apply_thread_settings(priority: int | None, cpus: list[int] | None, slack: int | None):
    """Ask the OS for the calling thread's policy and affinity; report what it granted."""
    got: dict = {"thread_id": threading.get_native_id()}
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)  # pid 0: this thread only (Linux)
        except OSError as err:
            got["affinity_error"] = err.strerror
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as err:
            got["scheduler_error"] = err.strerror
    policy = os.sched_getscheduler(0)
    got["scheduler"] = _POLICIES.get(policy, str(policy))
    got["priority"] = os.sched_getparam(0).sched_priority
    got["affinity"] = sorted(os.sched_getaffinity(0))
    got["timer_slack_ns"] = timer_slack(slack)
    return got


# --------------------------------------------------------------------------------------
# the two measuring loops


def _python_loop(period_ns, max_wakeups, last_deadline, deadline, latency, stop, out):
    """The same grid and skip rule as ``rtc_measure``, in Python with ``time.sleep``."""
    mono, sleep = time.monotonic_ns, time.sleep
    n, k, skipped = 0, 1, 0
    t0 = mono()
    out["start_ns"] = t0
    while n < max_wakeups and (last_deadline <= 0 or k <= last_deadline) and not stop.value:
        nxt = t0 + k * period_ns
        dt = nxt - mono()
        if dt > 0:
            sleep(dt * 1e-9)
        t = mono()
        deadline[n] = nxt - t0
        latency[n] = t - nxt
        n += 1
        k += 1
        while t0 + k * period_ns <= t:
            if last_deadline <= 0 or k <= last_deadline:
                skipped += 1
            k += 1
    out["n"], out["skipped"] = n, skipped


def _c_loop(lib, period_ns, max_wakeups, last_deadline, deadline, latency, stop, out):
    start, skipped = ctypes.c_int64(), ctypes.c_int64()
    p64 = ctypes.POINTER(ctypes.c_int64)
    n = lib.rtc_measure(
        period_ns,
        max_wakeups,
        last_deadline,
        deadline.ctypes.data_as(p64),
        latency.ctypes.data_as(p64),
        ctypes.byref(start),
        ctypes.byref(skipped),
        ctypes.byref(stop),
    )
    if n < 0:
        raise OSError(-n, f"clock call failed in the measuring loop: {os.strerror(-n)}")
    out["start_ns"], out["n"], out["skipped"] = start.value, int(n), skipped.value


class _Measurement(threading.Thread):
    """One measuring thread: its own policy/affinity/slack, gone with it when it ends."""

    def __init__(self, loop, period_ns, max_wakeups, last_deadline, stop, settings):
        super().__init__(name="stsi-rt-check", daemon=True)
        self.loop, self.args, self.settings = (
            loop,
            (period_ns, max_wakeups, last_deadline),
            settings,
        )
        self.stop = stop
        self.deadline = np.zeros(max_wakeups, dtype=np.int64)
        self.latency = np.zeros(max_wakeups, dtype=np.int64)
        self.out: dict = {}
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.out["granted"] = _apply_thread_settings(*self.settings)
            self.loop(*self.args, self.deadline, self.latency, self.stop, self.out)
        except BaseException as err:  # handed to the caller's thread
            self.error = err

    def summary(self, name: str, threshold_s: float, stalls: int) -> dict:
        """The statistics, what was granted, the grid's origin and the raw samples."""
        n, period_ns = self.out["n"], self.args[0]
        d, lat = self.deadline[:n], self.latency[:n]
        out = {"implementation": name}
        out.update(
            summarize(
                d,
                lat,
                period_s=period_ns / 1e9,
                threshold_s=threshold_s,
                skipped=self.out["skipped"],
                stalls=stalls,
            )
        )
        out["granted"] = self.out["granted"]
        out["start_monotonic_s"] = self.out["start_ns"] / 1e9
        out["samples"] = {"deadline_ns": d, "latency_ns": lat}
        return out


def _lock_memory(lib) -> tuple[str, bool]:
    """mlockall for the measurement: (what was granted, whether to unlock afterwards)."""
    if lib is None:
        return "not granted: needs the compiled helper", False
    if (_vm_locked_kib() or 0) > 0:
        return "already locked", False
    err = lib.rtc_mlockall(1)
    if err:
        return f"not granted: {os.strerror(err)}", False
    return "locked (MCL_CURRENT | MCL_FUTURE)", True


def _hold_cpu_dma_latency(us: int) -> tuple[str, int | None]:
    """Ask the kernel's PM QoS to keep idle CPUs within ``us`` µs of waking (cyclictest's
    ``--latency``): the request holds while the returned descriptor stays open."""
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as err:
        return f"not granted: {err.strerror}", None
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as err:
        os.close(fd)
        return f"not granted: {err.strerror}", None
    return f"{us} µs held", fd


# --------------------------------------------------------------------------------------
# statistics


def _rank_value(sorted_ns: np.ndarray, num: int, den: int) -> int:
    """Nearest rank: the smallest sample that at least num/den of the samples do not exceed."""
    n = sorted_ns.size
    return int(sorted_ns[max(-(-n * num // den), 1) - 1])


def summarize(
    deadline_ns: np.ndarray,
    latency_ns: np.ndarray,
    *,
    period_s: float,
    threshold_s: float,
    skipped: int = 0,
    stalls: int = 5,
) -> dict:
    """Statistics of one measurement's raw samples.

    Parameters
    ----------
    deadline_ns, latency_ns : numpy.ndarray of int64
        Per wake-up: its deadline after the start, and how late it came, ns.
    period_s, threshold_s : float
        The grid's period and the lateness counted as on time (strictly below), s.
    skipped : int
        Deadlines skipped because they had passed when the thread woke.
    stalls : int
        How many of the latest wake-ups to list.

    Returns
    -------
    dict
        ``wakeups``, ``deadlines`` (wake-ups + skipped), ``skipped_deadlines``,
        ``within_threshold`` (share of wake-ups later than their deadline by less than the
        threshold), ``deadlines_within_threshold`` (the same share of all deadlines),
        ``latency_us`` (``min``, ``p50``, ``p99``, ``p99.9``, ``max``, ``mean``),
        ``overruns`` (wake-ups later than one period) and ``worst_stalls``: the latest
        wake-ups, latest first, each with ``t_s`` (its deadline after the start, s),
        ``latency_ms`` and ``skipped`` (deadlines it made the loop skip).
    """
    n = int(latency_ns.size)
    period_ns, threshold_ns = round(period_s * 1e9), round(threshold_s * 1e9)
    out: dict = {"wakeups": n, "deadlines": n + int(skipped), "skipped_deadlines": int(skipped)}
    if n == 0:
        out.update(within_threshold=None, deadlines_within_threshold=None, latency_us=None)
        out.update(overruns=0, worst_stalls=[])
        return out
    within = int(np.count_nonzero(latency_ns < threshold_ns))
    s = np.sort(latency_ns)
    lat_us = {"min": int(s[0]) / 1e3}
    lat_us.update({name: _rank_value(s, a, b) / 1e3 for name, a, b in _PERCENTILES})
    lat_us.update(max=int(s[-1]) / 1e3, mean=float(latency_ns.mean()) / 1e3)
    # deadlines skipped after each wake-up: the gaps in the grid, the rest after the last
    gaps = np.diff(deadline_ns) // period_ns - 1
    after = np.append(gaps, int(skipped) - int(gaps.sum()))
    worst = np.argsort(latency_ns, kind="stable")[::-1][: max(int(stalls), 0)]
    stall_list = [
        {
            "t_s": int(deadline_ns[i]) / 1e9,
            "latency_ms": int(latency_ns[i]) / 1e6,
            "skipped": int(after[i]),
        }
        for i in worst
    ]
    out.update(
        within_threshold=within / n,
        deadlines_within_threshold=within / (n + int(skipped)),
        latency_us=lat_us,
        overruns=int(np.count_nonzero(latency_ns > period_ns)),
        worst_stalls=stall_list,
    )
    return out


def histogram(latency_ns: np.ndarray, max_us: int) -> dict:
    """cyclictest's histogram: 1 µs bins from 0 to ``max_us`` and an overflow count.

    Returns
    -------
    dict
        ``bin_us`` (1), ``counts`` (``max_us`` ints; bin i holds latencies in [i, i+1) µs,
        negative ones in bin 0) and ``overflow`` (latencies of ``max_us`` µs or more).
    """
    us = np.maximum(latency_ns // 1000, 0)
    counts = np.bincount(us[us < max_us], minlength=max_us)
    return {
        "bin_us": 1,
        "counts": [int(c) for c in counts],
        "overflow": int(np.count_nonzero(us >= max_us)),
    }


# --------------------------------------------------------------------------------------
# the measurement


def _real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check(period_s, seconds, loops, threshold_s, priority, cpus) -> tuple[int, int]:
    """Validate a request (in ns, so 10 µs is 10 µs); return (wake-up capacity, last k)."""
    lo, hi = round(MIN_PERIOD_S * 1e9), round(MAX_PERIOD_S * 1e9)
    if not (_real(period_s) and lo <= round(period_s * 1e9) <= hi):
        got = f"{period_s * 1e6:g} µs" if _real(period_s) else repr(period_s)
        raise RtCheckError(
            f"period must be between {MIN_PERIOD_S * 1e6:g} µs and {MAX_PERIOD_S:g} s, got {got}"
        )
    if not (_real(threshold_s) and 0 < round(threshold_s * 1e9) < round(period_s * 1e9)):
        got = f"{threshold_s * 1e6:g} µs" if _real(threshold_s) else repr(threshold_s)
        raise RtCheckError(
            f"threshold must be positive and below the period ({period_s * 1e6:g} µs), got {got}"
        )
    if seconds is None and loops is None:
        raise RtCheckError("give a duration or a loop count")
    if seconds is not None and not (_real(seconds) and seconds > 0):
        raise RtCheckError(f"duration must be positive, got {seconds!r} s")
    if loops is not None and not (
        isinstance(loops, int) and not isinstance(loops, bool) and loops > 0
    ):
        raise RtCheckError(f"loop count must be a positive integer, got {loops!r}")
    period_ns = round(period_s * 1e9)
    last = 0 if seconds is None else int(math.floor(seconds * 1e9 / period_ns + 1e-9))
    if seconds is not None and last < 1:
        raise RtCheckError(f"duration {seconds:g} s is shorter than one period")
    capacity = min(x for x in (loops, last or None) if x is not None)
    if capacity > MAX_WAKEUPS:
        raise RtCheckError(
            f"{capacity:,} wake-ups asked, at most {MAX_WAKEUPS:,} per measurement "
            "(lengthen the period or shorten the duration)"
        )
    if priority is not None:
        top = os.sched_get_priority_max(os.SCHED_FIFO)
        if not (isinstance(priority, int) and 0 <= priority <= top):
            raise RtCheckError(f"SCHED_FIFO priority must be 1..{top} (0: none), got {priority!r}")
    if cpus is not None:
        allowed = os.sched_getaffinity(0)
        if not cpus:
            raise RtCheckError("CPU affinity is an empty set")
        bad = [c for c in cpus if c not in allowed]
        if bad:
            raise RtCheckError(
                f"CPU {bad[0]} is not one this process may run on ({_cpu_list(allowed)})"
            )
    return capacity, last


def _cpu_list(cpus) -> str:
    """``[0, 1, 2, 5]`` as the kernel writes it: ``0-2,5``."""
    cpus, parts = sorted(cpus), []
    i = 0
    while i < len(cpus):
        j = i
        while j + 1 < len(cpus) and cpus[j + 1] == cpus[j] + 1:
            j += 1
        parts.append(str(cpus[i]) if i == j else f"{cpus[i]}-{cpus[j]}")
        i = j + 1
    return ",".join(parts)


def host_latency(
    period_s: float = 1e-3,
    seconds: float | None = 10.0,
    *,
    loops: int | None = None,
    threshold_s: float = 100e-6,
    priority: int | None = None,
    cpus: list[int] | None = None,
    mlockall: bool = False,
    cpu_dma_latency_us: int | None = None,
    timer_slack_ns: int | None = 1,
    stalls: int = 5,
    implementation: str = "c",
    baseline: bool = False,
) -> dict:
    """Measure this host's wake-up latency on a deadline grid (the loop's floor).

    A new thread sleeps to each deadline ``start + k·period_s`` on CLOCK_MONOTONIC with
    ``clock_nanosleep(TIMER_ABSTIME)`` and records how late it woke; the caller's thread
    and its scheduling are left as they were. Blocks for the measurement's duration;
    Ctrl-C stops it cleanly (the KeyboardInterrupt is re-raised).

    Parameters
    ----------
    period_s : float
        Deadline period, s (1 ms: the controller's 1 kHz loop).
    seconds : float or None
        Duration, s: the grid has ``floor(seconds / period_s)`` deadlines.
    loops : int or None
        Stop after this many wake-ups (whichever of the two limits comes first).
    threshold_s : float
        Lateness below which a wake-up counts as on time, s; below the period.
    priority : int or None
        Ask SCHED_FIFO at this priority for the measuring thread (None or 0: keep the
        inherited policy). What was granted is reported, never assumed.
    cpus : list of int or None
        Pin the measuring thread to these CPUs.
    mlockall : bool
        Lock the process' memory (``mlockall(MCL_CURRENT | MCL_FUTURE)``) for the
        measurement; unlocked afterwards unless it was locked before.
    cpu_dma_latency_us : int or None
        Hold a PM QoS request that keeps idle CPUs out of idle states slower than this to
        leave (``/dev/cpu_dma_latency``; 0: poll, never sleep) for the measurement, as
        cyclictest does by default. None: leave idle states alone, as the controller does.
    timer_slack_ns : int or None
        The measuring thread's timer slack, ns (1: the least; the Linux default of 50 µs
        would let every SCHED_OTHER wake-up come up to 50 µs late by design — a real-time
        thread has none). None: keep the inherited one.
    stalls : int
        How many of the latest wake-ups to list in ``worst_stalls``.
    implementation : {"c", "python"}
        ``"c"``: the compiled loop (falls back to ``"python"`` with an
        :class:`RtHelperWarning` if it cannot be built); ``"python"``: a pure-Python
        ``time.sleep`` loop on the same grid.
    baseline : bool
        Also run the pure-Python ``time.sleep`` loop in a second thread at the same time,
        same grid and duration, inherited scheduling and timer slack: what a plain Python
        loop gets at the same moments. Its summary goes under ``"baseline"``.

    Returns
    -------
    dict
        The :func:`summarize` statistics, plus ``implementation``, ``period_s``,
        ``threshold_s``, ``requested``, ``granted`` (``scheduler``, ``priority``,
        ``affinity``, ``timer_slack_ns``, ``thread_id``, ``mlockall``, ``cpu_dma_latency``
        and any
        ``*_error`` the OS returned), ``host`` (:func:`host_info`), ``loadavg_start`` and
        ``loadavg_end`` (1, 5, 15 min), ``start_monotonic_s`` (the grid's origin on
        ``time.monotonic``), ``start_utc``, ``elapsed_s`` and ``samples``: ``deadline_ns``
        and ``latency_ns`` int64 arrays, one entry per wake-up (not JSON-serialisable:
        :func:`without_samples` drops them).

    Raises
    ------
    RtCheckError
        Invalid parameters (one line naming the value).
    """
    capacity, last = _check(period_s, seconds, loops, threshold_s, priority, cpus)
    if cpu_dma_latency_us is not None and not (
        isinstance(cpu_dma_latency_us, int) and 0 <= cpu_dma_latency_us <= 2_000_000_000
    ):
        raise RtCheckError(
            f"CPU DMA latency must be a whole number of µs, 0 or more, got {cpu_dma_latency_us!r}"
        )
    if implementation not in ("c", "python"):
        raise RtCheckError(f"implementation must be 'c' or 'python', got {implementation!r}")
    period_ns = round(period_s * 1e9)
    impl, lib = implementation, None
    if impl == "c":
        try:
            lib = load_helper()
        except HelperUnavailable as err:
            warnings.warn(
                f"rt-check: {err}; measuring with the pure-Python time.sleep loop, "
                "which overstates the host's latency",
                RtHelperWarning,
                stacklevel=2,
            )
            impl = "python"

    stop = ctypes.c_int32(0)
    loop = (lambda *a: _c_loop(lib, *a)) if impl == "c" else _python_loop
    runs = [_Measurement(loop, period_ns, capacity, last, stop, (priority, cpus, timer_slack_ns))]
    if baseline:
        runs.append(_Measurement(_python_loop, period_ns, capacity, last, stop, (None, None, None)))

    lock_note, unlock = _lock_memory(lib) if mlockall else ("not requested", False)
    qos_note, qos_fd = "not requested", None
    if cpu_dma_latency_us is not None:
        qos_note, qos_fd = _hold_cpu_dma_latency(cpu_dma_latency_us)
    load_start = os.getloadavg()
    start_utc = datetime.now(UTC).isoformat(timespec="milliseconds")
    t_wall = time.monotonic()
    try:
        try:
            # the start inside the try: a Ctrl-C that lands while Thread.start() waits for
            # the thread to run must stop it too, or it measures on for the whole duration
            for r in runs:
                r.start()
            for r in runs:
                while r.is_alive():
                    r.join(0.1)
        except KeyboardInterrupt:
            stop.value = 1
            for r in runs:
                if r.ident is not None:  # started
                    r.join()
            raise
    finally:
        if unlock:
            lib.rtc_mlockall(0)
        if qos_fd is not None:
            os.close(qos_fd)
    elapsed = time.monotonic() - t_wall
    load_end = os.getloadavg()
    for r in runs:
        if r.error is not None:
            raise r.error

    names = {
        "c": "C loop (clock_nanosleep TIMER_ABSTIME, no GIL)",
        "python": "Python loop (time.sleep)",
    }
    out = {"period_s": period_ns / 1e9, "threshold_s": float(threshold_s)}
    out.update(runs[0].summary(names[impl], threshold_s, stalls))
    out["granted"]["mlockall"] = lock_note
    out["granted"]["cpu_dma_latency"] = qos_note
    out["requested"] = {
        "seconds": seconds,
        "loops": loops,
        "priority": priority,
        "cpus": cpus,
        "mlockall": bool(mlockall),
        "cpu_dma_latency_us": cpu_dma_latency_us,
        "timer_slack_ns": timer_slack_ns,
        "implementation": implementation,
    }
    out.update(
        host=host_info(),
        loadavg_start=list(load_start),
        loadavg_end=list(load_end),
        start_utc=start_utc,
        elapsed_s=elapsed,
    )
    if baseline:
        name = names["python"] + ", same moments, inherited scheduling"
        out["baseline"] = runs[1].summary(name, threshold_s, stalls)
    return out


def without_samples(result: dict) -> dict:
    """The result without its raw sample arrays (what ``--json`` prints)."""
    out = {k: v for k, v in result.items() if k != "samples"}
    if "baseline" in out:
        out["baseline"] = without_samples(out["baseline"])
    return out
