"""Benchmark: every fault the simulated device can inject × every profile kind × lockstep
and real time (issue 14): detected, how fast, what the run did, where the table went.

Each case runs a short profile (random, sine dwell, sweep, earthquake; drawn at random over
each kind's range) on the simulated NBUT table with the 6.5 t / 7 Hz specimen, in-process
over the virtual CAN bus, with one fault injected about a second into the program. A
listener on the loop thread notes the row at which the simulator's own injection counter
first moved (the simulator counts on its side of the bus: the referee of "when") and the
rows the loop handed to the log. Per case, from the run log with numpy alone:

* detected: the run tripped, or an indication or the driver's counters named the fault;
* time to detect: the first trip or indication after the injection;
* action: the tier of the trip (TAPER, CLOSE_VALVE, ESTOP, the device's own stop) or
  INDICATE / retried;
* the stop: from the first trip (or the device lost) to the end, peak |v| and peak
  |x − x̄| against the test's own envelope (a clean run of the same profile: excursion
  bound max(1.1 × its peak excursion about its mean, 0.5 mm), velocity bound 1.1 × its
  peak velocity), the safe-stop bounds of benchmarks/safe_stop_matrix.py. An indication
  stops nothing: a run that only indicated (or counted) went on, and its excursion from
  the detection to the end is reported apart, as the run's (its tracking), not a stop's;
* data lost: cycles the loop ran against rows in the log, the log's ``complete`` flag and
  ``end_reason``.

Faults: frame drop, duplicate, corrupt, delay (random, the whole run); a link that fails
mid-run (every frame corrupted from a cycle on); commands that stop arriving (device
watchdog); a device that hangs (frozen: no ticks, no answers); stuck and spike on each
sensor channel; supply pressure decay; the device's own e-stop button; a stroke limit
(its own 2.9 Hz sine against a 12 mm stroke limit); the run log's storage failing with
ENOSPC and with EIO (injected into the writer's flush: h5py's own call raises); and the
separate ``stsi sim`` process killed (SIGKILL) mid-run over a pseudo-terminal.

Quick mode (``--quick``, CI): every fault once in lockstep, the profile kind rotating, plus
a real-time subset (five faults, one kind each); no process kill. The full mode runs
every fault × every kind × both clocks.

Run: python benchmarks/fault_matrix.py [--quick] [--seed N] [--json FILE]
     [--clock lockstep|realtime] [--fault TEXT ...] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402
from random_profile import random_profile_toml  # noqa: E402

from drivers.registry import open_device  # noqa: E402
from stsi_hil.controller import Controller  # noqa: E402
from stsi_hil.run.listeners import Listener  # noqa: E402
from stsi_hil.runlog import read_run  # noqa: E402
from stsi_hil.testprofile import load_test_profile  # noqa: E402
from stsi_physics.profiles import load_system  # noqa: E402

BASE = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5"
KINDS = ("random", "sine", "sweep", "earthquake")
RUNNING = 2.0
#: device cycle of the injection: the program has run about a second by then
AT = 1500
#: s a run may take before it counts as a hang
HANG_S = 120.0


@dataclass(frozen=True)
class Fault:
    name: str
    query: str = ""
    #: driver counters (``stats``) that report it when no trip or indication does
    counters: tuple = ()
    #: special cases: "stroke", "enospc", "eio", "kill"
    special: str = ""


FAULTS = [
    Fault("frame drop 2 %", "&drop=0.02&seed=7", ("lost",)),
    Fault("frame duplicate 2 %", "&duplicate=0.02&seed=7", ("repeated",)),
    Fault("frame corrupt 2 %", "&corrupt=0.02&seed=7", ("corrupted",)),
    Fault("frame delay 2 %", "&delay=0.02&seed=7", ("late",)),
    Fault("link fails", f"&corrupt=1&frames_from={AT}"),
    Fault("commands lost (watchdog)", f"&command_drop=1&frames_from={AT}"),
    Fault("device frozen", f"&freeze_at={AT}"),
    *[
        Fault(f"stuck {ch}", f"&stuck={ch}&stuck_at={AT}")
        for ch in ("table_displacement", "table_acceleration", "load_pressure", "spool")
    ],
    *[
        Fault(f"spike {ch}", f"&spike={ch}&spike_every={AT}")
        for ch in ("table_displacement", "table_acceleration", "load_pressure", "spool")
    ],
    Fault("supply decay", f"&supply_loss_at={AT}"),
    Fault("device e-stop", f"&estop_at={AT}"),
    Fault("stroke limit", special="stroke"),
    Fault("storage ENOSPC", special="enospc"),
    Fault("storage EIO", special="eio"),
    Fault("stsi sim killed", special="kill"),
]
#: the real-time subset of the quick mode
QUICK_RT = ("device frozen", "spike table_acceleration")
#: the faults the quick mode runs on the earthquake kind
QUICK_EARTHQUAKE = ("stuck load_pressure", "spike table_acceleration")


def _profile_text(kind: str, rng: np.random.Generator, duration: float) -> str:
    if kind == "random":
        return random_profile_toml(rng, duration)
    if kind == "sine":
        f = float(np.exp(rng.uniform(np.log(1.0), np.log(30.0))))
        w = 2 * np.pi * f
        amp = min(10e-3, 0.15 / w, 3.0 / w**2) * rng.uniform(0.3, 1.0)
        return f"""
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {f}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {duration}, unit = "s" }}
ramp_in = {{ value = {min(0.5, max(0.2, 1.0 / f))}, unit = "s" }}
"""
    if kind == "sweep":
        f1 = float(rng.uniform(8.0, 30.0))
        amp = min(2e-3, 3.0 / (2 * np.pi * f1) ** 2) * rng.uniform(0.5, 1.0)
        return f"""
