"""Benchmark: the run engine's per-cycle work against today's loop, and a real-time run.

1. Lockstep (no real time needed): the run engine's work per cycle (reference generator,
   PID, interlock signals and checks, command encode + send, listeners) p50/p99 in µs
   from lockstep runs against the simulated device, against today's loop
   (``benchmarks/_baseline_loop.py``, the inline ``Controller.run`` the engine replaced)
   measured in the same process, interleaved repeat by repeat on the same profile, on the
   ``sim:`` default (the device ticks inside the command's send; that time is the
   device's, not the loop's). Target: engine p99 < 50 µs (issue 15). Also the feedback
   decode (two frames: CRC check + unpack).
2. Real time (skipped with ``--lockstep-only``): per repeat, the host floor (``stsi
   rt-check``'s compiled loop, at SCHED_OTHER and at SCHED_FIFO ``--rt-priority``), a bare
   ``time.sleep``-paced loop, and 1 kHz runs of the engine against ``stsi serve-sim`` as its own
   process on a pty given SCHED_FIFO (as a hardware controller, which does not wait for
   the host's CPU), once per step of :class:`stsi_hil.run.pacing.PacingOptions`; then the
   default against the device at default scheduling, with the loop at SCHED_FIFO, and
   in-process; then, against a fresh device process, the default and the loop at
   SCHED_FIFO each with the run log's writer process (:class:`stsi_hil.runlog.RunLogProcess`,
   a real-time run's default) and with the writer thread it replaced, in turn. Share of all deadlines met within 100 µs (skipped ones missed), lateness
   p99, the spin's CPU share, cycles whose feedback came > 100 µs after the deadline;
   min / median / max over the repeats with the load average. Targets: the loop's share
   ≥ 0.9× the floor's in the same repeat, and ≥ 99.5 %.

Run: python benchmarks/bench_controller.py [--quick] [--lockstep-only] [--seconds 30]
[--repeats 3] [--rt-priority 80]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from math import nan
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402

from stsi_hil.runlog import INLINE_CHUNKS  # noqa: E402


def sleep_paced_loop(seconds: float, period: float) -> dict:
    """The baseline: sleep to each deadline with time.sleep and nothing else."""
    n = int(seconds / period)
    late = np.empty(n)
    t0 = time.monotonic()
    for k in range(n):
        deadline = t0 + (k + 1) * period
        dt = deadline - time.monotonic()
        if dt > 0:
            time.sleep(dt)
        late[k] = time.monotonic() - deadline
    return _stats(late, period)


def _stats(late: np.ndarray, period: float) -> dict:
    return {
        "within_100us": float(np.mean(late < 1e-4)),
        "late_p50_us": float(np.percentile(late, 50) * 1e6),
        "late_p99_us": float(np.percentile(late, 99) * 1e6),
        "worst_stall_ms": float(late.max() * 1e3),
        "overruns": int(np.sum(late > period)),
    }


def decode_cost(n: int = 20000) -> float:
    """µs to check (CRC, counter) and unpack one cycle's two feedback frames."""
    from drivers.protocol import FEEDBACK_HYDRAULIC, FEEDBACK_MOTION, check_frame

    frames = [
        (lay.frame_id, lay.encode({}, counter=5), lay)
        for lay in (FEEDBACK_MOTION, FEEDBACK_HYDRAULIC)
    ]
    t0 = time.perf_counter()
    for _ in range(n):
        for fid, data, layout in frames:
            check_frame(fid, data)
            layout.unpack(data)
    return (time.perf_counter() - t0) / n * 1e6


class DeviceProcess:
    """``stsi serve-sim`` on a pseudo-terminal in its own process, as a real servo controller would
    be: it shares no interpreter (and no GIL) with the loop."""

    def __init__(self):
        import re
        import subprocess
        import sys

        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "stsi_hil.cli",
                "serve-sim",
                "--device",
                "serial:pty",
                "--table",
                "nbut",
                "--specimen",
                "nbut-sdof",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        line = self.proc.stdout.readline()
        m = re.search(r"on (serial:\S+)", line)
        if not m:
            self.proc.kill()
            raise RuntimeError(f"stsi serve-sim did not start: {line!r}")
        self.url = m.group(1)

    def close(self):
        self.proc.terminate()
        self.proc.wait(timeout=10)


