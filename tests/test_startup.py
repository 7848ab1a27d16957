"""Start-up of the small commands (issue 15): what `stsi model frf --json` imports.

Not a timing: the modules that cost the start-up (measured with ``python -X importtime``:
scipy.signal ≈ 1.5 s, python-control ≈ 2 s, h5py, matplotlib) must stay out of a command
that does not use them, so the next module-level import that drags one in fails here.
"""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("scipy.signal", "control", "h5py", "matplotlib", "can", "numba")

PROBE = """
import contextlib, io, json, sys
from stsi_hil.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    rc = main(["model", "frf", "--table", "nbut", "--specimen", "nbut-sdof", "--json"])
heavy = sorted(m for m in {heavy!r} if m in sys.modules)
print(json.dumps({{"rc": rc, "heavy": heavy, "out": out.getvalue()}}))
"""


def test_model_frf_json_imports_none_of_the_heavy_modules():
    res = subprocess.run(
        [sys.executable, "-c", PROBE.format(heavy=HEAVY)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["rc"] in (0, None)
    assert got["heavy"] == [], f"stsi model frf --json imported {got['heavy']}"
    frf = json.loads(got["out"])  # the command's own output is still there and parses
    assert frf