[test]
kind = "sine_sweep"
[signal]
f_start = {{ value = {rng.uniform(0.5, 2.0)}, unit = "Hz" }}
f_stop = {{ value = {f1}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {duration}, unit = "s" }}
law = "log"
ramp_in = {{ value = 0.5, unit = "s" }}
"""
    return f"""
[test]
kind = "earthquake"
[signal]
record = "kanai-tajimi:{max(3, int(duration))}s:seed={int(rng.integers(1, 1000))}"
peak_displacement = {{ value = {rng.uniform(5.0, 25.0)}, unit = "mm" }}
"""


#: m: the stroke case's declared ``[limits] stroke``
STROKE_LIMIT = 12e-3
STROKE_PROFILE = f"""
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = 2.9, unit = "Hz" }}
amplitude = {{ value = 10, unit = "mm" }}
duration = {{ value = 4, unit = "s" }}
ramp_in = {{ value = 1, unit = "s" }}
[limits]
stroke = {{ value = {STROKE_LIMIT * 1e3:g}, unit = "mm" }}
"""


class Watch(Listener):
    """On the loop thread: the rows handed to the log and the first row at which the
    simulator had reached the injection cycle ``at`` (or, without one, had counted an
    injection)."""

    def __init__(self, dev, at: int | None = None):
        self.sim = getattr(dev, "simulator", None)
        self.at = at
        self.rows = 0
        self.injected_row: int | None = None

    def on_cycle(self, row):
        self.rows += 1
        sim = self.sim
        if self.injected_row is None and sim is not None:
            if sim.stats.injected if self.at is None else sim.cycle >= self.at:
                self.injected_row = self.rows - 1


@contextlib.contextmanager
def failing_flush(code: int, when):
    """h5py's dataset flush raises ``OSError(code)`` once ``when()`` is true (the run-log
    writer's thread is the only h5py user during a run)."""
    orig = h5py.Dataset.flush
    calls = [0]

    def flush(ds):
        calls[0] += 1
        if when():
            raise OSError(code, os.strerror(code))
        return orig(ds)

    h5py.Dataset.flush = flush
    try:
        yield calls
    finally:
        h5py.Dataset.flush = orig


