"""The controller: a test profile through the device layer, with safety and a run log.

The loop itself is the run engine (:mod:`stsi_hil.run.engine`): explicit phases, declared
interlocks, the program under amplitude control and listeners. This module is the name
the commands use: :class:`Controller` (the engine), how a device URL names its table
(:func:`system_for_device`) and what SIGINT/SIGTERM do while a run is on
(:func:`abort_on_signals`).
"""

from __future__ import annotations

import contextlib
import signal
import threading

from drivers.registry import parse_url
from stsi_hil.errors import ProfileError
from stsi_hil.run.engine import ControllerError, LoopStatus, Phase, RunEngine, RunResult
from stsi_physics.profiles import load_system

__all__ = [
    "Controller",
    "LoopStatus",
    "Phase",
    "RunResult",
    "ControllerError",
    "system_for_device",
    "abort_on_signals",
]

#: the run engine under the name the commands know it by
Controller = RunEngine


def system_for_device(url: str, table: str | None, specimen: str | None, overrides):
    """Table and specimen for a device URL: a ``sim:`` URL names its own."""
    u = parse_url(url)
    if u.scheme == "sim":
        sim_specimen = u.options.get("specimen")
        if table and table != u.target:
            raise ProfileError(
                f"--table {table!r} differs from the simulated table {u.target!r} of {url!r}"
            )
        if specimen and sim_specimen and specimen != sim_specimen:
            raise ProfileError(
                f"--specimen {specimen!r} differs from the simulated specimen {sim_specimen!r} of {url!r}"
            )
        table = table or u.target
        specimen = specimen or sim_specimen
    if not table:
        raise ProfileError(
            f"--table is required with device {url!r} (only sim: URLs name their table)"
        )
    return load_system(table, specimen, overrides)


@contextlib.contextmanager
def abort_on_signals(controller: RunEngine):
    """While running: the first SIGINT or SIGTERM aborts (the program tapers to the test's
    mean, then the device disarms); a second one is an emergency stop (valve closed, device
    e-stopped, no taper); a third raises KeyboardInterrupt. Main thread only; elsewhere it
    does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    seen = []

    def handler(signum, frame):
        seen.append(signum)
        name = signal.Signals(signum).name
        if len(seen) == 1:
            controller.request_abort(f"signal {name}")
        elif len(seen) == 2:
            # recorded only: the handler may have interrupted a driver send (the loop's
            # tick holds the driver's lock), so the loop thread sends the ESTOP
            controller.request_estop(f"second signal {name}", defer=True)
        else:
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
