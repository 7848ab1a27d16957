"""UFF dataset 58: what the reader accepts and refuses, and what the writer writes, against
pyuff and against an independent parser written here from the format description.

The independent parser (:func:`parse_58`) reads the ASCII layout by the fixed columns
the format gives: record 6 ``2(I5,I10),2(1X,10A1,I10,I4)``, record 7 ``3I10,3E13.5``,
records 8-11 ``I10,3I5,2(1X,20A1)``, data ``4E20.12`` (even abscissa) or
``E13.5,2E20.12`` (uneven, complex). It shares no code with the project's reader or pyuff.
The real files are pyuff's samples (tests/data/uff/, sources in SOURCES.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import pyuff

from stsi_hil.datafiles import read_data
from stsi_hil.datafiles.uff58 import read_uff58, run_ids, write_uff58
from stsi_hil.errors import InputDataError
from stsi_hil.frf import FRF
from stsi_hil.measure import run_frf
from stsi_hil.runlog import read_run

from clisupport import REPO, assert_one_line_error, run_cli

DATA = REPO / "tests" / "data" / "uff"
EXAMPLES = REPO / "docs" / "examples"


# ------------------------------------------------------------------ independent parser


def parse_58(path: Path) -> list[dict]:
    """Every ASCII dataset 58 of a file, by the fixed columns of the format description."""
    lines = path.read_text(encoding="utf-8").split("\n")
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() == "-1" and i + 1 < len(lines) and lines[i + 1][:6].strip() == "58":
            h = lines[i + 2 : i + 13]  # records 1-11
            r6, r7 = h[5], h[6]
            d = {
                "ids": [x.rstrip() for x in h[:5]],
                "func_type": int(r6[0:5]),
                "load_case": int(r6[20:30]),
                "rsp": (r6[31:41].strip(), int(r6[41:51]), int(r6[51:55])),
                "ref": (r6[56:66].strip(), int(r6[66:76]), int(r6[76:80])),
                "ord_type": int(r7[0:10]),
                "npts": int(r7[10:20]),
                "even": int(r7[20:30]),
                "x0": float(r7[30:43]),
                "dx": float(r7[43:56]),
            }
            for k, rec in zip(("abscissa", "ordinate", "denominator", "z"), h[7:11]):
                d[k] = {
                    "type": int(rec[0:10]),
                    "exps": (int(rec[10:15]), int(rec[15:20]), int(rec[20:25])),
                    "label": rec[26:46].strip(),
                    "units": rec[47:67].strip(),
                }
            j = i + 13
            body = []
            while lines[j].strip() != "-1":
                body.append(lines[j])
                j += 1
            cplx = d["ord_type"] in (5, 6)
            if d["even"]:
                vals = [float(ln[k : k + 20]) for ln in body for k in range(0, len(ln), 20)]
                x = d["x0"] + d["dx"] * np.arange(d["npts"])
                y = np.array(vals)
                y = y[0::2] + 1j * y[1::2] if cplx else y
            else:
                widths = (13, 20, 20) if cplx else (13, 20, 13, 20)
                vals = []
                for ln in body:
                    pos = 0
                    for w in widths:
                        if pos < len(ln):
                            vals.append(float(ln[pos : pos + w]))
                        pos += w
                step = 3 if cplx else 2
                v = np.array(vals)
                x = v[0::step]
                y = v[1::step] + 1j * v[2::step] if cplx else v[1::step]
            d["x"], d["y"] = x, y
            assert x.size == d["npts"] == y.size, (path, d["npts"], x.size, y.size)
            out.append(d)
            i = j + 1
        else:
            i += 1
    return out


def write_58(path: Path, recs: list[dict]) -> None:
    """Write ASCII datasets 58 by the format description (complex double, uneven x)."""
    with open(path, "w", encoding="utf-8") as fh:
        for r in recs:
            fh.write(f"{-1:6d}\n{58:6d}{'':74s}\n")
            for k in range(5):
                fh.write(f"{r.get('ids', [''] * 5)[k] or 'NONE':<80s}\n")
            fh.write(
                f"{r['func_type']:5d}{0:10d}{0:5d}{r.get('load_case', 0):10d} "
                f"{'NONE':>10s}{r['rsp'][0]:10d}{r['rsp'][1]:4d} "
                f"{'NONE':>10s}{r['ref'][0]:10d}{r['ref'][1]:4d}\n"
            )
            cplx = np.iscomplexobj(r["y"])
            n = len(r["x"])
            fh.write(f"{6 if cplx else 4:10d}{n:10d}{0:10d}{0.0:13.5e}{0.0:13.5e}{0.0:13.5e}\n")
            for typ, exps, units in (
                (18, (0, 0, 0), "Hz"),
                (r["num"], r.get("num_exps", (0, 0, 0)), r.get("num_units", "NONE")),
                (r["den"], r.get("den_exps", (0, 0, 0)), r.get("den_units", "NONE")),
                (0, (0, 0, 0), "NONE"),
            ):
                fh.write(
                    f"{typ:10d}{exps[0]:5d}{exps[1]:5d}{exps[2]:5d} {'NONE':<20s} {units:<20s}\n"
                )
            for x, y in zip(r["x"], r["y"]):
                if cplx:
                    fh.write(f"{x:13.5e}{y.real:20.11e}{y.imag:20.11e}\n")
                else:
                    fh.write(f"{x:13.5e}{y:20.11e}\n")
            fh.write(f"{-1:6d}\n")


def _pair(path, *, num=8, den=8, num_exps=(1, 0, 0), den_exps=(1, 0, 0), coh=0.97, **extra):
    f = np.arange(1, 41) * 0.5
    H = 1 / (1 + 1j * f / 5)
    ids = ["", "", "", "n_averages=10 table=nbut", ""]
    frf = dict(
        func_type=4,
        rsp=(1, 1),
        ref=(1, 1),
        x=f,
        y=H,
        num=num,
        den=den,
        ids=ids,
        num_exps=num_exps,
        den_exps=den_exps,
        **extra,
    )
    c = dict(func_type=6, rsp=(1, 1), ref=(1, 1), x=f, y=np.full(f.size, coh), num=0, den=0)
    write_58(path, [frf, c])
    return f, H


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("seed", range(12))
def test_writer_round_trip_through_pyuff_and_the_independent_parser(tmp_path, seed):
    """Seeded random exports (output, line grid even or not, 1-3 steps): pyuff, the
    independent parser and the project's reader agree with what was written."""
    rng = np.random.default_rng(seed)
    output = ["table_displacement", "table_acceleration", "load_pressure"][seed % 3]
    n = int(rng.integers(5, 60))
    if seed % 2:
        f = np.sort(rng.uniform(0.1, 50.0, n))
    else:
        f = 0.125 * np.arange(1, n + 1)
    scale = {"table_displacement": 1.0, "table_acceleration": 1e3, "load_pressure": 1e8}[output]
    steps = {}
    for k in range(int(rng.integers(1, 4))):
        H = scale * (rng.normal(size=n) + 1j * rng.normal(size=n))
        coh = rng.uniform(0.5, 0.999, n)
        steps[f"step-{k}"] = FRF(f, H, output, coh, None, int(rng.integers(2, 50)), "H1", None)
        steps[f"step-{k}"].kappa = 1.94
    frfs = steps if len(steps) > 1 else next(iter(steps.values()))
    ids = {"table": "nbut", "specimen": "nbut-sdof", "loop_rate": "1000Hz", "Gp": "1.67"}
    path = write_uff58(tmp_path / "x.uff", frfs, ids=ids)
    want_type, want_exps, want_units = {
        "table_displacement": (8, (1, 0, 0), "m"),
        "table_acceleration": (12, (1, 0, 0), "m/s^2"),
        "load_pressure": (15, (-2, 1, 0), "Pa"),
    }[output]
    mine = parse_58(path)
    theirs = [d for d in pyuff.UFF(str(path)).read_sets() if d["type"] == 58]
    ours = read_uff58(path)
    assert len(mine) == len(theirs) == 2 * len(steps) and len(ours) == len(steps)
    for k, (name, F) in enumerate(steps.items()):
        h, c = mine[2 * k], mine[2 * k + 1]
        assert (h["func_type"], c["func_type"]) == (4, 6)
        assert h["ordinate"]["type"] == want_type and h["ordinate"]["exps"] == want_exps
        assert h["ordinate"]["units"] == want_units
        assert h["denominator"] == {
            "type": 8,
            "exps": (1, 0, 0),
            "label": "reference",
            "units": "m",
        }
        assert h["abscissa"]["type"] == 18 and h["abscissa"]["units"] == "Hz"
        assert h["rsp"][1:] == c["rsp"][1:] and h["ref"][1:] == c["ref"][1:]
        assert h["load_case"] == c["load_case"] == (k + 1 if len(steps) > 1 else 0)
        words = " ".join(h["ids"])
        for key, value in {**ids, "output": output, "n_averages": F.n_averages}.items():
            assert f"{key}={value}" in words, (key, words)
        assert ("step=" + name in words) == (len(steps) > 1)
        # frequencies: %13.5e in ASCII, so 6 significant digits (exact on a 0.125 Hz grid)
        np.testing.assert_allclose(h["x"], f, rtol=0 if seed % 2 == 0 else 5e-6)
        np.testing.assert_allclose(h["y"], F.response, rtol=1e-10, atol=1e-10 * scale)
        np.testing.assert_allclose(np.real(c["y"]), F.coherence, rtol=1e-10)
        t = theirs[2 * k]
        assert t["ordinate_spec_data_type"] == want_type
        assert (t["orddenom_spec_data_type"], t["orddenom_len_unit_exp"]) == (8, 1)
        np.testing.assert_allclose(t["data"], F.response, rtol=1e-10, atol=1e-10 * scale)
        o = ours[k]
        assert o.output == output and o.n_averages == F.n_averages
        assert o.config.table == "nbut" and o.config.si["loop_rate"] == 1000.0
        np.testing.assert_allclose(o.response, F.response, rtol=1e-10, atol=1e-10 * scale)
        np.testing.assert_allclose(o.coherence, F.coherence, rtol=1e-10)


