"""Fixtures shared by the test folder (helpers to import live in clisupport.py)."""

import pytest

from clisupport import run_cli


@pytest.fixture
def cli():
    """Run the real ``stsi`` command line in a subprocess."""
    return run_cli
