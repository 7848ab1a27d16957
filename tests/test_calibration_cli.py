"""``stsi calibrate`` end to end on the shipped example files."""

from __future__ import annotations

import json

import numpy as np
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
        "trace.png",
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


# ------------------------------------------------------------------ bad input (issue 12)


def test_a_candidate_range_the_data_do_not_reach_is_one_line(capsys):
    rc, _out, err = _main(
        capsys,
        "calibrate",
        str(EX / "frf-table.csv"),
        "--candidates",
        "specimen_mode:mode_hz=200:300",
    )
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "specimen_mode:mode_hz=200:300" in lines[0] and "do not reach" in lines[0]


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("specimen_mode:mode_hz=30:10", "0 < LO < HI"),
        ("specimen_mode:mode_hz=abc", "PARAM=LO:HI"),
        ("specimen_mode:wobble=1:2", "unknown parameter 'wobble'"),
        ("transport_delay:tau=1:2", "outside its bounds"),
    ],
)
def test_impossible_candidate_ranges_are_one_line(capsys, spec, needle):
    rc, _out, err = _main(capsys, "calibrate", str(EX / "frf-table.csv"), "--candidates", spec)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert needle in lines[0], lines[0]


@pytest.mark.parametrize("bound", ["Ka=0:2", "Ka=-1:2", "Ka=1:1", "Ka=nan:2", "Ka=1:inf", "Ka=1"])
def test_impossible_free_bounds_are_one_line(capsys, bound):
    rc, _out, err = _main(capsys, "calibrate", str(EX / "frf-table.csv"), "--free", bound)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "--free" in lines[0]


def test_a_run_without_coherent_lines_is_one_line(tmp_path, capsys):
    """A table displacement that has nothing to do with the reference: no coherent line."""
    rng = np.random.default_rng(3)
    n = 20000
    t = np.arange(n) / 1000.0
    r = np.convolve(rng.normal(size=n), np.ones(20) / 20, mode="same")
    x = rng.normal(size=n)
    path = tmp_path / "incoherent.csv"
    with open(path, "w") as fh:
        fh.write("# table: nbut\n# loop_rate: 1000 Hz\n")
        fh.write("time [s],reference [mm],table_displacement [mm]\n")
        for row in zip(t, r, x):
            fh.write(",".join(f"{v:.6g}" for v in row) + "\n")
    rc, _out, err = _main(capsys, "calibrate", str(path))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "incoherent.csv" in lines[0] and "coherence" in lines[0]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler: only with --batch"),
        (["--workers", "0"], "--workers"),
    ],
)
def test_batch_options_need_their_mode(capsys, args, needle):
    rc, _out, err = _main(capsys, "calibrate", str(EX / "frf-table.csv"), *args)
    assert rc == 2 and needle in err, err


def test_batch_of_an_empty_folder_is_one_line(tmp_path, capsys):
    rc, _out, err = _main(capsys, "calibrate", "--batch", str(tmp_path))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "no data files" in lines[0], err


def test_batch_calibrates_every_test_of_a_folder_on_dask(tmp_path, cli):
    """Two tests in one folder, one of them given as two level files: one JSON line each,
    from a local dask cluster on the loopback interface."""
    import shutil

    shutil.copy(EX / "frf-table.csv", tmp_path / "table-test.csv")
    shutil.copy(EX / "frf-table.csv", tmp_path / "levels-L1.csv")
    shutil.copy(EX / "frf-table-complex.csv", tmp_path / "levels-L2.csv")
    proc = cli(
        "calibrate",
        "--batch",
        str(tmp_path),
        "--candidates",
        "transport_delay",
        "--json",
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(s) for s in proc.stdout.splitlines() if s.strip().startswith("{")]
    assert sorted(r["name"] for r in rows) == ["levels", "table-test"]
    by = {r["name"]: r for r in rows}
    assert len(by["levels"]["files"]) == 2 and len(by["levels"]["runs"]) == 2
    for r in rows:
        assert "error" not in r, r
        assert r["effect"] is None and KEYS <= set(r)


def test_unexplained_and_trace_keys_in_the_json(time_history_result):
    d, _ = time_history_result
    assert d["unexplained"] is False
    assert d["trace"]["band_hz"] is not None and d["trace"]["lines"] > 10
    assert d["simulate_with"].startswith("transport_delay:tau=")
    td = d["time_domain"]
    assert td["nrmse_after"] < td["nrmse_before"] and not td["worsened"]
    named = next(c for c in d["candidates"] if c["status"] == "named")
    assert named["local_solves"] >= 1 and named["optima"]