def test_a_pyuff_written_file_and_an_independent_one_are_read(tmp_path):
    f = np.linspace(0.5, 20, 40)
    H = 1 / (1 + 1j * f / 5)
    common = dict(
        binary=0,
        id4="n_averages=12 table=eerc",
        rsp_node=3,
        rsp_dir=1,
        ref_node=3,
        ref_dir=1,
        abscissa_spacing=0,
        abscissa_spec_data_type=18,
        orddenom_spec_data_type=8,
        orddenom_len_unit_exp=1,
        x=f,
    )
    sets = [
        pyuff.prepare_58(
            func_type=4,
            ordinate_spec_data_type=12,
            ordinate_len_unit_exp=1,
            data=H * 100,
            **common,
        ),
        pyuff.prepare_58(func_type=6, ordinate_spec_data_type=0, data=np.full(40, 0.9), **common),
    ]
    path = tmp_path / "pyuff.uff"
    pyuff.UFF(str(path)).write_sets(sets, mode="add")
    (d,) = read_uff58(path)
    assert d.output == "table_acceleration" and d.config.table == "eerc"
    np.testing.assert_allclose(d.response, H * 100, rtol=1e-9)
    mine = tmp_path / "mine.uff"
    f2, H2 = _pair(mine)
    (e,) = read_uff58(mine)
    np.testing.assert_allclose(e.frequency_hz, f2)
    np.testing.assert_allclose(e.response, H2, rtol=1e-10)
    assert e.output == "table_displacement" and e.n_averages == 10


