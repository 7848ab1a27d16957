"""``stsi run`` unattended and ``stsi frf`` on its run log, end to end through the CLI."""

import json

import numpy as np
import pytest

from stsi_hil import model
from stsi_hil.datafiles import read_data
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, read_unit_csv, run_cli

URL = "sim:nbut?specimen=nbut-sdof"
MULTISINE = """
[test]
kind = "multisine"
[signal]
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 30, unit = "Hz" }
period = { value = 2, unit = "s" }
periods = 6
rms = { value = 1, unit = "mm" }
[controller]
loop_rate = { value = 1000, unit = "Hz" }
[frf]
method = "multisine"
"""


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    (d / "ms.toml").write_text(MULTISINE)
    out = d / "ms.h5"
    proc = run_cli(
        "run",
        str(d / "ms.toml"),
        "--device",
        URL,
        "--yes",
        "--no-console",
        "--json",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_unattended_run_summary(run_log):
    out, summary = run_log
    assert summary["state"] == "COMPLETE" and summary["trips"] == []
    assert summary["run_file"] == str(out)
    assert summary["samples"] >= 12_000  # 6 periods of 2 s at 1 kHz, plus settling
    assert summary["bus"]["corrupted"] == 0 and summary["bus"]["lost"] == 0


def test_frf_of_the_run_log_against_the_model(run_log, tmp_path):
    out, _ = run_log
    csv_path, png = tmp_path / "f.csv", tmp_path / "f.png"
    proc = run_cli("frf", str(out), "--json", "--csv", str(csv_path), "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["method"] == "multisine" and s["averages"] == 5
    assert set(s["indicators"]) >= {
        "bandwidth_3db_hz",
        "phase_crossover_hz",
        "notch_hz",
        "peak_hz",
        "stable",
    }
    assert s["indicators"]["notch_hz"] == pytest.approx(7.0, abs=0.3)
    assert s["model"]["max_abs_db_where_coherent"] < 0.5
    cols = read_unit_csv(csv_path)
    assert [(k, u) for k, (u, _) in cols.items()] == [
        ("frequency", "Hz"),
        ("magnitude", "1"),
        ("phase", "deg"),
        ("coherence", "1"),
        ("random_error", "1"),
    ]
    f, mag = cols["frequency"][1], cols["magnitude"][1]
    # the project's reader reads it back, with no flags: the same FRF and its system
    (F,) = read_data(csv_path)
    np.testing.assert_allclose(F.frequency_hz, f)
    np.testing.assert_allclose(np.abs(F.response), mag, rtol=1e-8)
    np.testing.assert_allclose(F.coherence, cols["coherence"][1], rtol=1e-8)
    assert F.config.table == "nbut" and F.config.specimen == "nbut-sdof"
    assert F.config.si["loop_rate"] == pytest.approx(1000.0)
    Hm = model.frf(load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0), f).response
    sel = (f >= 1) & (f <= 25)
    assert np.max(np.abs(20 * np.log10(mag[sel] / np.abs(Hm[sel])))) < 0.5
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_frf_refuses_a_file_that_is_not_a_run_log(tmp_path):
    bad = tmp_path / "notes.h5"
    bad.write_text("hello")
    assert_one_line_error(run_cli("frf", str(bad)), str(bad), "not a readable HDF5 run log")


def test_run_needs_yes_when_unattended(tmp_path):
    proc = run_cli(
        "run", "nbut-sine-7hz", "--device", URL, "--no-console", "--out", str(tmp_path / "x.h5")
    )
    assert_one_line_error(proc, "needs --yes")
    assert not (tmp_path / "x.h5").exists()


def test_run_never_overwrites_a_log(tmp_path):
    out = tmp_path / "keep.h5"
    out.write_bytes(b"previous run")
    proc = run_cli(
        "run", "nbut-sine-7hz", "--device", URL, "--yes", "--no-console", "--out", str(out)
    )
    assert_one_line_error(proc, "exists")
    assert out.read_bytes() == b"previous run"


def test_bad_device_url_is_one_line(tmp_path):
    proc = run_cli(
        "run",
        "nbut-sine-7hz",
        "--device",
        "sim:nbut?specimen=nbut-sdof&warp=9",
        "--yes",
        "--no-console",
        "--out",
        str(tmp_path / "x.h5"),
    )
    assert_one_line_error(proc, "warp")
