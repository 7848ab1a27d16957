"""``stsi simulate`` end to end: real HDF5/CSV/PNG files, the summary against the written
histories, and one-line errors with nothing half-written."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from stsi_hil import cli


def assert_one_line_error(proc, *needles: str) -> None:
    """Exit status 2, exactly one line on stderr naming what is wrong, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _run(capsys, *args):
    code = cli.main(["simulate", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sweep_to_hdf5_with_summary(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code, stdout, _ = _run(
        capsys,
        "--table",
        "nbut",
        "--specimen",
        "nbut-sdof",
        "--input",
        "sweep:0.5-20Hz:20s:2mm",
        "--out",
        str(out),
        "--json",
    )
    assert code == 0
    s = json.loads(stdout)
    with h5py.File(out, "r") as f:  # the run-log layout of stsi run (stsi_hil.runlog)
        ds = f["cycles/data"]
        names = json.loads(ds.attrs["channels"])
        col = {n: ds[:, j] for j, n in enumerate(names)}
        assert dict(zip(names, json.loads(ds.attrs["units"])))["table_displacement"] == "m"
        t = col["time"]
        x = col["table_displacement"]
        r = col["reference"]
        rel = col["specimen_relative"]
        ground = col["specimen_relative_fixed_base"]
        sat = col["saturated"]
        assert json.loads(f.attrs["summary"])["peaks"] == s["peaks"]
        assert f.attrs["complete"] and f.attrs["loop_rate_hz"] == 1000.0
    assert t.size == 20_000 and t[1] - t[0] == pytest.approx(1e-3)
    assert s["peaks"]["table_displacement_m"] == pytest.approx(np.max(np.abs(x)))
    assert s["peaks"]["reference_displacement_m"] == pytest.approx(2e-3, rel=1e-3)
    assert s["tracking_error"]["rms_m"] == pytest.approx(np.sqrt(np.mean((r - x) ** 2)))
    sr = s["specimen_response"]
    assert sr["peak_relative_on_table_m"] == pytest.approx(np.max(np.abs(rel)))
    assert sr["peak_relative_on_rigid_ground_m"] == pytest.approx(np.max(np.abs(ground)))
    # the thesis' NBUT finding: the 7 Hz structure responds far less on the table
    assert sr["ratio_table_to_ground"] < 0.2
    assert s["valve_saturation"]["time_s"] == 0 and not sat.any()


def test_valve_saturation_time_is_reported(tmp_path, capsys):
    out = tmp_path / "run.csv"
    code, stdout, _ = _run(
        capsys,
        "--table",
        "eerc",
        "--input",
        "sine:2Hz:4s:60mm",
        "--effects",
        "valve",
        "--out",
        str(out),
        "--json",
    )
    assert code == 0
    s = json.loads(stdout)
    lines = out.read_text().splitlines()
    h = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))  # after # key: value
    header = lines[h].split(",")
    assert header[0] == "time [s]" and "saturated [1]" in header  # name [unit]
    data = np.loadtxt(out, delimiter=",", skiprows=h + 1)
    sat = data[:, header.index("saturated [1]")]
    assert s["valve_saturation"]["time_s"] == pytest.approx(np.count_nonzero(sat) * 1e-3)
    assert s["valve_saturation"]["time_s"] > 0.1
    assert s["peaks"]["spool"] == pytest.approx(1.0, abs=1e-3)
    # velocity stays under the no-load limit rated_flow/A
    assert s["peaks"]["table_velocity_m_s"] <= s["limits"]["no_load_velocity_m_s"]


def test_record_file_input_plot_and_effect_override(tmp_path, capsys):
    plot = tmp_path / "run.png"
    args = ["--table", "eerc", "--input", "example-nga", "--pga", "0.1g", "--json"]
    code, stdout, _ = _run(capsys, *args, "--plot", str(plot))
    assert code == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    base = json.loads(stdout)
    assert base["record_pga_m_s2"] == pytest.approx(0.1 * 9.80665)
    code, stdout, _ = _run(capsys, *args, "--set", "coulomb_force=50kN", "--set", "Gp=1.5")
    fric = json.loads(stdout)
    assert fric["effects"]["coulomb_force"] == pytest.approx(5e4)
    assert fric["tracking_error"]["rms_m"] > base["tracking_error"]["rms_m"]


def test_human_summary(capsys):
    code, stdout, _ = _run(capsys, "--table", "nbut", "--input", "sine:5Hz:2s:1mm")
    assert code == 0
    assert "valve saturation time" in stdout and "table displacement" in stdout


def test_malformed_record_is_one_line_exit_2(tmp_path, cli):
    bad = tmp_path / "bad.AT2"
    bad.write_text(
        "PEER NGA STRONG MOTION DATABASE RECORD\nx\nACCELERATION TIME SERIES IN UNITS OF G\n"
        "NPTS=      5, DT=   .0050 SEC\n  .1E-01  .2E-01\n"
    )
    out = tmp_path / "run.h5"
    proc = cli("simulate", "--table", "nbut", "--input", str(bad), "--out", str(out))
    assert_one_line_error(proc, str(bad), "NPTS=5")
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--input", "sinus:7Hz:1s:1mm"], "unknown signal kind"),
        (["--input", "sine:7Hz:1s:1mm", "--out", "x.txt"], "unknown extension"),
        (["--input", "sine:7Hz:1s:1mm", "--set", "coulomb_force=lots"], "coulomb_force"),
        (["--input", "sine:7Hz:1s:1mm", "--set", "flow_law=maybe"], "on or off"),
        (["--input", "sine:7Hz:1s:1mm", "--set", "Gq=2"], "unknown parameter"),
        (["--input", "sine:7Hz:1s:1mm", "--scale", "nan"], "--scale"),
        (
            ["--input", "sine:7Hz:1s:1mm", "--set", "valve_fn=1000", "--internal-rate", "2000"],
            "internal_rate",
        ),
        (["--input", "sine:7Hz:1s:1mm", "--pga", "0.3g"], "--pga applies to earthquake records"),
        (["--input", "nope/missing.csv"], "no such record file"),
    ],
)
def test_bad_arguments(tmp_path, capsys, args, needle):
    code, _, err = _run(capsys, "--table", "nbut", *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "x.txt").exists()


def test_text_record_needs_units(tmp_path, cli):
    rec = tmp_path / "r.txt"
    rec.write_text("\n".join(f"{0.01 * i:.2f} {np.sin(i / 5):.4f}" for i in range(300)) + "\n")
    proc = cli("simulate", "--table", "nbut", "--input", str(rec))
    assert_one_line_error(proc, str(rec), "no units")
    proc = cli(
        "simulate", "--table", "nbut", "--input", str(rec), "--record-units", "s,m/s^2", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["record_pga_m_s2"] == pytest.approx(1.0, abs=1e-3)
