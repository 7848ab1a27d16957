"""One run-log layout: what ``stsi run``, ``stsi simulate`` (HDF5 and CSV), compensation
runs and certification steps write, ``stsi frf`` and ``stsi calibrate`` read.

Each writer's file goes through both readers as a user calls them (the CLI). Referees that
share no code with the readers: ``h5py`` and the ``csv`` module read the same files raw,
and the analytical model (``stsi_hil.model``, frequency domain) checks the FRF that
``stsi frf`` measures on the time-domain plant's histories.
"""

from __future__ import annotations

import csv
import json
import shutil

import h5py
import numpy as np
import pytest

from stsi_hil import model
from stsi_hil.certification.sequence import load_certification, run_certification
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, run_cli

# a loaded CI machine can stall the loop for over a second: not what these tests are about
URL = "sim:nbut?specimen=nbut-sdof&clock=lockstep&lockstep_timeout=30"
SHORT = """
[test]
kind = "multisine"
[signal]
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 30, unit = "Hz" }
period = { value = 2, unit = "s" }
periods = 4
rms = { value = 1, unit = "mm" }
[controller]
loop_rate = { value = 1000, unit = "Hz" }
[frf]
method = "multisine"
"""
CERT = """
[certification]
name = "layout"
table = "nbut"

[[step]]
name = "short"
test = "{test}"

[[criterion]]
name = "thd short"
kind = "thd"
step = "short"
maximum = {{ value = 100, unit = "%" }}
"""


def _until_complete(attempt, tries: int = 3):
    """Run ``attempt()`` again when the shared machine starved the loop (a feedback-timeout
    trip: 5 cycles without feedback); any other failure fails at once."""
    for _ in range(tries):
        proc = attempt()
        if proc.returncode == 0 or "feedback_timeout" not in proc.stdout + proc.stderr:
            break
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """One file per writer: name -> path."""
    d = tmp_path_factory.mktemp("layout")
    prof = d / "short.toml"
    prof.write_text(SHORT)
    files = {}
    out = d / "run.h5"

    def run():
        out.unlink(missing_ok=True)  # a starved attempt's log: runs never overwrite
        return run_cli(
            "run", str(prof), "--device", URL, "--yes", "--no-console", "--out", str(out)
        )

    _until_complete(run)
    files["stsi run"] = out
    for suffix in ("h5", "csv"):
        out = d / f"simulate.{suffix}"
        proc = run_cli(
            "simulate",
            "--table",
            "nbut",
            "--specimen",
            "nbut-sdof",
            "--input",
            "multisine:0.5-30Hz:2s:1mm:periods=6",
            "--out",
            str(out),
        )
        assert proc.returncode == 0, proc.stderr
        files[f"stsi simulate .{suffix}"] = out
    runs = d / "compensate-runs"
    gentle = d / "gentle.toml"  # the inverse drive stays inside the velocity limit
    gentle.write_text(
        SHORT.replace("30, unit", "12, unit").replace("rms = { value = 1,", "rms = { value = 0.5,")
    )

    def compensate():
        shutil.rmtree(runs, ignore_errors=True)
        (d / "drive.csv").unlink(missing_ok=True)
        return run_cli(
            "compensate",
            str(gentle),
            "--device",
            URL,
            "--iterations",
            "1",
            "--out",
            str(d / "drive.csv"),
            "--runs",
            str(runs),
        )

    _until_complete(compensate)
    files["compensation run"] = sorted(runs.glob("*.h5"))[-1]
    cert = d / "cert.toml"
    cert.write_text(CERT.format(test=prof.as_posix()))
    for k in range(3):  # as _until_complete: a starved loop trips on feedback timeout
        r = run_certification(load_certification(cert), device_url=URL, run_dir=d / f"cert-{k}")
        if r.steps[0].status == "COMPLETE" or "feedback_timeout" not in r.steps[0].message:
            break
    assert r.steps[0].status == "COMPLETE", r.steps[0].message
    files["certification step"] = r.steps[0].run_file
    return files


WRITERS = [
    "stsi run",
    "stsi simulate .h5",
    "stsi simulate .csv",
    "compensation run",
    "certification step",
]


