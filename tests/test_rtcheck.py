"""``stsi rt-check`` and :func:`stsi_hil.rtcheck.host_latency`: the host's wake-up latency.

Referees that share no code with the module: statistics recomputed with numpy from the
raw samples (percentiles checked against their definition by counting), an independent
simulator of the deadline grid and its skip rule, stalls injected from outside with
SIGSTOP/SIGCONT at times the test knows, the scheduling policy and affinity read by the
test from the kernel for the measuring thread, and a plain Python ``time.sleep`` loop
measured at the same moments. No timing assertion beyond gross facts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from stsi_hil import rtcheck
from stsi_hil.rtcheck import RtCheckError, RtHelperWarning, histogram, host_latency, summarize

from clisupport import REPO, assert_one_line_error

CPUS = sorted(os.sched_getaffinity(0))


def _cli_env(**extra) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", **extra)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _sigint_default() -> None:
    # a suite started in the background by a non-interactive shell inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler in the child: give the
    # child the terminal's default, as an operator's shell does
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _popen(*args: str, **env) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "stsi_hil.cli", "rt-check", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_cli_env(**env),
        preexec_fn=_sigint_default,
    )


def _threads(pid: int) -> list[int]:
    return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))


def _wait_for_thread(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """The measuring thread's id: the process' second thread (BLAS threads are off)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()
        tids = [t for t in _threads(proc.pid) if t != proc.pid]
        if tids:
            return tids[0]
        time.sleep(0.005)
    raise AssertionError("the measuring thread never started")


# --------------------------------------------------------------------------------------
# statistics against numpy, on an independently simulated grid


def _simulate_grid(rng, period_ns: int, last: int):
    """Deadlines k·period, random lateness, and cyclictest's skip rule, written afresh."""
    deadlines, latencies, skipped_after = [], [], []
    k = 1
    while k <= last:
        if rng.random() < 0.02:
            lat = int(rng.uniform(1.0, 25.0) * period_ns)  # a stall of whole periods
        else:
            lat = int(rng.lognormal(np.log(60e3), 0.8))  # ns, a busy VM's wake-ups
        deadlines.append(k * period_ns)
        latencies.append(lat)
        wake = k * period_ns + lat
        nxt = wake // period_ns + 1  # the first grid point strictly after the wake-up
        skipped_after.append(max(0, min(nxt, last + 1) - k - 1))
        k = nxt
    return (
        np.array(deadlines, dtype=np.int64),
        np.array(latencies, dtype=np.int64),
        np.array(skipped_after),
    )


def _check_stats(s: dict, d: np.ndarray, lat: np.ndarray, skipped_after, *, period_s, thr_s):
    n = lat.size
    assert s["wakeups"] == n
    assert s["skipped_deadlines"] == int(np.sum(skipped_after))
    assert s["deadlines"] == n + int(np.sum(skipped_after))
    assert s["within_threshold"] == pytest.approx(np.mean(lat < round(thr_s * 1e9)), abs=1e-12)
    assert s["deadlines_within_threshold"] == pytest.approx(
        np.sum(lat < round(thr_s * 1e9)) / s["deadlines"], abs=1e-12
    )
    assert s["overruns"] == int(np.sum(lat > round(period_s * 1e9)))
    L = s["latency_us"]
    assert L["min"] == pytest.approx(lat.min() / 1e3, abs=1e-9)
    assert L["max"] == pytest.approx(lat.max() / 1e3, abs=1e-9)
    assert L["mean"] == pytest.approx(lat.mean() / 1e3, rel=1e-9)
    for name, frac in (("p50", (1, 2)), ("p99", (99, 100)), ("p99.9", (999, 1000))):
        v = round(L[name] * 1e3)  # ns
        num, den = frac
        # nearest rank, by definition: the smallest sample at or above num/den of them
        assert v in set(lat.tolist())
        assert den * np.count_nonzero(lat <= v) >= num * n, name
        assert den * np.count_nonzero(lat < v) < num * n, name
        # and numpy's inverted-CDF percentile lands on the same sample or its neighbour
        ref = np.percentile(lat, 100 * num / den, method="inverted_cdf")
        srt = np.sort(lat)
        i = np.searchsorted(srt, v)
        assert ref in srt[max(i - 1, 0) : i + 2], name
    # worst stalls: the latest wake-ups, latest first, each at its deadline
    k = len(s["worst_stalls"])
    top = np.sort(lat)[::-1][:k]
    assert [round(w["latency_ms"] * 1e6) for w in s["worst_stalls"]] == top.tolist()
    by_t = {int(t): (int(la), int(sk)) for t, la, sk in zip(d, lat, skipped_after)}
    for w in s["worst_stalls"]:
        la, sk = by_t[round(w["t_s"] * 1e9)]
        assert la == round(w["latency_ms"] * 1e6)
        assert w["skipped"] == sk


