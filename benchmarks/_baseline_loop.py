"""Today's control loop, frozen as the benchmark baseline (``bench_controller.py``).

A verbatim copy of ``Controller.run`` as it was before the run engine (issue 13: trips,
ramps and logging inline, a velocity-extrapolating ramp to rest), with the safety classes
it used, so that the engine's work per cycle can be measured against it in the same run.
Not used by the application.
"""

from __future__ import annotations

import contextlib
import enum
import gc
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from drivers.device import Device
from drivers.errors import DriverError, DriverTimeoutError
from drivers.protocol import DeviceState
from stsi_hil import __version__
from stsi_hil.errors import StsiError
from stsi_hil.pid import PID
from stsi_hil.runlog import RunLogWriter
from stsi_hil.safety import Limits, preflight
from stsi_hil.testprofile import TestProfile
from stsi_physics.parameters import SystemParameters


class ControllerError(StsiError, RuntimeError):
    """The loop cannot start or lost its device."""


#: m/s² the stroke check assumes the table can brake with when no acceleration limit is
#: declared (about 1 g; an assumption, not a table property)
BRAKE_ACCELERATION = 10.0


class State(enum.IntEnum):
    """Run states (the integer goes into the run log's ``state`` channel)."""

    DISARMED = 0
    ARMED = 1
    RUNNING = 2
    COMPLETE = 3
    ABORTING = 4
    TRIPPED = 5


@dataclass(frozen=True)
class Trip:
    """Why a run tripped: which limit, when, what value."""

    limit: str
    time: float
    value: float
    bound: float
    detail: str = ""

    def __str__(self) -> str:
        if self.detail:
            return f"{self.limit} tripped at t = {self.time:.3f} s: {self.detail}"
        return f"{self.limit} limit tripped at t = {self.time:.3f} s: {self.value:.4g} beyond {self.bound:.4g}"


class LimitMonitor:
    """Checks one cycle of feedback against :class:`Limits`.

    Velocity is the measured one when the device reports it, otherwise a backward
    difference of displacement (one period).
    """

    __slots__ = ("lim", "T", "_x_prev", "_sat_since", "_missing", "margins", "brake_acceleration")

    def __init__(self, limits: Limits, period: float):
        self.lim = limits
        self.T = period
        # deceleration the stroke check assumes for braking: the acceleration limit, or
        # BRAKE_ACCELERATION where the table declares none
        self.brake_acceleration = (
            limits.acceleration if math.isfinite(limits.acceleration) else BRAKE_ACCELERATION
        )
        self._x_prev = None
        self._sat_since = None
        self._missing = 0
        # fraction of each limit used so far (the console shows these)
        self.margins = {"stroke": 0.0, "velocity": 0.0, "acceleration": 0.0, "following_error": 0.0}

    def feedback_missing(self, t: float) -> Trip | None:
        """Count one cycle without fresh feedback; a trip after the configured run."""
        self._missing += 1
        if self._missing >= self.lim.feedback_timeout_cycles:
            return Trip("feedback_timeout", t, self._missing, self.lim.feedback_timeout_cycles)
        return None

    def feedback_ok(self) -> None:
        """Fresh feedback arrived: the run of missing cycles ends."""
        self._missing = 0

    def check(
        self, t: float, r: float, x: float, a: float, saturated: bool, v: float | None = None
    ) -> Trip | None:
        """Check one cycle; returns the first limit exceeded, or None."""
        lim = self.lim
        if v is None:
            v = 0.0 if self._x_prev is None else (x - self._x_prev) / self.T
        self._x_prev = x
        m = self.margins
        # moving outward, the table needs v²/(2a) to stop: trip before the end, not at it
        brake = v * v / (2 * self.brake_acceleration) if x * v > 0 else 0.0
        for name, val, bound in (
            ("stroke", abs(x) + brake, lim.stroke),
            ("velocity", abs(v), lim.velocity),
            ("acceleration", abs(a), lim.acceleration),
            ("following_error", abs(r - x), lim.following_error),
        ):
            frac = val / bound
            if frac > m[name]:
                m[name] = frac
            if val > bound:
                return Trip(name, t, val, bound)
        if saturated:
            if self._sat_since is None:
                self._sat_since = t
            elif t - self._sat_since > lim.saturation_time:
                return Trip("valve_saturation", t, t - self._sat_since, lim.saturation_time)
        else:
            self._sat_since = None
        return None


