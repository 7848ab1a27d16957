"""The record readers over a corpus of real record layouts (tests/data/records/, sources in
its SOURCES.md), against what each file states and against independent parses.

Referees, none of them the reader's own output:

* what the file states, transcribed here by hand from its header: the sample count (NPTS,
  NDATA, SMC integer 17, the COSMOS data line), the sample interval, the units;
* a hand parse of each file by the fixed columns of its documented Fortran format
  (``5E15.7``, ``8F10.5``, ``5E14.7``, K-NET's ``8I9``, one value a line), on lines split
  at the line end the file is known to use;
* peaks the header states for the whole record (a part's peak cannot exceed them).

Cut copies keep their whole record's count: they are refused with the one-line count
error, and read from a copy whose count field alone is set to the kept count.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from stsi_hil.errors import InputDataError
from stsi_hil.records import read_at2, read_record, record_format
from stsi_physics.constants import STANDARD_GRAVITY as G

from clisupport import REPO, assert_one_line_error, run_cli

DATA = REPO / "tests" / "data" / "records"
CM = 0.01  # m per cm


@dataclass(frozen=True)
class Layout:
    """What one file states, and how to parse it by hand."""

    name: str
    format: str
    eol: bytes  # the line end the whole file uses
    first_data_line: int  # 1-based
    width: int  # Fortran field width; 0 = blank-separated
    stated_count: int  # the whole record's, as the header says
    kept: int  # values in this copy
    count_text: tuple[str, str] | None  # (as in the file, the kept count in the same columns)
    count_line: int  # the line the count error must name
    dt: float  # s, as stated
    si: float  # SI per file unit
    stated_peak: float | None = None  # |peak| of the whole record, in the file's unit
    last_data_line: int | None = None  # before a trailer


LAYOUTS = [
    Layout(
        "IELC180.AT2",
        "PEER AT2",
        b"\n",
        5,
        15,
        4000,
        905,
        ("NPTS=  4000", "NPTS=   905"),
        4,
        0.01,
        G,
    ),
    Layout(
        "ARL360.at2",
        "PEER AT2",
        b"\r\r\n",
        5,
        15,
        2000,
        1000,
        ("NPTS=  2000", "NPTS=  1000"),
        4,
        0.02,
        G,
    ),
    Layout(
        "HAD-NS.AT2",
        "PEER AT2",
        b"\n",
        5,
        15,
        12000,
        690,
        ("NPTS=  12000", "NPTS=    690"),
        4,
        0.005,
        G,
    ),
    Layout("elCentro_Peknold.AT2", "PEER AT2", b"\n", 5, 10, 1559, 1559, None, 4, 0.02, G),
    Layout(
        "el_centro_multiline.AT2", "PEER AT2", b"\n", 8, 10, 1559, 1559, None, 7, 0.02, G, None, 202
    ),
    Layout(
        "RSN8883_14383980_13849360.AT2",
        "PEER AT2",
        b"\n",
        5,
        15,
        16396,
        690,
        ("NPTS=  16396", "NPTS=    690"),
        4,
        0.005,
        G,
    ),
    Layout(
        "Oak_2_50_5_FN.AT2",
        "PEER AT2",
        b"\r\n",
        8,
        0,
        7997,
        1000,
        ("7997 0.0050 NPTS", "1000 0.0050 NPTS"),
        7,
        0.005,
        G,
    ),
    Layout(
        "A-CAT180.AT2.smc",
        "USGS SMC (unknown)",
        b"\n",
        37,
        14,
        1646,
        150,
        ("      1646", "       150"),
        14,
        1 / 50.0,
        CM,
        58.01,
    ),
    Layout(
        "Cosmos12TimeSeriesTest.v1",
        "COSMOS V2",
        b"\n",
        47,
        10,
        7000,
        400,
        ("   7000  acceleration pts", "    400  acceleration pts"),
        46,
        0.010,
        CM,
        161.962,
    ),
    Layout(
        "AOM0011801241951.NS", "K-NET ASCII", b"\n", 18, 9, 10200, 240, None, 0, 0.01, CM, 4.954
    ),
    Layout(
        "20101114230825_3104_ap_RawAcc_E.asc",
        "ESM ASCII",
        b"\n",
        65,
        0,
        5600,
        200,
        ("NDATA: 5600", "NDATA: 0200"),
        30,
        0.01,
        CM,
        1.632,
    ),
]
IDS = [lay.name for lay in LAYOUTS]


def _lines(lay: Layout) -> list[bytes]:
    raw = (DATA / lay.name).read_bytes()
    # the file uses its one line end throughout (a CR CR LF file has no lone LF, ...)
    assert raw.count(b"\n") == raw.count(lay.eol), lay.name
    lines = raw.split(lay.eol)
    return lines[:-1] if lines[-1] == b"" else lines


def hand_parse(lay: Layout) -> np.ndarray:
    """The file's values by the fixed columns of its format (blank-separated when width 0)."""
    lines = _lines(lay)
    stop = lay.last_data_line or len(lines)
    out: list[float] = []
    for raw in lines[lay.first_data_line - 1 : stop]:
        text = raw.decode("ascii").rstrip()
        if lay.width == 0:
            out += [float(t) for t in text.split()]
        else:
            out += [float(text[j : j + lay.width]) for j in range(0, len(text), lay.width)]
    values = np.array(out)
    if lay.format == "K-NET ASCII":
        # counts x 3920/6182761 gal (the header's Scale Factor), offset: the record's mean
        values = (values - values.mean()) * 3920.0 / 6182761.0
    return values


