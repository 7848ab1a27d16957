"""What a user of the one CLI relies on, end to end through the real ``stsi``: a value
with a unit does what the bare number in the flag's unit does; every file written is
named on a ``wrote PATH`` line; ``--json`` stdout stays JSON while progress bars draw;
calibrated values go back in through ``--set``."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from clisupport import REPO, read_unit_csv

EXAMPLES = REPO / "docs" / "examples"


def stsi(*args: str, cwd: Path | None = None, progress: bool | None = None, timeout=300):
    env = dict(os.environ)
    env.pop("STSI_PROGRESS", None)
    if progress is not None:
        env["STSI_PROGRESS"] = "1" if progress else "0"
    return subprocess.run(
        [sys.executable, "-m", "stsi_hil.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


def wrote(proc) -> list[Path]:
    return [Path(m) for m in re.findall(r"^wrote (.+)$", proc.stderr, flags=re.M)]


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    "with_units, bare",
    [
        (["--f-min", "500e-3Hz", "--f-max", "0.04kHz"], ["--f-min", "0.5", "--f-max", "40"]),
        # --set in the unit of the profile (in^3/ksi) and in SI, converted here by hand:
        # 1 in = 0.0254 m exactly, 1 ksi = 1000 lbf/in^2, 1 lbf = 4.4482216152605 N
        (
            ["--set", f"Ka={2 * 0.0254**3 / (1000 * 4.4482216152605 / 0.0254**2)!r}m^3/Pa"],
            ["--set", "Ka=2"],
        ),
        (["--set", "Td=1.5ms"], ["--set", "Td=0.0015"]),
    ],
)
def test_a_value_with_a_unit_is_the_bare_number_in_the_flags_unit(with_units, bare):
    base = ["model", "frf", "--table", "nbut", "--specimen", "nbut-sdof", "--json"]
    a, b = stsi(*base, *with_units), stsi(*base, *bare)
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)
    ia, ib = json.loads(a.stdout)["indicators"], json.loads(b.stdout)["indicators"]
    assert ia == pytest.approx(ib, rel=1e-9)
    default = json.loads(stsi(*base).stdout)["indicators"]
    if "--set" in bare:  # the override took effect: the model differs from the profile's
        assert ia["oil_column_hz"] != pytest.approx(default["oil_column_hz"], rel=1e-6) or (
            ia["phase_crossover_hz"] != pytest.approx(default["phase_crossover_hz"], rel=1e-6)
        )


def test_simulate_loop_rate_and_record_flags_take_units(tmp_path):
    base = ["simulate", "--table", "nbut", "--input", "sine:7Hz:1s:1mm", "--json"]
    a = stsi(*base, "--loop-rate", "2kHz", "--peak-displacement", "0.2cm")
    b = stsi(*base, "--rate", "2000", "--peak-displacement", "0.002")
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)
    sa, sb = json.loads(a.stdout), json.loads(b.stdout)
    assert sa == sb
    assert "old spelling of --loop-rate" in b.stderr and "old spelling" not in a.stderr


def test_every_file_written_is_named_once_and_exists(tmp_path):
    runs = [
        (
            "model",
            "frf",
            "--table",
            "nbut",
            "--plot",
            str(tmp_path / "m.png"),
            "--csv",
            str(tmp_path / "m.csv"),
        ),
        (
            "frf",
            str(EXAMPLES / "run-log.h5"),
            "--plot",
            str(tmp_path / "f.png"),
            "--csv",
            str(tmp_path / "f.csv"),
        ),
        (
            "simulate",
            "--table",
            "nbut",
            "--input",
            "sine:7Hz:1s:1mm",
            "--out",
            str(tmp_path / "s.h5"),
            "--plot",
            str(tmp_path / "s.png"),
        ),
        (
            "model",
            "sweep",
            "--study",
            "nbut-mass-7hz",
            "--points",
            "5",
            "--out-dir",
            str(tmp_path / "sweeps"),
        ),
        (
            "calibrate",
            str(EXAMPLES / "frf-table.csv"),
            "--plot",
            str(tmp_path / "c.png"),
            "--report",
            str(tmp_path / "report"),
        ),
    ]
    for argv in runs:
        before = files_under(tmp_path)
        proc = stsi(*argv, cwd=tmp_path)
        assert proc.returncode in (0, 1), (argv, proc.stderr)
        named = wrote(proc)
        made = files_under(tmp_path) - before
        assert named, argv
        assert len(named) == len(set(named)), (argv, named)
        assert {p.resolve() for p in named} == {p.resolve() for p in made}, (argv, named, made)
        assert all(p.stat().st_size > 0 for p in named)
        assert "wrote" not in proc.stdout  # stdout holds the result only


def test_json_stdout_parses_while_progress_bars_draw(tmp_path):
    argv = ["simulate", "--table", "nbut", "--input", "sweep:0.5-20Hz:20s:1mm", "--json"]
    shown = stsi(*argv, "--out", str(tmp_path / "a.h5"), progress=True)
    assert shown.returncode == 0, shown.stderr
    json.loads(shown.stdout)  # a progress bar never writes to stdout
    assert "simulating" in shown.stderr and "\x1b[" in shown.stderr  # drawn on stderr
    quiet = stsi(*argv, "--out", str(tmp_path / "b.h5"), "--quiet", progress=True)
    assert quiet.returncode == 0 and "simulating" not in quiet.stderr
    assert quiet.stderr.strip() == f"wrote {tmp_path / 'b.h5'}"
    piped = stsi(*argv, "--out", str(tmp_path / "c.h5"))  # not a terminal: no bar
    assert "\x1b[" not in piped.stderr and "simulating" not in piped.stderr
    frf = stsi("frf", str(tmp_path / "a.h5"), "--json", progress=True)
    assert frf.returncode == 0 and json.loads(frf.stdout)["table"] == "nbut"


def test_calibrated_values_go_back_in_through_set(tmp_path):
    proc = stsi("calibrate", str(EXAMPLES / "frf-table.csv"))
    assert proc.returncode == 0, proc.stderr
    (line,) = [ln for ln in proc.stdout.splitlines() if ln.startswith("as flags")]
    flags = shlex.split(line.split(":", 1)[1])
    js = json.loads(stsi("calibrate", str(EXAMPLES / "frf-table.csv"), "--json").stdout)
    given = dict(f.split("=", 1) for f in flags[1::2])
    assert set(given) == set(js["parameters"])
    from stsi_physics.profiles import load_system

    p = load_system("nbut", "nbut-sdof", flags[1::2])
    for name, e in js["parameters"].items():
        assert getattr(p, name) == pytest.approx(e["value"], rel=1e-5), name
    back = stsi("model", "frf", "--table", "nbut", "--specimen", "nbut-sdof", *flags, "--json")
    assert back.returncode == 0, back.stderr


def test_frf_csv_round_trips_through_the_projects_reader(tmp_path):
    from stsi_hil.datafiles import read_data
    from stsi_hil.measure import run_frf
    from stsi_hil.runlog import read_run

    out = tmp_path / "f.csv"
    proc = stsi("frf", str(EXAMPLES / "run-log.h5"), "--csv", str(out), "--no-model")
    assert proc.returncode == 0, proc.stderr
    (F,) = read_data(out)
    m = run_frf(read_run(EXAMPLES / "run-log.h5"))
    assert F.frequency_hz == pytest.approx(m.frequency_hz, rel=1e-9)
    assert F.response == pytest.approx(m.response, rel=1e-8)
    assert F.random_error == pytest.approx(m.random_error, rel=1e-8)
    cols = read_unit_csv(out)  # and plain csv sees name [unit] columns
    assert list(cols) == ["frequency", "magnitude", "phase", "coherence", "random_error"]
    # calibrate reads it with no flags: the table and loop rate are in its '#' lines
    cal = stsi("calibrate", str(out), "--json", "--max-effects", "0")
    assert cal.returncode == 0, cal.stderr


def test_certification_frf_export_reads_back(tmp_path):
    import numpy as np

    from stsi_hil.certification.export import write_frf_csv
    from stsi_hil.datafiles.frftable import read_frf_csv
    from stsi_hil.frf import FRF

    rng = np.random.default_rng(3)
    f = np.linspace(1, 30, 40)
    H = (1 + 0.1 * rng.standard_normal(40)) * np.exp(-1j * rng.uniform(0, 3, 40))
    coh = rng.uniform(0.8, 0.999, 40)
    eps = rng.uniform(0.01, 0.05, 40)
    F0 = FRF(f, H, "table_displacement", coh, eps, 8, "H1")
    path = write_frf_csv(tmp_path / "frf-step.csv", "step", F0)
    F = read_frf_csv(path)
    assert F.response == pytest.approx(H, rel=1e-8)
    assert F.coherence == pytest.approx(coh, rel=1e-8)
    rows = np.genfromtxt(path, delimiter=",", skip_header=2)  # spreadsheets' view
    assert rows[:, 3] + 1j * rows[:, 4] == pytest.approx(H, rel=1e-8)
    # a table whose two forms of H disagree is refused, naming the line
    text = path.read_text().splitlines()
    cells = text[5].split(",")
    cells[1] = str(2 * float(cells[1]))
    text[5] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(text) + "\n")
    with pytest.raises(Exception, match="line 6: magnitude/phase disagree"):
        read_frf_csv(bad)