class RestRamp:
    """Reference from (x0, v0) to rest: raised-cosine velocity decay over ``duration``.

    r(τ) = x0 + v0/2·(τ + D/π·sin(πτ/D)) for 0 ≤ τ ≤ D, then x0 + v0·D/2. Continuous in
    position and velocity at τ = 0 and τ = D; peak deceleration π·|v0|/(2D), kept within half
    the acceleration limit. Moving outward, D is shortened so the stop (x0 + v0·D/2) stays
    within 90 % of the stroke: staying inside the stroke wins over a gentle deceleration.
    """

    def __init__(
        self,
        x0: float,
        v0: float,
        *,
        max_acceleration: float = math.inf,
        min_duration: float = 0.2,
        stroke: float = math.inf,
    ):
        self.x0, self.v0 = float(x0), float(v0)
        need = (
            math.pi * abs(v0) / (2 * max_acceleration) if math.isfinite(max_acceleration) else 0.0
        )
        D = max(min_duration, 2 * need)  # half the limit, for margin
        if math.isfinite(stroke) and self.v0 * self.x0 >= 0 and abs(self.v0) > 0:
            room = max(0.9 * stroke - abs(self.x0), 0.0)
            D = min(D, max(2 * room / abs(self.v0), 0.02))
        self.duration = D

    def __call__(self, tau: float) -> float:
        D = self.duration
        if tau >= D:
            return self.x0 + self.v0 * D / 2
        return self.x0 + 0.5 * self.v0 * (tau + D / math.pi * math.sin(math.pi * tau / D))

    def velocity(self, tau: float) -> float:
        """dr/dτ (m/s): v0·(1 + cos(πτ/D))/2, zero after D."""
        D = self.duration
        return 0.0 if tau >= D else 0.5 * self.v0 * (1 + math.cos(math.pi * tau / D))

    def acceleration(self, tau: float) -> float:
        """d²r/dτ² (m/s²): −v0·π/(2D)·sin(πτ/D), zero after D."""
        D = self.duration
        return 0.0 if tau >= D else -0.5 * self.v0 * math.pi / D * math.sin(math.pi * tau / D)

    def at_rest(self, tau: float) -> bool:
        return tau >= self.duration


#: driver fault codes after which the measured position is not to be trusted
_UNTRUSTED = ("STUCK_SENSOR", "IMPLAUSIBLE_FEEDBACK", "LINK_ERRORS")


class _Cancelled(Exception):
    """The operator aborted before the profile started."""


@dataclass
class LoopStatus:
    """What the loop publishes each cycle for the console (read without locks)."""

    state: State = State.DISARMED
    cycle: int = 0
    total_cycles: int = 0
    time: float = 0.0
    reference: float = 0.0
    displacement: float = 0.0
    error: float = 0.0
    command: float = 0.0  #: valve command u, fraction of full opening
    spool: float = 0.0  #: measured spool position, fraction of full opening
    pressure: float = 0.0
    acceleration: float = 0.0
    margins: dict = field(default_factory=dict)
    overruns: int = 0
    events: list = field(default_factory=list)


@dataclass
class RunResult:
    """Summary of one run (the ``--json`` output of ``stsi run``)."""

    state: str
    trips: list[str]
    samples: int
    run_file: str
    loop: dict
    bus: dict
    preflight: dict
    events: list
    errors: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def _final_name(state: State) -> str:
    """How a run ended: an abort that reached rest is ABORTED."""
    return "ABORTED" if state == State.ABORTING else state.name


def _apply_os_realtime(rt_priority: int | None) -> dict:
    """Ask for what soft real time this OS allows; report what was granted."""
    got = {}
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, {cpus[-1]})
        got["cpu_affinity"] = str(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError) as err:
        got["cpu_affinity"] = f"not granted: {err}"
    if rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(rt_priority)))
            got["scheduler"] = f"SCHED_FIFO priority {rt_priority}"
        except (AttributeError, OSError, PermissionError) as err:
            got["scheduler"] = f"SCHED_FIFO not granted: {err}"
    else:
        got["scheduler"] = "default (SCHED_OTHER); pass rt_priority for SCHED_FIFO"
    gc.collect()
    gc.freeze()
    gc.disable()
    got["gc"] = "frozen and disabled during the run"
    return got


