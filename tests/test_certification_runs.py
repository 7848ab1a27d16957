"""``stsi certify`` end to end on the simulated tables (virtual CAN bus, lockstep).

The three shipped CI profiles run once per module, concurrently (NBUT and EERC must pass,
NBUT with a 50 ms valve must fail); the tests then read their JSON, run logs, report and
exports. Measured indicators are compared with the analytical model (an independent
construction), not with the code's own numbers.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stsi_hil.certification.sequence import load_certification, run_certification
from stsi_hil.indicators import indicators
from stsi_hil.model import frf
from stsi_hil.runlog import read_run
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, run_cli

CASES = {"nbut": 0, "eerc": 0, "nbut-slow-valve": 1}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("certify")
    procs = {}
    for name in CASES:
        procs[name] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "stsi_hil.cli",
                "certify",
                name,
                "--json",
                "--report",
                str(root / f"rep-{name}"),
            ],
            cwd=root,  # report folders are not named like a table: profile names resolve first
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        out[name] = (p.returncode, stdout, stderr, root / f"rep-{name}")
    return out


def _summary(runs, name):
    rc, stdout, stderr, folder = runs[name]
    assert "Traceback" not in stderr, stderr
    return rc, json.loads(stdout), folder


@pytest.mark.parametrize("name", list(CASES))
def test_exit_status_and_verdict(runs, name):
    rc, s, folder = _summary(runs, name)
    assert rc == CASES[name], (s["verdict"], [c for c in s["criteria"] if c["outcome"] != "PASS"])
    assert s["verdict"] == ("PASS" if rc == 0 else "FAIL")
    assert all(st["status"] == "COMPLETE" for st in s["steps"])
    # every step logged its own readable HDF5 run
    files = [folder / st["run_file"] for st in s["steps"]]  # relative to the report folder
    assert len(set(files)) == len(s["steps"])
    for f in files:
        rec = read_run(f)
        assert rec.complete and rec.attrs["table"] == s["table"]
    on_disk = json.loads((folder / "certification.json").read_text())
    assert on_disk["verdict"] == s["verdict"] and on_disk["criteria"] == s["criteria"]


def _model_bandwidth(table, specimen, **over):
    p = load_system(table, specimen, over or None).with_(loop_rate=1000.0)
    f = np.geomspace(0.5, 20, 400)
    return indicators(f, frf(p, f, "table_displacement").response).bandwidth_3db_hz


@pytest.mark.parametrize(
    ("name", "table", "specimen", "over"),
    [
        ("nbut", "nbut", "nbut-sdof", {}),
        ("nbut-slow-valve", "nbut", "nbut-sdof", {"Td": 0.05}),
    ],
)
def test_measured_bandwidth_matches_the_model(runs, name, table, specimen, over):
    _, s, _ = _summary(runs, name)
    bw = next(c for c in s["criteria"] if c["name"] == "bandwidth")
    assert bw["measurands"][0]["value"] == pytest.approx(
        _model_bandwidth(table, specimen, **over), rel=0.1
    )


def test_the_slow_valve_is_caught_by_the_frf_criteria(runs):
    _, s, _ = _summary(runs, "nbut-slow-valve")
    failed = {c["name"] for c in s["criteria"] if c["outcome"] == "FAIL"}
    assert {
        "bandwidth",
        "flatness to 2 Hz",
        "out-of-phase frequency",
        "rigid-mass bandwidth",
    } <= failed
    _, good, _ = _summary(runs, "nbut")
    # same criteria, same steps: only the table differs
    assert [c["name"] for c in good["criteria"]] == [c["name"] for c in s["criteria"]]


def test_report_names_what_was_certified(runs):
    _, s, folder = _summary(runs, "nbut")
    page = (folder / "certification.html").read_text()
    for needle in ("stsi-hil 0.1.0", "nbut-sdof", "sim:nbut?specimen=nbut-sdof", s["started_utc"]):
        assert needle in page
    for st in s["steps"]:
        assert st["run_file"] in page


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(runs, tmp_path):
    _, s, folder = _summary(runs, "nbut")
    html = (folder / "certification.html").resolve()
    args = [
        _chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    dom = subprocess.run(
        [*args, "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=120
    ).stdout
    assert "Verdict: PASS" in dom
    # the verdict table: one row per criterion with its outcome
    table = dom[dom.index('id="criteria"') : dom.index("</table>", dom.index('id="criteria"'))]
    assert table.count("<tr>") == len(s["criteria"]) + 1
    for c in s["criteria"]:
        assert c["name"] in table
    # the plots are embedded (no external files): Bode per FRF step, spectra, replay
    figures = json.loads((folder / "certification.json").read_text())["figures"]
    assert dom.count('src="data:image/png;base64,') == len(figures) >= 4
    shot = tmp_path / "page.png"
    subprocess.run(
        [*args, "--window-size=1000,1400", f"--screenshot={shot}", html.as_uri()],
        capture_output=True,
        timeout=120,
    )
    from matplotlib.image import imread

    img = imread(shot)
    assert img.shape[:2] == (1400, 1000)
    # not a blank page: dark text and coloured verdict pixels are present
    assert (img[..., :3].mean(axis=2) < 0.3).mean() > 0.005


def test_exports_are_readable_by_modal_tools(runs):
    import pyuff

    from stsi_hil.measure import run_frf

    _, s, folder = _summary(runs, "nbut")
    sets = [d for d in pyuff.UFF(str(folder / "frf.uff")).read_sets() if d["type"] == 58]
    frf_steps = [st for st in s["steps"] if (folder / f"frf-{st['name']}.csv").exists()]
    assert len(sets) == 2 * len(frf_steps)
    for st, (h, c) in zip(frf_steps, zip(sets[::2], sets[1::2])):
        assert h["func_type"] == 4 and c["func_type"] == 6
        assert h["data"].dtype == np.complex128
        assert (h["ordinate_len_unit_exp"], h["orddenom_len_unit_exp"]) == (1, 1)
        F = run_frf(read_run(folder / st["run_file"]))  # recomputed from the run log
        assert np.allclose(h["x"], F.frequency_hz)
        assert np.allclose(h["data"], F.response, rtol=1e-6, atol=1e-12)
        assert np.allclose(c["data"], F.coherence, atol=1e-6)
        rows = np.genfromtxt(folder / f"frf-{st['name']}.csv", delimiter=",", skip_header=2)
        assert np.allclose(rows[:, 3] + 1j * rows[:, 4], F.response, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- errors and step failures
STEP_ERR = """
[certification]
name = "step-error"
table = "nbut"
on_error = "{on_error}"