def _run_case(url: str, tp, path: Path, special: str = "", at: int | None = None) -> dict:
    """One run; never raises (a traceback is counted), never hangs (counted)."""
    p = load_system("nbut", "nbut-sdof")
    out: dict = {"traceback": None, "hang": False}
    with contextlib.ExitStack() as stack:
        try:
            dev = stack.enter_context(open_device(url))
            c = Controller(dev, p, tp, run_path=path)
            watch = Watch(dev, at)
            c.extra_listeners.append(watch)
            if special in ("enospc", "eio"):
                # the error is injected into h5py's flush in this process, so the log is
                # written here by the writer thread; a real-time run's writer process meets
                # real ENOSPC and EFBIG in tests/test_storage_faults.py instead
                c.log_writer = "thread"
                stack.enter_context(
                    failing_flush(
                        errno.ENOSPC if special == "enospc" else errno.EIO,
                        lambda: watch.rows >= AT,
                    )
                )
            box: dict = {}

            def go():
                try:
                    box["res"] = c.run().as_dict()
                except BaseException:  # counted, the matrix goes on
                    box["tb"] = traceback.format_exc()

            th = threading.Thread(target=go, daemon=True)
            th.start()
            th.join(HANG_S)
            if th.is_alive():
                out["hang"] = True
                c.request_estop("fault matrix: hang")
                th.join(10.0)
            out["traceback"] = box.get("tb")
            out["res"] = box.get("res")
            out["rows"] = watch.rows
            out["injected_row"] = watch.injected_row
            out["bus"] = {
                k: getattr(dev.stats, k) for k in ("lost", "repeated", "corrupted", "late")
            }
        except BaseException:
            out["traceback"] = traceback.format_exc()
    return out


def _run_killed(tp, path: Path, folder: Path) -> dict:
    """``stsi sim`` in its own process over a pty, SIGKILLed mid-run."""
    out: dict = {"traceback": None, "hang": False, "injected_row": None, "bus": {}}
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stsi_hil.cli",
            "sim",
            "--bus",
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
    try:
        line, t_end = "", time.monotonic() + 60
        while time.monotonic() < t_end:
            line = sim.stdout.readline()
            m = re.search(r"(/dev/pts/\d+)", line)
            if m:
                break
        else:
            out["traceback"] = f"stsi sim printed no pty: {line!r}"
            return out
        p = load_system("nbut", "nbut-sdof")
        with open_device(f"serial:{m.group(1)}") as dev:
            c = Controller(dev, p, tp, run_path=path)
            watch = Watch(dev)
            c.extra_listeners.append(watch)
            box: dict = {}

            def kill():
                while watch.rows < AT and "res" not in box:
                    time.sleep(0.001)
                watch.injected_row = watch.rows
                sim.send_signal(signal.SIGKILL)

            threading.Thread(target=kill, daemon=True).start()
            try:
                box["res"] = c.run().as_dict()
            except BaseException:
                out["traceback"] = traceback.format_exc()
            out["res"] = box.get("res")
            out["rows"] = watch.rows
            out["injected_row"] = watch.injected_row
    except BaseException:
        out["traceback"] = traceback.format_exc()
    finally:
        with contextlib.suppress(OSError):
            sim.kill()
        sim.wait(10)
    return out


def own_envelope(path: Path) -> dict:
    rec = read_run(path)
    ch = rec.channels
    run = np.flatnonzero(ch["state"] == RUNNING)
    x = ch["table_displacement"][run]
    mean = float(np.mean(ch["reference"][run]))
    v = np.diff(ch["table_displacement"]) / np.maximum(np.diff(ch["time"]), 1.0 / rec.fs)
    return {
        "mean": mean,
        "excursion": float(np.max(np.abs(x - mean))),
        "velocity": float(np.max(np.abs(v[run[:-1]]))),
    }