def _profile(folder: Path, seconds: float) -> Path:
    prof = folder / f"bench-{len(list(folder.glob('*.toml')))}.toml"
    prof.write_text(f"""
[test]
kind = "random"
[signal]
f_low = {{ value = 0.5, unit = "Hz" }}
f_high = {{ value = 30, unit = "Hz" }}
rms = {{ value = 1, unit = "mm" }}
duration = {{ value = {seconds}, unit = "s" }}
[controller]
loop_rate = {{ value = 1000, unit = "Hz" }}
""")
    return prof


def controller_run(
    seconds: float,
    *,
    realtime: bool,
    rt_priority: int | None,
    folder: Path,
    url: str = "sim:nbut?specimen=nbut-sdof",
    baseline: bool = False,
    pacing=None,
    log_writer: str | None = None,
) -> dict:
    """One run of the engine (or, with ``baseline``, of today's loop); its loop figures
    (``log_writer``: the engine's, None for its default)."""
    from drivers.registry import open_device
    from stsi_hil.controller import Controller
    from stsi_hil.testprofile import load_test_profile
    from stsi_physics.profiles import load_system

    if baseline:
        from _baseline_loop import BaselineController as Controller  # noqa: N814

    prof = _profile(folder, seconds)
    p = load_system("nbut", "nbut-sdof")
    with open_device(url) as dev:
        c = Controller(
            dev,
            p,
            load_test_profile(prof),
            run_path=folder / f"{prof.stem}.h5",
            realtime=realtime,
            rt_priority=rt_priority,
            **({"pacing": pacing} if pacing is not None else {}),
        )
        if log_writer is not None:
            c.log_writer = log_writer
        t0 = time.perf_counter()
        res = c.run()
        wall = time.perf_counter() - t0
    out = dict(res.loop)
    out["state"] = res.state
    why = [*res.trips, *res.errors, getattr(res, "log_error", None) or ""]
    out["why"] = str(why[0])[:160]
    out["wall_s"] = wall
    out["cycles"] = res.samples
    return out


#: issue 15: the run engine's work per cycle, p99 (µs)
WORK_P99_TARGET = 50.0


def lockstep_part(folder: Path, seconds: float, repeats: int) -> list[Row]:
    """The engine against today's loop, interleaved (engine, baseline, engine, …), on the
    ``sim:`` default: the synchronous in-process link (the device ticks inside the
    command's send; its time there, :attr:`~drivers.device.Device.device_seconds`, is
    the device's and is not counted as the loop's work, in both loops)."""
    eng, base, bus = [], [], []
    loads = [os.getloadavg()[0]]
    for _ in range(repeats):
        eng.append(controller_run(seconds, realtime=False, rt_priority=None, folder=folder))
        base.append(
            controller_run(seconds, realtime=False, rt_priority=None, folder=folder, baseline=True)
        )
        bus.append(
            controller_run(
                seconds,
                realtime=False,
                rt_priority=None,
                folder=folder,
                url="sim:nbut?specimen=nbut-sdof&transport=can",
            )
        )
        loads.append(os.getloadavg()[0])
    dec = decode_cost(2000 if seconds < 5 else 20000)
    load = f"load average {min(loads):.1f}–{max(loads):.1f}"
    print(
        f"controller work per cycle (lockstep runs of {seconds:g} s, {repeats} each, "
        f"min / median / max, {load}):"
    )

    def mmm(values, fmt="{:.1f}"):
        v = sorted(values)
        return " / ".join(fmt.format(x) for x in (v[0], statistics.median(v), v[-1]))

    for name, runs in (
        ("run engine", eng),
        ("today's loop", base),
        ("run engine, device on the virtual bus (its own thread)", bus),
    ):
        p50 = [r["work_p50_us"] for r in runs]
        p99 = [r["work_p99_us"] for r in runs]
        p999 = [r.get("work_p999_us", nan) for r in runs]
        top = [r.get("work_max_us", nan) for r in runs]
        mean = [r.get("work_mean_us", nan) for r in runs]
        slow = [r.get("work_over_1ms", nan) for r in runs]
        cps = [r["cycles"] / r["wall_s"] for r in runs]
        print(
            f"  {name}:\n    p50 {mmm(p50)} µs   p99 {mmm(p99)} µs   p99.9 {mmm(p999)} µs   "
            f"max {mmm(top, '{:.0f}')} µs   mean {mmm(mean)} µs\n"
            f"    cycles over 1 ms {mmm(slow, '{:.0f}')} of {runs[0].get('work_cycles', '?')} "
            f"timed   {mmm(cps, '{:.0f}')} cycles/s incl. device and plant   "
            f"({runs[0]['state']})"
        )
    print(
        f"  feedback decode (2 frames, CRC + unpack): {dec:.1f} µs\n"
        "  the engine's run log in lockstep: written inline, one cycle in "
        f"{INLINE_CHUNKS} chunks' rows (1,024 at 1 kHz) writes a block (< 0.1 % of the "
        "cycles: in the max, the mean and the cycles over 1 ms, below p99.9); "
        "today's loop: a writer thread"
    )
    note = (
        f"lockstep, sim: default (synchronous in-process link), interleaved; {load}; "
        "engine log inline (1 cycle in 1,024 writes a block)"
    )
    return [
        Row(
            "bench_controller",
            "run engine work per cycle, p99",
            "µs",
            [r["work_p99_us"] for r in eng],
            target=WORK_P99_TARGET,
            baseline=[r["work_p99_us"] for r in base],
            baseline_name="today's loop",
            note=note,
        ),
        Row(
            "bench_controller",
            "run engine work per cycle, p99, against the device on the virtual bus",
            "µs",
            [r["work_p99_us"] for r in eng],
            target=WORK_P99_TARGET,
            baseline=[r["work_p99_us"] for r in bus],
            baseline_name="engine, sim: over the virtual bus (device thread)",
            note=note,
        ),
        *(
            Row(
                "bench_controller",
                f"run engine work per cycle, {what}",
                "µs",
                [r[key] for r in eng],
                baseline=[r[key] for r in base],
                baseline_name="today's loop",
                note=note,
            )
            for what, key in (
                ("p99.9", "work_p999_us"),
                ("max", "work_max_us"),
                ("p50", "work_p50_us"),
            )
        ),
        Row(
            "bench_controller",
            "lockstep cycles/s incl. device and plant",
            "cycles/s",
            [r["cycles"] / r["wall_s"] for r in eng],
            higher_is_better=True,
            baseline=[r["cycles"] / r["wall_s"] for r in base],
            baseline_name="today's loop",
            note=note,
        ),
    ]


