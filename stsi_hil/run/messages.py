"""Operator messages: what happened, what the table did, what to do next.

Each message starts with the name of what acted (the check, ``abort``, ``estop``), so a
log line or a JSON summary can be searched by it, and goes on in words. The numbers are in
the engineering units the console shows.
"""

from __future__ import annotations

from drivers.protocol import DeviceState

__all__ = [
    "trip_message",
    "indication_message",
    "device_advice",
    "abort_message",
    "estop_message",
    "log_failed_message",
    "TAPER_DONE",
    "BRAKED",
    "VALVE_CLOSED",
]

#: what the table did, by tier
TAPER_DONE = (
    "The program's amplitude is tapering to the test's mean over {window:.3g} s; the device "
    "then disarms."
)
BRAKED = (
    "The table is braked to rest at up to {acceleration:.3g} m/s² (the actuator's force over "
    "the moving mass), inside the stroke; the device then disarms."
)
VALVE_CLOSED = (
    "The valve was commanded closed and the device disarmed at once (no taper: the loop "
    "cannot be closed); the table stopped where the valve held it."
)
HELD_STILL = "The table was holding its position; the device disarms."

#: advice by device fault code (own protocol names; CANopen EMCY codes fall back)
_DEVICE_ADVICE = {
    "WATCHDOG": (
        "its watchdog fired: commands reached it too late. Check the loop's timing "
        "(--realtime, --rt-priority) and the bus load"
    ),
    "ESTOP": "an e-stop was pressed or requested. Find out why before resetting it",
    "SUPPLY_PRESSURE": (
        "the hydraulic supply pressure is low. Check the pump, the accumulators and the "
        "supply valves"
    ),
    "LINK": "it received a run of bad frames. Check the cable and the bus termination",
    "STROKE_LIMIT": ("the table reached the end of its stroke. Inspect the table and the specimen"),
    "TRANSDUCER": "a transducer failed. Check the sensors and their cabling",
    "INTERNAL": "it reports an internal error. Power-cycle it; if it repeats, service it",
    "HEARTBEAT_LOST": "its heartbeat stopped. Check the cable and the device's power",
    "SYNC_LOST": "it stopped seeing the SYNC. Check the cable and the bus load",
}


def device_advice(code: str | None) -> str:
    """What a device fault means and what to do, in words."""
    if not code:
        return "check the device's own display or log for why"
    if code in _DEVICE_ADVICE:
        return _DEVICE_ADVICE[code]
    if code.startswith("EMCY_9"):
        return _DEVICE_ADVICE["SUPPLY_PRESSURE"]
    return f"see the device's manual for {code}"


def _state_name(state) -> str:
    try:
        return DeviceState(int(state)).name
    except (TypeError, ValueError):
        return str(state)


def _limit_trip(name: str, v, b) -> tuple[str, str] | None:
    """What happened and what to do, of a tripped limit check (stroke, velocity,
    acceleration, following error, valve saturation; ``v`` the value and ``b`` the limit
    as shown); None for the other checks."""
    if name == "stroke":
        what = (
            f"the table would reach {v} (its position plus the distance to brake) against "
            f"the ±{b} stroke limit"
        )
        todo = "Lower the test level, or check the specimen's response, before running again."
        return what, todo
    if name == "velocity":
        what = f"the table moved at {v} against the {b} velocity limit"
        todo = "Lower the test level or its high-frequency content before running again."
        return what, todo
    if name == "acceleration":
        what = f"the table accelerated at {v} against the {b} limit"
        todo = "Lower the test level, or check for a loose specimen or a sensor fault."
        return what, todo
    if name == "following_error":
        what = f"the table lagged the reference by {v} against the {b} limit"
        todo = (
            "The table cannot follow this test as tuned: check the gains and the supply "
            "pressure, or lower the level."
        )
        return what, todo
    if name == "valve_saturation":
        what = f"the valve was fully open for {v} against the {b} limit"
        todo = "The valve cannot deliver this test: lower the level or check the supply pressure."
        return what, todo
    return None


