"""Fixtures of the device-layer tests: every driver test runs over the three transports of
``sim:`` devices: the in-process link, the python-can ``virtual`` bus and a real
pseudo-terminal pair."""

from __future__ import annotations

import pytest

from drivers import open_device
from stsi_physics.profiles import load_system

TRANSPORTS = ("inproc", "can", "serial")
TABLE, SPECIMEN = "nbut", "nbut-sdof"


@pytest.fixture(scope="session")
def params():
    return load_system(TABLE, SPECIMEN)


@pytest.fixture(scope="session")
def p_gain(params):
    """The thesis' P loop as a gain from displacement error (m) to valve opening."""
    return params.CF * params.Gp / params.volts_per_full_opening


@pytest.fixture(params=TRANSPORTS)
def transport(request):
    return request.param


@pytest.fixture
def sim_device(transport):
    """``sim_device(query="", **device_options)`` opens the simulated NBUT table with the
    NBUT SDOF specimen over the parametrized transport; all are closed after the test."""
    opened = []

    def _open(query: str = "", **options):
        url = f"sim:{TABLE}?specimen={SPECIMEN}&transport={transport}"
        if query:
            url += "&" + query
        dev = open_device(url, **options)
        opened.append(dev)
        return dev

    yield _open
    for dev in opened:
        dev.close()
