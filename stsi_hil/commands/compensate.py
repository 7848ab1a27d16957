"""``stsi compensate``: pre-amplify a test profile's reference and iterate the drive on a
device until the table reproduces it (time waveform replication)."""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np

from drivers.registry import open_device
from stsi_hil.commands import add_band, add_choice, add_command, add_test_arguments, print_json
from stsi_hil.commands._args import (
    alias,
    frequency,
    input_file,
    integer,
    nonnegative_number,
    number,
    output_file,
    output_folder,
    positive_number,
)
from stsi_hil.commands._output import progress, wrote
from stsi_hil.compensation import (
    QUANTITIES,
    CompensationFilter,
    DriveWarning,
    band_limited,
    device_runner,
    iterate,
    target_acceleration,
)
from stsi_hil.controller import system_for_device
from stsi_hil.datafiles.timehistory import write_time_history_csv
from stsi_hil.errors import InputDataError
from stsi_hil.io import atomic_path
from stsi_hil.measure import run_frf
from stsi_hil.plots import xy_plot
from stsi_hil.runlog import read_run
from stsi_hil.safety import Limits
from stsi_hil.testprofile import load_test_profile

#: built-in settings, when neither a flag nor the profile's [compensation] gives one
DEFAULTS = {
    "quantity": "displacement",
    "weight": 0.5,
    "iterations": 5,
    "alpha": 0.5,
    "gain_limit": 4.0,
    "lambda": 1e-3,
    "f_min": 0.0,
    "f_max": 30.0,
    "target_error": 0.02,
    "crossover": None,
}


def register(sub) -> None:
    p = add_command(sub, "compensate")
    add_test_arguments(p)
    p.add_argument(
        "--quantity",
        choices=QUANTITIES,
        help="what to replicate and stop on (default: the profile's [compensation] "
        "quantity, else displacement)",
    )
    p.add_argument("--weight", type=number(0.0, 1.0), help="both: the acceleration's share (0 … 1)")
    p.add_argument("--iterations", type=integer(0, 1000), help="most drive updates (default 5)")
    gain = p.add_argument(
        "--update-gain",
        dest="alpha",
        type=positive_number(),
        help="drive-iteration gain α (default 0.5)",
    )
    alias(p, gain, "--alpha")
    p.add_argument("--gain-limit", type=number(minimum=1), help="largest |L| (default 4)")
    p.add_argument(
        "--lambda", dest="lam", type=nonnegative_number(), help="regularization λ (default 1e-3)"
    )
    add_band(
        p,
        "lowest frequency of the inverse's band (Hz; default 0)",
        "highest frequency of the inverse's band (Hz; default 30)",
    )
    p.add_argument(
        "--crossover",
        type=frequency(above=0),
        help="acceleration/both: displacement error below, acceleration above (Hz; default "
        "where the sensors' noise floors cross)",
    )
    p.add_argument(
        "--frf-run",
        type=input_file,
        help="run log whose measured FRF is inverted (default: the model's FRF)",
    )
    p.add_argument(
        "--target-error",
        type=nonnegative_number(),
        help="stop at this in-band NRMS error of the quantity (default 0.02)",
    )
    add_choice(
        p,
        "--initial",
        ("inverse", "reference"),
        "first drive: L·target (default) or the target itself",
    )
    p.add_argument(
        "--reidentify",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="re-estimate the FRF from the runs so far after each run (default: on when "
        "acceleration is replicated)",
    )
    p.add_argument(
        "--clip", action="store_true", help="clip over-limit drives (warning) instead of refusing"
    )
    p.add_argument(
        "--out",
        type=output_file(".csv", ".h5", ".hdf5"),
        metavar="FILE",
        help="write the final drive to FILE, .csv or .h5 (default <profile>-drive.csv)",
    )
    p.add_argument(
        "--plots",
        type=output_folder,
        metavar="DIR",
        help="folder for the plots (default <out>-plots)",
    )
    p.add_argument(
        "--runs",
        type=output_folder,
        metavar="DIR",
        help="folder for the run logs (default <out>-runs)",
    )
    p.add_argument("--json", action="store_true", help="print the per-iteration metrics as JSON")
    p.set_defaults(func=cmd_compensate)


def _counted(runner, bar):
    """``runner``, advancing the progress bar one step per run on the device."""

    def run(drive):
        bar.say(f"drive run {int(bar_count[0])}")
        out = runner(drive)
        bar_count[0] += 1
        bar.advance()
        return out

    bar_count = [0]
    return run