def test_statistics_match_numpy_on_simulated_grids():
    """A seeded randomized matrix: periods, durations, thresholds and stall rates."""
    rng = np.random.default_rng(20240615)
    failures, cases = [], 200
    for case in range(cases):
        period_ns = int(rng.choice([100_000, 250_000, 1_000_000, 2_000_000]))
        last = int(rng.integers(1, 5000))
        thr_s = float(rng.uniform(0.05, 0.95)) * period_ns / 1e9
        d, lat, after = _simulate_grid(rng, period_ns, last)
        s = summarize(
            d,
            lat,
            period_s=period_ns / 1e9,
            threshold_s=thr_s,
            skipped=int(after.sum()),
            stalls=int(rng.integers(0, 12)),
        )
        try:
            _check_stats(s, d, lat, after, period_s=period_ns / 1e9, thr_s=thr_s)
        except AssertionError as err:
            failures.append((case, repr(err)[:200]))
    print(f"statistics vs numpy: {len(failures)} of {cases} randomized cases failed")
    assert not failures, failures[:3]


def test_histogram_counts_every_sample_in_its_microsecond():
    rng = np.random.default_rng(7)
    lat = rng.integers(0, 300_000, size=5000)
    h = histogram(lat, 200)
    ref, _ = np.histogram(lat / 1e3, bins=np.arange(201))
    assert h["counts"] == ref.tolist()
    assert h["overflow"] == int(np.sum(lat >= 200_000))
    assert sum(h["counts"]) + h["overflow"] == lat.size


# --------------------------------------------------------------------------------------
# real measurements: the raw samples, the grid, what the OS granted


