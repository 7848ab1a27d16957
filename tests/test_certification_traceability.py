"""Traceability, uncertainty, decision rules and sourced RRS of the certification report.

Referees: a first-order propagation of the FRF's random error written here (for the Monte
Carlo bandwidth uncertainty), the valve's EDS file parsed with configparser (for the
identity a CANopen device reports), an IEEE 693-2005 RRS written here from the published
piecewise equations in another form (for the project's), closed forms of the AC156-style
shape, and real files changed by one byte (for the hashes).
"""

from __future__ import annotations

import configparser
import datetime
import math
import re
from pathlib import Path

import numpy as np
import pytest

from stsi_hil.certification import spectra as sp
from stsi_hil.certification import trace
from stsi_hil.certification.criteria import FAIL, PASS, Criterion, Judgement, StepData
from stsi_hil.certification.sequence import load_certification, run_certification
from stsi_hil.errors import ProfileError
from stsi_hil.frf import FRF
from stsi_physics.profiles import load_table

EPS = 0.05  # normalized random error per line of the synthetic FRFs


def lag(fc: float = 5.0, eps: float = EPS, coherence=None, n: int = 160) -> StepData:
    """A first-order lag (−3 dB exactly at fc) with a random error ε on every line."""
    f = np.linspace(0.25, 40, n)
    H = 1 / (1 + 1j * f / fc)
    coh = np.full(f.size, 0.95) if coherence is None else coherence
    return StepData(frf=FRF(f, H, "table_displacement", coh, np.full(f.size, eps), 16, "H1"))


# ---------------------------------------------------------------- uncertainty
def test_bandwidth_uncertainty_matches_first_order_propagation():
    # g(f) = 20·log10|H(f)/H(f0)| + 3.01 dB crosses 0 at the bandwidth; σ_g from the relative
    # errors of |H| at the crossing and at the reference line, σ_f = σ_g / |dg/df|
    d = lag()
    out = Criterion("bw", "bandwidth_3db", "s", 1.0).evaluate(d)
    m = out.measurands[0]
    f = d.frf.frequency_hz
    fb = m.value
    db = 20 * np.log10(np.abs(d.frf.response))
    slope = np.interp(fb, f[1:], np.diff(db) / np.diff(f))
    sigma_g = 20 / math.log(10) * math.sqrt(EPS**2 + EPS**2)
    expected = sigma_g / abs(slope)
    assert m.uncertainty.standard == pytest.approx(expected, rel=0.2)
    lo, hi = m.uncertainty.low, m.uncertainty.high
    assert lo < fb < hi and (hi - lo) == pytest.approx(2 * 1.96 * expected, rel=0.25)


def test_uncertainty_grows_with_the_random_error():
    u = [
        Criterion("bw", "bandwidth_3db", "s", 1.0).evaluate(lag(eps=e)).measurands[0].uncertainty
        for e in (0.01, 0.04)
    ]
    assert u[1].standard == pytest.approx(4 * u[0].standard, rel=0.25)


def test_a_guard_banded_criterion_flips_inside_its_uncertainty():
    d = lag()
    m = Criterion("bw", "bandwidth_3db", "s", 1.0).evaluate(d).measurands[0]
    lo95 = m.uncertainty.low
    between = 0.5 * (lo95 + m.value)  # a limit inside the 95 % interval, below the value
    simple = Criterion("bw", "bandwidth_3db", "s", between).evaluate(d, Judgement("simple"))
    guard = Criterion("bw", "bandwidth_3db", "s", between).evaluate(d, Judgement("guard_band"))
    assert (
        simple.outcome == PASS and simple.conformity == "pass, within the uncertainty of the limit"
    )
    assert simple.within_uncertainty
    assert guard.outcome == FAIL and guard.conformity == "fail: inside the guard band"
    gm = guard.measurands[0]
    assert gm.accept_min == pytest.approx(between + (m.value - lo95))
    # below the interval the guard band passes too; the plain pass is not flagged
    clear = Criterion("bw", "bandwidth_3db", "s", lo95 - 0.05).evaluate(d, Judgement("guard_band"))
    assert clear.outcome == PASS and clear.conformity == "pass"
    # an upper limit: the guard band lowers the acceptance limit
    top = Criterion("bw", "bandwidth_3db", "s", None, m.uncertainty.high - 0.01)
    assert top.evaluate(d, Judgement("simple")).outcome == PASS
    assert top.evaluate(d, Judgement("guard_band")).outcome == FAIL


