"""The run engine: one test profile through the device layer, in explicit phases.

Phases (:class:`Phase`)::

    IDLE ─arm─► ARMING ─► PRE_HOLD ─start─► RUN ⇄ (hold / resume / level)
                            │  ▲                │
                            ▼  │                ▼ end, abort, limit trip
                           RETURN             STOP ─► SETTLE ─┬─► POST_HOLD ⇄ RETURN
                                                              │        │
                                                              └────────┴─► DISARM

* **IDLE** waits for the operator's arm (``gated``) — an abort here never arms;
* **ARMING** arms the device and waits for feedback that says ARMED;
* **PRE_HOLD** holds the table where it stands with the loop closed until the start; a
  return to zero or to a named position (:class:`~stsi_hil.run.program.Move`) may run
  here;
* **RUN** plays the test (:class:`~stsi_hil.run.program.Program`) about where the table
  stood; hold, resume and level steps fade its amplitude;
* **STOP** tapers the amplitude to the test's mean (the end of a test that ends moving,
  an abort, the run log failing: the stop window; a limit trip: the shorter trip window);
* **SETTLE** holds until the table is at rest;
* **POST_HOLD** (console) keeps holding, armed, until the operator disarms; a return may
  run here; unattended runs may return to a position (``return_to``) instead;
* **DISARM** closes the valve and disarms (e-stop if the device does not answer).

Per cycle k (period T), one small function on plain floats::

    fb_k ← device feedback sampled at k·T
    r_k  ← the phase's reference generator          (program / hold / move)
    u_k  ← PID(r_k, x_k)                            valve command, fraction of full opening
    interlocks: measure the signals, evaluate the declared checks
    send u_k (0 when an interlock closes the valve)
    cycle → listeners (run log, console ring, …)

Interlocks are declared (:mod:`stsi_hil.run.interlocks`), each with its tier: ``TAPER``
(limits: the program tapers fast to its mean, then the device disarms), ``CLOSE_VALVE``
(no or implausible feedback, the device left ARMED, the link failed: valve closed and the
device disarmed at once), ``INDICATE`` (reported, the run goes on). An e-stop
(:meth:`RunEngine.request_estop`) is not an abort: it e-stops the device at once, with no
taper, and says so. Every exit path ends disarmed (or e-stopped) with the listeners
finished (the run log closed).

Clocks: with a lockstep device the loop runs as fast as the device answers (CI), giving
the CPU up between cycles (``os.sched_yield``: the host's other jobs run there, not inside a
cycle's work); with ``realtime=True`` the host paces itself with a deadline scheduler on the monotonic clock
(:mod:`stsi_hil.run.pacing`: the lockstep device's answer read in the slack, then a sleep
to just before the deadline and a spin holding the GIL; deadlines t0 + j·T, no drift; a
stall longer than a period skips the deadlines it missed, as cyclictest does) and counts
late and missed deadlines. Python on a general-purpose kernel is soft real time: the loop
asks for a frozen garbage collector, 1 ns timer slack and (``rt_priority``) SCHED_FIFO,
and the run log records what the OS granted. The device-side watchdog is the safety net.

Thread model: one loop thread runs :meth:`RunEngine.run`; any other thread (console,
signal handler) calls the ``request_*`` methods, which answer at once with the reason a
request cannot be taken now (or None) and queue it for the loop; the loop publishes a
:class:`LoopStatus` snapshot each cycle.
"""

from __future__ import annotations

import collections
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

from drivers.device import Device, Feedback
from drivers.errors import DriverError, DriverFaultError, DriverOwnedError, DriverTimeoutError
from drivers.protocol import DeviceState
from stsi_hil import __version__
from stsi_hil.errors import ProfileError, StsiError
from stsi_hil.pid import PID
from stsi_hil.run import messages
from stsi_hil.run.interlocks import (
    InterlockBank,
    Tier,
    default_checks,
    sensor_model,
    stroke_brake,
    stroke_margin,
)
from stsi_hil.run.listeners import Listener, LoopTiming
from stsi_hil.run.pacing import DEFAULT as DEFAULT_PACING
from stsi_hil.run.pacing import DeadlinePacer, PacingOptions
from stsi_hil.run.program import Brake, Hold, Move, Program
from stsi_hil.runlog import RunLogInline, RunLogProcess, RunLogWriter
from stsi_hil.safety import Limits, ReturnLimits, State, Trip, level_ceiling, preflight
from stsi_hil.testprofile import TestProfile
from stsi_physics.parameters import SystemParameters

__all__ = [
    "RunEngine",
    "Phase",
    "LoopStatus",
    "RunResult",
    "ControllerError",
    "NAMED_POSITIONS",
]


class ControllerError(StsiError, RuntimeError):
    """The loop cannot start or lost its device."""


class Phase(enum.Enum):
    """Where the engine is (module docstring)."""

    IDLE = "idle"
    ARMING = "arming"
    PRE_HOLD = "pre-hold"
    RUN = "run"
    STOP = "stop"
    SETTLE = "settle"
    POST_HOLD = "post-hold"
    RETURN = "return"
    DISARM = "disarm"
    DONE = "done"


#: named positions a return may go to, besides a length: ``zero`` (the centre of the
#: stroke) and ``start`` (where the table stood when it was armed)
NAMED_POSITIONS = ("zero", "start")

_ARMED = DeviceState.ARMED
_LEVEL_EPS = 1e-9
_sched_yield = getattr(os, "sched_yield", None)  # POSIX
_perf_counter = time.perf_counter


class _Cancelled(Exception):
    """The operator aborted before the device was armed."""


class _Leave(Exception):
    """Leave the cycling phases now (valve closed by an interlock, e-stop, abort while
    holding): go to DISARM."""


@dataclass
class LoopStatus:
    """What the loop publishes each cycle (read without locks by the console).

    ``cycle`` and ``total_cycles`` count the program's samples; ``time`` is the run-log
    time (from arming).
    """

    state: State = State.DISARMED
    phase: Phase = Phase.IDLE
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
    device_state: DeviceState | None = None
    supply_low: bool = False
    level: float = 1.0
    held: bool = False
    moving_to: float | None = None
    overruns: int = 0
    fs: float = 1000.0
    final_state: str | None = None
    final_position: float | None = None
    message: str = ""
    events: list = field(default_factory=list)
    margins: dict = field(default_factory=dict)

    @property
    def elapsed(self) -> float:
        """Program time played (s), never past its length."""
        return min(self.cycle, self.total_cycles) / self.fs

    @property
    def remaining(self) -> float:
        """Program time left (s), never negative."""
        return max(self.total_cycles - self.cycle, 0) / self.fs

    @property
    def percent(self) -> float:
        """Share of the program played (%), 0 … 100."""
        return 100.0 * min(self.cycle, self.total_cycles) / max(self.total_cycles, 1)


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
    final_position_m: float | None = None
    stop: dict = field(default_factory=dict)
    #: why the run log could not be written (None when it was): the file then holds the
    #: ``samples`` cycles written before the failure, ``complete = False``
    log_error: str | None = None
    #: per sensor channel: what judged it, or ``not judged`` and why
    sensors: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def _final_name(state: State) -> str:
    """How a run ended: an abort that reached rest is ABORTED."""
    if state == State.ABORTING:
        return "ABORTED"
    if state in (State.RUNNING, State.HOLDING, State.ARMED, State.RETURNING):
        return "ABORTED"  # left before the program reached its end
    return state.name