def _readable_copy(lay: Layout, tmp_path: Path) -> Path:
    """The file itself if whole, else a copy with only its count field set to the kept count."""
    if lay.count_text is None:
        return DATA / lay.name
    raw = (DATA / lay.name).read_bytes()
    old, new = (t.encode() for t in lay.count_text)
    assert len(old) == len(new) and raw.count(old) == 1
    copy = tmp_path / lay.name
    copy.write_bytes(raw.replace(old, new))
    return copy


def test_corpus_is_the_documented_one():
    sources = (DATA / "SOURCES.md").read_text()
    files = sorted(p.name for p in DATA.iterdir() if p.suffix != ".md")  # SOURCES*.md
    assert set(IDS) <= set(files), set(IDS) - set(files)
    for name in IDS:
        assert f"`{name}`" in sources, name
    peknold = (DATA / "elCentro_Peknold.AT2").read_bytes()
    assert (
        hashlib.sha256(peknold).hexdigest()
        == "e096f0458ae7565ac8e9fac80eda018e4715a357ea4c14504ce1cfa6556c53a6"
    )


@pytest.mark.parametrize("lay", LAYOUTS, ids=IDS)
def test_reader_against_the_file_and_a_hand_parse(lay, tmp_path):
    path = _readable_copy(lay, tmp_path)
    assert record_format(path).split(" (")[0] == lay.format.split(" (")[0].replace(" V2", "")
    rec = read_record(path)
    expected = hand_parse(lay)
    assert expected.size == lay.kept
    assert rec.values.size == lay.kept
    assert rec.dt == pytest.approx(lay.dt, rel=1e-12)
    assert rec.quantity == "acceleration"
    assert rec.meta["format"] == lay.format
    np.testing.assert_allclose(rec.values, expected * lay.si, rtol=1e-12, atol=1e-15)
    if lay.stated_peak is not None:  # a part of the record cannot exceed the whole's peak
        assert rec.peak <= lay.stated_peak * lay.si * (1 + 1e-9)


@pytest.mark.parametrize("lay", [lay for lay in LAYOUTS if lay.count_text], ids=lambda x: x.name)
def test_a_cut_copy_is_refused_with_the_count_line(lay):
    with pytest.raises(InputDataError) as err:
        read_record(DATA / lay.name)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{DATA / lay.name}: line {lay.count_line}:")
    assert str(lay.stated_count) in msg and str(lay.kept) in msg


def test_peknold_peak_and_both_el_centro_copies_agree():
    a = read_record(DATA / "elCentro_Peknold.AT2")
    b = read_record(DATA / "el_centro_multiline.AT2")
    np.testing.assert_array_equal(a.values, b.values)
    hand = hand_parse(LAYOUTS[IDS.index("elCentro_Peknold.AT2")])
    assert int(np.argmax(np.abs(a.values))) == int(np.argmax(np.abs(hand))) == 101  # t = 2.02 s
    assert a.pga == pytest.approx(0.31882 * G, rel=1e-12)
    assert a.name.startswith("Data for El Centro 1940 North South")


