"""Bus captures as data: a python-can capture of a run, turned into a run log.

python-can's own logger (``python -m can.logger -c can0 -i socketcan -f run.blf``, or a
:class:`can.Logger` behind a :class:`can.Notifier`) records every frame of a bus.
:func:`read_capture` reads the file back with python-can's readers (:class:`can.LogReader`:
Vector ASC and BLF, can-utils candump ``.log``, PCAN ``.trc``, python-can ``.csv``);
:func:`own_protocol_run` and :func:`canopen_run` find the run in it, a row per loop cycle;
:func:`import_capture` adds what the bus does not carry and writes the project's run log
through :class:`stsi_hil.runlog.RunLogWriter`, so ``stsi frf`` and ``stsi calibrate``
analyse a lab's bus capture like a log the controller wrote itself.

What the bus carries, and what comes from elsewhere (docs/data-formats.md, "Bus captures"):

* own protocol, node n (docs/protocol.md): each cycle's feedback (displacement,
  acceleration, load pressure, spool, device state) and the valve command that answered
  it, both with the device's cycle number; the loop period and clock (heartbeats); the
  arm, disarm and e-stop requests; the device's faults. Rolling counters and CRC-8 prove
  the capture whole: a gap, a repeat or a bad CRC refuses it.
* CANopen (docs/canopen.md): one SYNC per cycle with its counter, the TPDOs in the
  valve's increments, the RPDO setpoints, EMCYs and heartbeats and, if the capture holds
  the connection, the SDO configuration (loop period 0x1006, the scaling the driver read,
  the control-word writes that arm and disarm). The PDO mapping is the driver's
  (:data:`drivers.canopen_device.PDO_LAYOUT`) with the EDS's data types; the scaling is
  the one read over SDO in the capture, else the EDS's defaults.
* neither carries the reference, the table or the gains: the reference is rebuilt from
  the test profile and checked against every command by replaying the controller's law
  (:class:`stsi_hil.pid.PID`) with the table's and profile's gains; without a profile, a
  proportional loop's reference is recovered from the commands, r = x + u·V/(CF·Gp).

Bad input — an unknown format, a damaged or truncated file, no feedback of the node asked
for, a counter, CRC or SYNC gap, commands that do not follow the profile — is one line
naming the file and the frame (index, time, identifier); nothing is written.
"""

from __future__ import annotations

import hashlib
import os
import time
import uuid
from pathlib import Path

import numpy as np

from stsi_hil import __version__
from stsi_hil.capture.cia408 import canopen_run
from stsi_hil.capture.files import FORMATS, Capture, CaptureError, read_capture
from stsi_hil.capture.frames import BusRun
from stsi_hil.capture.own import own_protocol_run
from stsi_hil.capture.reference import Rebuilt, rebuild
from stsi_hil.capture.setup import BusSetup, bus_setup
from stsi_hil.pid import PIDGains
from stsi_hil.runlog import CHANNELS, RunLogWriter
from stsi_hil.safety import State
from stsi_hil.testprofile import TestProfile
from stsi_physics.parameters import SystemParameters

__all__ = [
    "FORMATS",
    "CaptureError",
    "Capture",
    "BusRun",
    "BusSetup",
    "Rebuilt",
    "read_capture",
    "bus_setup",
    "own_protocol_run",
    "canopen_run",
    "rebuild",
    "import_capture",
]


def _started_utc(t: float) -> str | None:
    """The capture's time stamp as UTC when it is a calendar time (loggers write epoch
    seconds; some formats keep only the time since the start)."""
    if t < 1e9:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def import_capture(
    capture: Capture | str | Path,
    out: str | Path,
    params: SystemParameters,
    profile: TestProfile | None,
    setup: BusSetup,
    *,
    run: int | None = None,
) -> dict:
    """Turn a capture into a run log at ``out`` (a new file: nothing is overwritten, and
    nothing is left behind when anything fails).

    Parameters
    ----------
    capture : Capture, str or Path
        The capture (read with :func:`read_capture` if a file name).
    out : str or Path
        The run log to write.
    params : SystemParameters
        The table and specimen of the run (gains, valve scaling, limits).
    profile : TestProfile or None
        The test profile that ran (rebuilds the reference); None: recovered from the
        commands (proportional loops only).
    setup : BusSetup
        What was on the bus (:func:`bus_setup`).
    run : int, optional
        Which armed run (1-based) of several.

    Returns
    -------
    dict
        A summary (cycles, running cycles, start row, frames, protocol, …).
    """
    cap = capture if isinstance(capture, Capture) else read_capture(capture)
    bus = _bus_run(cap, setup, profile, run)
    rb = rebuild(bus, params, profile, where=cap.where(int(bus.frame[0])))
    events, final = _events(bus, rb)
    _write(Path(out), _attrs(cap, bus, rb, params, profile, setup), rb.channels, events, final)
    return {
        "capture": str(cap.path),
        "format": cap.format,
        "frames": len(cap),
        "run_log": str(out),
        "protocol": bus.description,
        "loop_rate_hz": 1.0 / bus.period,
        "cycles": len(bus),
        "start_row": rb.start,
        "running": int(np.sum(rb.channels["state"] == float(State.RUNNING))),
        "commands_following_profile": rb.followed,
        "final_state": final,
        "reference": rb.reference_source,
        "events": [{"time": t, "kind": k, "message": m} for t, k, m in events],
    }