def settings(args, profile) -> dict:
    """The iteration's settings: each flag given, else the profile's [compensation] value,
    else :data:`DEFAULTS`; checked (one line naming the flag or key)."""
    flags = {
        "quantity": args.quantity,
        "weight": args.weight,
        "iterations": args.iterations,
        "alpha": args.alpha,
        "gain_limit": args.gain_limit,
        "lambda": args.lam,
        "f_min": args.f_min,
        "f_max": args.f_max,
        "target_error": args.target_error,
        "crossover": args.crossover,
    }
    out = {}
    for k, v in flags.items():
        out[k] = v if v is not None else profile.compensation.get(k, DEFAULTS[k])
    where = lambda k: f"--{k.replace('_', '-')}"  # noqa: E731
    if out["iterations"] < 0:
        raise InputDataError(f"--iterations {out['iterations']}: must be ≥ 0")
    for k, ok, need in (
        ("alpha", out["alpha"] > 0, "must be > 0"),
        ("weight", 0 <= out["weight"] <= 1, "must be 0 … 1"),
        ("gain_limit", out["gain_limit"] >= 1, "must be ≥ 1"),
        ("lambda", out["lambda"] >= 0, "must be ≥ 0"),
        ("target_error", out["target_error"] >= 0, "must be ≥ 0"),
        ("f_min", out["f_min"] >= 0, "must be ≥ 0 Hz"),
        ("f_max", out["f_max"] > out["f_min"], "must be above --f-min"),
        ("crossover", out["crossover"] is None or out["crossover"] > 0, "must be > 0 Hz"),
    ):
        v = out[k]
        if not ok or (v is not None and not math.isfinite(v)):
            flag = {"lambda": "--lambda", "alpha": "--update-gain"}.get(k, where(k))
            raise InputDataError(f"{flag} {v:g}: {need}")
    return out


def _check_args(args) -> None:
    if args.out is not None and args.out.suffix.lower() not in (".csv", ".h5", ".hdf5"):
        raise InputDataError(f"--out {args.out}: the drive file must end in .csv or .h5")


def write_drive(path: Path, drive: np.ndarray, target: np.ndarray, fs: float, meta: dict) -> Path:
    """The drive (and its target) as a CSV with units or an HDF5 file, atomically."""
    t = np.arange(drive.size) / fs
    if path.suffix.lower() == ".csv":
        return write_time_history_csv(
            path,
            {"time": t, "drive": drive, "target": target},
            units={"time": "s", "drive": "m", "target": "m"},
            meta={k: str(v) for k, v in meta.items()},
        )

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as fh:
        for name, data in (("drive", drive), ("target", target)):
            ds = fh.create_dataset(name, data=data)
            ds.attrs["unit"] = "m"
        fh.attrs["fs_hz"] = fs
        for k, v in meta.items():
            fh.attrs[k] = str(v)
    return path