def test_cr_cr_lf_line_numbers_are_physical_lines(tmp_path):
    """A broken value in data line 10 of ARL360 (CR CR LF) is named at line 14."""
    lines = (DATA / "ARL360.at2").read_bytes().split(b"\r\r\n")
    lines[13] = lines[13].replace(b".", b"x", 1)
    bad = tmp_path / "ARL360.at2"
    bad.write_bytes(b"\r\r\n".join(lines))
    with pytest.raises(InputDataError, match=r"ARL360\.at2: line 14: not a number: 'x"):
        read_record(bad)


def test_k_net_scale_and_offset_by_hand():
    rec = read_record(DATA / "AOM0011801241951.NS")
    counts = np.array([13186, 13190, 13196, 13187, 13185, 13194, 13191, 13185])
    first_line = (DATA / "AOM0011801241951.NS").read_text().splitlines()[17]
    assert [int(t) for t in first_line.split()] == counts.tolist()
    text = (DATA / "AOM0011801241951.NS").read_text().splitlines()[17:]
    every = np.array([int(t) for ln in text for t in ln.split()])
    gal = (counts - every.mean()) * 3920 / 6182761
    np.testing.assert_allclose(rec.values[:8], gal * CM, rtol=1e-12)
    assert rec.meta["stated"]["max_acc_gal"] == 4.954


def _three_columns(tmp_path) -> Path:
    """time (s), FN (g), FP (g) from the whole El Centro record."""
    fn = read_record(DATA / "elCentro_Peknold.AT2").values / G
    path = tmp_path / "el-centro-fn-fp.txt"
    rows = [f"{0.02 * i:.2f}\t{v:.5f}\t{-0.5 * v:.6f}" for i, v in enumerate(fn)]
    path.write_text("time (s)\tFN (g)\tFP (g)\n" + "\n".join(rows) + "\n")
    return path


def test_three_column_record_needs_and_takes_a_column(tmp_path):
    path = _three_columns(tmp_path)
    with pytest.raises(InputDataError) as err:
        read_record(path)
    assert "2 value columns (2 FN [g], 3 FP [g])" in str(err.value)
    assert "--record-column" in str(err.value)
    fn = read_record(path, column="FN")
    fp = read_record(path, column=3)
    assert fn.dt == pytest.approx(0.02) and fn.values.size == 1559
    np.testing.assert_allclose(fp.values, -0.5 * fn.values, rtol=1e-5, atol=1e-7)
    with pytest.raises(InputDataError, match="--record-column 1: not a value column"):
        read_record(path, column=1)
    with pytest.raises(InputDataError, match="--record-column EW: no column of that name"):
        read_record(path, column="EW")
    # no titles: the units and the time column come from --record-units
    bare = tmp_path / "bare.dat"
    bare.write_text("\n".join(path.read_text().splitlines()[1:]) + "\n")
    rec = read_record(bare, units="s,g,g", column=2)
    np.testing.assert_allclose(rec.values, fn.values, rtol=1e-12)


def test_declared_units_and_dt_win_for_any_suffix(tmp_path):
    peknold = DATA / "elCentro_Peknold.AT2"
    g = read_record(peknold)
    cm = read_record(peknold, units="cm/s^2", dt=0.01)
    np.testing.assert_allclose(cm.values, g.values / G * CM, rtol=1e-12)
    assert cm.dt == 0.01 and cm.meta["overrides"] == {
        "unit": "file g, declared cm/s^2",
        "dt": "file 0.02 s, declared 0.01 s",
    }
    assert read_at2(peknold, dt=0.005).dt == 0.005
    # a text table named .AT2 is a table once its units and dt are declared
    table = tmp_path / "values.AT2"
    table.write_text("0.1\n0.2\n-0.3\n")
    with pytest.raises(InputDataError, match="no 'NPTS= n, DT= dt' line"):
        read_record(table)
    rec = read_record(table, units="g", dt=0.01)
    assert rec.dt == 0.01 and rec.values[2] == pytest.approx(-0.3 * G)
    # and for the other layouts
    esm = _readable_copy(LAYOUTS[IDS.index("20101114230825_3104_ap_RawAcc_E.asc")], tmp_path)
    assert read_record(esm, dt=0.02).dt == 0.02


