"""What the bus does not carry: the reference and the controller's state, rebuilt from
the test profile and checked by replaying the controller's law over the captured rows."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from drivers.device import DeviceState
from stsi_hil.capture.files import CaptureError
from stsi_hil.capture.frames import BusRun
from stsi_hil.pid import PID, PIDGains
from stsi_hil.safety import State
from stsi_hil.testprofile import TestProfile
from stsi_physics.parameters import SystemParameters

__all__ = ["Rebuilt", "rebuild"]

#: rows a replayed start must follow the profile for before it is taken (or the run's end)
_MIN_MATCH = 1000


@dataclass
class Rebuilt:
    """The run-log channels of a :class:`BusRun`, with what the bus does not carry.

    Attributes
    ----------
    channels : dict of numpy.ndarray
        :data:`stsi_hil.runlog.CHANNELS`.
    start : int
        First row of the profile (RUNNING); rows before held position armed.
    followed : int
        Rows from ``start`` whose command the controller's law reproduces.
    end_state : State
        How the run ended (COMPLETE, TRIPPED: the device left ARMED, ABORTING: the
        commands left the profile, an operator abort or a limit trip).
    reference_source : str
    reference_meta : dict
    """

    channels: dict
    start: int
    followed: int
    end_state: State
    reference_source: str
    reference_meta: dict = field(default_factory=dict)


def _pid(params: SystemParameters, gains, period: float) -> PID:
    return PID(
        gains,
        period=period,
        volts_per_full_opening=params.volts_per_full_opening,
        u_max=params.limits.get("max_opening", 1.0),
    )


def _replay(pid: PID, rows: dict, j: int, profile: tuple) -> tuple[int, bool]:
    """Run the controller's law over the rows from ``j`` with the profile starting there:
    how many rows the wire's commands follow it (to one increment), and whether the
    last of them is where the device left ARMED (the controller trips there).

    ``rows``: the run's rows as lists (``x``, ``raw``, ``armed``, ``step``, ``lo``,
    ``hi``); ``profile``: the reference, its velocity and acceleration as lists."""
    x, raw, armed = rows["x"], rows["raw"], rows["armed"]
    step, lo, hi = rows["step"], rows["lo"], rows["hi"]
    ref, rd, rdd = profile
    x0 = x[j]
    n, last = len(ref), ref[-1]
    update = pid.update
    for k in range(j, len(x)):
        i = k - j
        if i < n:
            u = update(x0 + ref[i], x[k], rd[i], rdd[i])
        else:
            u = update(x0 + last, x[k], 0.0, 0.0)
        if not armed[k]:
            # the device left ARMED: the run engine closes the valve (u = 0) on this row,
            # its reference is still the profile's
            return k - j + 1, True
        # the driver saturates u to ±1, the wire to its range
        want = round((1.0 if u > 1.0 else -1.0 if u < -1.0 else u) / step)
        want = lo if want < lo else hi if want > hi else want
        if abs(want - raw[k]) > 1:
            return k - j, False
    return len(x) - j, False


def _find_start(bus: BusRun, pid: PID, profile: tuple, where: str) -> tuple[int, int, bool]:
    """The first row of the profile: row 0 for a run armed and started at once; after a
    hold (the operator console) the first row from which the commands follow the profile
    to the end, or to a device fault; else the longest such stretch."""
    rows = {
        "x": bus.table_displacement.tolist(),
        "raw": bus.command_raw.tolist(),
        "armed": (bus.device_state == int(DeviceState.ARMED)).tolist(),
        "step": bus.command_step,
        "lo": bus.raw_range[0],
        "hi": bus.raw_range[1],
    }
    profile = tuple(np.asarray(a).tolist() for a in profile)
    x, raw, n = rows["x"], rows["raw"], len(rows["x"])
    best = (0, 0, False)
    for j in range(n):
        got, tripped = _replay(copy.copy(pid), rows, j, profile)
        if got == n - j or tripped:
            return j, got, tripped
        if got > best[1]:
            best = (j, got, tripped)
        # the hypothesis "still holding at row j": the law with the reference held
        u = pid.update(x[0], x[j])
        if abs(round(u / bus.command_step) - raw[j]) > 1:
            break  # row j answers neither a hold nor the profile from j: no later start
    if best[1] >= min(_MIN_MATCH, n - best[0]):
        return best
    raise CaptureError(
        f"{where}: the commands do not follow this test profile with these gains from any "
        f"row (at most {best[1]} rows from row {best[0]}): another profile, other gains "
        "(--set), or another table"
    )


def rebuild(
    bus: BusRun, params: SystemParameters, profile: TestProfile | None, *, where: str
) -> Rebuilt:
    """The run-log channels of ``bus``: the bus's own values, with the reference and the
    controller's state rebuilt.

    With a test profile the reference is the profile's, started where the commands
    follow it through the controller's law (:class:`stsi_hil.pid.PID` with the profile's
    gains on the table); without one, a proportional loop's reference is recovered from
    each command, r = x + u·V/(CF·Gp), to the command's quantization.

    Raises
    ------
    CaptureError
        The commands do not follow the profile (another profile, gains or table).
    """
    T = bus.period
    n = len(bus)
    x, u = bus.table_displacement, bus.command
    armed = bus.device_state == int(DeviceState.ARMED)
    gains = profile.gains(params) if profile is not None else None
    if gains is None:
        gains = PIDGains(Gp=params.Gp, CF=params.CF)
    p_only = not (gains.Ki or gains.Kd or gains.Kvf or gains.Kaf)
    inverted = x + u * params.volts_per_full_opening / (gains.CF * gains.Gp) if p_only else None
    state = np.full(n, float(State.RUNNING))
    if profile is None:
        if not p_only:
            raise CaptureError(
                f"{where}: without --test only a proportional loop's reference can be recovered"
            )
        ref_src = "recovered from the commands: r = x + u·V/(CF·Gp) (no test profile)"
        start, followed, tripped, reference, meta = 0, n, False, inverted, {}
    else:
        exc = profile.reference(1.0 / T)
        r = exc.displacement
        rd = np.gradient(r, T)
        rdd = np.gradient(rd, T)
        pid = _pid(params, gains, T)
        pid.reset(float(x[0]))
        start, followed, tripped = _find_start(bus, pid, (r, rd, rdd), where)
        reference = np.empty(n)
        reference[:start] = x[0]  # held position armed until the start
        k = np.arange(followed)
        reference[start : start + followed] = x[start] + r[np.minimum(k, r.size - 1)]
        rest = slice(start + followed, n)
        reference[rest] = inverted[rest] if inverted is not None else x[start] + r[-1]
        state[:start] = float(State.ARMED)
        ref_src = f"rebuilt from test profile {profile.name} ({profile.path.name}), not on the bus"
        meta = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in exc.meta.items()}
    end = State.COMPLETE
    off = start + followed
    left = np.nonzero(~armed[start:])[0]
    if left.size and start + left[0] < n:
        state[start + left[0] :] = float(State.TRIPPED)
        end = State.TRIPPED
    elif off < n:
        state[off:] = float(State.ABORTING)
        end = State.ABORTING
    if end == State.COMPLETE and profile is not None:
        # the run engine logs the cycles after the program's last sample (settling) COMPLETE
        state[min(start + r.size, n) :] = float(State.COMPLETE)
    channels = {
        "time": np.arange(n) * T,
        "reference": reference,
        "command": u,
        "table_displacement": x,
        "table_acceleration": bus.table_acceleration,
        "load_pressure": bus.load_pressure,
        "spool": bus.spool,
        "state": state,
    }
    return Rebuilt(channels, start, followed, end, ref_src, meta)