def _plots(folder: Path, target, result, fs: float, name: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(target.size) / fs
    lo, hi = result.band
    out = []
    accel = result.quantity != "displacement"  # draw what is replicated, in its band
    goal = band_limited(target_acceleration(target, fs) if accel else target, fs, result.band)
    scale, unit = (1.0, "m/s²") if accel else (1e3, "mm")
    what = "table acceleration" if accel else "table displacement"
    for h, resp in zip(result.history, result.responses):
        ch = "table_acceleration" if accel else "table_displacement"
        y = band_limited(np.asarray(resp[ch])[: target.size], fs, result.band)
        k = h["iteration"]
        e = h["nrms_acceleration" if accel else "nrms_displacement"]
        out.append(
            xy_plot(
                [
                    ("target", t, goal * scale),
                    (f"response, iteration {k}", t, y * scale),
                    ("error", t, (goal - y) * scale),
                ],
                folder / f"iteration-{k:02d}.png",
                xlabel="time (s)",
                ylabel=f"{what}, {lo:g}–{hi:.3g} Hz ({unit})",
                title=f"{name}: iteration {k}, NRMS error {100 * e:.2f} %",
            )
        )
    it = np.array([h["iteration"] for h in result.history], float)
    out.append(
        xy_plot(
            [
                ("displacement", it, [100 * h["nrms_displacement"] for h in result.history]),
                ("acceleration", it, [100 * h["nrms_acceleration"] for h in result.history]),
            ],
            folder / "nrms.png",
            xlabel="iteration",
            ylabel=f"NRMS error in {lo:g}–{hi:.3g} Hz (%)",
            title=f"{name}: convergence ({result.quantity} replicated)",
        )
    )
    return out


def _drive_metadata(args, tp, filt, result, cfg: dict) -> dict:
    """What the drive file records of how it was computed (profile, device, FRF, band,
    settings, the iteration it is and why the iteration stopped)."""
    lo, hi = result.band
    return {
        "profile": tp.name,
        "device": args.device,
        "frf": filt.source,
        "quantity": result.quantity,
        "band_hz": f"{lo:g}-{hi:.4g}",
        "gain_limit": cfg["gain_limit"],
        "lambda": cfg["lambda"],
        "alpha": cfg["alpha"],
        "iteration": result.best_iteration,
        "stop": result.stop_reason,
    }


def _print_history(result, rows: list[dict], cfg: dict, out: Path, plots: Path) -> None:
    """The iteration history as a table on stdout, with the noise floor and the stop."""
    lo, hi = result.band
    floor = result.noise_floor
    print(
        f"replicating {result.quantity}; NRMS errors in {lo:g}–{hi:.3g} Hz (where |H| is "
        f"within the gain limit {cfg['gain_limit']:g})"
        + (
            f"; update: displacement below {result.crossover_hz:.3g} Hz, acceleration above"
            if result.crossover_hz
            else ""
        )
    )
    print("iter  NRMS disp  NRMS acc  peak err (mm)  delay (ms)  saturated (s)")
    for r in rows:
        print(
            f"{r['iteration']:4d}  {100 * r['nrms_displacement']:8.2f}%  "
            f"{100 * r['nrms_acceleration']:7.2f}%  {1e3 * r['peak_error']:13.3f}  "
            f"{1e3 * r['delay_s']:10.1f}  {r['saturation_s']:13.3f}"
        )
    if floor:
        print(
            f"sensor noise floor in the band: displacement {100 * floor['displacement']:.2f}"
            f" %, acceleration {100 * floor['acceleration']:.2f} % (read above "
            f"{floor['from_hz']:g} Hz)"
        )
    print(
        f"stopped: {result.stop_reason} ({result.stop_detail}); drive of iteration "
        f"{result.best_iteration} written to {out}; plots in {plots}"
    )


def cmd_compensate(args) -> int:
    _check_args(args)
    tp = load_test_profile(args.profile)
    cfg = settings(args, tp)
    fs = tp.loop_rate()
    p = system_for_device(args.device, args.table, args.specimen, args.overrides)
    p = p.with_(loop_rate=fs, Gp=tp.gains(p).Gp)
    target = tp.reference(fs).displacement
    options = dict(
        band=(cfg["f_min"], cfg["f_max"]), gain_limit=cfg["gain_limit"], lam=cfg["lambda"]
    )
    if args.frf_run is not None:
        filt = CompensationFilter.from_measured(run_frf(read_run(args.frf_run)), **options)
    else:
        filt = CompensationFilter.from_model(p, fs=fs, **options)
    out = args.out or Path(f"{tp.name}-drive.csv")
    plots = args.plots or out.with_name(out.stem + "-plots")
    runs = args.runs or out.with_name(out.stem + "-runs")
    limits = Limits.for_table(p, **tp.limits)
    old_runs = set(runs.glob("*.h5"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DriveWarning)
        with (
            open_device(args.device) as dev,
            progress(args, f"compensating {tp.name}", total=cfg["iterations"] + 1) as bar,
        ):
            result = iterate(
                target,
                filt,
                _counted(device_runner(dev, p, tp, run_dir=runs), bar),
                params=p,
                fs=fs,
                iterations=cfg["iterations"],
                alpha=cfg["alpha"],
                initial=args.initial,
                target_error=cfg["target_error"],
                limits=limits,
                clip=args.clip,
                reidentify=args.reidentify,
                quantity=cfg["quantity"],
                weight=cfg["weight"],
                crossover_hz=cfg["crossover"],
            )
    for w in caught:
        print(f"{args.prog}: warning: {w.message}", file=sys.stderr)
    write_drive(
        out,
        result.drive,
        target,
        fs,
        _drive_metadata(args, tp, filt, result, cfg),
    )
    written = _plots(plots, target, result, fs, tp.name)
    wrote(out, *written, *sorted(set(runs.glob("*.h5")) - old_runs))
    keys = (
        "iteration",
        "error",
        "nrms_displacement",
        "nrms_acceleration",
        "nrms_displacement_full",
        "nrms_acceleration_full",
        "peak_error",
        "delay_s",
        "saturation_s",
        "spectrum_ratio",
        "peak_drive",
    )
    rows = [{k: h[k] for k in keys} for h in result.history]
    if args.json:
        print_json(rows)
    else:
        _print_history(result, rows, cfg, out, plots)
    return 1 if result.stop_reason in ("diverging", "limits") else 0