[[step]]
name = "too-big"
test = "nbut-sine-7hz"
[step.signal]
amplitude = {{ value = 500, unit = "mm" }}
duration = {{ value = 2, unit = "s" }}

[[step]]
name = "small"
test = "nbut-sine-7hz"
[step.signal]
frequency = {{ value = 3, unit = "Hz" }}
duration = {{ value = 4, unit = "s" }}

[[criterion]]
name = "thd big"
kind = "thd"
step = "too-big"
maximum = {{ value = 5, unit = "%" }}

[[criterion]]
name = "thd small"
kind = "thd"
step = "small"
maximum = {{ value = 5, unit = "%" }}
"""


@pytest.mark.parametrize("on_error", ["continue", "stop"])
def test_a_step_that_errors_is_recorded(tmp_path, on_error):
    path = tmp_path / "p.toml"
    path.write_text(STEP_ERR.format(on_error=on_error))
    cp = load_certification(path)
    r = run_certification(cp, device_url="sim:nbut", run_dir=tmp_path / "runs")
    big, small = r.steps
    assert big.status == "ERROR" and "stroke" in big.message  # pre-flight refused it
    assert big.run_file is None  # refused before anything was armed or logged
    o = {x.name: x for x in r.outcomes}
    assert o["thd big"].outcome == "NOT RUN" and "ERROR" in o["thd big"].detail
    if on_error == "continue":
        assert small.status == "COMPLETE" and o["thd small"].outcome == "PASS"
    else:
        assert small.status == "NOT RUN" and o["thd small"].outcome == "NOT RUN"
    assert r.verdict == "ERROR" and r.exit_status == 2


def test_step_error_exit_status_2_with_report(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(STEP_ERR.format(on_error="stop"))
    p = run_cli(
        "certify",
        str(path),
        "--device",
        "sim:nbut",
        "--report",
        str(tmp_path / "rep"),
        cwd=tmp_path,
    )
    assert p.returncode == 2, p.stderr
    s = json.loads((tmp_path / "rep" / "certification.json").read_text())
    assert s["verdict"] == "ERROR" and s["steps"][0]["status"] == "ERROR"


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        (
            '[certification]\nname="x"\n[[step]]\nname="a"\ntest="nbut-sine-7hz"\n'
            '[[criterion]]\nname="c"\nkind="bandwdith"\nstep="a"\nminimum=1\n',
            ("kind must be one of", "bandwdith"),
        ),
        (
            '[certification]\nname="x"\n[[step]]\nname="a"\ntest="nbut-sine-7hz"\n'
            '[[criterion]]\nname="c"\nkind="bandwidth_3db"\nstep="b"\nminimum={value=1,unit="Hz"}\n',
            ("step 'b'",),
        ),
        (
            '[certification]\nname="x"\n[[step]]\nname="a"\ntest="nbut-sine-7hz"\n'
            '[[criterion]]\nname="c"\nkind="phase_lag"\nstep="a"\nfrequency={value=2,unit="Hz"}\n'
            'maximum={value=90,unit="Hz"}\n',
            ("'c' maximum", "unit 'Hz'"),
        ),
        (
            '[certification]\nname="x"\n[[step]]\nname="a"\ntest="nbut-sine-7hz"\n'
            '[step.signal]\nfrequency={value=-2,unit="Hz"}\n',
            ("step 'a'", "frequency"),
        ),
        (
            '[certification]\nname="x"\n[[step]]\nname="a"\ntest="no-such-test"\n',
            ("step 'a'", "no-such-test"),
        ),
    ],
)
def test_bad_profile_is_one_line_exit_2(tmp_path, text, needles):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    p = run_cli(
        "certify",
        str(path),
        "--device",
        "sim:nbut",
        "--report",
        str(tmp_path / "rep"),
        cwd=tmp_path,
    )
    assert_one_line_error(p, "bad.toml", *needles)
    assert not (tmp_path / "rep").exists()  # nothing half-written


def test_profile_for_another_table_is_refused(tmp_path):
    p = run_cli("certify", "nbut", "--device", "sim:eerc", cwd=tmp_path)
    assert_one_line_error(p, "nbut.toml", "table 'nbut'", "'eerc'")
    assert not (tmp_path / "runs").exists()


def test_a_tripped_step_fails_the_certification(tmp_path):
    # the simulated supply pressure collapses mid-run: the safety state machine trips, the
    # run log exists, the criteria on the step are NOT RUN and the verdict is FAIL (exit 1)
    text = STEP_ERR.format(on_error="continue")
    text = text[text.index('[[step]]\nname = "small"') :]
    text = '[certification]\nname = "trip"\ntable = "nbut"\n' + text.replace(
        '[[criterion]]\nname = "thd big"\nkind = "thd"\nstep = "too-big"\nmaximum = { value = 5, unit = "%" }\n',
        "",
    )
    path = tmp_path / "trip.toml"
    path.write_text(text)
    p = run_cli(
        "certify", str(path), "--device", "sim:nbut?supply_loss_at=1500", "--json", cwd=tmp_path
    )
    assert p.returncode == 1, p.stderr
    s = json.loads(p.stdout)
    (step,) = s["steps"]
    assert step["status"] == "TRIPPED" and "SUPPLY_PRESSURE" in step["message"]
    assert read_run(tmp_path / step["run_file"]).attrs["final_state"] == "TRIPPED"
    assert [c["outcome"] for c in s["criteria"]] == ["NOT RUN"]


def test_user_rrs_table_is_found_next_to_the_profile(tmp_path):
    (tmp_path / "lab-rrs.csv").write_text("frequency [Hz],psa [g]\n0.5,0.2\n3,0.4\n")
    text = (
        '[certification]\nname="x"\n[[step]]\nname="eq"\ntest="nbut-earthquake"\n'
        '[[criterion]]\nname="rrs"\nkind="spectrum_match"\nstep="eq"\nrrs="{}"\nrule="envelope"\n'
    )
    (tmp_path / "ok.toml").write_text(text.format("lab-rrs.csv"))
    cp = load_certification(tmp_path / "ok.toml")
    assert Path(cp.criteria[0].params["rrs"]) == tmp_path / "lab-rrs.csv"
    (tmp_path / "bad.toml").write_text(text.format("nope.csv"))
    p = run_cli("certify", str(tmp_path / "bad.toml"), "--device", "sim:nbut", cwd=tmp_path)
    assert_one_line_error(p, "bad.toml", "'rrs'", "nope.csv")


# ---------------------------------------------------------------- machine-readable report
@pytest.mark.parametrize("name", list(CASES))
def test_json_validates_against_the_schema(runs, name):
    import jsonschema

    from stsi_hil.certification.report import SCHEMA_PATH

    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    _, _, folder = _summary(runs, name)
    doc = json.loads((folder / "certification.json").read_text())
    jsonschema.Draft202012Validator(schema).validate(doc)
    # every judged measurand has numeric limits, a value, a unit and an uncertainty (or says why not)
    for c in doc["criteria"]:
        for m in c["measurands"]:
            assert isinstance(m["unit"], str) and m["unit"]
            if m["outcome"] in ("PASS", "FAIL") and m["limit"]["min"] is None:
                assert isinstance(m["limit"]["max"], float)
            assert m["uncertainty"] is not None or m["uncertainty_note"]
    # the old free-text limit is no longer valid: the schema bites
    broken = json.loads(json.dumps(doc))
    broken["criteria"][0]["measurands"][0]["limit"]["min"] = "≥ 3.8 Hz"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.Draft202012Validator(schema).validate(broken)


def test_every_frf_and_time_domain_criterion_carries_an_uncertainty(runs):
    _, s, _ = _summary(runs, "nbut")
    for c in s["criteria"]:
        m = c["measurands"][0]
        assert m["uncertainty"] is not None, c["name"]
        lo, hi = m["uncertainty"]["interval_95"]
        assert lo <= m["value"] <= hi and m["uncertainty"]["standard"] > 0, c["name"]
    assert s["simulated"] and s["traceability"]["device"]["simulated"]


def test_delays_are_named_by_what_they_are(runs):
    _, s, _ = _summary(runs, "nbut")
    q = [m["quantity"] for c in s["criteria"] for m in c["measurands"]]
    assert "displacement tracking delay" in q
    assert "acceleration replay delay (removed)" in q
    assert not any(x == "replay delay" for x in q)


def _pdftoppm():
    return shutil.which("pdftoppm")


@pytest.mark.skipif(
    _chromium() is None or _pdftoppm() is None, reason="needs chromium and poppler-utils"
)
@pytest.mark.parametrize("name", ["nbut", "eerc"])
def test_pdf_pages_are_rendered_numbered_and_carry_every_plot(runs, tmp_path, name):
    from matplotlib.image import imread
    from pypdf import PdfReader

    _, _, folder = _summary(runs, name)
    doc = json.loads((folder / "certification.json").read_text())
    pdf = folder / "certification.pdf"
    assert doc["pdf"] == "certification.pdf" and pdf.is_file()
    reader = PdfReader(pdf)
    n = len(reader.pages)
    assert n >= 3
    images = 0
    for i, page in enumerate(reader.pages, start=1):
        text = page.extract_text()
        assert f"Page {i} of {n}" in text, (i, text[-200:])
        assert doc["report_id"] in text
        assert "SIMULATED DEVICE" in text  # the mark on every page
        images += len(page.images)
    assert images == len(doc["figures"]) >= 4  # every plot is in the PDF
    assert f"End of report {doc['report_id']}" in reader.pages[-1].extract_text()
    subprocess.run(
        [_pdftoppm(), "-r", "40", "-png", str(pdf), str(tmp_path / "p")], check=True, timeout=120
    )
    pngs = sorted(tmp_path.glob("p-*.png"))
    assert len(pngs) == n
    for png in pngs:  # not blank: dark text pixels on every page
        img = imread(png)[..., :3].mean(axis=2)
        assert (img < 0.5).mean() > 0.002, png.name