def test_masked_lines_are_absent_from_the_fitted_criteria():
    d = lag()
    f = d.frf.frequency_hz
    bad = (f > 3.0) & (f < 3.8)  # just below the 5 Hz corner, where they would matter
    coh = np.where(bad, 0.2, 0.95)
    H = d.frf.response.copy()
    H[bad] *= 0.1  # a -20 dB dropout on the masked lines
    corrupted = StepData(frf=FRF(f, H, "table_displacement", coh, d.frf.random_error, 16, "H1"))
    clean = StepData(
        frf=FRF(
            f[~bad],
            d.frf.response[~bad],
            "table_displacement",
            coh[~bad],
            np.full((~bad).sum(), EPS),
            16,
            "H1",
        )
    )
    for kind, kw in [
        ("bandwidth_3db", {}),
        ("out_of_phase", {}),
        ("flatness", {"f_max": 4.5}),
        ("phase_lag", {"frequency": 3.5}),
    ]:
        c = Criterion(kind, kind, "s", 0.0, None, kw)
        a, b = c.evaluate(corrupted), c.evaluate(clean)
        assert a.measured == pytest.approx(b.measured, rel=1e-9), kind
        assert sorted(a.as_dict()["masked_lines_hz"]) == pytest.approx(sorted(f[bad]))
    # the dropout would have shown in the criteria had it not been masked
    unmasked = Criterion("flat", "flatness", "s", 0.0, None, {"f_max": 4.5}).evaluate(
        corrupted, Judgement(coherence_floor=0.0)
    )
    assert unmasked.measured > 15.0


# ---------------------------------------------------------------- traceability
def test_simulated_detection():
    assert trace.simulated("sim:nbut")[0] and trace.simulated("sim-canopen:nbut")[0]
    assert trace.simulated("can:virtual:bench")[0]
    assert "virtual" in trace.simulated("canopen:virtual:x?node=32&eds=v.eds")[1]
    assert not trace.simulated("can:socketcan:can0")[0]
    assert not trace.simulated("serial:/dev/ttyUSB0")[0]


def test_canopen_identity_is_what_the_eds_declares():
    from drivers.registry import open_device

    eds = configparser.ConfigParser()
    eds.read(Path(__file__).parents[1] / "sim_backend" / "stsi_valve.eds")
    with open_device("sim-canopen:nbut") as dev:
        ident = dev.identity
    (node,) = ident["nodes"]
    for sub, key in [(1, "vendor"), (2, "product"), (3, "revision"), (4, "serial")]:
        assert int(node[key], 16) == int(eds[f"1018sub{sub}"]["DefaultValue"], 16), key
    assert int(node["device_type"], 16) & 0xFFFF == 408


SINE = """
[certification]
name = "tiny"
table = "nbut"

[[step]]
name = "sine"
test = "{test}"
[step.signal]
frequency = {{ value = 3, unit = "Hz" }}
duration = {{ value = 2, unit = "s" }}

[[criterion]]
name = "thd"
kind = "thd"
step = "sine"
maximum = {{ value = 5, unit = "%" }}
"""


def _profile(tmp_path: Path, comment: str = "") -> Path:
    src = Path(__file__).parents[1] / "profiles" / "tests" / "nbut-sine-7hz.toml"
    test = tmp_path / "sine.toml"
    test.write_text(src.read_text() + comment)
    path = tmp_path / "tiny.toml"
    path.write_text(SINE.format(test="sine.toml"))
    return path