class BaselineController:
    """Runs one test profile on an open device.

    Parameters
    ----------
    device : drivers.device.Device
        Open device (any backend).
    params : SystemParameters
        The table (limits, valve scaling, default gains).
    profile : TestProfile
    run_path : str or Path
        New HDF5 run log file.
    realtime : bool or None
        Pace with the deadline scheduler; default: only when the device is not lockstep.
    rt_priority : int, optional
        Ask for SCHED_FIFO at this priority (realtime only).
    settle_time : float
        s the table must stay at rest (|velocity| < ``rest_velocity``) after the profile
        ends, or the ramp to rest, before the device disarms.
    rest_velocity : float
        m/s below which the table counts as at rest.
    settle_timeout : float
        s after which the loop disarms even if the table has not come to rest (logged).
    limits : Limits, optional
        Default: the table's, tightened by the profile's ``[limits]``.
    reference : numpy.ndarray, optional
        Demanded table displacement (m) at the loop rate, run instead of the profile's
        signal (the profile still gives gains, limits and FRF settings); pre-flight checks it.
    reference_meta : dict, optional
        Facts about that reference kept in the run log (e.g. multisine ``period_samples``).
    """

    def __init__(
        self,
        device: Device,
        params: SystemParameters,
        profile: TestProfile,
        *,
        run_path: str | Path,
        realtime: bool | None = None,
        rt_priority: int | None = None,
        settle_time: float = 0.1,
        rest_velocity: float = 1e-3,
        settle_timeout: float = 5.0,
        limits: Limits | None = None,
        device_url: str = "",
        feedback_timeout_cycles: int | None = None,
        reference: np.ndarray | None = None,
        reference_meta: dict | None = None,
    ):
        self.dev = device
        self.p = params
        self.profile = profile
        self.fs = profile.loop_rate()
        self.T = 1.0 / self.fs
        if device.period and abs(device.period - self.T) > 1e-9:
            raise ControllerError(
                f"profile {profile.name!r} asks for {self.fs:g} Hz but the device runs at {1 / device.period:g} Hz"
            )
        self.realtime = (not device.lockstep) if realtime is None else bool(realtime)
        # a lockstep device answers when it has computed: a short wait under CPU load would
        # hold a stale sample and shift the reference against the plant (runs would not
        # repeat); a real-time device's next tick is one period away
        self._fb_timeout = 0.5 if device.lockstep else max(2 * self.T, 0.05)
        self.rt_priority = rt_priority
        self.settle_cycles = int(round(settle_time * self.fs))
        self.rest_velocity = float(rest_velocity)
        self.settle_timeout_cycles = int(round(settle_timeout * self.fs))
        lim = limits or Limits.for_table(params, **profile.limits)
        if feedback_timeout_cycles is not None:
            lim = Limits(**{**lim.__dict__, "feedback_timeout_cycles": feedback_timeout_cycles})
        self.limits = lim
        self.run_path = Path(run_path)
        self.device_url = device_url or device.url
        self.status = LoopStatus()
        self._abort = threading.Event()
        self._abort_reason = "operator abort"
        self._arm = threading.Event()
        self._start = threading.Event()
        self._last_cycle = 0
        if reference is None:
            exc = profile.reference(self.fs)
            self.reference, self.reference_meta = exc.displacement, exc.meta
        else:  # a drive signal (compensation, certification steps) in place of the profile's
            self.reference = np.asarray(reference, dtype=float)
            self.reference_meta = dict(reference_meta or {})
        self.r_dot = np.gradient(self.reference, self.T)
        self.r_ddot = np.gradient(self.r_dot, self.T)
        self.status.total_cycles = self.reference.size
        # refuse before anything is armed
        self.preflight = preflight(self.reference, self.fs, self.limits, where=str(profile.path))
        self.pid = PID(
            profile.gains(params),
            period=self.T,
            volts_per_full_opening=params.volts_per_full_opening,
            u_max=params.limits.get("max_opening", 1.0),
        )

    def _rest_ramp(self, r: float, rd: float) -> RestRamp:
        """The ramp to rest from reference ``r`` (m) moving at ``rd`` (m/s)."""
        return RestRamp(r, rd, max_acceleration=self.limits.acceleration, stroke=self.limits.stroke)

    def request_abort(self, reason: str = "operator abort") -> None:
        """Ask the loop to ramp to rest and disarm (any thread, any time)."""
        self._abort_reason = reason
        self._abort.set()

    def _device_trip(self, fb, t: float) -> Trip | None:
        """A trip when the device has left ARMED (a device fault or e-stop)."""
        if fb.state == DeviceState.ARMED:
            return None
        fault = self.dev.faults[-1].message if self.dev.faults else "none reported"
        return Trip(
            "device_state",
            t,
            float(fb.state),
            float(DeviceState.ARMED),
            detail=f"device left ARMED: {DeviceState(fb.state).name} (fault {fault})",
        )

    def request_arm(self) -> None:
        """Operator: arm the device (the loop thread does it)."""
        self._arm.set()

    def request_start(self) -> None:
        """Operator: start the profile (after arming)."""
        self._start.set()

    # ---------------------------------------------------------------- the loop
    def run(self, *, gated: bool = False) -> RunResult:
        """Arm, run the profile, ramp to rest, disarm; returns the summary.

        Parameters
        ----------
        gated : bool
            Wait for :meth:`request_arm`, then hold position armed until
            :meth:`request_start` (the operator console). Otherwise arm and start at once.

        Every exit path ends disarmed (or e-stopped if disarming fails) with the run log
        closed; a device error mid-run is recorded as a trip.
        """
        if not gated:
            self._arm.set()
            self._start.set()
        attrs = {
            "table": self.p.table_name,
            "specimen": self.p.specimen_name,
            "device": self.device_url,
            "profile": self.profile.text,
            "profile_name": self.profile.name,
            "software_version": __version__,
            "loop_rate_hz": self.fs,
            "gains": self.profile.gains(self.p).__dict__,
            "volts_per_full_opening": self.p.volts_per_full_opening,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "frf": {k: v for k, v in self.profile.frf.items()},
            "reference_meta": {
                k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in self.reference_meta.items()
            },
        }
        log = RunLogWriter(self.run_path, attrs=attrs)
        os_rt = {}
        gc_was = gc.isenabled()
        affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        if self.realtime:
            os_rt = _apply_os_realtime(self.rt_priority)
            log.event(0.0, "os_realtime", "; ".join(f"{k}: {v}" for k, v in os_rt.items()))
        trips: list[Trip] = []
        lateness: list[float] = []
        response: list[float] = []
        work: list[float] = []
        state = State.DISARMED
        st = self.status
        errors: list[str] = []
        try:
            if self._abort.is_set():
                raise _Cancelled
            while not self._arm.wait(0.05):
                if self._abort.is_set():
                    raise _Cancelled
                self.dev.poll()
            self.dev.arm()
            state = st.state = State.ARMED
            log.event(0.0, "state", "ARMED")
            fb = self.dev.recv_feedback()
            # feedback sampled before the arm took effect still says DISARMED: wait for ARMED
            for _ in range(max(10, int(0.5 * self.fs))):
                if fb.state == DeviceState.ARMED:
                    break
                self.dev.send_command(fb.cycle, 0.0)
                fb = self.dev.recv_feedback(fb.cycle + 1)
            else:
                raise ControllerError(
                    f"{self.device_url}: device acknowledged ARM but its feedback never says ARMED"
                )
            self.pid.reset(fb.table_displacement)
            mon = LimitMonitor(self.limits, self.T)
            x_hold = fb.table_displacement
            k_arm = 0
            while not self._start.is_set():
                # armed: hold position with the loop closed, paced at real time
                if self._abort.is_set():
                    raise _Cancelled
                u = self.pid.update(x_hold, fb.table_displacement)
                trip = mon.check(
                    k_arm * self.T,
                    x_hold,
                    fb.table_displacement,
                    fb.table_acceleration,
                    fb.saturated,
                ) or self._device_trip(fb, k_arm * self.T)
                if trip is not None:
                    trips.append(trip)
                    log.event(k_arm * self.T, "trip", str(trip))
                    raise ControllerError(str(trip))
                self.dev.send_command(fb.cycle, u)
                self._last_cycle = fb.cycle
                log.append(
                    (
                        k_arm * self.T,
                        x_hold,
                        u,
                        fb.table_displacement,
                        fb.table_acceleration,
                        fb.load_pressure,
                        fb.spool,
                        float(state),
                    )
                )
                k_arm += 1
                if self.dev.lockstep:
                    time.sleep(self.T)  # a real-time device paces itself: no sleeping then
                fb = self.dev.recv_feedback(fb.cycle + 1, timeout=self._fb_timeout)
            n = self.reference.size
            ramp: RestRamp | None = None
            ramp_k0 = 0
            x_offset = fb.table_displacement  # the profile runs about where the table stands
            peak = float(np.max(np.abs(x_offset + self.reference)))
            if peak > self.limits.stroke:
                raise ControllerError(
                    f"the table stands at {x_offset * 1e3:.2f} mm: the profile about it would reach "
                    f"{peak * 1e3:.2f} mm, beyond the {self.limits.stroke * 1e3:.1f} mm stroke"
                )
            r_prev, rd_prev = x_offset, 0.0
            n_faults = len(self.dev.faults)
            state = State.RUNNING
            log.event(k_arm * self.T, "state", "RUNNING")
            k = 0
            done_k = None
            t0 = time.monotonic()
            last_fb = fb
            x_last, still = x_offset, 0
            while True:
                t = (k_arm + k) * self.T  # run-log time; k indexes the profile
                w0 = time.perf_counter()  # controller work: reference, PID, limits, encode, log
                # (an in-process device's tick is not in it: its CPU in this thread's sends,
                # as the engine subtracts it)
                d0 = self.dev.device_seconds
                # reference
                if ramp is None and self._abort.is_set() and state == State.RUNNING:
                    state = State.ABORTING
                    ramp, ramp_k0 = self._rest_ramp(r_prev, rd_prev), k
                    log.event(t, "abort", self._abort_reason)
                if ramp is not None:
                    tau = (k - ramp_k0 + 1) * self.T
                    r, rd, rdd = ramp(tau), ramp.velocity(tau), ramp.acceleration(tau)
                    if ramp.at_rest(tau) and done_k is None:
                        done_k = k
                elif k < n:
                    r = x_offset + self.reference[k]
                    rd, rdd = self.r_dot[k], self.r_ddot[k]
                else:
                    r, rd, rdd = x_offset + self.reference[-1], 0.0, 0.0
                    if done_k is None:
                        done_k = k
                x = fb.table_displacement
                u = self.pid.update(r, x, rd, rdd)
                trip = mon.check(t, r, x, fb.table_acceleration, fb.saturated) or self._device_trip(
                    fb, t
                )
                if len(self.dev.faults) > n_faults:
                    new = self.dev.faults[n_faults:]
                    n_faults += len(new)
                    bad = [f for f in new if f.source == "driver" and f.code in _UNTRUSTED]
                    if bad and state in (State.RUNNING, State.ABORTING, State.TRIPPED):
                        # the position itself cannot be trusted: no ramp on it, close the valve
                        trips.append(Trip("sensor", t, 0.0, 0.0, detail=bad[0].message))
                        log.event(t, "trip", str(trips[-1]))
                        state = State.TRIPPED
                        break
                if trip is not None and state == State.RUNNING:
                    trips.append(trip)
                    state = State.TRIPPED
                    log.event(t, "trip", str(trip))
                    ramp, ramp_k0 = self._rest_ramp(r_prev, rd_prev), k
                self.dev.send_command(fb.cycle, u)
                self._last_cycle = fb.cycle
                if (k & 0xFF) == 0 and log.failed is not None and state == State.RUNNING:
                    # the log cannot be written (disk full …): nothing may run unrecorded
                    trips.append(
                        Trip("run_log", t, 0.0, 0.0, detail=f"run log failed: {log.failed}")
                    )
                    state = State.TRIPPED
                    ramp, ramp_k0 = self._rest_ramp(r_prev, rd_prev), k
                if not self.dev.lockstep:
                    # device-paced: the command must reach the device before its next tick
                    response.append(time.monotonic() - fb.received)
                log.append(
                    (t, r, u, x, fb.table_acceleration, fb.load_pressure, fb.spool, float(state))
                )
                work.append(time.perf_counter() - w0 - (self.dev.device_seconds - d0))
                # publish for the console: plain attribute writes
                st.state, st.cycle, st.time, st.reference, st.displacement = state, k, t, r, x
                st.error, st.command, st.spool = r - x, u, fb.spool
                st.pressure, st.acceleration = fb.load_pressure, fb.table_acceleration
                st.margins = mon.margins
                r_prev, rd_prev = r, rd
                if done_k is not None:
                    # disarm only once the table itself is at rest, not just the reference
                    v_meas = (x - x_last) * self.fs
                    still = still + 1 if abs(v_meas) < self.rest_velocity else 0
                    if still >= self.settle_cycles:
                        break
                    if k - done_k >= self.settle_timeout_cycles:
                        log.event(
                            t, "warning", "table not at rest after the settle timeout; disarming"
                        )
                        break
                x_last = x
                k += 1
                if self.realtime and self.dev.lockstep:
                    deadline = t0 + k * self.T
                    now = time.monotonic()
                    if deadline - now > 5e-4:
                        time.sleep(deadline - now - 4e-4)
                    while time.monotonic() < deadline:
                        pass
                    late = time.monotonic() - deadline
                    lateness.append(late)
                try:
                    fb = self.dev.recv_feedback(last_fb.cycle + 1, timeout=self._fb_timeout)
                    if fb.cycle > last_fb.cycle + 1:
                        st.overruns += fb.cycle - last_fb.cycle - 1
                    last_fb = fb
                    mon.feedback_ok()
                except DriverTimeoutError:
                    trip = mon.feedback_missing(t)
                    if trip is not None:
                        trips.append(trip)
                        log.event(t, "trip", str(trip))
                        state = State.TRIPPED
                        raise ControllerError(str(trip)) from None
                    fb = last_fb  # hold the last sample this cycle; counted by the monitor
            if state == State.RUNNING:
                state = State.COMPLETE
            log.event((k_arm + k) * self.T, "state", state.name)
        except _Cancelled:
            log.event(self.status.time, "abort", f"{self._abort_reason} before the run started")
            state = State.ABORTING
        except (DriverError, ControllerError) as err:
            if not trips or str(trips[-1]) != str(err):
                log.event(self.status.time, "error", str(err))
                errors.append(str(err))
            if state in (State.RUNNING, State.ARMED):
                state = State.TRIPPED
        except BaseException as err:
            log.event(self.status.time, "error", f"{type(err).__name__}: {err}")
            state = State.TRIPPED
            raise
        finally:
            self._finish(log, state)
            if self.realtime:
                gc.unfreeze()
                if gc_was:
                    gc.enable()
                if affinity is not None:
                    with contextlib.suppress(OSError):
                        os.sched_setaffinity(0, affinity)
        st.state = state
        return RunResult(
            state=_final_name(state),
            trips=[str(t) for t in trips],
            errors=errors,
            samples=log.samples,
            run_file=str(self.run_path),
            loop=self._loop_stats(lateness, response, work, os_rt),
            bus=self._bus_stats(),
            preflight=self.preflight,
            events=log.events,
        )

    def _finish(self, log: RunLogWriter, state: State) -> None:
        try:
            self.dev.send_command(self._last_cycle, 0.0)
        except DriverError:
            pass
        try:
            self.dev.disarm()
        except DriverError as err:
            log.event(self.status.time, "error", f"disarm failed ({err}); e-stop sent")
            try:
                self.dev.estop()
            except DriverError:
                pass
        log.close(final_state=_final_name(state))

    def _loop_stats(
        self, lateness: list[float], response: list[float], work: list[float], os_rt: dict
    ) -> dict:
        out = {
            "rate_hz": self.fs,
            "realtime": self.realtime or not self.dev.lockstep,
            "overruns": self.status.overruns,
            **os_rt,
        }
        if work:
            wk = np.asarray(work)
            out.update(
                work_p50_us=float(np.percentile(wk, 50) * 1e6),
                work_p99_us=float(np.percentile(wk, 99) * 1e6),
                work_p999_us=float(np.percentile(wk, 99.9) * 1e6),
                work_max_us=float(wk.max() * 1e6),
                work_cycles=len(wk),
            )
        if response:  # device-paced: time from feedback arrival to command sent
            rs = np.asarray(response)
            out.update(
                response_p50_us=float(np.percentile(rs, 50) * 1e6),
                response_p99_us=float(np.percentile(rs, 99) * 1e6),
                response_max_us=float(rs.max() * 1e6),
                missed_ticks=int(np.sum(rs > self.T)),
            )
        if lateness:  # host-paced: how late each cycle started against its deadline
            lat = np.asarray(lateness)
            out.update(
                late_p50_us=float(np.percentile(lat, 50) * 1e6),
                late_p99_us=float(np.percentile(lat, 99) * 1e6),
                late_max_us=float(lat.max() * 1e6),
                within_100us=float(np.mean(lat < 1e-4)),
                overruns=int(np.sum(lat > self.T)) + self.status.overruns,
            )
        return out

    def _bus_stats(self) -> dict:
        s = self.dev.stats
        keys = [
            k for k in dir(s) if not k.startswith("_") and isinstance(getattr(s, k), (int, float))
        ]
        return {k: getattr(s, k) for k in keys}