def trip_message(
    check,
    value: float,
    t: float,
    *,
    action: str,
    detail: str = "",
    device_state=None,
    fault=None,
) -> str:
    """The message of a tripped check.

    Parameters
    ----------
    check : stsi_hil.run.interlocks.Check
    value : float
        The signal's value at the trip (SI).
    t : float
        Run time (s).
    action : str
        What the table did (:data:`TAPER_DONE`, :data:`VALVE_CLOSED` filled in).
    detail : str
        The driver's own description (sensor checks).
    device_state : DeviceState, optional
    fault : drivers.device.FaultReport, optional
        The newest device fault (device-state checks).
    """
    name = check.name
    at = f"t = {t:.3f} s"
    b, v = check.threshold, check.shown(value)
    limit = _limit_trip(name, v, b)
    if limit is not None:
        what, todo = limit
    elif name == "feedback_timeout":
        what = f"no feedback came from the device for {int(round(value))} cycles in a row"
        todo = "Check the device, its power and its cable, then re-arm."
    elif name == "device_state":
        code = fault.code if fault is not None else None
        state = _state_name(device_state)
        said = f" ({fault.message})" if fault is not None else " (it reported no fault)"
        what = f"the device left ARMED and is now {state}{said}: {device_advice(code)}"
        action = "The device closed its valve itself; the table stopped where the valve held it."
        todo = "Then reset the device and re-arm."
    elif name == "sensor" or check.signal.startswith("sensor:"):
        channel = check.signal.partition(":")[2] or "displacement"
        what = f"the {channel.replace('_', ' ')} feedback is not plausible" + (
            f" ({detail})" if detail else ""
        )
        if check.tier.name == "TAPER":
            what += "; the loop does not close on it, so the run was stopped gently"
        todo = "Check that transducer and its cabling before re-arming."
    elif name == "sensor_intermittent":
        what = (
            f"{int(round(value))} displacement samples were implausible and rejected since "
            "arming: the transducer is intermittent" + (f" (first: {detail})" if detail else "")
        )
        todo = "Check the displacement transducer and its cabling before re-arming."
    elif name == "commands_not_taken":
        what = (
            f"the device held its previous command for {int(round(value))} cycles in a row: "
            "it is not taking our commands (they come late, are lost, or another controller "
            "holds it)"
        )
        todo = (
            "Check the loop's timing (--realtime, --rt-priority), the bus load and that no "
            "other controller talks to the device, then re-arm."
        )
    elif name == "link":
        what = "the bus link failed" + (f" ({detail})" if detail else "")
        todo = "Check the cable and the bus termination, then reset the device and re-arm."
    else:
        what = f"{check.what or check.signal} reached {v} against {b}"
        todo = "Find the cause before running again."
    return f"{name} at {at}: {what}. {action} {todo}"


def indication_message(check, value: float, t: float, detail: str = "") -> str:
    """The message of an ``INDICATE`` check that crossed its bound (the run goes on;
    ``detail``: the driver's own description, sensor checks)."""
    name = check.name
    if name == "sensor_sample":
        return (
            f"sensor_sample at t = {t:.3f} s: an implausible displacement sample was "
            "rejected" + (f" ({detail})" if detail else "") + ". The run goes on; if it "
            "repeats (an intermittent transducer), the run is stopped gently."
        )
    if name == "commands_held":
        return (
            f"commands_held at t = {t:.3f} s: the device held its previous command for "
            f"{int(value)} cycles in a row (our commands came late). The run goes on; if "
            "this repeats, the loop is not keeping up: use --realtime with --rt-priority, "
            "or a lower loop rate."
        )
    if name == "link_quality":
        return (
            f"link_quality at t = {t:.3f} s: {int(value)} frames in a row were lost or bad. "
            "The run goes on; the driver disarms the device if the run grows. Check the "
            "cable and the bus load."
        )
    if name == "supply_low":
        return (
            f"supply_low at t = {t:.3f} s: the device reports low hydraulic supply pressure. "
            "The run goes on until the device faults; check the pump and accumulators."
        )
    return f"{name} at t = {t:.3f} s: {check.what or check.signal} {check.shown(value)}."


def abort_message(
    reason: str, t: float, window: float, *, running: bool, after: bool = False
) -> str:
    """An operator abort (key, signal)."""
    if after:
        return (
            f"abort at t = {t:.3f} s ({reason}): the run had ended and the table was holding "
            "its position; the device disarms."
        )
    if running:
        return (
            f"abort at t = {t:.3f} s ({reason}): the program's amplitude tapers to the "
            f"test's mean over {window:.3g} s; the device disarms once the table is at rest."
        )
    return (
        f"abort at t = {t:.3f} s ({reason}): the program had not started; the table was "
        "holding its position and the device disarms."
    )


def estop_message(reason: str, t: float, x: float | None, *, confirmed: bool) -> str:
    """An emergency stop: distinct from an abort, and says what it did."""
    how = (
        "the device confirmed the e-stop"
        if confirmed
        else "the device did not confirm the e-stop: use the hardware e-stop"
    )
    if x is None:
        return (
            f"estop at t = {t:.3f} s ({reason}): EMERGENCY STOP. The device was not armed "
            f"and nothing moved; it was e-stopped ({how}). Reset the device before arming it."
        )
    return (
        f"estop at t = {t:.3f} s ({reason}): EMERGENCY STOP. The valve was commanded closed "
        f"and the device e-stopped ({how}); the program was not tapered and the table "
        f"stopped where the valve held it, at {x * 1e3:.2f} mm. Inspect the table and the "
        "specimen, then reset the device before re-arming."
    )


def log_failed_message(reason: str, t: float, window: float | None) -> str:
    """The run log cannot be written (``reason``: why, one line): nothing may run
    unrecorded (``window`` None: the table was holding, not running a program)."""
    did = HELD_STILL if window is None else TAPER_DONE.format(window=window)
    return (
        f"run_log at t = {t:.3f} s: the run log cannot be written ({reason}); "
        "it keeps the cycles written before. "
        + did
        + " Free disk space (or check the disk) or choose another --out, then run again."
    )