def test_the_shipped_example_carries_types_exponents_and_its_configuration():
    (h, c) = parse_58(EXAMPLES / "frf.uff")
    assert h["ordinate"] == {
        "type": 8,
        "exps": (1, 0, 0),
        "label": "table_displacement",
        "units": "m",
    }
    assert h["denominator"]["type"] == 8 and h["denominator"]["exps"] == (1, 0, 0)
    words = " ".join(h["ids"])
    for w in ("table=nbut", "specimen=nbut-sdof", "loop_rate=1000Hz", "Gp=1.67", "window=hann"):
        assert w in words
    (d,) = read_data(EXAMPLES / "frf.uff")
    p = d.config.system()
    assert p.table_name == "nbut" and p.specimen_name == "nbut-sdof" and p.loop_rate == 1000.0


def test_an_export_of_a_run_describes_itself(tmp_path):
    """run_ids of the project's run log, written with the FRF: read back with no flags."""
    rec = read_run(EXAMPLES / "run-log.h5")
    F = run_frf(rec)
    path = write_uff58(tmp_path / "run.uff", {"run": F}, step_ids={"run": run_ids(rec)})
    (d,) = read_uff58(path)
    gains = json.loads(rec.attrs["gains"])
    p = d.config.system()
    assert (p.table_name, p.specimen_name) == ("nbut", "bare")
    assert p.loop_rate == rec.fs == 1000.0
    assert p.Gp == pytest.approx(gains["Gp"]) and p.CF == pytest.approx(gains["CF"])
    assert d.meta["window"] == ("none" if F.estimator == "multisine" else "hann")
    proc = run_cli("calibrate", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["error_after"] is not None


# ------------------------------------------------------------------ what is refused


def test_the_impact_test_file_is_refused_as_force_referenced(tmp_path):
    """pyuff's measurement file: acceleration (12) per excitation force (13)."""
    path = DATA / "measurement_trimmed84_rec1-2.uff"
    assert [d["denominator"]["type"] for d in parse_58(path)] == [13, 13]
    with pytest.raises(InputDataError) as err:
        read_uff58(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: dataset 1 (FRF, response 1:1, reference 1:1):")
    assert "acceleration per excitation force" in msg and "force-referenced" in msg
    # rewritten as receptance (m/N): still force-referenced
    receptance = tmp_path / "receptance.uff"
    f = np.arange(1, 41) * 1.0
    write_58(
        receptance,
        [
            dict(
                func_type=4,
                rsp=(1, 1),
                ref=(1, 1),
                x=f,
                y=f * (1 + 1j),
                num=8,
                den=13,
                num_exps=(1, 0, 0),
                den_exps=(0, 1, 0),
                ids=["", "", "", "n_averages=4", ""],
            ),
            dict(func_type=6, rsp=(1, 1), ref=(1, 1), x=f, y=np.full(40, 0.9), num=0, den=0),
        ],
    )
    assert_one_line_error(
        run_cli("calibrate", str(receptance), "--table", "nbut"),
        "displacement per excitation force",
        "force-referenced",
        "per metre of reference table displacement",
    )


@pytest.mark.parametrize(
    "name,needle",
    [
        (
            "Sample_UFF58_ascii_trimmed180.uff",
            "no FRF record (dataset 58, function type 4): it holds time response",
        ),
        ("sample_dataset58_psd_trimmed40.uff", "it holds power spectral density"),
    ],
)
def test_other_real_uff58_functions_are_named(name, needle):
    assert_one_line_error(run_cli("calibrate", str(DATA / name), "--table", "nbut"), name, needle)


@pytest.mark.parametrize(
    "kwargs,needle",
    [
        (dict(num_exps=(0, 1, 0)), "record 9: unit exponents length 0, force 1"),
        (dict(den_exps=(2, 0, 0)), "record 10: unit exponents length 2"),
        (dict(num_units="mm"), "record 9: units label 'mm' does not fit"),
        (dict(den_units="N"), "record 10: units label 'N' does not fit"),
        (dict(den=0), "record 10 (ordinate denominator) is unknown (type 0)"),
        (dict(num=11, num_exps=(1, 0, 0)), "record 9 (ordinate) is velocity (type 11)"),
        (dict(num=1, num_exps=(0, 0, 0)), "say what it is"),
    ],
)
def test_types_exponents_and_labels_are_checked(tmp_path, kwargs, needle):
    path = tmp_path / "bad.uff"
    _pair(path, **kwargs)
    with pytest.raises(InputDataError) as err:
        read_uff58(path)
    msg = str(err.value)
    assert needle in msg and msg.startswith(f"{path}: dataset 1") and "\n" not in msg


def test_exponents_zero_are_allowed_for_typed_ordinates(tmp_path):
    """The format: exponents matter only for general types or scalar directions."""
    path = tmp_path / "zero.uff"
    f, H = _pair(path, num_exps=(0, 0, 0), den_exps=(0, 0, 0))
    (d,) = read_uff58(path)
    np.testing.assert_allclose(d.response, H, rtol=1e-10)


def test_coherence_goes_with_its_reference_node(tmp_path):
    """Three FRFs (reference nodes 1-3) and three coherences 0.90/0.95/0.99."""
    f = np.arange(1, 21) * 0.5
    recs = []
    for node in (1, 2, 3):
        recs.append(
            dict(
                func_type=4,
                rsp=(1, 1),
                ref=(node, 1),
                x=f,
                y=node * (1 + 0j) * f,
                num=8,
                den=8,
                ids=["", "", "", "n_averages=5", ""],
            )
        )
    for node, coh in ((3, 0.99), (1, 0.90), (2, 0.95)):  # another order on purpose
        recs.append(
            dict(func_type=6, rsp=(1, 1), ref=(node, 1), x=f, y=np.full(f.size, coh), num=0, den=0)
        )
    path = tmp_path / "three.uff"
    write_58(path, recs)
    frfs = read_uff58(path)
    assert [float(d.coherence[0]) for d in frfs] == [0.90, 0.95, 0.99]
    assert [float(d.response[0].real) for d in frfs] == [0.5, 1.0, 1.5]
    # two coherences for one FRF: which one is meant cannot be told
    write_58(path, recs[:1] + recs[4:5] + [dict(recs[4], y=np.full(f.size, 0.5))])
    with pytest.raises(InputDataError, match="datasets 2, 3 are all coherences"):
        read_uff58(path)


def test_units_dataset_scales_to_si(tmp_path):
    """A pressure FRF in an inch-pound file (dataset 164: 39.37 in/m, 0.2248 lbf/N)."""
    path = tmp_path / "inch.uff"
    f, H = _pair(path, num=15, num_exps=(-2, 1, 0), num_units="NONE")
    L, F = 1 / 0.0254, 1 / 4.4482216152605
    units = pyuff.prepare_164(
        units_code=7,
        units_description="IN",
        temp_mode=1,
        length=L,
        force=F,
        temp=1.0,
        temp_offset=0.0,
    )
    body = path.read_text()
    pyuff.UFF(str(path)).write_sets([units], mode="overwrite")
    path.write_text(path.read_text() + body)
    (d,) = read_uff58(path)
    # psi per inch: (lbf / in^2) / in = F/L^3 in file units; SI = file * L^3 / F
    np.testing.assert_allclose(d.response, H * L**3 / F, rtol=1e-9)
