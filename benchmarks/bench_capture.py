"""Benchmark: turning a bus capture of a run into a run log (``stsi import``).

1. A run of the main job's profile (nbut-random-frf: band-limited random, 128 s at 1 kHz)
   on the simulated NBUT table with the SDOF specimen, once on the own protocol and once
   on a simulated CiA 408 valve (CANopen), each recorded by python-can's own BLF, ASC and
   candump writers behind a ``can.Notifier`` on the ``virtual`` bus. Quick: a 16 s run.
2. Import speed: each capture imported (read, checked, decoded, the reference rebuilt and
   every command replayed through the controller's law, the HDF5 run log written), in
   frames of the capture per second; baseline, measured in the same run: python-can's
   reader alone iterating the same file (what reading the format costs by itself).
3. Agreement with the controller's own run log of the same run: the FRF (reference ->
   displacement, the profile's Welch settings), max |H_capture - H_log| / |H_log| over the
   lines; the command, max |difference| in wire increments (the log keeps the value
   before the wire's rounding: at most 0.5).

Run: python benchmarks/bench_capture.py [--repeat R] [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import can
import numpy as np
from _report import Row, add_quick, emit

from drivers import open_device
from drivers.canopen_device import CanopenDevice
from stsi_hil.capture import bus_setup, import_capture, read_capture
from stsi_hil.controller import Controller
from stsi_hil.measure import run_frf
from stsi_hil.runlog import read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

TABLE, SPECIMEN = "nbut", "nbut-sdof"
#: the simulated devices' watchdogs wide: on a machine shared with other work the loop
#: may stall for seconds, and the import, not the loop, is measured here
URLS = {
    "own protocol": f"sim:{TABLE}?specimen={SPECIMEN}&lockstep_timeout=60&transport=can",
    "CANopen": f"sim-canopen:{TABLE}?specimen={SPECIMEN}&sync_timeout=60",
}
FORMATS = ("blf", "asc", "log")
#: the wire's command increment of each protocol (the simulated valve's 100 % = 16384)
STEP = {"own protocol": 1e-6, "CANopen": 1 / 16384}


def record(folder: Path, url: str, profile_path: Path) -> tuple[Path, dict[str, Path], float]:
    """Run the profile on ``url`` while python-can's writers record the bus; the run log,
    the captures and the run's wall time."""
    tp = load_test_profile(profile_path)
    caps = {ext: folder / f"run.{ext}" for ext in FORMATS}
    t0 = time.perf_counter()
    with open_device(url) as dev:
        channel = dev.channel if isinstance(dev, CanopenDevice) else dev.link.channel
        bus = can.Bus(interface="virtual", channel=channel)
        notifier = can.Notifier(bus, [can.Logger(str(p)) for p in caps.values()])
        try:
            res = Controller(
                dev, load_system(TABLE, SPECIMEN), tp, run_path=folder / "run.h5"
            ).run()
        finally:
            while not bus.queue.empty():
                time.sleep(0.01)
            time.sleep(0.1)
            notifier.stop()
            bus.shutdown()
    if res.state != "COMPLETE":
        raise SystemExit(f"the recorded run ended {res.state}: {res.trips} {res.errors}")
    return folder / "run.h5", caps, time.perf_counter() - t0


def read_only(path: Path) -> int:
    """python-can's reader alone: every message of the file, nothing done with it."""
    n = 0
    with can.LogReader(path) as reader:
        for _ in reader:
            n += 1
    return n


def agreement(log: Path, imported: Path, step: float) -> tuple[float, float, int]:
    a, b = read_run(log), read_run(imported)
    ha, hb = run_frf(a).response, run_frf(b).response
    dh = float(np.max(np.abs(hb - ha) / np.abs(ha)))
    du = float(np.max(np.abs(b.channels["command"] - a.channels["command"])) / step)
    return dh, du, len(b) - len(a)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="imports of each capture")
    add_quick(ap)
    args = ap.parse_args(argv)
    repeat = 1 if args.quick else args.repeat
    params = load_system(TABLE, SPECIMEN)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        profile = tmp / "profile.toml"
        text = load_test_profile("nbut-random-frf").text
        if args.quick:
            text = text.replace("value = 128, unit", "value = 16, unit")
        profile.write_text(text)
        seconds = load_test_profile(profile).signal["duration"]
        for proto, url in URLS.items():
            folder = tmp / proto.replace(" ", "-")
            folder.mkdir()
            log, caps, wall = record(folder, url, profile)
            print(f"{proto}: {seconds:g} s run recorded in {wall:.1f} s wall time")
            for ext, path in caps.items():
                imp_rates, read_rates = [], []
                for k in range(repeat):
                    t = time.perf_counter()
                    n = read_only(path)
                    read_rates.append(n / (time.perf_counter() - t))
                    out = folder / f"imported-{ext}-{k}.h5"
                    t = time.perf_counter()
                    cap = read_capture(path)
                    import_capture(
                        cap, out, params, load_test_profile(profile), bus_setup(url, cap)
                    )
                    imp_rates.append(len(cap) / (time.perf_counter() - t))
                dh, du, drows = agreement(log, out, STEP[proto])
                print(
                    f"  {ext}: {path.stat().st_size / 1e6:.1f} MB, {n} frames; FRF max "
                    f"|dH|/|H| {dh:.2e}; command max |du| {du:.3f} increments; rows "
                    f"{'equal' if drows == 0 else f'{drows:+d}'}"
                )
                rows.append(
                    Row(
                        bench="bench_capture",
                        name=f"import {proto} {ext}, {seconds:g} s run ({n:,} frames)",
                        unit="frames/s",
                        measured=imp_rates,
                        higher_is_better=True,
                        baseline=read_rates,
                        baseline_name="python-can reader alone",
                        note="read + check + decode + reference rebuilt + every command "
                        "replayed + HDF5 written",
                        quick=args.quick,
                    )
                )
                rows.append(
                    Row(
                        bench="bench_capture",
                        name=f"FRF capture vs run log, {proto} {ext}: max |dH|/|H|",
                        unit="1",
                        measured=[dh],
                        note=f"command max |du| {du:.3f} wire increments",
                        quick=args.quick,
                    )
                )
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