#: the steps of the real-time loop, each measured in the same run: the default (index
#: DEFAULT_STEP) and, after it, what did not pay here
DEFAULT_STEP = 4


def _steps():
    from stsi_hil.run.pacing import DEFAULT, LEGACY

    skip = LEGACY.with_(skip_missed=True)
    first = skip.with_(feedback_first=True)
    slack = first.with_(timer_slack_ns=1, margin=None)
    return [
        ("before (sleep to -400 µs, Python spin, catch-up, pinned)", LEGACY),
        ("+ missed deadlines skipped (cyclictest's grid)", skip),
        ("+ feedback read before the wait", first),
        ("+ timer slack 1 ns, adaptive margin", slack),
        ("+ not pinned (the default)", DEFAULT),
        ("default + compiled wait (GIL released in the spin)", DEFAULT.with_(compiled_wait=True)),
        ("default + switch interval 100 µs", DEFAULT.with_(switch_interval=100e-6)),
        ("default without the GC frozen", DEFAULT.with_(freeze_gc=False)),
    ]


def host_floor(seconds: float, priority: int | None) -> dict:
    """``stsi rt-check``'s compiled loop for ``seconds`` (SCHED_FIFO at ``priority`` when
    given, as the loop asks): this host's floor."""
    from stsi_hil.rtcheck import host_latency

    r = host_latency(1e-3, seconds, threshold_s=100e-6, stalls=0, priority=priority)
    return {
        "within_100us": r["deadlines_within_threshold"],
        "late_p50_us": r["latency_us"]["p50"],
        "late_p99_us": r["latency_us"]["p99"],
        "late_max_us": r["latency_us"]["max"],
        "overruns": r["overruns"] + r["skipped_deadlines"],
    }


def _set_fifo(pid: int, priority: int | None) -> str:
    """SCHED_FIFO at ``priority`` (None: back to SCHED_OTHER) for every thread of ``pid``."""
    policy = os.SCHED_FIFO if priority else os.SCHED_OTHER
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), policy, os.sched_param(priority or 0))
    except (AttributeError, OSError) as err:
        return f"refused ({err})"
    return f"SCHED_FIFO {priority}" if priority else "SCHED_OTHER"


