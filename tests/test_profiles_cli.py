"""Profiles and the ``stsi model`` command line, including every bad-input case."""

import csv
import json

import numpy as np
import pytest

from stsi_hil import model
from stsi_hil.datafiles import csvtable
from stsi_physics.profiles import load_system

from clisupport import REPO, assert_one_line_error, read_unit_csv, run_cli

NBUT = (REPO / "profiles" / "tables" / "nbut.toml").read_text()


def _write(tmp_path, text, name="lab.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_lab_table_from_a_path(tmp_path):
    path = _write(tmp_path, NBUT.replace("Gp = { value = 1.67", "Gp = { value = 2.5"))
    p = load_system(path)
    assert p.Gp == 2.5
    assert p.Mt == load_system("nbut").Mt


def test_eerc_foundation_variant_extends_eerc():
    a, b = load_system("eerc"), load_system("eerc-foundation")
    assert b.Mt == pytest.approx(0.305 * 175126.835, rel=1e-6)
    assert (a.Ka, a.Cl, a.Kv, a.Gp) == (b.Ka, b.Cl, b.Kv, b.Gp)


BAD = [
    (
        "missing key",
        lambda t: t.replace('Ka = { value = 1, unit = "in^3/ksi" }\n', ""),
        ["missing required key 'Ka'"],
    ),
    (
        "unknown key",
        lambda t: t.replace("[parameters]\n", '[parameters]\nKb = { value = 1, unit = "1" }\n'),
        ["unknown key 'Kb'"],
    ),
    (
        "wrong unit",
        lambda t: t.replace('unit = "in^3/ksi"', 'unit = "kip/in"'),
        ["Ka", "expected a compressibility"],
    ),
    (
        "unknown unit",
        lambda t: t.replace('unit = "in^3/ksi"', 'unit = "furlong"'),
        ["Ka", "unknown unit symbol"],
    ),
    (
        "zero mass",
        lambda t: t.replace("Mt = { value = 0.0885", "Mt = { value = 0"),
        ["Mt", "must be positive"],
    ),
    (
        "negative mass",
        lambda t: t.replace("Mt = { value = 0.0885", "Mt = { value = -0.0885"),
        ["Mt", "must be positive"],
    ),
    ("NaN", lambda t: t.replace("Cl = { value = 7,", "Cl = { value = nan,"), ["Cl", "finite"]),
    (
        "no unit",
        lambda t: t.replace('A = { value = 10, unit = "in^2" }', "A = { value = 10 }"),
        ["A", "no unit"],
    ),
    (
        "bare number",
        lambda t: t.replace('A = { value = 10, unit = "in^2" }', "A = 10"),
        ["A", "expected"],
    ),
    ("not TOML", lambda t: t + "\n[[[oops\n", ["not valid TOML"]),
]


@pytest.mark.parametrize("case, edit, needles", BAD, ids=[b[0] for b in BAD])
def test_bad_table_profile_is_one_line_exit_2_and_writes_nothing(tmp_path, case, edit, needles):
    path = _write(tmp_path, edit(NBUT))
    plot = tmp_path / "plot.png"
    proc = run_cli(
        "model", "frf", "--table", str(path), "--plot", str(plot), "--csv", str(tmp_path / "x.csv")
    )
    assert_one_line_error(proc, str(path), *needles)
    assert not plot.exists() and not (tmp_path / "x.csv").exists()


def test_bad_specimen_negative_stiffness(tmp_path):
    text = (
        (REPO / "profiles" / "specimens" / "nbut-sdof.toml")
        .read_text()
        .replace("value = 71.96", "value = -71.96")
    )
    path = _write(tmp_path, text, "spec.toml")
    assert_one_line_error(
        run_cli("model", "frf", "--table", "nbut", "--specimen", str(path)), "Kst", "negative"
    )


def test_mdof_matrix_must_be_positive_definite(tmp_path):
    text = (
        (REPO / "profiles" / "specimens" / "nbut-2dof.toml")
        .read_text()
        .replace("[[3250, 0], [0, 3250]]", "[[3250, 0], [0, -3250]]")
    )
    path = _write(tmp_path, text, "mdof.toml")
    assert_one_line_error(
        run_cli("model", "frf", "--table", "nbut", "--specimen", str(path)),
        "M must be positive definite",
    )


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--set", "Kz=3"], ["unknown parameter 'Kz'"]),
        (["--set", "Ka=abc"], ["Ka=abc", "not a number"]),
        (["--set", "Ka"], ["expected NAME=VALUE"]),
        (["--set", "Mt=-1"], ["Mt", "positive"]),
        (["--set", "Ka=nan"], ["finite"]),
        (["--fmin", "10", "--fmax", "1"], ["--fmin"]),
        (["--output", "torque"], ["--output", "torque"]),
    ],
)
def test_bad_flags_are_one_line(args, needles):
    assert_one_line_error(run_cli("model", "frf", "--table", "nbut", *args), *needles)


