"""``stsi calibrate`` end to end on the shipped example files."""

from __future__ import annotations

import json

import pytest

from clisupport import REPO, assert_one_line_error

EX = REPO / "docs" / "examples"
KEYS = {
    "effect",
    "effect_parameters",
    "parameters",
    "error_before",
    "error_after",
    "nrmse_time_before",
    "nrmse_time_after",
    "noise_floor",
    "candidates",
}


@pytest.fixture(scope="module")
def time_history_result(tmp_path_factory):
    from clisupport import run_cli

    out = tmp_path_factory.mktemp("cal")
    proc = run_cli(
        "calibrate",
        str(EX / "time-history.csv"),
        "--json",
        "--plot",
        str(out / "o.png"),
        "--report",
        str(out / "rep"),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), out


def test_json_has_the_documented_keys_and_finds_the_delay(time_history_result):
    d, _ = time_history_result
    assert KEYS <= set(d)
    # the example's plant ran a 4 ms transport delay the eerc profile does not declare
    assert d["effect"] == "transport_delay"
    assert d["effect_parameters"]["tau"]["value"] == pytest.approx(0.004, rel=0.1)
    assert d["error_after"] < d["error_before"]
    assert d["nrmse_time_after"] < d["nrmse_time_before"] / 2
    assert set(d["parameters"]) == {"Ka", "Cl", "Gp", "Td", "Ct"}
    for e in d["parameters"].values():
        assert {"value", "unit", "std", "identifiable", "flags"} <= set(e)
    names = [c["name"] for c in d["candidates"]]
    assert names[:3] == ["transport_delay", "valve_dynamics", "flow_nonlinearity"]
    assert {"name", "error", "score"} <= set(d["candidates"][0])
    assert sum(c["status"] == "named" for c in d["candidates"]) == 1


def test_plot_and_report_are_written(time_history_result):
    _, out = time_history_result
    assert (out / "o.png").stat().st_size > 10_000
    rep = out / "rep"
    for name in (
        "report.md",
        "calibration.json",
        "residual.csv",
        "bode.png",
        "residual.png",
        "time.png",
    ):
        assert (rep / name).is_file(), name
    assert "transport_delay" in (rep / "report.md").read_text()
    assert json.loads((rep / "calibration.json").read_text())["effect"] == "transport_delay"
    assert not list(rep.glob(".*"))  # no temporary files left behind


def _main(capsys, *args):
    from stsi_hil.cli import main

    rc = main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_frf_table_without_an_effect_returns_null(capsys):
    rc, out, err = _main(capsys, "calibrate", str(EX / "frf-table.csv"), "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["effect"] is None and d["effect_parameters"] == {}
    assert d["error_after"] == d["error_before"]
    assert d["nrmse_time_before"] is None  # no time history given


def test_human_readable_summary(capsys):
    rc, out, err = _main(
        capsys,
        "calibrate",
        str(EX / "frf-table-complex.csv"),
        "--candidates",
        "transport_delay,sensor_filter",
    )
    assert rc == 0, err
    assert "missing effect: none found" in out
    assert "transport_delay" in out


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--free", "Kx"], ["--free: unknown symbol 'Kx'"]),
        (["--free", "Ka=3:1"], ["--free Ka=3:1", "0 < LO < HI"]),
        (["--candidates", "gremlins"], ["unknown effect 'gremlins'"]),
        (["--fmin", "10", "--fmax", "5"], ["fmin < fmax"]),
        (["--table", "nowhere"], ["unknown table profile 'nowhere'"]),
    ],
)
def test_bad_options_are_one_line(capsys, args, needles):
    rc, _out, err = _main(capsys, "calibrate", str(EX / "frf-table.csv"), *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_bad_option_in_a_real_process(cli):
    assert_one_line_error(
        cli("calibrate", str(EX / "frf-table.csv"), "--free", "Kx"), "unknown symbol 'Kx'"
    )