def _bus_run(cap: Capture, setup: BusSetup, profile: TestProfile | None, run) -> BusRun:
    """The decoded run, its loop period checked against the test profile's rate (or taken
    from it where the bus does not say)."""
    if setup.protocol == "stsi":
        bus = own_protocol_run(cap, setup.ids, run=run)
    else:
        bus = canopen_run(cap, setup, run=run)
    if profile is not None:
        fs = profile.loop_rate()
        if bus.period and abs(bus.period * fs - 1.0) > 1e-6:
            raise CaptureError(
                f"{cap.path}: the bus ran at {1 / bus.period:g} Hz, test profile "
                f"{profile.name} at {fs:g} Hz"
            )
        bus.period = bus.period or 1.0 / fs
    if not bus.period:
        raise CaptureError(
            f"{cap.path}: the capture does not say the loop rate (no heartbeat, no 0x1006 "
            "write): give --test or the URL's rate"
        )
    return bus


def _events(bus: BusRun, rb: Rebuilt) -> tuple[list, str]:
    """The run log's events (time, kind, message), as the controller writes them, and the
    final state's name."""
    T = bus.period
    events = [(0.0, "state", "ARMED")]
    if rb.start < len(bus):
        events.append((rb.start * T, "state", "RUNNING"))
    events += [(row * T, kind, message) for row, kind, message in bus.events]
    if rb.end_state == State.ABORTING:
        events.append(
            (
                (rb.start + rb.followed) * T,
                "abort",
                "the commands leave the test profile here (an operator abort or a "
                "controller trip: not on the bus)",
            )
        )
    events.append(((len(bus) - 1) * T, "state", rb.end_state.name))
    events.sort(key=lambda e: e[0])
    return events, "ABORTED" if rb.end_state == State.ABORTING else rb.end_state.name


def _attrs(cap, bus: BusRun, rb: Rebuilt, params, profile, setup: BusSetup) -> dict:
    """The run log's attributes, as the controller writes them, and where they came from."""
    gains = profile.gains(params) if profile is not None else PIDGains(Gp=params.Gp, CF=params.CF)
    attrs = {
        "table": params.table_name,
        "specimen": params.specimen_name,
        "device": setup.url,
        "software_version": __version__,
        "loop_rate_hz": 1.0 / bus.period,
        "gains": gains.__dict__,
        "volts_per_full_opening": params.volts_per_full_opening,
        "frf": dict(profile.frf) if profile is not None else {},
        "reference_meta": rb.reference_meta,
        "source": "bus capture",
        "capture_file": cap.path.name,
        "capture_format": cap.format,
        "capture_sha256": _sha256(cap.path),
        "capture_protocol": bus.description,
        "capture_first_frame": int(bus.frame[0]),
        "reference_source": rb.reference_source,
        "command_resolution": bus.command_step,
        "imported_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if profile is not None:
        attrs.update(profile=profile.text, profile_name=profile.name)
    started = _started_utc(float(cap.time[bus.frame[0]]))
    if started:
        attrs["started_utc"] = started
    if bus.lockstep is not None:
        attrs["capture_lockstep"] = bus.lockstep
    return attrs


def _write(out: Path, attrs: dict, channels: dict, events: list, final_state: str) -> None:
    """The run log through :class:`RunLogWriter`, written under a temporary name and
    linked to ``out`` only when complete (``out`` is never overwritten)."""
    if out.is_dir():
        raise CaptureError(f"{out}: is a folder, expected a run log file name")
    if out.exists():
        raise CaptureError(f"{out}: exists; not overwriting a run log")
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:12]}.partial")
    data = np.column_stack([np.asarray(channels[c], dtype=float) for c in CHANNELS])
    try:
        log = RunLogWriter(tmp, attrs=attrs, channels=CHANNELS)
        try:
            for row in data.tolist():
                log.append(row)
            for t, kind, message in events:
                log.event(t, kind, message)
        finally:
            log.close(final_state=final_state)
        try:
            os.link(tmp, out)  # fails, rather than replaces, if out appeared meanwhile
        except FileExistsError:
            raise CaptureError(f"{out}: exists; not overwriting a run log") from None
    finally:
        tmp.unlink(missing_ok=True)