def test_unknown_profile_name():
    assert_one_line_error(
        run_cli("model", "frf", "--table", "nbutt"), "unknown table profile 'nbutt'"
    )


def test_set_uses_the_declared_unit():
    # Ka is declared in in³/ksi in nbut.toml: --set Ka=0.5 means 0.5 in³/ksi
    a = load_system("nbut", overrides=["Ka=0.5"])
    assert a.Ka == pytest.approx(0.5 * load_system("nbut").Ka)
    b = load_system("nbut", "nbut-sdof", overrides=["Mst=0.0744"])
    assert b.Ms[0, 0] == pytest.approx(2 * load_system("nbut", "nbut-sdof").Ms[0, 0])


def test_frf_json_csv_and_plot(tmp_path):
    out_csv, out_png = tmp_path / "h.csv", tmp_path / "h.png"
    proc = run_cli(
        "model",
        "frf",
        "--table",
        "nbut",
        "--specimen",
        "nbut-sdof",
        "--json",
        "--csv",
        str(out_csv),
        "--plot",
        str(out_png),
        "--set",
        "Gp=2",
    )
    assert proc.returncode == 0, proc.stderr
    ind = json.loads(proc.stdout)["indicators"]
    assert set(ind) >= {
        "bandwidth_3db_hz",
        "phase_crossover_hz",
        "oil_column_hz",
        "peak_hz",
        "peak_mag",
        "notch_hz",
        "notch_mag",
        "stable",
    }
    assert ind["notch_hz"] == pytest.approx(7.0, abs=0.05)
    assert ind["stable"] is True
    cols = read_unit_csv(out_csv)
    assert {k: u for k, (u, _) in cols.items()} == {
        "frequency": "Hz",
        "magnitude": "1",
        "phase": "deg",
    }
    f, mag = cols["frequency"][1], cols["magnitude"][1]
    p = load_system("nbut", "nbut-sdof", ["Gp=2"])
    np.testing.assert_allclose(mag, model.frf(p, f).magnitude, rtol=1e-6)
    # the project's own reader takes the table's header and metadata back
    meta, _sets, (hline, cells), _rows, _num = csvtable.split_csv(
        out_csv.read_text().splitlines(), str(out_csv)
    )
    assert csvtable.parse_header(str(out_csv), hline, cells)[1] == ("magnitude", "1")
    assert meta["table"] == "nbut" and meta["specimen"] == "nbut-sdof"
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out_png.stat().st_size > 10_000


def test_sweep_writes_bode_ratio_and_csv(tmp_path):
    proc = run_cli(
        "model",
        "sweep",
        "--study",
        "nbut-mass-7hz",
        "--out",
        str(tmp_path),
        "--points",
        "12",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    files = json.loads(proc.stdout)["nbut-mass-7hz"]
    with open(files["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12
    notch = [float(r["notch_ratio"]) for r in rows]
    # heavier structure, deeper notch (thesis §5.3): the notch ratio falls with mass
    assert notch[-1] < notch[0]
    for key in ("bode", "ratio"):
        assert open(files[key], "rb").read(4) == b"\x89PNG"


def test_unknown_study():
    assert_one_line_error(run_cli("model", "sweep", "--study", "nope"), "unknown study 'nope'")