def test_hashes_change_when_an_input_changes(tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    a.mkdir(), b.mkdir()
    ra = run_certification(
        load_certification(_profile(a)), device_url="sim:nbut", run_dir=a / "runs"
    )
    rb = run_certification(
        load_certification(_profile(b, "\n# one more line\n")),
        device_url="sim:nbut",
        run_dir=b / "runs",
    )
    ha = {f.role: f.sha256 for f in ra.inputs}
    hb = {f.role: f.sha256 for f in rb.inputs}
    assert (
        set(ha)
        == set(hb)
        >= {
            "certification profile",
            "table profile",
            "test profile (sine)",
            "run log (sine)",
            "demand (sine)",
        }
    )
    assert ha["test profile (sine)"] != hb["test profile (sine)"]  # the changed file
    assert ha["table profile"] == hb["table profile"]  # unchanged inputs hash the same
    assert ha["certification profile"] == hb["certification profile"]
    assert ha["demand (sine)"] == hb["demand (sine)"]  # the same demand was generated
    assert ha["run log (sine)"] != hb["run log (sine)"]  # every run is its own
    assert ra.trace["report_id"] != rb.trace["report_id"]
    # each hash is the file's: recompute one independently
    import hashlib

    assert ha["table profile"] == hashlib.sha256(load_table("nbut").path.read_bytes()).hexdigest()
    # the report ID is stable for the same inputs: writing the report twice gives one ID
    from stsi_hil.certification.report import write_report

    j1 = write_report(ra, a / "r1", pdf=False)["json"].read_text()
    j2 = write_report(ra, a / "r2", pdf=False)["json"].read_text()
    assert ra.trace["report_id"] in j1 and ra.trace["report_id"] in j2
    # and paths are relative in the JSON
    assert str(tmp_path) not in j1 and not re.search(r'"/[^"]', j1)  # no absolute path


def test_report_id_is_a_function_of_the_facts():
    facts = {"inputs": [("x", "0" * 64)], "test_date": "2026-01-02"}
    assert trace.report_id("nbut", facts) == trace.report_id("nbut", dict(facts))
    assert trace.report_id("nbut", facts) != trace.report_id(
        "nbut", {**facts, "inputs": [("x", "1" + "0" * 63)]}
    )
    assert trace.report_id("nbut", facts).startswith("STSI-NBUT-20260102-")


def test_simulated_mark_and_lab_fields_for_sim(tmp_path):
    from stsi_hil.certification.report import write_report

    r = run_certification(
        load_certification(_profile(tmp_path)),
        device_url="sim:nbut",
        run_dir=tmp_path / "runs",
        report={"operator": "O. Perator", "approver": "A. Pprover", "laboratory": "Lab X"},
        test_date=datetime.date(2026, 3, 1),
    )
    paths = write_report(r, tmp_path / "rep", pdf=False)
    page = paths["html"].read_text()
    assert "id=simulated" in page and "SIMULATED DEVICE" in page
    assert '@top-right{content:"SIMULATED DEVICE"' in page  # on every printed page
    for needle in ("O. Perator", "A. Pprover", "Lab X", "2026-03-01", r.trace["report_id"]):
        assert needle in page
    s = r.as_dict(tmp_path / "rep")
    assert s["simulated"] and s["traceability"]["device"]["simulated"]
    assert s["traceability"]["device"]["identity"]["protocol"].startswith("stsi-hil wire protocol")
    # transducers are listed but not judged on a simulated device
    assert {t["outcome"] for t in s["traceability"]["transducers"]} == {"NOT JUDGED"}
    assert s["steps"][0]["run_file"] == "../runs/01-sine.h5"  # relative to the report


def test_lapsed_transducer_fails_unless_waived():
    ts = [
        {"id": "A", "channel": "table_acceleration", "calibration_due": datetime.date(2026, 1, 31)},
        {
            "id": "B",
            "channel": "table_displacement",
            "calibration_due": datetime.date(2026, 1, 31),
            "waiver": "QA 12",
        },
        {"id": "C", "channel": "load_pressure", "calibration_due": datetime.date(2026, 2, 1)},
    ]
    st = trace.transducer_status(ts, datetime.date(2026, 2, 1), sim=False)
    assert [(t["status"], t["outcome"]) for t in st] == [
        ("LAPSED", FAIL),
        ("waived", PASS),
        ("in date", PASS),  # due that day: still valid
    ]
    assert {
        t["outcome"] for t in trace.transducer_status(ts, datetime.date(2026, 2, 1), sim=True)
    } == {"NOT JUDGED"}


@pytest.mark.parametrize(
    ("entry", "needles"),
    [
        ('id = "X"\nchannel = "table_acceleration"\n', ("missing required key 'calibration_due'",)),
        (
            'id = "X"\nchannel = "table_acceleration"\ncalibration_due = "2026-01-01"\n',
            ("calibration_due", "unquoted"),
        ),
        ('id = "X"\nchannel = "velocity"\ncalibration_due = 2026-01-01\n', ("channel", "velocity")),
    ],
)
def test_bad_transducer_entry_is_one_line(tmp_path, entry, needles):
    src = Path(__file__).parents[1] / "profiles" / "tables" / "nbut.toml"
    text = src.read_text().split("[[transducer]]")[0] + "[[transducer]]\n" + entry
    p = tmp_path / "t.toml"
    p.write_text(text)
    with pytest.raises(ProfileError) as err:
        load_table(p)
    msg = str(err.value)
    assert "\n" not in msg and "t.toml" in msg and "[[transducer]]" in msg
    for n in needles:
        assert n in msg


def test_duplicate_transducer_id_is_refused(tmp_path):
    src = Path(__file__).parents[1] / "profiles" / "tables" / "nbut.toml"
    p = tmp_path / "t.toml"
    p.write_text(src.read_text().replace('"NBUT-PT-X1"', '"NBUT-ACC-X1"'))
    with pytest.raises(ProfileError, match="NBUT-ACC-X1"):
        load_table(p)


# ---------------------------------------------------------------- sourced RRS
def ieee693_referee(f, level: str, damping: float) -> np.ndarray:
    """IEEE 693-2005 horizontal RRS written from the published table (Moderate = High/2),
    in another form than the project's: a coefficient tuple scaled per level."""
    a1, a2, a3, a4, a5, a6, zpa = (1.144, 1.25, 13.2, 5.28, 0.4, 0.66, 0.5)
    k = {"high": 1.0, "moderate": 0.5}[level]
    b = (3.21 - 0.68 * math.log(100 * damping)) / 2.1156
    out = []
    for x in np.atleast_1d(f):
        if x <= 1.1:
            v = a1 * b * x
        elif x <= 8.0:
            v = a2 * b
        elif x <= 33.0:
            v = (a3 * b - a4) / x - a5 * b + a6
        else:
            v = zpa
        out.append(k * v)
    return np.array(out)


@pytest.mark.parametrize("level", ["high", "moderate"])
@pytest.mark.parametrize("damping", [0.02, 0.05, 0.10])
def test_ieee693_two_implementations_agree(level, damping):
    f = np.geomspace(0.3, 50, 300)
    ours = sp.ieee693_rrs(level=level, damping=damping)(f) / sp.G
    ref = ieee693_referee(f, level, damping)
    # the project's is tabulated on 400 log points and interpolated log-log: corners round
    assert np.max(np.abs(ours / ref - 1)) < 0.01
    # the published anchor values: plateau 1.25 g at 5 %, 1.618 g at 2 %; ZPA independent of ζ
    k = 1.0 if level == "high" else 0.5
    beta = {0.02: 1.2946, 0.05: 1.0, 0.10: 0.7772}[damping]
    assert sp.ieee693_rrs(level=level, damping=damping)(4.0) / sp.G == pytest.approx(
        k * 1.25 * beta, rel=1e-3
    )
    assert sp.ieee693_rrs(level=level, damping=damping)(45.0) / sp.G == pytest.approx(
        k * 0.5, rel=1e-3
    )


def test_ac156_style_shape():
    # A_FLX = S_DS(1 + 2 z/h) capped 1.6 S_DS; 0.1·A_FLX at 0.1 Hz (log-log rise, exponent
    # ln 10 / ln 13); log-log from (8.3, A_FLX) to (33.3, A_RIG)
    r = sp.ac156_rrs(sds=1.0, z_over_h=0.5)
    flx, rig = 1.6, 0.8
    assert r(0.1) / sp.G == pytest.approx(0.1 * flx)
    n1 = math.log(10) / math.log(13)
    assert r(0.5) / sp.G == pytest.approx(flx * (0.5 / 1.3) ** n1, rel=1e-9)
    x = math.sqrt(8.3 * 33.3)  # log midpoint
    assert r(x) / sp.G == pytest.approx(math.sqrt(flx * rig), rel=1e-9)
    assert "not verified" in r.source