def realtime_part(folder: Path, seconds: float, rt_priority: int, repeats: int) -> list[Row]:
    """Per repeat: the host floor (rt-check; also at SCHED_FIFO), a bare time.sleep loop,
    the engine at each step against the device process given SCHED_FIFO (as a hardware
    controller, which does not wait for the host's CPU), the default against the device
    process at default scheduling, with the loop at SCHED_FIFO, and in-process;
    min/median/max over the repeats with the load average."""
    steps = _steps()
    default = steps[DEFAULT_STEP][1]
    extra = [
        ("default again (run log by the writer process), fresh device", "log-process"),
        ("  the same, run log by a writer thread (before)", "log-thread"),
        (f"  writer process, loop at SCHED_FIFO {rt_priority}", "log-process-fifo"),
        (f"  writer thread, loop at SCHED_FIFO {rt_priority}", "log-thread-fifo"),
        ("default, device process at default scheduling", "dev-other"),
        (f"default, loop at SCHED_FIFO {rt_priority}", "loop-fifo"),
        ("default, device in-process (one interpreter)", "in-process"),
    ]
    keys = ["floor", "floor-fifo", "sleep", *(n for n, _ in steps), *(k for _, k in extra)]
    runs: dict[str, list[dict]] = {k: [] for k in keys}
    loads, dev_sched = [], ""
    for rep in range(repeats):
        loads.append(os.getloadavg()[0])
        runs["floor"].append(host_floor(seconds, None))
        runs["floor-fifo"].append(host_floor(seconds, rt_priority))
        runs["sleep"].append(sleep_paced_loop(seconds, 1e-3))
        dev = DeviceProcess()

        def run(opts, prio=None, key=None, _dev=dev, writer=None):
            return controller_run(
                seconds,
                realtime=True,
                rt_priority=prio,
                folder=folder,
                url=_dev.url,
                pacing=opts,
                log_writer=writer,
            )

        try:
            dev_sched = _set_fifo(dev.proc.pid, max(1, rt_priority - 10))
            for name, opts in steps:
                runs[name].append(run(opts))
        finally:
            dev.close()
        dev = DeviceProcess()  # a fresh one: a long stall may have faulted the first
        try:
            _set_fifo(dev.proc.pid, max(1, rt_priority - 10))
            runs["loop-fifo"].append(run(default, rt_priority, _dev=dev))
            _set_fifo(dev.proc.pid, None)
            runs["dev-other"].append(run(default, _dev=dev))
        finally:
            dev.close()
        dev = DeviceProcess()  # the run log's writer process against its thread, in turn
        try:
            _set_fifo(dev.proc.pid, max(1, rt_priority - 10))
            runs["log-process"].append(run(default, _dev=dev))
            runs["log-thread"].append(run(default, _dev=dev, writer="thread"))
            runs["log-process-fifo"].append(run(default, rt_priority, _dev=dev))
            runs["log-thread-fifo"].append(run(default, rt_priority, _dev=dev, writer="thread"))
        finally:
            dev.close()
        runs["in-process"].append(
            controller_run(seconds, realtime=True, rt_priority=None, folder=folder, pacing=default)
        )
        loads.append(os.getloadavg()[0])
        bad = [
            f"{k}: {v[-1]['state']} ({v[-1].get('why', '')})"
            for k, v in runs.items()
            if v and v[-1].get("state") not in (None, "COMPLETE")
        ]
        if bad:
            print("  runs that did not complete: " + ", ".join(bad))
        print(
            f"  repeat {rep + 1}/{repeats}: floor {100 * runs['floor'][-1]['within_100us']:.2f} %"
            # a run that tripped before its first deadline has no share: nan, not a crash
            f", loop {100 * runs[steps[DEFAULT_STEP][0]][-1].get('within_100us', nan):.2f} %",
            flush=True,
        )

    def mmm(name, key, scale=1.0, fmt="{:.2f}"):
        v = sorted(scale * r.get(key, float("nan")) for r in runs[name])
        return " / ".join(fmt.format(x) for x in (v[0], v[len(v) // 2], v[-1]))

    load = f"load average {min(loads):.1f}–{max(loads):.1f}"
    print(
        f"\nreal time, 1 kHz, {seconds:g} s per run, {repeats} repeats (min / median / max), "
        f"{load}; the device as its own process on a pty, at {dev_sched} unless said:"
    )
    print(f"  {'':58s}{'within 100 µs, %':>24s}{'lateness p99, µs':>22s}  spin CPU  fb late")
    labels = [
        ("host floor: stsi rt-check (C, no GIL), SCHED_OTHER", "floor"),
        (f"host floor: stsi rt-check, SCHED_FIFO {rt_priority}", "floor-fifo"),
        ("bare time.sleep loop", "sleep"),
        *((n, n) for n, _ in steps),
        *extra,
    ]
    for name, key in labels:
        more = ""
        if "spin_cpu_share" in runs[key][0]:
            spin = statistics.median(r["spin_cpu_share"] for r in runs[key])
            fbw = statistics.median(r["feedback_waits_over_100us"] for r in runs[key])
            more = f"  {100 * spin:6.1f} %  {fbw:7.0f}"
        share = mmm(key, "within_100us", 100.0)
        print(f"  {name:58s}{share:>24s}{mmm(key, 'late_p99_us', fmt='{:.0f}'):>22s}{more}")
    d = runs[steps[DEFAULT_STEP][0]][0]
    f = runs["loop-fifo"][0]
    print(
        f"  OS: {d.get('scheduler')}; with rt_priority: {f.get('scheduler')}; affinity "
        f"{d.get('cpu_affinity')}; gc {d.get('gc')}; wait {d.get('wait')}; timer slack "
        f"{d.get('timer_slack_ns')} ns; switch interval {1e3 * sys.getswitchinterval():.0f} ms;"
        f" margin mean {d.get('margin_mean_us', 0):.0f} µs; 'fb late': cycles whose feedback "
        "came > 100 µs after its deadline"
    )

    def share(key):
        return [100 * r.get("within_100us", nan) for r in runs[key]]

    def per_floor(key, floor_key="floor"):
        """Each repeat's share over the host floor's share in the same repeat."""
        return [a / b for a, b in zip(share(key), share(floor_key))]

    loop, floor = share(steps[DEFAULT_STEP][0]), share("floor")
    return [
        Row(
            "bench_controller",
            "real-time 1 kHz: cycles within 100 µs (device process as hardware)",
            "%",
            loop,
            target=99.5,
            higher_is_better=True,
            baseline=floor,
            baseline_name="host floor (stsi rt-check)",
            note=load,
        ),
        Row(
            "bench_controller",
            "real-time 1 kHz: loop's share / host floor's share, same repeat",
            "×",
            per_floor(steps[DEFAULT_STEP][0]),
            target=0.9,
            higher_is_better=True,
            baseline=per_floor("sleep"),
            baseline_name="bare sleep loop / floor",
            note=load,
        ),
        Row(
            "bench_controller",
            f"real-time 1 kHz: loop at SCHED_FIFO {rt_priority} / floor at SCHED_FIFO",
            "×",
            per_floor("loop-fifo", "floor-fifo"),
            target=0.9,
            higher_is_better=True,
            note=f"{load}; {runs['loop-fifo'][0].get('scheduler')}",
        ),
        Row(
            "bench_controller",
            "real-time 1 kHz: loop's share / floor's, run log by the writer process",
            "×",
            per_floor("log-process"),
            target=0.9,
            higher_is_better=True,
            baseline=per_floor("log-thread"),
            baseline_name="writer thread (before) / floor",
            note=load,
        ),
        Row(
            "bench_controller",
            f"real-time 1 kHz, SCHED_FIFO {rt_priority}: loop / floor, writer process",
            "×",
            per_floor("log-process-fifo", "floor-fifo"),
            target=0.9,
            higher_is_better=True,
            baseline=per_floor("log-thread-fifo", "floor-fifo"),
            baseline_name="writer thread (before) / floor",
            note=load,
        ),
        Row(
            "bench_controller",
            "real-time 1 kHz: cycles within 100 µs, the loop before these steps",
            "%",
            share(steps[0][0]),
            higher_is_better=True,
            baseline=loop,
            baseline_name="the loop now",
            note=load,
        ),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--seconds", type=float, default=None, help="real-time run length")
    ap.add_argument("--lockstep-seconds", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--lockstep-only", action="store_true", help="skip the real-time part")
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=80,
        help="SCHED_FIFO priority of the runs that ask for it (80)",
    )
    args = ap.parse_args()
    rt_seconds = args.seconds or (2.0 if args.quick else 10.0)
    ls_seconds = args.lockstep_seconds or (2.0 if args.quick else 10.0)
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rows = lockstep_part(folder, ls_seconds, repeats)
        if not args.lockstep_only:
            rows += realtime_part(folder, rt_seconds, args.rt_priority, repeats)
    for r in rows:
        r.quick = args.quick
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