@pytest.mark.parametrize("implementation", ["c", "python"])
def test_measurement_samples_lie_on_the_grid_and_match_the_report(implementation):
    period_s, seconds = 1e-3, 0.6
    t_before = time.monotonic()
    r = host_latency(period_s, seconds, implementation=implementation, stalls=8)
    t_after = time.monotonic()
    d, lat = r["samples"]["deadline_ns"], r["samples"]["latency_ns"]
    P = 1_000_000
    assert r["implementation"].lower().startswith(implementation)
    assert d.size == lat.size == r["wakeups"] > 0
    assert np.all(d % P == 0) and d[0] == P and np.all(np.diff(d) > 0)
    wake = d + lat
    # after each wake-up the next deadline is the first grid point still ahead
    assert np.all(d[1:] > wake[:-1]) and np.all(d[1:] - P <= wake[:-1])
    after = np.append(np.diff(d) // P - 1, 0)
    after[-1] = r["skipped_deadlines"] - after[:-1].sum()
    assert 0 <= after[-1]
    # every deadline of the grid is either a wake-up or a skipped one
    assert r["deadlines"] == round(seconds / period_s)
    if implementation == "c":
        assert lat.min() >= 0  # clock_nanosleep(TIMER_ABSTIME) never returns early
    # the grid's origin and its last wake-up, on the test's own monotonic clock
    t0 = r["start_monotonic_s"]
    assert t_before <= t0 and t0 + wake[-1] / 1e9 <= t_after
    assert t_after - t_before >= seconds
    _check_stats(r, d, lat, after, period_s=period_s, thr_s=r["threshold_s"])
    json.dumps(rtcheck.without_samples(r))  # the rest is JSON as it stands


def test_cli_loop_count_alone_sets_the_length(cli):
    proc = cli("rt-check", "--loops", "25", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["wakeups"] == 25 and r["requested"]["seconds"] is None


def test_loop_count_limits_the_wakeups():
    r = host_latency(1e-3, None, loops=37)
    assert r["wakeups"] == 37 == r["samples"]["latency_ns"].size
    r = host_latency(1e-3, 5.0, loops=20)  # whichever limit comes first
    assert r["wakeups"] == 20


def test_callers_thread_keeps_its_scheduling_and_memory_unlocks():
    policy, aff = os.sched_getscheduler(0), os.sched_getaffinity(0)
    r = host_latency(1e-3, 0.2, priority=5, cpus=[CPUS[-1]], mlockall=True)
    g = r["granted"]
    assert g["affinity"] == [CPUS[-1]]
    assert g["scheduler"] == "SCHED_FIFO" or "scheduler_error" in g
    assert g["thread_id"] != os.getpid()
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == aff
    assert g["mlockall"].startswith(("locked", "not granted"))
    locked = [
        ln.split()[1]
        for ln in Path("/proc/self/status").read_text().splitlines()
        if ln.startswith("VmLck:")
    ]
    assert locked == ["0"]  # unlocked again (it was not locked before)


def test_cli_reports_what_the_kernel_granted_the_measuring_thread():
    """The policy and affinity in the report are what the kernel shows for that thread."""
    cpu = CPUS[-1]
    proc = _popen("--duration", "1.5", "--priority", "10", "--affinity", str(cpu), "--json")
    tid = _wait_for_thread(proc)
    time.sleep(0.3)
    seen_policy, seen_aff = os.sched_getscheduler(tid), sorted(os.sched_getaffinity(tid))
    seen_prio = os.sched_getparam(tid).sched_priority
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    g = json.loads(out)["granted"]
    assert g["thread_id"] == tid
    assert g["affinity"] == seen_aff == [cpu]
    assert g["scheduler"] == {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_OTHER: "SCHED_OTHER"}.get(
        seen_policy
    )
    assert g["priority"] == seen_prio
    if seen_policy != os.SCHED_FIFO:
        assert g["scheduler_error"]  # refused, and the report says so


def _fd_targets(pid) -> list[str]:
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            pass  # closed meanwhile
    return out


def test_cpu_dma_latency_request_is_held_only_while_measuring():
    """The PM QoS request is an open /dev/cpu_dma_latency: seen from outside while the
    measurement runs if (and only if) the report says it was held."""
    proc = _popen("--duration", "1.5", "--cpu-dma-latency", "0", "--json")
    _wait_for_thread(proc)
    time.sleep(0.3)
    held = "/dev/cpu_dma_latency" in _fd_targets(proc.pid)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    note = json.loads(out)["granted"]["cpu_dma_latency"]
    assert note == "0 µs held" if held else note.startswith("not granted: ")
    # in-process: released when the measurement returns
    r = host_latency(1e-3, 0.1, cpu_dma_latency_us=5)
    note = r["granted"]["cpu_dma_latency"]
    assert note == "5 µs held" or note.startswith("not granted: ")
    assert "/dev/cpu_dma_latency" not in _fd_targets(os.getpid())


# --------------------------------------------------------------------------------------
# stalls injected from outside


def _wait_stopped(pid: int, timeout: float = 2.0) -> None:
    """Return once ``/proc/PID/stat`` shows the process stopped (state T)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with open(f"/proc/{pid}/stat") as fh:
            if fh.read().rsplit(")", 1)[1].split()[0] in ("T", "t"):
                return
    raise AssertionError(f"process {pid} not stopped {timeout} s after SIGSTOP")


def test_sigstop_stalls_show_up_where_and_as_long_as_they_were():
    """SIGSTOP/SIGCONT the measuring process at seeded random times for 50–90 ms each."""
    rng = np.random.default_rng(15)
    period = 1e-3
    proc = _popen("--duration", "3.5", "--stalls", "30", "--json")
    _wait_for_thread(proc)
    t_ref = time.monotonic()
    plan = np.sort(rng.uniform(0.3, 2.6, size=3))
    plan = plan + np.arange(3) * 0.2  # at least 0.2 s apart
    stops = []
    for at, hold in zip(plan, rng.uniform(0.050, 0.090, size=3)):
        time.sleep(max(0.0, t_ref + at - time.monotonic()))
        t_before = time.monotonic()
        os.kill(proc.pid, signal.SIGSTOP)
        # the stop takes effect when the process next runs (on a busy host it may wait
        # for a CPU for milliseconds): t_after is once the kernel shows it stopped
        _wait_stopped(proc.pid)
        t_after = time.monotonic()  # the stop took effect between the two readings
        time.sleep(hold)
        t_cont = time.monotonic()  # the process cannot run again before this
        os.kill(proc.pid, signal.SIGCONT)
        stops.append((t_before, t_after, t_cont))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    r = json.loads(out)
    t0 = r["start_monotonic_s"]
    missing = []
    for t_before, t_after, t_cont in stops:
        held_ms = (t_cont - t_after) * 1e3
        found = [
            s
            for s in r["worst_stalls"]
            # the deadline it slept to (or had just woken for) when stopped, and it woke
            # no earlier than SIGCONT
            if t_before - 0.005 <= t0 + s["t_s"] <= t_after + period + 0.002
            and t0 + s["t_s"] + s["latency_ms"] / 1e3 >= t_cont
        ]
        if not found:
            missing.append((t_before - t0, t_after - t0, held_ms))
            continue
        s = found[0]
        assert s["latency_ms"] >= 40 and s["latency_ms"] >= held_ms - 1e3 * period - 2
        # the deadlines that passed while stopped were skipped, not slept to
        assert abs(s["skipped"] - int(s["latency_ms"] / 1e3 / period)) <= 1
    assert not missing, (missing, r["worst_stalls"][:5])


def test_ctrl_c_stops_the_measurement_at_once():
    proc = _popen("--duration", "60")
    _wait_for_thread(proc)
    t = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and time.monotonic() - t < 10
    assert err.strip() == "stsi: interrupted"


# --------------------------------------------------------------------------------------
# against a plain Python time.sleep loop at the same moments


def test_baseline_sleep_loop_runs_at_the_same_moments_on_the_same_grid():
    r = host_latency(1e-3, 1.5, baseline=True)
    b = r["baseline"]
    print(
        f"median lateness: compiled {r['latency_us']['p50']:.1f} µs, "
        f"time.sleep {b['latency_us']['p50']:.1f} µs; within 100 µs "
        f"{100 * r['within_threshold']:.1f} % vs {100 * b['within_threshold']:.1f} %"
    )
    assert b["implementation"].startswith("Python")
    assert abs(b["start_monotonic_s"] - r["start_monotonic_s"]) < 0.5  # the same moments
    assert b["deadlines"] == r["deadlines"] == 1500
    # which loop wakes earlier is a measurement (docs/controller.md), not an assertion


# --------------------------------------------------------------------------------------
# the compiled helper: cached, and a clear fall-back without a compiler


def test_helper_is_compiled_once_into_the_cache(tmp_path):
    env = {"STSI_HIL_CACHE": str(tmp_path)}
    proc = _popen("--duration", "0.05", "--json", **env)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and err == "", err
    assert json.loads(out)["implementation"].startswith("C loop")
    libs = list(tmp_path.glob("rtcheck-*.so"))
    assert len(libs) == 1 and not list(tmp_path.glob(".rtcheck-*"))
    mtime = libs[0].stat().st_mtime_ns
    proc = _popen("--duration", "0.05", "--json", CC="/nonexistent/cc", **env)  # not needed now
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and err == "", err
    assert libs[0].stat().st_mtime_ns == mtime


@pytest.mark.parametrize(
    "cc, says", [("/nonexistent/cc", "did not run"), ("false", "failed"), ("", "no C compiler")]
)
def test_without_a_compiler_it_falls_back_with_one_line(tmp_path, cc, says):
    env = {"STSI_HIL_CACHE": str(tmp_path / "cache"), "CC": cc}
    if cc == "":
        env["PATH"] = str(tmp_path)  # no cc, no gcc
    proc = _popen("--duration", "0.2", "--json", **env)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and says in lines[0] and "pure-Python" in lines[0], err
    r = json.loads(out)
    assert r["implementation"].startswith("Python") and r["wakeups"] > 0
    assert r["granted"]["mlockall"] == "not requested"


def test_python_api_warns_when_it_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("STSI_HIL_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = host_latency(1e-3, 0.05, mlockall=True)
    assert [w.category for w in caught] == [RtHelperWarning]
    assert r["implementation"].startswith("Python")
    assert r["granted"]["mlockall"].startswith("not granted")


# --------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "args, says",
    [
        (["--period-us", "-1000"], "period"),
        (["--period-us", "0"], "period"),
        (["--period-us", "abc"], "--period-us"),
        (["--threshold-us", "1000"], "threshold"),
        (["--threshold-us", "2000"], "threshold"),
        (["--period-us", "500", "--threshold-us", "500"], "threshold"),
        (["--threshold-us", "-5"], "threshold"),
        (["--duration", "-1"], "duration"),
        (["--duration", "0"], "duration"),
        (["--duration", "0.0001"], "shorter than one period"),
        (["--period-us", "50", "--threshold-us", "20", "--duration", "2000"], "at most"),
        (["--loops", "0"], "--loops"),
        (["--priority", "200"], "priority"),
        (["--priority", "-3"], "priority"),
        (["--affinity", "x"], "--affinity"),
        (["--affinity", "3-1"], "--affinity"),
        (["--affinity", "4096"], "CPU 4096"),
        (["--histogram", "0"], "--histogram"),
        (["--cpu-dma-latency", "-1"], "CPU DMA latency"),
        (["--cpu-dma-latency", "1.5"], "--cpu-dma-latency"),
        (["--loop", "rust"], "--loop"),
        (["--bogus"], "--bogus"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(cli, args, says):
    if "--duration" not in args:
        args = [*args, "--duration", "0.05"]  # should it start after all, keep it short
    proc = cli("rt-check", *args)
    assert_one_line_error(proc, says)
    assert proc.stdout == ""


@pytest.mark.parametrize(
    "kw",
    [
        {"period_s": -1e-3},
        {"period_s": 1e-3, "threshold_s": 1e-3},
        {"period_s": 1e-3, "seconds": None, "loops": None},
        {"period_s": 1e-3, "loops": 2.5},
        {"period_s": 1e-3, "cpus": []},
        {"period_s": 1e-3, "implementation": "rust"},
        {"period_s": 1e-3, "cpu_dma_latency_us": -1},
    ],
)
def test_python_api_rejects_bad_parameters(kw):
    with pytest.raises(RtCheckError):
        host_latency(**kw)