def _apply_os_realtime(rt_priority: int | None, pacing: PacingOptions = DEFAULT_PACING) -> dict:
    """Ask for what soft real time this OS allows; report what was granted."""
    got = {}
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1 and pacing.pin_cpu:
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
    if pacing.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        got["gc"] = "frozen and disabled during the run"
    else:
        got["gc"] = "left running"
    return got


def resolve_position(target, stroke: float, *, start: float | None = None) -> float:
    """A return target as m: ``zero``, ``start`` or a number (m).

    Raises
    ------
    ProfileError
        A target outside the stroke, or an unknown name.
    """
    if isinstance(target, str):
        if target == "zero":
            x = 0.0
        elif target == "start":
            if start is None:
                raise ProfileError("return to 'start': the table has not been armed yet")
            x = float(start)
        else:
            raise ProfileError(
                f"return target {target!r}: not a position (use {', '.join(NAMED_POSITIONS)} "
                "or a length such as 5mm)"
            )
    else:
        x = float(target)
    if not math.isfinite(x) or (math.isfinite(stroke) and abs(x) > stroke):
        raise ProfileError(
            f"return target {x * 1e3:.4g} mm is outside the ±{stroke * 1e3:.4g} mm stroke"
        )
    return x


class RunEngine:
    """Runs one test profile on an open device.

    Parameters
    ----------
    device : drivers.device.Device
        Open device (any backend).
    params : SystemParameters
        The table (limits, valve scaling, default gains, return speed).
    profile : TestProfile
    run_path : str or Path
        New HDF5 run log file.
    realtime : bool or None
        Pace with the deadline scheduler; default: only when the device is not lockstep.
    rt_priority : int, optional
        Ask for SCHED_FIFO at this priority (realtime only).
    pacing : PacingOptions, optional
        How the host paces a real-time run (:mod:`stsi_hil.run.pacing`; default
        :data:`stsi_hil.run.pacing.DEFAULT`).
    settle_time : float
        s the table must stay at rest (|velocity| < ``rest_velocity``) after a stop, or
        after a return, before the engine goes on.
    rest_velocity : float
        m/s below which the table counts as at rest.
    settle_timeout : float
        s after which the engine goes on even if the table has not come to rest (logged).
    limits : Limits, optional
        Default: the table's, tightened by the profile's ``[limits]``.
    feedback_timeout_cycles : int, optional
        Overrides the limits' value.
    reference : numpy.ndarray, optional
        Demanded table displacement (m) at the loop rate, run instead of the profile's
        signal (the profile still gives gains, limits, stop windows and FRF settings).
    reference_meta : dict, optional
        Facts about that reference kept in the run log (e.g. multisine ``period_samples``).
    level : float, optional
        Initial level (1 = 100 %), within the profile's ``[level]`` range and the limits.
    start_at : str or float, optional
        Before the start, move to this position (``zero`` or m) and settle there, so that
        the test runs about it rather than about wherever the table stands.
    return_to : str or float, optional
        Unattended: after the run has stopped and settled, move to this position (``zero``,
        ``start`` or m) before disarming.
    hold_after : bool
        After the run, hold armed until :meth:`request_disarm` (the console), up to
        ``post_hold_timeout`` s.
    listeners : sequence of Listener
        Besides the run log (console ring, event pane …).
    """

    #: who writes the run log: "process" (:class:`RunLogProcess`, no HDF5 call in this
    #: process while the loop runs), "thread" (:class:`RunLogWriter`), "inline"
    #: (:class:`RunLogInline`: the loop thread writes a block of whole chunks every 1,024
    #: cycles, no other thread to take the GIL), None: the process for a real-time run,
    #: inline for a lockstep one (no deadline to protect: docs/controller.md)
    log_writer: str | None = None

    def __init__(
        self,
        device: Device,
        params: SystemParameters,
        profile: TestProfile,
        *,
        run_path: str | Path,
        realtime: bool | None = None,
        rt_priority: int | None = None,
        pacing: PacingOptions | None = None,
        settle_time: float = 0.1,
        rest_velocity: float = 1e-3,
        settle_timeout: float = 5.0,
        limits: Limits | None = None,
        device_url: str = "",
        feedback_timeout_cycles: int | None = None,
        reference: np.ndarray | None = None,
        reference_meta: dict | None = None,
        level: float | None = None,
        start_at: str | float | None = None,
        return_to: str | float | None = None,
        hold_after: bool = False,
        post_hold_timeout: float = 600.0,
        listeners=(),
    ):
        self.dev = device
        self.p = params
        self.profile = profile
        self.fs = profile.loop_rate()
        self.T = 1.0 / self.fs
        if device.period and abs(device.period - self.T) > 1e-9:
            raise ControllerError(
                f"profile {profile.name!r} asks for {self.fs:g} Hz but the device runs at "
                f"{1 / device.period:g} Hz"
            )
        self.realtime = (not device.lockstep) if realtime is None else bool(realtime)
        # a lockstep device answers when it has computed: a short wait under CPU load would
        # hold a stale sample and shift the reference against the plant (runs would not
        # repeat); a real-time device's next tick is one period away
        self._fb_timeout = 0.5 if device.lockstep else max(2 * self.T, 0.05)
        self.rt_priority = rt_priority
        self.pacing = pacing or DEFAULT_PACING
        self.settle_cycles = int(round(settle_time * self.fs))
        self.rest_velocity = float(rest_velocity)
        self.settle_timeout_cycles = int(round(settle_timeout * self.fs))
        self.post_hold_cycles = int(round(post_hold_timeout * self.fs))
        lim = limits or Limits.for_table(params, **profile.limits)
        if feedback_timeout_cycles is not None:
            lim = Limits(**{**lim.__dict__, "feedback_timeout_cycles": feedback_timeout_cycles})
        self.limits = lim
        self.return_limits = ReturnLimits.for_table(params, lim)
        self.run_path = Path(run_path)
        self.device_url = device_url or device.url
        self._init_reference(reference, reference_meta)
        self._init_level(level)
        self._init_positions(start_at, return_to)
        self.hold_after = bool(hold_after)
        self.extra_listeners = list(listeners)
        self.checks = default_checks(self.limits, period=self.T)
        # the stroke stop brakes (program.Brake) at what the actuator can deliver, through
        # the loop's inverse; the stroke check predicts where that brake comes to rest
        self.brake_acceleration, self.loop_inverse, self.brake_shortest = stroke_brake(
            params, profile.gains(params), self.limits
        )
        self.interlocks = self._bank = InterlockBank(
            self.checks,
            self.T,
            brake_acceleration=self.brake_acceleration,
            brake_shortest=self.brake_shortest,
            brake_margin=stroke_margin(self.loop_inverse),
            device=device,
            model=sensor_model(params),
        )
        self.pid = PID(
            profile.gains(params),
            period=self.T,
            volts_per_full_opening=params.volts_per_full_opening,
            u_max=params.limits.get("max_opening", 1.0),
        )
        self.status = LoopStatus(total_cycles=self.reference.size, fs=self.fs, level=self.level)
        self.timing = LoopTiming()
        self._work = self.timing.work  # the cycle's one call for its timing
        self.phase = Phase.IDLE
        self._init_loop_state()

    def _init_reference(self, reference, reference_meta) -> None:
        """The reference (m) the run follows, the profile's or a given drive, and what is
        read off it: preflight, stop windows, lowest frequency (Hz)."""
        if reference is None:
            exc = self.profile.reference(self.fs)
            self.reference, self.reference_meta = exc.displacement, exc.meta
        else:  # a drive signal (compensation, certification steps) in place of the profile's
            self.reference = np.asarray(reference, dtype=float)
            self.reference_meta = dict(reference_meta or {})
        self._ceilings: dict[float, float] = {}
        where = str(self.profile.path)
        self.preflight = preflight(self.reference, self.fs, self.limits, where=where)
        # stop windows: declared or from the test's lowest band; refused when longer than it
        self.stop_window, self.trip_window = self.profile.stop_windows(self.reference, self.fs)
        try:
            f_low = self.profile.lowest_frequency(self.reference, self.fs)
        except ValueError:
            f_low = 1.0
        self.lowest_frequency = f_low

    def _init_level(self, level) -> None:
        """The test level (fraction of the profile's reference) and its range and step."""
        lv = self.profile.level
        self.level_range = (lv["min"] / 100.0, lv["max"] / 100.0)
        self.level_step = lv["step"] / 100.0
        self.level = 1.0 if level is None else float(level)
        self._check_level(self.level, x0=0.0, what="--level")

    def _init_positions(self, start_at, return_to) -> None:
        """Where the table moves before the program and returns to after it; a position
        outside the stroke is refused before anything moves."""
        self.start_at = None
        if start_at is not None:
            if start_at == "start":
                raise ProfileError("start_at 'start' is where the table stands already")
            self.start_at = resolve_position(start_at, self.limits.stroke)
        self.return_to = return_to
        if return_to is not None and return_to != "start":
            # a target outside the stroke is refused before anything moves
            resolve_position(return_to, self.limits.stroke)

    def _init_loop_state(self) -> None:
        """The loop's own state before a run: requests, state machine, feedback, trips,
        listeners, timing."""
        self._requests: collections.deque = collections.deque()
        self._arm_req = threading.Event()
        self._start_req = threading.Event()
        self._abort_reason: str | None = None
        self._estop: tuple[str, bool] | None = None
        self._estop_sent = False
        self._loop_ident: int | None = None  # the thread running run()
        #: the refusal, when the device was armed by another controller (nothing ran)
        self.arm_refused: DriverOwnedError | None = None
        self._skipped = 0  # device cycles the last receive skipped (a stall)
        self._sent_cycle: int | None = None  # the cycle of the last command sent
        self._state = State.DISARMED
        self._state_f = float(State.DISARMED)
        self._k = 0
        self._fb: Feedback | None = None
        self._last: Feedback | None = None
        self._start_x: float | None = None
        self.program: Program | None = None
        self._gen = None
        self._trips: list[Trip] = []
        self._tripped: set[int] = set()
        self._errors: list[str] = []
        self._events: list[dict] = []
        self._close_valve = False
        self._leave_after_settle = False
        self._log: RunLogWriter | None = None
        self._cycle_fns: tuple = ()
        self._event_fns: tuple = ()
        self._pace_rt = False
        self._pacer: DeadlinePacer | None = None
        self._t0 = 0.0
        self._record_work = False
        self._gated = False
        self._armed_at = math.inf
        # a lockstep loop without a deadline grid never sleeps: it yields between cycles
        self._yield_cpu = self.dev.lockstep and not self.realtime and _sched_yield is not None

    # ------------------------------------------------------------------ requests (any thread)
    def request_arm(self) -> str | None:
        """Operator: arm the device (the loop thread does it)."""
        if self._arm_req.is_set():
            return "already armed" if self.phase != Phase.IDLE else "arming already"
        self._arm_req.set()
        return None

    def request_start(self) -> str | None:
        """Operator: start the program (armed, holding, not moving)."""
        why = self.refusal("start")
        if why is None:
            self._start_req.set()
        return why

    def request_abort(self, reason: str = "operator abort") -> str | None:
        """Stop now: before arming, never arm; holding, disarm; running, taper the program
        to the test's mean over the stop window, then disarm (any thread, any time)."""
        if self._abort_reason is None:
            self._abort_reason = reason
        self._requests.append(("abort", reason))
        return None

    def request_estop(self, reason: str = "operator e-stop", *, defer: bool = False) -> str | None:
        """Emergency stop (no taper): the valve closes and the run ends. From an operator's
        thread the device is e-stopped at once from that thread. With ``defer`` (a signal
        handler: it may have interrupted a send that holds the driver's lock, so no driver
        I/O there) or on the loop's own thread, the request is only recorded: the loop sends
        the ESTOP at its next step (within one cycle or its feedback timeout)."""
        self._estop_sent = True  # before the device hears it: its ESTOP is then no trip
        if defer or threading.get_ident() == self._loop_ident:
            if self._estop is None:
                self._estop = (reason, None)  # None: not sent yet (the loop sends it)
        else:
            confirmed = False
            with contextlib.suppress(DriverError):
                confirmed = bool(self.dev.estop())
            self._estop = (reason, confirmed)
        self._requests.append(("estop", reason))
        return None

    def _send_estop(self) -> None:
        """Send a recorded e-stop request not sent yet (loop thread)."""
        est = self._estop
        if est is not None and est[1] is None:
            confirmed = False
            with contextlib.suppress(DriverError):
                confirmed = bool(self.dev.estop())
                # a device opened on another thread (the console's) leaves its frames to
                # this loop thread, the estop's wait included: the answer is read here
                t_end = time.monotonic() + 0.2
                while not confirmed and time.monotonic() < t_end:
                    self.dev.poll(0.01)
                    confirmed = self.dev.state == DeviceState.ESTOP
            self._estop = (est[0], confirmed)

    def request_hold(self) -> str | None:
        """Hold the program: its amplitude settles to the running mean, its clock stops."""
        return self._queue("hold")

    def request_resume(self) -> str | None:
        """Continue a held program from where it froze."""
        return self._queue("resume")

    def request_level(self, steps: int) -> str | None:
        """Step the level by ``steps`` level steps (+1 up, −1 down)."""
        return self._queue("level", int(steps))

    def request_return(self, target: str | float = "zero") -> str | None:
        """Move to zero, ``start`` or a position (m) at the table's return velocity and
        acceleration; refused unless armed and not running."""
        return self._queue("return", target)

    def request_disarm(self) -> str | None:
        """End the post-run hold (disarm)."""
        return self._queue("disarm")

    def _queue(self, name: str, arg=None) -> str | None:
        why = self.refusal(name, arg)
        if why is None:
            self._requests.append((name, arg))
        return why

    def refusal(self, name: str, arg=None) -> str | None:
        """Why request ``name`` cannot be taken in the current phase, or None."""
        ph = self.phase
        prog = self.program
        if ph in (Phase.DISARM, Phase.DONE):
            return "the run has ended"
        if name == "start":
            if ph == Phase.IDLE:
                return "arm first"
            if ph == Phase.ARMING:
                return "arming: wait until the device says ARMED"
            if ph == Phase.RETURN:
                return "the table is moving: wait for the return to end"
            if ph != Phase.PRE_HOLD:
                return "the program has already run"
            return None
        if name in ("hold", "resume", "level"):
            if ph != Phase.RUN or prog is None:
                if ph in (Phase.STOP, Phase.SETTLE):
                    return "the program is stopping"
                return "the program is not running"
            if prog.stopping:
                return "the program is stopping"
            if name == "hold" and (prog.held or (prog.fading and not prog.advancing)):
                return "already held"
            if name == "resume" and prog.advancing and not self._holding:
                return "not held"
            if name == "level":
                new = prog.level + int(arg or 0) * self.level_step
                return self._level_refusal(new, x0=prog.x0)
            return None
        if name == "return":
            if ph in (Phase.IDLE, Phase.ARMING):
                return "the device is not armed: arm it first (a return moves the table)"
            if ph in (Phase.RUN, Phase.STOP, Phase.SETTLE):
                return "the program is running or stopping: wait until it has stopped"
            if ph == Phase.RETURN:
                return "already moving"
            try:
                resolve_position(arg, self.limits.stroke, start=self._start_x)
            except ProfileError as err:
                return str(err)
            return None
        if name == "disarm":
            return None if ph == Phase.POST_HOLD else "disarm comes after the run (or abort)"
        return f"unknown request {name!r}"

    @property
    def _holding(self) -> bool:
        prog = self.program
        return prog is not None and (not prog.advancing or (prog.fading and prog._freeze))

    # ------------------------------------------------------------------ levels
    def _level_refusal(self, level: float, *, x0: float) -> str | None:
        lo, hi = self.level_range
        if level < lo - _LEVEL_EPS or level > hi + _LEVEL_EPS:
            return (
                f"level {100 * level:.0f} % is outside the profile's range "
                f"{100 * lo:.0f} … {100 * hi:.0f} %"
            )
        ceiling = self._ceilings.get(x0)
        if ceiling is None:  # once per position: the whole reference is scanned
            ceiling = self._ceilings[x0] = level_ceiling(
                self.reference, self.fs, self.limits, x0=x0
            )
        if level > ceiling * (1 + 1e-9):
            return (
                f"level {100 * level:.0f} % would exceed the table's limits "
                f"(at most {100 * ceiling:.0f} % here)"
            )
        return None

    def _check_level(self, level: float, *, x0: float, what: str) -> None:
        why = self._level_refusal(level, x0=x0)
        if why is not None:
            raise ProfileError(f"{self.profile.path}: {what}: {why}")

    # ------------------------------------------------------------------ events
    def _event(self, kind: str, message: str, **extra) -> None:
        ev = {"time": self._k * self.T, "kind": kind, "message": message, **extra}
        self._events.append(ev)
        self.status.events = self._events
        if kind in ("trip", "abort", "estop", "error", "indicate", "refused", "warning"):
            self.status.message = message
        for f in self._event_fns:
            f(ev)

    def _set_state(self, state: State) -> None:
        self._state = state
        self._state_f = float(state)
        self.status.state = state

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, gen) -> None:
        """One control cycle on reference generator ``gen``."""
        fb = self._fb
        dev = self.dev
        w0 = _perf_counter()
        d0 = dev.device_seconds  # an in-process device ticking in our send: not ours
        r = gen.step()
        x = fb.table_displacement
        a = fb.table_acceleration
        u = self.pid.update(r, x, gen.rd, gen.rdd)
        bank = self._bank
        bank.measure(
            r,
            x,
            a,
            fb.saturated,
            fb.state == _ARMED,
            fb.command_held,
            fb.supply_low,
            None,
            self._skipped,
        )
        hit = bank.evaluate()  # every declared check, every cycle
        if hit >= 0:
            u = self._on_trip(hit, u)
        cycle = fb.cycle
        try:
            dev.send_command(cycle, u)
        except DriverFaultError:
            if not self._close_valve:  # the link check closes the valve this very cycle
                raise
        self._sent_cycle = cycle
        k = self._k
        t = k * self.T
        p, spool = fb.load_pressure, fb.spool
        row = (t, r, u, x, a, p, spool, self._state_f)
        for f in self._cycle_fns:
            f(row)
        self._k = k + 1
        st = self.status
        st.time, st.reference, st.displacement, st.command = t, r, x, u
        st.acceleration, st.pressure, st.spool, st.error = a, p, spool, r - x
        st.device_state, st.supply_low = fb.state, fb.supply_low
        if self._record_work:
            # the device's CPU in our send is its work: recorded apart, not in ours
            dev_s = dev.device_seconds - d0
            self._work(_perf_counter() - w0 - dev_s, dev_s)
        if bank.indicated:
            self._indications()
        if self._close_valve:
            raise _Leave
        self._fb = self._receive()

    def _receive(self) -> Feedback:
        """The next cycle's feedback (the last one held when it does not come); host-paced,
        also the wait for the next deadline."""
        pacer = self._pacer if self._pace_rt else None
        if pacer is None:
            if self._yield_cpu:
                # lockstep: give the CPU up here, between cycles, so that the kernel runs
                # the host's other jobs now rather than preempting a later cycle's work
                _sched_yield()
            return self._next_feedback()
        if pacer.opt.feedback_first:
            # a lockstep device answers the command just sent: take its answer in the
            # slack before the deadline, so the cycle's work starts at the deadline
            fb = self._next_feedback()
            pacer.feedback_received()
            pacer.wait()
            return fb
        pacer.wait()
        fb = self._next_feedback()
        pacer.feedback_received()
        return fb

    def _next_feedback(self) -> Feedback:
        last = self._last
        try:
            fb = self.dev.recv_feedback(last.cycle + 1, timeout=self._fb_timeout)
        except DriverTimeoutError:
            self._bank.missing += 1  # the feedback_timeout check trips on the n-th
            self._skipped = 0
            return last
        except DriverFaultError:
            self._skipped = 0
            return last  # the link check sees the latched fault next cycle
        if not self.dev.lockstep:
            self.timing.add("response", time.monotonic() - fb.received)
        skipped = fb.cycle - last.cycle - 1
        if skipped > 0:
            self.status.overruns += skipped
        self._skipped = max(skipped, 0)
        self._last = fb
        self._bank.missing = 0
        return fb

    # ------------------------------------------------------------------ slow paths
    def _on_trip(self, i: int, u: float) -> float:
        """A declared check tripped: act by its tier; returns the command to send."""
        bank = self._bank
        c = bank.checks[i]
        if i in self._tripped and c.tier < Tier.CLOSE_VALVE:
            return u
        if c.signal == "device_not_armed" and self._estop_sent:
            # the device left ARMED on our own e-stop before its request reached the loop:
            # the e-stop, not a trip (the requesting thread queues it within moments)
            t_end = time.monotonic() + 1.0
            while not self._requests and time.monotonic() < t_end:
                time.sleep(1e-3)
            self._requests_pending()  # records the e-stop and leaves
        self._tripped.add(i)
        value = bank.signal(c.signal)
        t = self._k * self.T
        fb = self._fb
        if c.tier >= Tier.CLOSE_VALVE:
            if c.tier >= Tier.ESTOP:
                with contextlib.suppress(DriverError):
                    self.dev.estop()
            action = messages.VALVE_CLOSED
            self._close_valve = True
            u = 0.0
        elif (
            self.phase in (Phase.RUN, Phase.STOP)
            and c.name == "stroke"
            and self.program is not None
        ):
            # a taper lets the table finish its swing: brake it within the predicted stop
            action = messages.BRAKED.format(acceleration=self.brake_acceleration)
            prog = self.program
            r0 = self.status.reference + 2.0 * self.T * prog.rd  # the program's next sample
            prog.brake(
                Brake(
                    fb.table_displacement,
                    bank.velocity,
                    r0,
                    acceleration=self.brake_acceleration,
                    a0=fb.table_acceleration,
                    inverse=self.loop_inverse,
                    shortest=self.brake_shortest,
                    period=self.T,
                )
            )
            self.phase = Phase.STOP
        elif self.phase in (Phase.RUN, Phase.STOP) and self.program is not None:
            action = messages.TAPER_DONE.format(window=self.trip_window)
            self.program.stop(self.trip_window)
            self.phase = Phase.STOP
        elif self.phase == Phase.RETURN and isinstance(self._gen, Move):
            action = "The move was halted at its acceleration limit; the device then disarms."
            self._gen.halt()
            self._leave_after_settle = True
        else:
            action = messages.HELD_STILL
            self._close_valve = True
        fault = self._newest_device_fault() if c.signal == "device_not_armed" else None
        detail = bank.detail.get(c.signal, "")
        link = getattr(self.dev, "link_fault", None)
        if c.signal == "link_fault" and link is not None:
            detail = link.message.split(";")[0]  # what the driver saw, not its advice again
        text = messages.trip_message(
            c,
            value,
            t,
            action=action,
            detail=detail,
            device_state=fb.state,
            fault=fault,
        )
        self._trips.append(Trip(c.name, t, value, c.bound, detail=text))
        if self._state not in (State.TRIPPED, State.ESTOPPED):
            self._set_state(State.TRIPPED)
        self._event("trip", text, check=c.name, tier=c.tier.name)
        return u

    def _newest_device_fault(self):
        """The device's own fault report since arming (waiting up to 0.1 s for it: the
        feedback that says FAULT may come before the FAULT frame)."""
        for attempt in range(6):
            for f in reversed(self.dev.faults):
                if f.received < self._armed_at:
                    break
                if f.source == "device":
                    return f
            if attempt < 5:
                with contextlib.suppress(DriverError):
                    self.dev.poll(0.02)
        return None

    def _indications(self) -> None:
        bank = self._bank
        t = self._k * self.T
        while bank.indicated:
            c = bank.checks[bank.indicated.pop(0)]
            self._event(
                "indicate",
                messages.indication_message(
                    c, bank.signal(c.signal), t, bank.detail.get(c.signal, "")
                ),
                check=c.name,
            )

    def _requests_pending(self) -> None:
        """Take the queued requests (loop thread)."""
        while self._requests:
            name, arg = self._requests.popleft()
            if name == "estop":
                self._record_estop(arg)
                continue
            if name == "abort":
                self._abort(arg)
                continue
            why = self.refusal(name, arg)
            if why is not None:
                self._event("refused", f"{name}: {why}")
                continue
            getattr(self, f"_do_{name}")(arg)
        if self._close_valve:
            raise _Leave

    def _record_estop(self, reason: str) -> None:
        """Send the e-stop if a signal handler only recorded it, then log it (loop thread)."""
        self._send_estop()
        reason, confirmed = self._estop or (reason, False)
        self._set_state(State.ESTOPPED)
        x = self._fb.table_displacement if self._fb is not None else None
        text = messages.estop_message(reason, self._k * self.T, x, confirmed=bool(confirmed))
        self._trips.append(Trip("estop", self._k * self.T, 0.0, 0.0, detail=text))
        self._event("estop", text)
        self._close_valve = True

    def _abort(self, reason: str) -> None:
        t = self._k * self.T
        if self.phase in (Phase.RUN, Phase.STOP) and self.program is not None:
            if self._state not in (State.TRIPPED, State.ESTOPPED, State.COMPLETE):
                if self._state != State.ABORTING:
                    self._event(
                        "abort",
                        messages.abort_message(reason, t, self.stop_window, running=True),
                    )
                self._set_state(State.ABORTING)
            self.program.stop(self.stop_window)
            self.phase = Phase.STOP
        elif self.phase == Phase.RETURN and isinstance(self._gen, Move):
            self._event("abort", f"abort at t = {t:.3f} s ({reason}): the move was halted.")
            self._gen.halt()
            self._leave_after_settle = True
        elif self.phase == Phase.SETTLE:
            self._leave_after_settle = True
        else:  # holding: nothing to taper
            after = self.phase == Phase.POST_HOLD
            self._event("abort", messages.abort_message(reason, t, 0.0, running=False, after=after))
            if self._state not in (State.TRIPPED, State.ESTOPPED, State.COMPLETE):
                self._set_state(State.ABORTING)
            raise _Leave

    def _do_hold(self, _arg) -> None:
        self.program.hold(self.stop_window)
        self._set_state(State.HOLDING)
        self._event(
            "hold",
            f"hold at t = {self._k * self.T:.3f} s: the program settles to its running mean "
            f"over {self.stop_window:.3g} s and waits; resume continues it.",
        )

    def _do_resume(self, _arg) -> None:
        self.program.resume(self.stop_window)
        self._set_state(State.RUNNING)
        self._event(
            "resume",
            f"resume at t = {self._k * self.T:.3f} s: the program continues, fading back in "
            f"over {self.stop_window:.3g} s.",
        )

    def _do_level(self, steps) -> None:
        prog = self.program
        new = prog.level + int(steps) * self.level_step
        prog.set_level(new, self.stop_window)
        self.status.level = new
        self._event("level", f"level {100 * new:.0f} % (over {self.stop_window:.3g} s)")

    def _do_return(self, target) -> None:
        x = resolve_position(target, self.limits.stroke, start=self._start_x)
        self._start_move(x, target)

    def _do_disarm(self, _arg) -> None:
        raise _Leave

    # ------------------------------------------------------------------ phases
    def run(self, *, gated: bool = False) -> RunResult:
        """Arm, run the program, stop, settle, (return,) disarm; returns the summary.

        Parameters
        ----------
        gated : bool
            Wait for :meth:`request_arm`, then hold position armed until
            :meth:`request_start` (the operator console). Otherwise arm and start at once.
        """
        self._gated = bool(gated)
        self._loop_ident = threading.get_ident()  # an e-stop asked on it is sent by the loop
        if not gated:
            self._arm_req.set()
            self._start_req.set()
        writer = self.log_writer or ("process" if self.realtime else "inline")
        if writer == "process":  # a lockstep loop waits for room in a full ring
            log = RunLogProcess(
                self.run_path, attrs=self._attrs(), wait_when_full=not self.realtime
            )
        elif writer == "inline":
            log = RunLogInline(self.run_path, attrs=self._attrs())
        else:
            log = RunLogWriter(self.run_path, attrs=self._attrs())
        self._log = log
        listeners = [log, *self.extra_listeners]
        # a listener that does not take cycles costs nothing per cycle
        self._cycle_fns = tuple(
            lst.on_cycle
            for lst in listeners
            if getattr(type(lst), "on_cycle", Listener.on_cycle) is not Listener.on_cycle
        )
        self._event_fns = tuple(lst.on_event for lst in listeners)
        os_rt = {}
        gc_was = gc.isenabled()
        affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        pacing = contextlib.nullcontext()
        if self.realtime:
            os_rt = _apply_os_realtime(self.rt_priority, self.pacing)
            if self.dev.lockstep:  # host-paced: the deadline scheduler and its settings
                self._pacer = DeadlinePacer(self.T, self.pacing)
                pacing = self._pacer.session()
        try:
            with pacing:
                if self._pacer is not None:
                    os_rt.update(self._pacer.granted)
                if self.realtime:
                    self._event("os_realtime", "; ".join(f"{k}: {v}" for k, v in os_rt.items()))
                self._phases()
        except _Cancelled:
            self._event("abort", f"{self._abort_reason} before the run started; never armed")
            self._set_state(State.ABORTING)
        except _Leave:
            pass
        except (DriverError, ControllerError) as err:
            if not self._trips or str(self._trips[-1]) != str(err):
                self._event("error", str(err))
                self._errors.append(str(err))
            if self._state not in (State.ESTOPPED,):
                self._set_state(State.TRIPPED)
        except BaseException as err:
            self._event("error", f"{type(err).__name__}: {err}")
            self._set_state(State.TRIPPED)
            raise
        finally:
            self._phase_disarm()
            if self.realtime:
                gc.unfreeze()
                if gc_was:
                    gc.enable()
                if affinity is not None:
                    with contextlib.suppress(OSError):
                        os.sched_setaffinity(0, affinity)
        return self._result(log, os_rt)

    def _phases(self) -> None:
        """The run's phases in order: idle, arming, pre-hold, the program, settle, and the
        return move and post-hold when asked (a stop or trip leaves by exception)."""
        self._phase_idle()
        self._phase_arming()
        if self._phase_pre_hold():
            self._phase_run()
            self._phase_settle()
            if self.return_to is not None and self._state in (
                State.COMPLETE,
                State.ABORTING,
            ):
                self._start_move(
                    resolve_position(self.return_to, self.limits.stroke, start=self._start_x),
                    self.return_to,
                )
                self._phase_hold(Phase.POST_HOLD, until_still=True)
            if self.hold_after and self._state in (State.COMPLETE, State.ABORTING):
                self._phase_hold(Phase.POST_HOLD)

    def _result(self, log: RunLogWriter, os_rt: dict) -> RunResult:
        """The summary of the run that ended (``log``: its run log writer)."""
        return RunResult(
            state=self.status.final_state,
            trips=[str(t) for t in self._trips],
            errors=self._errors,
            samples=log.samples,
            run_file=str(self.run_path),
            loop=self._loop_stats(os_rt),
            bus=self._bus_stats(),
            preflight=self.preflight,
            events=log.events,
            final_position_m=self.status.final_position,
            stop={
                "window_s": self.stop_window,
                "trip_window_s": self.trip_window,
                "level": self.status.level,
            },
            log_error=log.failure,
            sensors=self._bank.sensor_coverage(),
        )

    def _phase_idle(self) -> None:
        self.phase = Phase.IDLE
        self.status.phase = Phase.IDLE
        while True:
            if self._estop is not None:
                self._requests_pending()  # records the e-stop, leaves
            if self._abort_reason is not None:
                raise _Cancelled
            if self._arm_req.is_set():
                return
            self._arm_req.wait(0.05)
            self.dev.poll()

    def _phase_arming(self) -> None:
        self.phase = self.status.phase = Phase.ARMING
        try:
            self.dev.arm()
        except DriverOwnedError as err:
            self.arm_refused = err  # another controller owns the device: never touch it
            raise
        self._set_state(State.ARMED)
        self._event("state", "ARMED")
        fb = self.dev.recv_feedback()
        # feedback sampled before the arm took effect still says DISARMED: wait for ARMED
        for _ in range(max(10, int(0.5 * self.fs))):
            if self._estop is not None:  # asked while arming: sent now, the run ends
                self._requests_pending()
            if fb.state == _ARMED:
                break
            self.dev.send_command(fb.cycle, 0.0)
            fb = self.dev.recv_feedback(fb.cycle + 1)
        else:
            raise ControllerError(
                f"{self.device_url}: the device acknowledged ARM but its feedback never says "
                "ARMED; it was disarmed again. Check the device's interlocks."
            )
        self._fb = self._last = fb
        self._armed_at = time.monotonic() - 1.0  # faults raised by the arming itself count
        self._start_x = fb.table_displacement
        self.pid.reset(fb.table_displacement)
        self._bank.reset()
        self._t0 = time.monotonic()
        self._pace_rt = self.realtime and self.dev.lockstep
        if self._pace_rt:
            self._pacer.start(self._t0)

    def _phase_pre_hold(self) -> bool:
        """Hold where the table stands (or move to ``start_at`` first) until the start;
        True when started."""
        self._gen = Hold(self._fb.table_displacement)
        if self.start_at is not None:
            self._start_move(self.start_at, self.start_at)
            self._phase_hold(Phase.PRE_HOLD, until_still=True)
            self.phase = self.status.phase = Phase.PRE_HOLD
        self._phase_hold(Phase.PRE_HOLD, until_start=True)
        return self._start_req.is_set() and self._state == State.ARMED

    def _phase_hold(
        self, phase: Phase, *, until_start: bool = False, until_still: bool = False
    ) -> None:
        """Hold (or run a return move) until the start, the end of a move, or a disarm."""
        if self._gen is None or (not isinstance(self._gen, Move) and phase != Phase.PRE_HOLD):
            self._gen = Hold(self.status.reference)
        self.phase = self.status.phase = Phase.RETURN if isinstance(self._gen, Move) else phase
        limit = self.post_hold_cycles if phase == Phase.POST_HOLD else None
        k0 = self._k
        while True:
            if until_start and self._start_req.is_set() and self.phase == Phase.PRE_HOLD:
                return
            self._cycle(self._gen)
            if self._requests:
                self._requests_pending()
            if (self._k & 0xFF) == 0 and self._log.failed is not None:
                self._log_failed_holding(self._log.failure)
            gen = self._gen
            if isinstance(gen, Move) and gen.done:
                self._end_move(phase)
                if until_still or self._leave_after_settle:
                    self._phase_settle()
                    if self._leave_after_settle:
                        raise _Leave
                    if until_still:
                        return
                self.phase = self.status.phase = phase
            if limit is not None and self._k - k0 > limit:
                self._event("warning", "no operator answer after the run: disarming")
                return
            if self._gated and self.dev.lockstep and not self._pace_rt:
                # an operator is waiting: hold at about the loop rate, not as fast as a
                # lockstep device answers (a real-time device paces itself)
                time.sleep(self.T)

    def _start_move(self, x: float, target) -> None:
        r_now = self.status.reference if self._k else self._fb.table_displacement
        self._gen = Move(
            r_now,
            x,
            velocity=self.return_limits.velocity,
            acceleration=self.return_limits.acceleration,
            period=self.T,
        )
        self._state_before_move = self._state
        self._set_state(State.RETURNING)
        self.phase = self.status.phase = Phase.RETURN
        self.status.moving_to = x
        name = target if isinstance(target, str) else f"{x * 1e3:.2f} mm"
        self._event(
            "return",
            f"return to {name} ({x * 1e3:.2f} mm) from {r_now * 1e3:.2f} mm at "
            f"{self.return_limits.velocity * 1e3:.3g} mm/s, "
            f"{self.return_limits.acceleration * 1e3:.3g} mm/s²: {self._gen.duration:.2f} s",
        )

    def _end_move(self, phase: Phase) -> None:
        gen = self._gen
        self._gen = Hold(gen.r)
        self.status.moving_to = None
        back = getattr(self, "_state_before_move", State.ARMED)
        if self._state == State.RETURNING:
            self._set_state(back)
        self._event("return", f"at {gen.r * 1e3:.2f} mm (reference); holding")

    def _phase_run(self) -> None:
        x0 = self._gen.step() if isinstance(self._gen, Hold) else self._fb.table_displacement
        prog = Program(
            self.reference,
            self.fs,
            x0=x0,
            level=self.level,
            extension=int(math.ceil(max(self.stop_window, self.trip_window) * self.fs)) + 2,
            period_samples=self.reference_meta.get("period_samples"),
            running_mean_samples=int(round(min(1.0 / self.lowest_frequency, 2.0) * self.fs)),
        )
        # the program about where the table stands must stay inside the stroke
        peak = float(np.max(np.abs(x0 + prog.mean + self.level * (self.reference - prog.mean))))
        if peak > self.limits.stroke:
            raise ControllerError(
                f"the table stands at {x0 * 1e3:.2f} mm: the profile about it would reach "
                f"{peak * 1e3:.2f} mm, beyond the {self.limits.stroke * 1e3:.1f} mm stroke. "
                "Return it to zero first; nothing was run."
            )
        self.program = prog
        self._gen = prog
        self.phase = self.status.phase = Phase.RUN
        self._set_state(State.RUNNING)
        self._event("state", "RUNNING", origin_m=x0)
        self._record_work = True
        st = self.status
        log = self._log
        while True:
            self._cycle(prog)
            st.cycle, st.held = min(prog.k, prog.n), prog.held
            if self._requests:
                self._requests_pending()
            if (self._k & 0xFF) == 0 and log.failed is not None and not prog.stopping:
                self._log_failed(log.failure)
            if prog.stopping:
                if prog.stopped:
                    break
            elif prog.ended and self._state in (State.RUNNING, State.HOLDING):
                self._set_state(State.COMPLETE)
                self._event("state", "COMPLETE")
                if not prog.ends_moving():
                    self._gen = Hold(self.status.reference)
                    break
                # a test that ends moving (a multisine mid-period) runs out through its own
                # continuation, tapered
                prog.stop(self.stop_window)
                self.phase = st.phase = Phase.STOP
        if self._gen is prog:
            self._gen = Hold(self.status.reference)

    def _log_failed(self, err) -> None:
        t = self._k * self.T
        text = messages.log_failed_message(err, t, self.stop_window)
        self._trips.append(Trip("run_log", t, 0.0, 0.0, detail=text))
        self._set_state(State.TRIPPED)
        self._event("trip", text, check="run_log")
        self.program.stop(self.stop_window)
        self.phase = self.status.phase = Phase.STOP

    def _log_failed_holding(self, err) -> None:
        """The run log failed while the table held (or moved) outside the program:
        nothing may run unrecorded, so the device disarms where the table stands."""
        t = self._k * self.T
        text = messages.log_failed_message(err, t, None)
        self._trips.append(Trip("run_log", t, 0.0, 0.0, detail=text))
        self._set_state(State.TRIPPED)
        self._event("trip", text, check="run_log")
        raise _Leave

    def _phase_settle(self) -> None:
        """Hold until the table is at rest (or the settle timeout)."""
        self.phase = self.status.phase = Phase.SETTLE
        if not isinstance(self._gen, Hold):
            self._gen = Hold(self.status.reference)
        still = 0
        x_last = self._fb.table_displacement
        k0 = self._k
        while True:
            self._cycle(self._gen)
            if self._requests:
                self._requests_pending()
            x = self._fb.table_displacement
            still = still + 1 if abs(x - x_last) * self.fs < self.rest_velocity else 0
            x_last = x
            if still >= self.settle_cycles:
                break
            if self._k - k0 >= self.settle_timeout_cycles:
                self._event("warning", "the table was not at rest after the settle timeout")
                break
        self._record_work = False
        if self._leave_after_settle and self.phase == Phase.SETTLE:
            raise _Leave

    def _phase_disarm(self) -> None:
        self.phase = self.status.phase = Phase.DISARM
        if self._estop is not None and self._state != State.ESTOPPED:
            self._record_estop(self._estop[0])  # asked after the loop's last step
        with contextlib.suppress(DriverError):
            # the last commanded cycle again, valve closed (then the disarm closes it): a
            # command for a cycle the loop did not run would be a row the log lacks
            if self._sent_cycle is not None:
                self.dev.send_command(self._sent_cycle, 0.0)
            elif self._last is not None:
                self.dev.send_command(self._last.cycle, 0.0)
        # a device in FAULT or ESTOP has closed its valve itself: nothing to disarm
        latched = self.dev.state in (DeviceState.FAULT, DeviceState.ESTOP)
        ours = self.arm_refused is None  # a device another controller armed is not disarmed
        if self._state != State.ESTOPPED and self._arm_req.is_set() and not latched and ours:
            try:
                self.dev.disarm()
            except DriverError as err:
                self._event(
                    "error",
                    f"the device did not take the disarm ({err}): an e-stop was sent. "
                    "Check the device before touching the table.",
                )
                with contextlib.suppress(DriverError):
                    self.dev.estop()
        if self._estop is not None and self._state != State.ESTOPPED:
            self._record_estop(self._estop[0])  # asked while the device disarmed
        final = _final_name(self._state)
        st = self.status
        st.final_state = final
        st.final_position = None if self._last is None else self._last.table_displacement
        where = (
            ""
            if st.final_position is None
            else f"; the table stands at {st.final_position * 1e3:.2f} mm"
        )
        self._event("state", f"{final}{where}")
        self.phase = st.phase = Phase.DONE
        if self._trips and final in ("TRIPPED", "ESTOPPED"):
            first = self._trips[0]  # the cause; later trips follow from it
            self._log.end_reason = {
                "check": first.limit,
                "time_s": first.time,
                "message": str(first),
            }
        elif self._errors and final in ("TRIPPED", "ESTOPPED"):  # the device or link failed
            self._log.end_reason = {
                "check": "error",
                "time_s": self._k * self.T,
                "message": self._errors[0],
            }
        for lst in [self._log, *self.extra_listeners]:
            lst.on_finish(final)

    # ------------------------------------------------------------------ summaries
    def _attrs(self) -> dict:
        return {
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
            "frf": dict(self.profile.frf),
            "reference_meta": {
                k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in self.reference_meta.items()
            },
            "stop": {"window_s": self.stop_window, "trip_window_s": self.trip_window},
            "level": self.level,
            "return_limits": {
                "velocity_m_s": self.return_limits.velocity,
                "acceleration_m_s2": self.return_limits.acceleration,
            },
            "interlocks": [
                {"name": c.name, "signal": c.signal, "bound": c.bound, "tier": c.tier.name}
                for c in self.checks
            ],
            "sensors": self._bank.sensor_coverage(),
        }

    def _loop_stats(self, os_rt: dict) -> dict:
        tm = self.timing
        out = {
            "rate_hz": self.fs,
            "realtime": self.realtime or not self.dev.lockstep,
            "overruns": self.status.overruns,
            **os_rt,
        }
        if tm.count("work"):
            out.update(
                work_p50_us=tm.percentile("work", 50),
                work_p99_us=tm.percentile("work", 99),
                work_p999_us=tm.percentile("work", 99.9),
                work_max_us=tm.maximum("work"),
                work_mean_us=tm.mean("work"),
                work_over_1ms=tm.count_above("work", 1000.0),
                work_cycles=tm.count("work"),
            )
        if tm.count("device"):  # an in-process device's tick in our send (CPU)
            out.update(
                device_p50_us=tm.percentile("device", 50),
                device_p99_us=tm.percentile("device", 99),
                device_max_us=tm.maximum("device"),
            )
        if tm.count("response"):  # device-paced: time from feedback arrival to command sent
            out.update(
                response_p50_us=tm.percentile("response", 50),
                response_p99_us=tm.percentile("response", 99),
                response_max_us=tm.maximum("response"),
                missed_ticks=tm.count_above("response", self.T * 1e6),
            )
        pacer = self._pacer
        if pacer is not None and pacer.wakeups:  # host-paced: lateness against the deadlines
            st = pacer.stats()
            st["overruns"] += self.status.overruns
            out.update(st)
        return out

    def _bus_stats(self) -> dict:
        s = self.dev.stats
        keys = [
            k for k in dir(s) if not k.startswith("_") and isinstance(getattr(s, k), (int, float))
        ]
        return {k: getattr(s, k) for k in keys}