def test_cosmos_channels_and_choice(tmp_path):
    one = _readable_copy(LAYOUTS[IDS.index("Cosmos12TimeSeriesTest.v1")], tmp_path).read_text()
    two = tmp_path / "two.v2"
    two.write_text(one + one.replace("340 deg", "250 deg"))
    with pytest.raises(InputDataError, match="2 acceleration channels: choose one"):
        read_record(two)
    a, b = read_record(two, column=1), read_record(two, column=2)
    np.testing.assert_array_equal(a.values, b.values)
    with pytest.raises(InputDataError, match="--record-column 3: the file has 2 data blocks"):
        read_record(two, column=3)


@pytest.mark.parametrize(
    "edit,needle",
    [
        (lambda t: t.replace("units=cm/sec2(04)", "units=furlong(04)"), "unit 'furlong'"),
        (lambda t: t.replace("    .00014    .00000", "    .000x4    .00000", 1), "not a number"),
        (lambda t: t.replace(" 100 Real-header", " 101 Real-header"), "says 101 real values"),
        (lambda t: t.replace("Corrected acceleration", "Response spectra      "), "V3 spectrum"),
    ],
)
def test_cosmos_bad_input_names_the_line(tmp_path, edit, needle):
    text = _readable_copy(LAYOUTS[IDS.index("Cosmos12TimeSeriesTest.v1")], tmp_path).read_text()
    bad = tmp_path / "bad.v1"
    bad.write_text(edit(text))
    with pytest.raises(InputDataError) as err:
        read_record(bad)
    msg = str(err.value)
    assert needle in msg and msg.startswith(f"{bad}: ") and "\n" not in msg


@pytest.mark.parametrize(
    "name,edit,needle",
    [
        ("20101114230825_3104_ap_RawAcc_E.asc", ("UNITS: cm/s^2", "UNITS: furlong"), "furlong"),
        (
            "20101114230825_3104_ap_RawAcc_E.asc",
            ("DATA_TYPE: Acceleration", "DATA_TYPE: Jerk"),
            "line 50: DATA_TYPE",
        ),
        ("AOM0011801241951.NS", ("3920(gal)/6182761", "3920/6182761"), "line 14: Scale Factor"),
        ("A-CAT180.AT2.smc", ("0 UNKNOWN", "5 UNKNOWN"), "line 1: SMC data type 5"),
        ("IELC180.AT2", ("UNITS OF G", "UNITS OF Q"), "line 3: cannot tell the units"),
    ],
)
def test_other_layouts_bad_input_names_file_and_line(tmp_path, name, edit, needle):
    lay = LAYOUTS[IDS.index(name)]
    text = _readable_copy(lay, tmp_path).read_bytes()
    bad = tmp_path / f"bad-{name}"
    bad.write_bytes(text.replace(edit[0].encode(), edit[1].encode()))
    with pytest.raises(InputDataError) as err:
        read_record(bad)
    assert needle in str(err.value) and str(bad) in str(err.value)


def test_cli_reads_the_real_layouts_and_refuses_in_one_line(tmp_path):
    """The issue's real-file failures through ``stsi simulate``: the CR CR LF Arleta record
    and the three-column record read; a cut copy and a missing column choice exit 2 with
    one line naming the file and what is wrong."""
    arl = _readable_copy(LAYOUTS[IDS.index("ARL360.at2")], tmp_path)
    ok = run_cli("simulate", "--table", "nbut", "--input", str(arl), "--pga", "0.05g", "--json")
    assert ok.returncode in (0, 1), ok.stderr  # 1: a physics limit flagged (exit status)
    summary = json.loads(ok.stdout)
    assert summary["record"]["format"] == "PEER AT2" and summary["record"]["dt_s"] == 0.02
    assert_one_line_error(
        run_cli("simulate", "--table", "nbut", "--input", str(DATA / "ARL360.at2")),
        "ARL360.at2: line 4: header says NPTS=2000 but the file holds 1000 values",
    )
    three = _three_columns(tmp_path)
    assert_one_line_error(
        run_cli("simulate", "--table", "nbut", "--input", str(three)),
        "el-centro-fn-fp.txt",
        "choose one with --record-column",
    )
    picked = run_cli(
        "simulate",
        "--table",
        "nbut",
        "--input",
        str(three),
        "--record-column",
        "FP",
        "--pga",
        "0.05g",
        "--json",
    )
    assert picked.returncode in (0, 1), picked.stderr
    assert json.loads(picked.stdout)["record_pga_m_s2"] == pytest.approx(0.05 * G)