def judge(fault: Fault, out: dict, path: Path, own: dict | None) -> dict:
    res = out.get("res") or {}
    row = {
        "fault": fault.name,
        "state": res.get("state"),
        "traceback": out["traceback"] is not None,
        "hang": out["hang"],
    }
    if not path.exists():
        row.update(detected=False, action="no log")
        return row
    rec = read_run(path)
    fs = rec.fs
    k_inj = out.get("injected_row")
    t_inj = None if k_inj is None else k_inj / fs
    if fault.special == "stroke":
        t_inj = 0.0
    if fault.special in ("enospc", "eio"):
        t_inj = None
    events = [
        e
        for e in (res.get("events") or rec.events)
        if e.get("kind") in ("trip", "indicate", "error")
    ]
    trips = [e for e in events if e["kind"] == "trip"]
    if k_inj is None and fault.special not in ("stroke", "enospc", "eio") and trips:
        # the run stopped before the fault came (real time on a loaded machine: the
        # device's watchdog): the fault was never injected, nothing to detect
        row.update(
            detected=None,
            action=f"not reached ({trips[0].get('check')})",
            rows_logged=len(rec),
            rows_run=out.get("rows"),
            complete=rec.complete,
            end_reason=(rec.end_reason or {}).get("check"),
        )
        return row
    after = [e for e in events if t_inj is None or e["time"] >= t_inj - 0.01]
    counted = {k: out["bus"].get(k, 0) for k in fault.counters}
    first = after[0] if after else None
    detected = first is not None or any(counted.values())
    action = "-"
    if first is not None:
        action = first.get("tier") or first["kind"].upper()
        if first.get("check") == "device_state":
            action = "DEVICE STOP"
        elif first.get("check") == "run_log":
            action = "TAPER"
        elif first["kind"] == "error":
            action = "DEVICE LOST"
    elif any(counted.values()):
        action = "counted/retried"
    t_det = None
    if first is not None and t_inj is not None:
        t_det = max(0.0, first["time"] - t_inj)
    row.update(
        detected=detected,
        detect_ms=None if t_det is None else t_det * 1e3,
        action=action,
        check=None if first is None else first.get("check"),
        counters=counted,
        rows_logged=len(rec),
        rows_run=out.get("rows"),
        complete=rec.complete,
        end_reason=(rec.end_reason or {}).get("check"),
        log_error=res.get("log_error"),
    )
    if own is not None and len(rec) > 2:
        x = rec.channels["table_displacement"]
        exc_bound = max(1.1 * own["excursion"], 0.5e-3)
        centre = own["mean"]
        if fault.special == "stroke":
            # its clean run trips too, early in its ramp-in (the brake's prediction): its
            # running excursion is not the test's envelope; the declared stroke about zero is
            exc_bound, centre = STROKE_LIMIT, 0.0
        v_bound = max(1.1 * own["velocity"], 5e-3)
        # the stop begins at the first trip or the device's loss: an indication stops nothing
        stop = next((e for e in after if e["kind"] in ("trip", "error")), None)
        if stop is not None:
            k0 = min(max(int(stop["time"] * fs), 0), len(x) - 2)
            seg = x[k0:]
            t = rec.channels["time"][k0:]
            # Δx/Δt: a real-time loop that overran skips cycles, the rows lie further apart
            v = np.abs(np.diff(seg)) / np.maximum(np.diff(t), 1.0 / fs)
            row.update(
                stop_excursion_mm=float(np.max(np.abs(seg - centre))) * 1e3,
                excursion_ratio=float(np.max(np.abs(seg - centre))) / exc_bound,
                stop_velocity_mm_s=float(np.max(v)) * 1e3 if v.size else 0.0,
                velocity_ratio=(float(np.max(v)) / v_bound) if v.size else 0.0,
            )
        if fault.special == "stroke":
            # the stroke case's clean run trips too (its sine drives the table beyond the
            # stroke): its running excursion ends at its own trip, mid-swing, so the
            # declared stroke (about zero, not the mean) is this test's own envelope too
            row["stroke_ratio"] = float(np.max(np.abs(x))) / STROKE_LIMIT
        # the run from the detection on (to the stop, or to its end): how it tracked
        k0 = int(first["time"] * fs) if first is not None else int((t_inj or 0) * fs)
        k0 = min(max(k0, 0), len(x) - 2)
        k1 = len(x) if stop is None else max(k0 + 1, min(int(stop["time"] * fs), len(x)))
        row["run_excursion_ratio"] = float(np.max(np.abs(x[k0:k1] - centre))) / exc_bound
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--json", type=Path, help="write every case's figures here")
    ap.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="run only the cases of this clock (default: both)",
    )
    ap.add_argument(
        "--fault",
        action="append",
        metavar="TEXT",
        help="run only the faults whose name contains TEXT (repeatable)",
    )
    ap.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="keep every case's run log in DIR (caseN.h5, numbered as printed)",
    )
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    duration = 2.5 if args.quick else 4.0
    plan = []  # (fault, kind, clock)
    for i, f in enumerate(FAULTS):
        if args.quick:
            if f.special == "kill":
                continue
            # the earthquake kind (its record runs far longer) on two faults only
            kind = "earthquake" if f.name in QUICK_EARTHQUAKE else KINDS[i % 3]
            plan.append((f, kind, "lockstep"))
            if f.name in QUICK_RT:
                plan.append((f, "sine", "realtime"))
        else:
            for kind in KINDS:
                for clock in ("lockstep", "realtime"):
                    if f.special == "kill" and clock == "realtime":
                        continue  # stsi sim's own clock is its lockstep default here
                    plan.append((f, kind, clock))
    plan = [
        (f, kind, clock)
        for f, kind, clock in plan
        if (args.clock is None or clock == args.clock)
        and (not args.fault or any(t in f.name for t in args.fault))
    ]
    rows = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            folder = args.keep
        profiles, owns = {}, {}
        for kind in KINDS:
            prof = folder / f"{kind}.toml"
            prof.write_text(_profile_text(kind, rng, duration))
            profiles[kind] = load_test_profile(prof)
        stroke = folder / "stroke.toml"
        stroke.write_text(STROKE_PROFILE)
        profiles["stroke"] = load_test_profile(stroke)
        # the test's own envelope: a clean lockstep run of the profile (deterministic; a
        # real-time run on a loaded machine may stop early), for both clocks
        needed = {"stroke" if f.special == "stroke" else k for f, k, _ in plan}
        for key, tp in profiles.items():
            if key not in needed:
                continue
            path = folder / f"own-{key}.h5"
            out = _run_case(BASE, tp, path)
            ok = (out.get("res") or {}).get("state") in ("COMPLETE", "TRIPPED")
            own = own_envelope(path) if ok and path.exists() else None
            owns[key, "lockstep"] = owns[key, "realtime"] = own
        for n, (f, kind, clock) in enumerate(plan):
            key = "stroke" if f.special == "stroke" else kind
            tp = profiles[key]
            path = folder / f"case{n}.h5"
            url = BASE + f.query + ("&clock=realtime" if clock == "realtime" else "")
            if f.special == "kill":
                out = _run_killed(tp, path, folder)
            else:
                at = AT if f"={AT}" in f.query else None
                out = _run_case(url, tp, path, f.special, at)
            r = judge(f, out, path, owns.get((key, clock)))
            r.update(kind=kind, clock=clock)
            if out["traceback"]:
                r["traceback_text"] = out["traceback"].strip().splitlines()[-1]
            rows.append(r)
            inside = (r.get("excursion_ratio") or 0) <= 1.0
            ran = r.get("run_excursion_ratio")
            print(
                f"#{n:<3d} {f.name:28s} {kind:10s} {clock:8s} detected {_yn(r['detected'])} "
                f"in {_ms(r.get('detect_ms'))} {r.get('action', '-'):15s} "
                f"stop |x−x̄| {r.get('stop_excursion_mm', float('nan')):7.3f} mm "
                f"(ratio {r.get('excursion_ratio', float('nan')):.2f}{'' if inside else ' OUT'}) "
                f"|v| {r.get('stop_velocity_mm_s', float('nan')):7.2f} mm/s "
                f"run {float('nan') if ran is None else ran:.2f} "
                f"rows {r.get('rows_logged')}/{r.get('rows_run')} "
                f"complete={r.get('complete')} {r.get('end_reason') or ''}"
                + (f" |x|/stroke {r['stroke_ratio']:.3f}" if "stroke_ratio" in r else "")
                + (f" TRACEBACK {r['traceback_text']}" if out["traceback"] else "")
                + (" HANG" if out["hang"] else ""),
                flush=True,
            )
    wall = time.monotonic() - t_start
    _summary(rows, wall, args.quick)
    reached = [r for r in rows if r["detected"] is not None]
    n = len(reached)
    det = sum(bool(r["detected"]) for r in reached)
    outside = sum((r.get("excursion_ratio") or 0) > 1.0 for r in rows)
    # runs that went on (no stop) beyond the clean lockstep run's excursion: tracking
    tracking = sum(
        r.get("excursion_ratio") is None and (r.get("run_excursion_ratio") or 0) > 1.0 for r in rows
    )
    tb = sum(r["traceback"] for r in rows)
    hang = sum(r["hang"] for r in rows)
    lost = sum(
        (r.get("rows_run") or 0) - (r.get("rows_logged") or 0) > 0
        and r["fault"] not in ("storage ENOSPC", "storage EIO")
        for r in rows
    )
    # a sensor check that tripped on a case whose fault is not on that channel
    false = sum(
        str(r.get("end_reason") or "").startswith("sensor")
        and not r["fault"].startswith(("stuck", "spike"))
        or (
            r["fault"].startswith(("stuck", "spike"))
            and str(r.get("end_reason") or "").startswith("sensor")
            and _channel_check(r["fault"]) not in ("", r.get("end_reason"))
        )
        for r in rows
    )
    print(f"sensor false alarms: {false}")
    load = os.getloadavg()[0]
    emit(
        [
            Row(
                "fault_matrix",
                f"faults detected ({n} cases reached)",
                "%",
                [100.0 * det / max(n, 1)],
                target=100.0,
                higher_is_better=True,
                quick=args.quick,
                note=f"load {load:.1f}",
            ),
            Row(
                "fault_matrix",
                "stops outside the test's envelope",
                "cases",
                [float(outside)],
                target=0.0,
                quick=args.quick,
            ),
            Row(
                "fault_matrix",
                "runs that went on beyond 1.1 × the clean run (no stop)",
                "cases",
                [float(tracking)],
                quick=args.quick,
            ),
            Row(
                "fault_matrix",
                "stroke stops beyond the declared stroke",
                "cases",
                [float(sum((r.get("stroke_ratio") or 0) > 1.0 for r in rows))],
                target=0.0,
                quick=args.quick,
                note="worst |x|/stroke "
                + f"{max([r['stroke_ratio'] for r in rows if 'stroke_ratio' in r] or [0]):.3f}",
            ),
            Row("fault_matrix", "tracebacks", "cases", [float(tb)], target=0.0, quick=args.quick),
            Row(
                "fault_matrix",
                "sensor false alarms",
                "cases",
                [float(false)],
                target=0.0,
                quick=args.quick,
            ),
            Row("fault_matrix", "hangs", "cases", [float(hang)], target=0.0, quick=args.quick),
            Row(
                "fault_matrix",
                "runs with rows lost (not storage faults)",
                "cases",
                [float(lost)],
                target=0.0,
                quick=args.quick,
            ),
            Row(
                "fault_matrix",
                "cases the run stopped before the fault",
                "cases",
                [float(len(rows) - n)],
                quick=args.quick,
            ),
            Row("fault_matrix", "wall time", "s", [wall], quick=args.quick),
        ]
    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


def _channel_check(fault: str) -> str:
    """The sensor check a stuck/spike fault on a channel must trip ("" when several may:
    the displacement spikes indicate, then taper as intermittent)."""
    ch = fault.split()[-1]
    return {
        "table_acceleration": "sensor_acceleration",
        "load_pressure": "sensor_pressure",
        "spool": "sensor_spool",
    }.get(ch, "")


def _yn(v) -> str:
    return "-" if v is None else ("y" if v else "n")


def _ms(v) -> str:
    return "   -    " if v is None else f"{v:6.1f} ms"


def _summary(rows: list[dict], wall: float, quick: bool) -> None:
    """Per fault: detected, worst time to detect, actions, worst stop, data lost."""
    print(
        f"\n{len(rows)} cases in {wall:.0f} s{' (quick)' if quick else ''}, load {os.getloadavg()[0]:.1f}"
    )
    print(
        f"{'fault':28s}{'cases':>6s}{'det.':>6s}{'max detect':>12s}  {'action':22s}"
        f"{'stops':>6s}{'max exc. ratio':>15s}{'max |v| mm/s':>13s}{'went on, max':>13s}"
        f"{'rows lost':>10s}  end_reason"
    )
    for f in FAULTS:
        rs = [r for r in rows if r["fault"] == f.name]
        if not rs:
            continue
        dt = [r["detect_ms"] for r in rs if r.get("detect_ms") is not None]
        acts = sorted({r.get("action", "-") for r in rs})
        exc = [r["excursion_ratio"] for r in rs if r.get("excursion_ratio") is not None]
        vel = [r["stop_velocity_mm_s"] for r in rs if r.get("stop_velocity_mm_s") is not None]
        went = [
            r["run_excursion_ratio"]
            for r in rs
            if r.get("excursion_ratio") is None and r.get("run_excursion_ratio") is not None
        ]
        lost = [max(0, (r.get("rows_run") or 0) - (r.get("rows_logged") or 0)) for r in rs]
        reasons = sorted({str(r.get("end_reason")) for r in rs})
        print(
            f"{f.name:28s}{len(rs):6d}{sum(bool(r['detected']) for r in rs):6d}"
            f"{(max(dt) if dt else float('nan')):10.1f}ms  {'/'.join(acts):22s}"
            f"{len(exc):6d}{(max(exc) if exc else float('nan')):15.2f}"
            f"{(max(vel) if vel else float('nan')):13.1f}"
            f"{(max(went) if went else float('nan')):13.2f}"
            f"{max(lost):10d}  {'/'.join(reasons)}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
