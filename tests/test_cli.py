"""The command line: every command listed, each one's own arguments when it is named."""

from __future__ import annotations

from clisupport import run_cli

COMMANDS = (
    "model",
    "simulate",
    "sim",
    "run",
    "frf",
    "import",
    "calibrate",
    "compensate",
    "certify",
    "rt-check",
)


def test_help_lists_every_command():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for name in COMMANDS:
        assert f"    {name}" in proc.stdout, name


def test_each_command_has_its_own_arguments():
    own = {
        "model": "frf",
        "simulate": "--input",
        "sim": "--bus",
        "run": "--device",
        "frf": "--resolution",
        "import": "--test",
        "calibrate": "--free",
        "compensate": "--iterations",
        "certify": "--report",
        "rt-check": "--period-us",
    }
    for name, flag in own.items():
        proc = run_cli(name, "--help")
        assert proc.returncode == 0 and flag in proc.stdout, name


def test_an_unknown_command_is_one_line():
    proc = run_cli("calibrat", "x.csv")
    assert proc.returncode == 2 and "invalid choice: 'calibrat'" in proc.stderr
    assert "Traceback" not in proc.stderr
