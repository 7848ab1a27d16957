"""Recording a controller run off the bus with python-can's own writers (imported by the
capture tests; not fixtures)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can

from drivers import open_device
from drivers.canopen_device import CanopenDevice
from stsi_hil.controller import Controller
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

TABLE, SPECIMEN = "nbut", "nbut-sdof"

#: a short band-limited random FRF run (8 s at 1 kHz, 0.5 Hz lines)
RANDOM = """
[test]
name = "capture-random"
kind = "random"
[signal]
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 40, unit = "Hz" }
rms = { value = 1, unit = "mm" }
duration = { value = DURATION, unit = "s" }
seed = 11
ramp_in = { value = 0.5, unit = "s" }
[controller]
loop_rate = { value = 1000, unit = "Hz" }
[frf]
method = "welch"
resolution = { value = 0.5, unit = "Hz" }
f_min = { value = 0.5, unit = "Hz" }
f_max = { value = 40, unit = "Hz" }
"""


@dataclass
class Recorded:
    """A run and what python-can's writers recorded of it."""

    result: object  #: the controller's RunResult
    log: Path  #: the controller's own run log
    captures: dict  #: suffix -> capture file
    profile: Path  #: the test profile file
    url: str


def channel_of(dev) -> str:
    """The python-can ``virtual`` channel a simulated device's bus is on."""
    return dev.channel if isinstance(dev, CanopenDevice) else dev.link.channel


def record(
    folder: Path,
    url: str,
    *,
    formats=("blf",),
    duration: float = 8.0,
    hold: int | None = None,
    profile_text: str | None = None,
) -> Recorded:
    """Run the random profile on ``url`` through the controller while a python-can bus on
    the same ``virtual`` channel feeds a :class:`can.Notifier` with one :class:`can.Logger`
    per format (python-can's own ASC, BLF and candump writers).

    ``hold``: arm, hold position for that many seconds, then start (the operator console's
    way); default arm and start at once.
    """
    folder.mkdir(parents=True, exist_ok=True)
    profile = folder / "profile.toml"
    profile.write_text(profile_text or RANDOM.replace("DURATION", f"{duration:g}"))
    tp = load_test_profile(profile)
    params = load_system(TABLE, SPECIMEN)
    captures = {ext: folder / f"run.{ext}" for ext in formats}
    with open_device(url) as dev:
        bus = can.Bus(interface="virtual", channel=channel_of(dev))
        notifier = can.Notifier(bus, [can.Logger(str(p)) for p in captures.values()])
        try:
            c = Controller(dev, params, tp, run_path=folder / "run.h5")
            if hold is None:
                result = c.run()
            else:
                starter = threading.Thread(target=_operator, args=(c, hold), daemon=True)
                starter.start()
                result = c.run(gated=True)
                starter.join()
        finally:
            drain(bus)
            notifier.stop()  # stops (closes) the writers too
            bus.shutdown()
    return Recorded(result, folder / "run.h5", captures, profile, url)


def _operator(c: Controller, hold: float) -> None:
    time.sleep(0.05)
    c.request_arm()
    time.sleep(hold)
    c.request_start()


def drain(bus, timeout: float = 10.0) -> None:
    """Wait until the logger's bus has handed every frame on (its queue is empty)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not bus.queue.empty():
        time.sleep(0.01)
    time.sleep(0.05)
