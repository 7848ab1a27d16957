"""Helpers for tests that run the real ``stsi`` command line (imported by test modules;
kept out of conftest.py so its module name cannot collide with another folder's)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Run the real ``stsi`` command line in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "stsi_hil.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit status 2, exactly one line on stderr naming what is wrong, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def read_unit_csv(path) -> dict:
    """A CSV with ``# ...`` lines and a ``name [unit]`` header, read with the standard
    library only (no project code): ``{name: (unit, numpy array)}``."""
    import csv

    import numpy as np

    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    head, data = rows[0], np.array(rows[1:], dtype=float)
    out = {}
    for j, cell in enumerate(head):
        name, _, unit = cell.partition(" [")
        assert unit.endswith("]"), f"{path}: header cell {cell!r} is not 'name [unit]'"
        out[name] = (unit[:-1], data[:, j])
    return out
