"""Benchmark: the run engine's per-cycle work against today's loop, and a real-time run.

1. Lockstep (no real time needed): the run engine's work per cycle (reference generator,
   PID, interlock signals and checks, command encode + send, listeners) p50/p99 in µs
   from lockstep runs against the simulated device, against today's loop
   (``benchmarks/_baseline_loop.py``, the inline ``Controller.run`` the engine replaced)
   measured in the same process, interleaved repeat by repeat on the same profile. Target:
   engine p99 ≤ 160 µs. Also the feedback decode (two frames: CRC check + unpack).
2. Real time (skipped with ``--lockstep-only``): a 1 kHz run against the simulated device
   (host-paced deadline scheduler): share of cycles that start within 100 µs of their
   deadline (target ≥ 99.5 %), lateness p99, overruns, worst stall — with the device as its
   own process on a pty (as hardware: no shared interpreter) and in-process on the virtual
   bus, beside the same figures for a bare ``time.sleep``-paced loop in the same run.

Run: python benchmarks/bench_controller.py [--quick] [--lockstep-only] [--seconds 30]
[--repeats 3] [--rt-priority N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402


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
) -> dict:
    """One run of the engine (or, with ``baseline``, of today's loop); its loop figures."""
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
        )
        t0 = time.perf_counter()
        res = c.run()
        wall = time.perf_counter() - t0
    out = dict(res.loop)
    out["state"] = res.state
    out["wall_s"] = wall
    out["cycles"] = res.samples
    return out


def lockstep_part(folder: Path, seconds: float, repeats: int) -> list[Row]:
    """The engine against today's loop, interleaved (engine, baseline, engine, …)."""
    eng, base = [], []
    for _ in range(repeats):
        eng.append(controller_run(seconds, realtime=False, rt_priority=None, folder=folder))
        base.append(
            controller_run(seconds, realtime=False, rt_priority=None, folder=folder, baseline=True)
        )
    dec = decode_cost(2000 if seconds < 5 else 20000)
    print(f"controller work per cycle (lockstep runs of {seconds:g} s, {repeats} each):")
    for name, runs in (("run engine", eng), ("today's loop", base)):
        p50 = [r["work_p50_us"] for r in runs]
        p99 = [r["work_p99_us"] for r in runs]
        cps = [r["cycles"] / r["wall_s"] for r in runs]
        print(
            f"  {name:13s} p50 {np.median(p50):6.1f} µs   p99 {np.median(p99):6.1f} µs   "
            f"{np.median(cps):6.0f} cycles/s incl. device and plant   ({runs[0]['state']})"
        )
    print(f"  feedback decode (2 frames, CRC + unpack): {dec:.1f} µs")
    note = "lockstep, simulated device on the virtual bus, same process, interleaved"
    return [
        Row(
            "bench_controller",
            "run engine work per cycle, p99",
            "µs",
            [r["work_p99_us"] for r in eng],
            target=160.0,
            baseline=[r["work_p99_us"] for r in base],
            baseline_name="today's loop",
            note=note,
        ),
        Row(
            "bench_controller",
            "run engine work per cycle, p50",
            "µs",
            [r["work_p50_us"] for r in eng],
            baseline=[r["work_p50_us"] for r in base],
            baseline_name="today's loop",
            note=note,
        ),
        Row(
            "bench_controller",
            "lockstep cycles/s incl. device and plant",
            "cycles/s",
            [r["cycles"] / r["wall_s"] for r in eng],
            higher_is_better=True,
            baseline=[r["cycles"] / r["wall_s"] for r in base],
            baseline_name="today's loop",
        ),
    ]


def realtime_part(folder: Path, seconds: float, rt_priority: int | None) -> list[Row]:
    base = sleep_paced_loop(seconds, 1e-3)
    rt_in = controller_run(seconds, realtime=True, rt_priority=rt_priority, folder=folder)
    dev = DeviceProcess()
    try:
        rt = controller_run(
            seconds, realtime=True, rt_priority=rt_priority, folder=folder, url=dev.url
        )
    finally:
        dev.close()
    print(f"\nreal time, 1 kHz, {seconds:g} s each ({rt['state']}, {rt_in['state']}):")
    print(f"  {'':24s}{'device process':>16s}{'device in-process':>19s}{'bare sleep loop':>17s}")

    def stall(d):
        return d["late_max_us"] / 1e3 if "late_max_us" in d else d["worst_stall_ms"]

    rows = [
        ("cycles within 100 µs", *(f"{100 * d['within_100us']:.2f} %" for d in (rt, rt_in, base))),
        ("lateness p50", *(f"{d['late_p50_us']:.0f} µs" for d in (rt, rt_in, base))),
        ("lateness p99 (jitter)", *(f"{d['late_p99_us']:.0f} µs" for d in (rt, rt_in, base))),
        ("worst stall", *(f"{stall(d):.2f} ms" for d in (rt, rt_in, base))),
        ("overruns (> 1 period)", *(f"{d['overruns']}" for d in (rt, rt_in, base))),
    ]
    for name, a, b, c in rows:
        print(f"  {name:24s}{a:>16s}{b:>19s}{c:>17s}")
    print(f"  OS: {rt.get('scheduler')}; affinity {rt.get('cpu_affinity')}; gc {rt.get('gc')}")
    return [
        Row(
            "bench_controller",
            "real-time 1 kHz: cycles within 100 µs (device process)",
            "%",
            [100 * rt["within_100us"]],
            target=99.5,
            higher_is_better=True,
            baseline=[100 * base["within_100us"]],
            baseline_name="bare sleep loop",
        )
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--seconds", type=float, default=None, help="real-time run length")
    ap.add_argument("--lockstep-seconds", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--lockstep-only", action="store_true", help="skip the real-time part")
    ap.add_argument("--rt-priority", type=int, default=None)
    args = ap.parse_args()
    rt_seconds = args.seconds or (2.0 if args.quick else 30.0)
    ls_seconds = args.lockstep_seconds or (2.0 if args.quick else 10.0)
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rows = lockstep_part(folder, ls_seconds, repeats)
        if not args.lockstep_only:
            rows += realtime_part(folder, rt_seconds, args.rt_priority)
    for r in rows:
        r.quick = args.quick
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