def _raw(path) -> dict[str, np.ndarray]:
    """The file's channels in SI by a reader that shares no code with the project's."""
    if str(path).endswith(".csv"):
        with open(path, newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
        head, data = rows[0], np.array(rows[1:], dtype=float)
        assert all(h.endswith("]") and " [" in h for h in head), head  # name [unit]
        return {h.split(" [")[0]: data[:, j] for j, h in enumerate(head)}
    with h5py.File(path, "r") as f:
        ds = f["cycles/data"]
        names = json.loads(ds.attrs["channels"])
        units = dict(zip(names, json.loads(ds.attrs["units"])))
        assert units["table_displacement"] == "m" and units["time"] == "s"
        return {n: ds[:, j] for j, n in enumerate(names)}


@pytest.mark.parametrize("writer", WRITERS)
def test_frf_reads_every_writer(written, writer, tmp_path):
    path = written[writer]
    table = tmp_path / "frf.csv"
    # 0.5 Hz: a Welch segment (the compensation run) spans one 2 s period of its drive
    proc = run_cli("frf", str(path), "--json", "--csv", str(table), "--resolution", "0.5")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["table"] == "nbut" and s["specimen"] == "nbut-sdof"
    if s["method"] == "multisine":  # Welch (a compensation drive) has lines out of band
        # the 6.5 t / 7 Hz specimen's notch, as the frequency-domain model has it
        assert s["indicators"]["notch_hz"] == pytest.approx(7.0, abs=0.5)
    cols = _raw(table)  # 'name [unit]' columns after '# key: value' lines
    f, mag, coh = cols["frequency"], cols["magnitude"], cols["coherence"]
    Hm = model.frf(load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0), f).response
    err = cols["random_error"]
    band = (f >= 1) & (f <= 10) & (coh > 0.95)  # inside every writer's excitation band
    assert band.sum() >= 5
    d_db = np.abs(20 * np.log10(mag[band] / np.abs(Hm[band])))
    # 0.5 dB, or 4 standard deviations of the line's own random error (a short Welch)
    assert np.all(d_db < np.maximum(0.5, 4 * 8.686 * err[band])), (f[band], d_db, err[band])


@pytest.mark.parametrize("writer", WRITERS)
def test_calibrate_reads_every_writer(written, writer):
    path = written[writer]
    proc = run_cli("calibrate", str(path), "--json", "--max-effects", "0")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["error_before"] <= d["error_profile"] * (1 + 1e-9)
    # the files name their table, specimen and gains: the nominal model fits them
    tol = 1e-3 if "simulate" in writer else 0.1  # the device adds sensor noise
    for name, par in d["parameters"].items():
        off = abs(par["value"] - par["nominal"])
        assert off <= max(tol * abs(par["nominal"]), 3 * par["std"]), (name, par)


def test_simulate_hdf5_and_csv_hold_the_same_histories(written):
    h5 = _raw(written["stsi simulate .h5"])
    tab = _raw(written["stsi simulate .csv"])
    assert set(h5) == set(tab) >= {"time", "reference", "table_displacement", "saturated"}
    for name, v in h5.items():
        np.testing.assert_allclose(tab[name], v, rtol=1e-8, atol=1e-15, err_msg=name)


@pytest.mark.parametrize("writer", ["stsi run", "compensation run", "certification step"])
def test_controller_runs_share_the_layout(written, writer):
    ch = _raw(written[writer])
    assert list(ch) == [
        "time",
        "reference",
        "command",
        "table_displacement",
        "table_acceleration",
        "load_pressure",
        "spool",
        "state",
    ]
    assert np.all(np.diff(ch["time"]) > 0)


def test_frf_refuses_the_old_csv_header_in_one_line(tmp_path):
    """The header simulate wrote before (``time (s)``) is a one-line error naming the
    file and the column, exit 2."""
    bad = tmp_path / "old.csv"
    t = np.arange(100) / 1000
    bad.write_text(
        "time (s),reference (m),table_displacement (m)\n"
        + "\n".join(f"{x},{np.sin(x)},{np.sin(x)}" for x in t)
        + "\n"
    )
    proc = run_cli("frf", str(bad), "--json")
    assert_one_line_error(proc, str(bad), "time")
    assert proc.stdout == ""
