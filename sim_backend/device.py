"""The simulated servo controller: the device side of the wire protocol around the plant.

It speaks :mod:`drivers.protocol` over any :class:`~drivers.link.FrameLink` (CAN through
python-can, serial through pyserial or a pty, or the in-process
:class:`~drivers.link.MemoryLink` of ``sim:`` URLs) and drives
:class:`sim_backend.plant.Plant`, so the controller cannot tell it from a real servovalve
controller. A cycle's two feedback frames go to the link together
(:meth:`~drivers.link.FrameLink.send_many`: one wake-up of the controller).

Serving
-------
On a link that hands frames over in the sender's thread (:attr:`FrameLink.hands_over
<drivers.link.FrameLink.hands_over>`: the :class:`~drivers.link.DirectLink` of lockstep
``sim:`` URLs), a lockstep device handles each frame there and then: command k makes tick
k+1 inside the controller's send, and the device's own thread only keeps time (heartbeats,
the lockstep watchdog), sleeping until the next heartbeat or watchdog deadline. On every
other link, and in real time, the device's thread receives and handles the frames itself (:meth:`serve`).

Clock modes
-----------
``lockstep``
    The plant advances one loop period per valid command: command k makes tick k+1.
    Deterministic and as fast as the bus allows (what CI uses). A repeated command k
    (the driver retrying because feedback k+1 was lost) is answered with feedback k+1
    again, not with another tick.
``realtime``
    The plant advances on the device's monotonic clock, one tick per period, with or
    without commands; a command that misses its tick is late and the previous one is held.

At tick k+1 the device samples the plant (which has run the period [kT, (k+1)T] under the
command held since tick k), sends feedback k+1, and takes command k as the new held
command: one period of computation delay, as :func:`sim_backend.plant.simulate_closed_loop`.

Safety (docs/protocol.md, "State machine")
------------------------------------------
* Valve commands are refused unless ARMED: the valve stays closed and the feedback says
  ``command_refused``.
* Command loss (real time): a tick without a valid command holds the last one taken for
  ``command_hold_periods`` ticks (a command that is merely late), then ramps the valve
  command linearly to zero over ``command_ramp_periods`` ticks: a table whose controller
  stalled stops where it is instead of running on at the last commanded velocity. The
  feedback says ``command_held`` all the while; the controller's next command in time
  is taken at once (docs/protocol.md §7).
* Watchdog: armed and no valid command for ``watchdog_periods`` ticks (real time), or for
  ``lockstep_timeout`` seconds (lockstep) -> valve to zero, FAULT, a FAULT frame.
* E-stop request -> valve to zero, ESTOP (latched until RESET).
* Supply pressure below ``supply_low`` of nominal -> FAULT SUPPLY_PRESSURE; arming and
  reset are refused while it lasts.
* Table beyond the stroke (``[limits] stroke``) -> FAULT STROKE_LIMIT.
* A run of ``max_bad_run`` bad received frames while armed -> FAULT LINK.
* One owner (docs/protocol.md, "Ownership"): the ARM it accepts names the owner; while
  armed an ARM, DISARM or RESET of another owner is refused (REFUSED_OWNED) and a command
  of another session discarded and counted; DISARM, ESTOP and every fault end it.

Fault injection is declared with :class:`FaultInjection`.
"""

from __future__ import annotations

import contextlib
import math
import random
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field, fields

from drivers.link import FrameLink, RawFrame
from drivers.protocol import (
    COMMAND,
    CONTROL,
    FAULT,
    FEEDBACK_HYDRAULIC,
    FEEDBACK_MOTION,
    FRAME_LENGTH,
    HEARTBEAT,
    OWNER,
    SESSION_MASK,
    AckResult,
    DeviceState,
    FaultCode,
    FrameAccounting,
    ProtocolIds,
    Request,
    check_frame,
    command_session,
    control_owner,
    fused_packer,
    unwrap,
)
from drivers.stats import LinkStats
from sim_backend.hydraulics import Hydraulics
from stsi_physics.errors import ModelError
from stsi_physics.parameters import SystemParameters

__all__ = [
    "CLOCKS",
    "CHANNELS",
    "FaultInjection",
    "DeviceCounters",
    "SimulatedServoController",
]

CLOCKS = ("lockstep", "realtime")
#: sensor channels that can be made stuck or spiking, with their default spike size (SI)
CHANNELS = {
    "table_displacement": 1e-3,
    "table_acceleration": 200.0,
    "load_pressure": 5e6,
    "spool": 0.5,
}
_PERIOD = HEARTBEAT.signals["period"]
_monotonic = time.monotonic
_isfinite = math.isfinite
#: the feedback signals the device always gives as ints in range (cycle & 0xFF, the
#: DeviceState, bools): encoded without rounding and saturation (fused_packer's ``exact``)
_EXACT_FEEDBACK = ("cycle", "state", "saturated", "command_refused", "command_held", "supply_low")
_feedback_packers: dict[tuple[int, int], object] = {}


def _feedback_packer(motion_id: int, hydraulic_id: int):
    """A cycle's two feedback frames, encoded and sealed in one call (one per node)."""
    key = (motion_id, hydraulic_id)
    packer = _feedback_packers.get(key)
    if packer is None:
        packer = _feedback_packers[key] = fused_packer(
            ((FEEDBACK_MOTION, motion_id), (FEEDBACK_HYDRAULIC, hydraulic_id)),
            exact=_EXACT_FEEDBACK,
        )
    return packer


#: the states the per-cycle path compares with (an enum member lookup costs more)
_ARMED, _DISARMED, _ESTOP = DeviceState.ARMED, DeviceState.DISARMED, DeviceState.ESTOP


@dataclass(frozen=True)
class FaultInjection:
    """Faults the simulated device injects (all off by default).

    Frame faults act on the frames the device sends (feedback, heartbeat, fault):

    Attributes
    ----------
    drop : float
        Probability that a frame is not sent.
    duplicate : float
        Probability that a frame is sent twice (same counter: a repeated frame).
    corrupt : float
        Probability that one random bit of a frame is flipped after its CRC was computed.
    delay : float
        Probability that a frame is held back until ``delay_frames`` more frames of the
        same message have been sent (it arrives late, out of order).
    delay_frames : int
        How far a delayed frame falls behind.
    command_drop : float
        Probability that a frame from the controller is ignored (loss towards the device).
    stuck : str or None
        Sensor channel (see :data:`CHANNELS`) that freezes at its value of cycle
        ``stuck_at``.
    stuck_at : int
        Device cycle from which the channel is stuck.
    spike : str or None
        Sensor channel that gets a one-sample spike every ``spike_every`` cycles.
    spike_every : int
        Cycles between spikes.
    spike_size : float or None
        Spike size (SI); None = the channel's default in :data:`CHANNELS`.
    supply_loss_at : int or None
        Device cycle at which the supply pressure starts to collapse.
    supply_decay : float
        Time constant of the collapse (s).
    frames_from : int
        Device cycle from which the frame faults (``drop``, ``duplicate``, ``corrupt``,
        ``delay``, ``command_drop``) act (0: from power-up; later: a link that fails
        mid-run, commands that stop arriving).
    estop_at : int or None
        Device cycle at which the device's own e-stop button is pressed.
    freeze_at : int or None
        Device cycle from which the device hangs: it neither ticks nor answers.
    seed : int or None
        Seed of the random choices.
    """

    drop: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    delay: float = 0.0
    delay_frames: int = 2
    command_drop: float = 0.0
    stuck: str | None = None
    stuck_at: int = 0
    spike: str | None = None
    spike_every: int = 100
    spike_size: float | None = None
    supply_loss_at: int | None = None
    supply_decay: float = 0.02
    frames_from: int = 0
    estop_at: int | None = None
    freeze_at: int | None = None
    seed: int | None = None

    def __post_init__(self):
        for name in ("drop", "duplicate", "corrupt", "delay", "command_drop"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ModelError(
                    f"fault injection {name} must be a probability in [0, 1], got {v!r}"
                )
        for name in ("stuck", "spike"):
            v = getattr(self, name)
            if v is not None and v not in CHANNELS:
                raise ModelError(
                    f"fault injection {name}={v!r}: unknown channel (one of {', '.join(CHANNELS)})"
                )
        if self.delay_frames < 1:
            raise ModelError("fault injection delay_frames must be >= 1")
        if self.spike_every < 1:
            raise ModelError("fault injection spike_every must be >= 1")
        if self.supply_decay <= 0:
            raise ModelError("fault injection supply_decay must be positive")

    @property
    def frame_faults(self) -> bool:
        return bool(self.drop or self.duplicate or self.corrupt or self.delay)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass
class DeviceCounters(LinkStats):
    """The device's own counters: received-frame accounting plus what it did.

    Attributes
    ----------
    ticks : int
        Plant periods advanced.
    commands : int
        Valid commands taken (for the current cycle).
    commands_late, commands_future : int
        Commands for a cycle already past / not yet reached (discarded).
    commands_missed : int
        Armed real-time ticks without the command (the previous one was held).
    commands_refused : int
        Non-zero commands while not armed.
    repeats_answered : int
        Lockstep: repeated commands answered with the same feedback again.
    commands_foreign : int
        Commands of another session (not the owner's) discarded while armed.
    requests_refused_owned : int
        ARM, DISARM or RESET requests of another owner refused while armed.
    overruns : int
        Real-time ticks the device itself was late for (not held against the controller).
    injected : dict
        Faults injected, by kind.
    """

    ticks: int = 0
    commands: int = 0
    commands_late: int = 0
    commands_future: int = 0
    commands_missed: int = 0
    commands_refused: int = 0
    repeats_answered: int = 0
    commands_foreign: int = 0
    requests_refused_owned: int = 0
    overruns: int = 0
    injected: dict = field(default_factory=dict)


def _raised_by_signal_handler(err: BaseException) -> bool:
    """True if ``err`` came out of a Python signal handler installed now (it ran in the
    sender's thread while the device ticked there: the sender's error, not the
    device's)."""
    codes = set()
    for sig in signal.valid_signals():
        try:
            h = signal.getsignal(sig)
        except (OSError, ValueError):
            continue
        code = getattr(getattr(h, "__func__", h), "__code__", None)
        if code is not None:
            codes.add(code)
    tb = err.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code in codes:
            return True
        tb = tb.tb_next
    return False


class SimulatedServoController:
    """A servovalve controller around the simulated plant, on a frame link.

    Parameters
    ----------
    link : FrameLink
        Transport (the device owns it and closes it).
    params : SystemParameters
        Table and specimen (SI).
    clock : {"lockstep", "realtime"}
    rate : float, optional
        Loop rate (Hz); default ``params.loop_rate`` or 1000 Hz. The heartbeat carries
        the period in whole microseconds (245 Hz to 1 MHz).
    watchdog_periods : int
        Real time: armed ticks in a row without a valid command before the watchdog fault.
    command_hold_periods, command_ramp_periods : int
        Real time: ticks without a valid command for which the last command taken is held,
        then ticks over which the valve command ramps from it to zero (0: no ramp, the
        command is held until the watchdog).
    lockstep_timeout : float
        Lockstep: s armed without a valid command before the watchdog fault.
    heartbeat_interval : float
        s between periodic heartbeats.
    max_bad_run : int
        Bad received frames in a row that fault an armed device (0 = off).
    supply_low : float
        Fraction of nominal supply pressure below which the device faults.
    faults : FaultInjection, optional
    effects : sim_backend.plant.PlantEffects, optional
        Plant effects (nonlinearities, sensor noise).
    plant : object, optional
        A ready plant with ``step(u) -> Measurement``, ``measure()`` and
        ``supply_pressure``; default a :class:`~sim_backend.plant.Plant` of ``params``.
    seed : int, optional
        Seed of the plant's sensor noise.
    ids : ProtocolIds, optional
        The device's identifiers (default node 1, the DBC's).
    """

    def __init__(
        self,
        link: FrameLink,
        params: SystemParameters,
        *,
        clock: str = "lockstep",
        rate: float | None = None,
        watchdog_periods: int = 20,
        command_hold_periods: int = 2,
        command_ramp_periods: int = 10,
        lockstep_timeout: float = 1.0,
        heartbeat_interval: float = 0.1,
        max_bad_run: int = 5,
        supply_low: float = 0.5,
        faults: FaultInjection | None = None,
        effects=None,
        plant=None,
        seed: int | None = None,
        ids: ProtocolIds | None = None,
    ):
        if clock not in CLOCKS:
            raise ModelError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        if rate is None:
            rate = params.loop_rate if params.loop_rate > 0 else 1000.0
        period_us = round(1e6 / rate) if rate > 0 and math.isfinite(rate) else 0
        if not (1 <= period_us <= _PERIOD.raw_max):
            raise ModelError(
                f"loop rate {rate!r} Hz is outside what the protocol carries (245 Hz to 1 MHz)"
            )
        if watchdog_periods < 1:
            raise ModelError("watchdog_periods must be >= 1")
        if command_hold_periods < 0 or command_ramp_periods < 0:
            raise ModelError("command_hold_periods and command_ramp_periods must be >= 0")
        if not lockstep_timeout > 0 or not heartbeat_interval > 0:
            raise ModelError("lockstep_timeout and heartbeat_interval must be positive")
        self.link = link
        self.ids = ids or ProtocolIds()
        self._controller_ids = self.ids.controller
        self._command_id = self.ids["COMMAND"]
        self._control_id = self.ids["CONTROL"]
        self._motion_id = self.ids["FEEDBACK_MOTION"]
        self._hydraulic_id = self.ids["FEEDBACK_HYDRAULIC"]
        self._pack_feedback = _feedback_packer(self._motion_id, self._hydraulic_id)
        self.params = params
        self.clock = clock
        self.lockstep = clock == "lockstep"
        self.period = period_us * 1e-6
        self.rate = 1.0 / self.period
        self.watchdog_periods = int(watchdog_periods)
        self.command_hold_periods = int(command_hold_periods)
        self.command_ramp_periods = int(command_ramp_periods)
        self.lockstep_timeout = float(lockstep_timeout)
        self.heartbeat_interval = float(heartbeat_interval)
        # frames handed over vs the time-keeping thread; re-entrant: the faults may be
        # replaced from inside a tick (a test's plant hook)
        self._lock = threading.RLock()
        self.faults = faults or FaultInjection()
        self.hydraulics = Hydraulics(
            params, self.period, self.faults, supply_low, effects=effects, seed=seed, plant=plant
        )
        self.plant = self.hydraulics.plant
        self._acct = FrameAccounting(max_bad_run=max_bad_run)
        self._acct.stats = DeviceCounters()
        self._rng = random.Random(self.faults.seed)
        self._tx_counter: dict[int, int] = {}
        self._batch: list[tuple[int, bytes]] | None = None  # frames _transmit collects
        self._held: dict[int, list[list]] = {}
        self._next_beat = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.error: BaseException | None = None
        self._power_up()

    def _power_up(self) -> None:
        """The device state after power-up: DISARMED at cycle 0, the plant's first sample."""
        self.state = DeviceState.DISARMED
        self.fault_code = FaultCode.NONE
        self.cycle = 0
        self._u_held = 0.0
        self._u_taken = 0.0  # the last valid command taken (the command-loss ramp's start)
        self._lost = 0  # armed ticks in a row without a valid command (on time or not)
        self._command: float | None = None  # valid command for the current cycle
        self._missed = 0
        self._last_valid = time.monotonic()
        self._ack_seq = 0
        self._ack_result = AckResult.OK
        self._stuck_value: float | None = None
        m = self.plant.measure()
        self._sample = (
            m.table_displacement,
            m.table_acceleration,
            m.load_pressure,
            m.spool,
            bool(m.saturated),
        )
        self._flags = (False, False)  # refused, held
        self._release()

    def _release(self) -> None:
        """No owner (DISARM, ESTOP, a fault, power-up)."""
        self.owner = 0  #: owner id of the accepted ARM (0 = none)
        self._nonce = 0
        self._session = -1  # no command matches while not owned
        self._owned_at = time.monotonic()
        self._foreign = 0

    def __repr__(self) -> str:
        return (
            f"SimulatedServoController({self.link.name!r}, {self.clock}, "
            f"{self.rate:g} Hz, {self.state.name})"
        )

    # ------------------------------------------------------------------ lifecycle
    @property
    def faults(self) -> FaultInjection:
        """The faults injected (may be replaced while serving)."""
        return self._faults

    @faults.setter
    def faults(self, faults: FaultInjection) -> None:
        # between ticks, never inside one (a handed-over frame or the time-keeping thread)
        with self._lock:
            self._faults = faults
            #: no frame fault declared: feedback goes out without the injection path (once
            #: the frames a delay fault held back have gone out: see _send_feedback)
            self._plain_frames = not faults.frame_faults

    @property
    def stats(self) -> DeviceCounters:
        return self._acct.stats  # type: ignore[return-value]

    def start(self) -> SimulatedServoController:
        """Serve on a background thread (the device's one thread) until :meth:`close`.

        A lockstep device on a link that hands frames over (:attr:`FrameLink.hands_over
        <drivers.link.FrameLink.hands_over>`) handles them in the sender's thread; its own
        thread then only keeps time."""
        if self._thread is None and not self._closed:
            target = self._run
            if self.lockstep and self.link.hands_over:
                handler = self._on_handed_frame
                if self.link.handler_lock is not None:
                    # the link's lock around its handler calls is the device's from now
                    # on: a handed-over frame holds it already (one lock per frame)
                    self._lock = self.link.handler_lock
                    handler = self._on_handed_frame_held
                with self._lock:
                    now = time.monotonic()
                    self._begin(now)
                    self._housekeep(now)
                # frames sent meanwhile were queued: handed over now, in order
                self.link.attach(handler)
                target = self._keep_time
            self._thread = threading.Thread(
                target=target, name=f"stsi-sim {self.link.name}", daemon=True
            )
            self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.serve(self._stop)
        except BaseException as err:  # kept for the owner: a dead device thread must show
            self._died(err)

    def _died(self, err: BaseException) -> None:
        self.error = err
        if not self._stop.is_set():
            self._stop.set()
            warnings.warn(f"{self!r} stopped: {err}", RuntimeWarning, stacklevel=1)

    def stop(self) -> None:
        """Ask :meth:`serve` to return."""
        self._stop.set()

    def close(self) -> None:
        """Stop serving and close the link (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.link.close()

    def __enter__(self) -> SimulatedServoController:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ serving
    def serve(self, stop: threading.Event) -> None:
        """Run the device until ``stop`` is set (blocking)."""
        link = self.link
        now = time.monotonic()
        next_tick = now + self.period
        self._begin(now)
        while not stop.is_set():
            now = time.monotonic()
            if not self.lockstep and now >= next_tick:
                behind = int((now - next_tick) / self.period)
                if behind > 100:  # the process was stopped: resynchronize, do not burst
                    self.stats.overruns += behind
                    next_tick += behind * self.period
                self._tick(on_time=behind == 0)
                next_tick += self.period
                continue
            self._housekeep(now)
            until = self._next_beat if self.lockstep else min(self._next_beat, next_tick)
            frame = link.recv(min(max(until - now, 0.0), 0.05))
            if frame is not None:
                self._on_frame(frame)

    def _begin(self, now: float) -> None:
        """Serving starts: the first heartbeat is due, the watchdog counts from now, and
        a lockstep device offers its first sample."""
        self._next_beat = now
        self._last_valid = now
        if self.lockstep:
            self._send_feedback()

    def _housekeep(self, now: float) -> None:
        """What is due on the clock rather than on a frame: the periodic heartbeat, and
        (lockstep) the watchdog of an armed device without a valid command."""
        if now >= self._next_beat:
            self._send_heartbeat()
            self._next_beat = now + self.heartbeat_interval
        if self.lockstep and self.state == _ARMED:
            if now - self._last_valid > self.lockstep_timeout:
                missed = int((now - self._last_valid) / self.period)
                self._fault(FaultCode.WATCHDOG, detail=min(missed, 0xFFFF))

    def _on_handed_frame(self, frame: RawFrame) -> None:
        """A frame handed over in the sender's thread (an attached link): handled as
        :meth:`serve` would, after what fell due on the clock."""
        with self._lock:
            self._on_handed_frame_held(frame)

    def _on_handed_frame_held(self, frame: RawFrame) -> None:
        """:meth:`_on_handed_frame` with the device's lock held (by the link, whose
        handler lock it is, or by :meth:`_on_handed_frame`)."""
        if self._stop.is_set():
            return  # closed, or stopped by an error: silent, as a dead device
        try:
            now = _monotonic()
            if now >= self._next_beat or (
                self.state == _ARMED and now - self._last_valid > self.lockstep_timeout
            ):
                self._housekeep(now)
            cid, data, _, ok = frame
            if (
                cid != self._command_id
                or not ok
                or self._faults.command_drop
                or len(data) != FRAME_LENGTH  # short: not read in place (corrupted there)
                or (self.owner and command_session(data) != self._session)
            ):
                self._on_frame(frame)
                return
            # what _on_frame does with a command of the owner's session (or of anyone
            # while nobody owns the device) on a link without command drops, written
            # out here: the path of every lockstep cycle
            acct = self._acct
            if acct.accept(frame, self._controller_ids):
                cycle16, u, _ = COMMAND.unpack(data)
                if cycle16 == self.cycle & 0xFFFF:
                    acct.stats.commands += 1
                    self._last_valid = _monotonic()
                    self._command = u
                    self._tick()
                else:
                    self._on_command(cycle16, u)
            if acct.fault:
                acct.clear_fault()
                if self.state == _ARMED:
                    self._fault(FaultCode.LINK, detail=min(acct.stats.longest_bad_run, 0xFFFF))
        except Exception as err:
            if _raised_by_signal_handler(err):
                raise  # the sender's (its SIGALRM timeout ...), as a KeyboardInterrupt
            self._died(err)  # the device's own: the sender sees a silent device
        # a KeyboardInterrupt (or SystemExit) is the sender's: it goes on up there

    def _keep_time(self) -> None:
        """The device's thread beside an attached link: heartbeats and the watchdog."""
        stop = self._stop
        while not stop.wait(self._keeper_wait(time.monotonic())):
            with self._lock:
                if stop.is_set():
                    return
                try:
                    self._housekeep(time.monotonic())
                except BaseException as err:
                    self._died(err)
                    return

    def _keeper_wait(self, now: float) -> float:
        """s until the clock is due (the next heartbeat; armed, the watchdog), at most
        ``lockstep_timeout``. While the sender's frames come, the housekeeping runs in its
        thread and moves both on, so this thread wakes about once a heartbeat interval:
        each wake takes the GIL from the sender's loop (a fixed 50 ms poll woke it twice
        as often)."""
        due = self._next_beat
        if self.state == _ARMED:  # 1 ms past it: the watchdog's test is strict
            due = min(due, self._last_valid + self.lockstep_timeout + 1e-3)
        return min(max(due - now, 0.0), self.lockstep_timeout)

    # ------------------------------------------------------------------ the plant
    def _tick(self, *, on_time: bool = True) -> None:
        """Advance one period: step the plant, send feedback k+1, take command k."""
        inj = self._faults
        if inj.freeze_at is not None and self.cycle >= inj.freeze_at:
            if self.cycle == inj.freeze_at:
                self._count("freeze")
                self.cycle += 1  # counted once; the device stays silent from here on
            return
        st = self._acct.stats
        cmd = self._command
        held = refused = False
        if self.state == _ARMED:
            if cmd is not None:
                u_next = cmd
            else:
                lost = self._lost + 1
                u_next = self._u_taken * self._loss_factor(lost)
                held = True
        else:
            u_next = 0.0
            refused = cmd is not None and cmd != 0.0
        hyd = self.hydraulics
        # nothing changed before the plant steps (a KeyboardInterrupt there leaves the
        # device as it was: the command repeated ticks it); from the step on, the tick
        # completes, or the device latches INTERNAL with its valve closed
        m = None
        cycle = self.cycle + 1
        try:
            u = self._u_held
            if hyd.loss_at is not None:  # else the flow factor is 1 (no supply collapse)
                u *= hyd.flow_factor(self.cycle)
            m = self.plant.step(u)
            x, a, p, s = m.table_displacement, m.table_acceleration, m.load_pressure, m.spool
            finite = _isfinite(x) and _isfinite(a) and _isfinite(p) and _isfinite(s)
            if not finite:
                x = a = p = s = 0.0
            xs, as_, ps, ss = self._sensors(x, a, p, s, cycle=cycle)
            sample = (xs, as_, ps, ss, bool(m.saturated))
            # commit: cycle, command taken, counters, sample and flags together
            self.cycle = cycle
            self._command = None
            st.ticks += 1
            if held:
                self._lost = lost
                if on_time:
                    self._missed += 1
                    st.commands_missed += 1
                else:
                    st.overruns += 1
            elif cmd is not None and self.state == _ARMED:
                self._u_taken = cmd
                self._missed = 0
                self._lost = 0
            if refused:
                st.commands_refused += 1
            self._u_held = u_next
            self._sample = sample
            self._flags = (refused, held)
        except BaseException:
            with contextlib.suppress(Exception):
                if m is not None and self.cycle != cycle:
                    # the plant moved: its cycle counts, sampled as the plant stands
                    self.cycle = cycle
                    self._command = None
                    self._u_held = u_next
                    self._sample = (
                        *(m.table_displacement, m.table_acceleration, m.load_pressure),
                        m.spool,
                        bool(m.saturated),
                    )
                    self._flags = (refused, held)
                self._fault(FaultCode.INTERNAL)  # a torn tick: the valve closes
                self._send_feedback()
            raise
        if not finite:
            self._fault(FaultCode.INTERNAL)
        if self.state == _ARMED:
            if held and self._missed >= self.watchdog_periods:
                self._fault(FaultCode.WATCHDOG, detail=min(self._missed, 0xFFFF))
            elif hyd.stroke and abs(x) > hyd.stroke:  # hyd.beyond_stroke(x), written out
                self._fault(FaultCode.STROKE_LIMIT, detail=min(int(abs(x) * 1e3), 0xFFFF))
        if hyd.supply_low and self.state in (_ARMED, _DISARMED):
            self._fault(FaultCode.SUPPLY_PRESSURE, detail=min(int(hyd.pressure / 1e5), 0xFFFF))
        if self.cycle == inj.estop_at and self.state != _ESTOP:
            self._count("estop")
            self._fault(FaultCode.ESTOP)
        self._send_feedback()

    def _loss_factor(self, lost: int) -> float:
        """Fraction of the last command taken that the valve gets ``lost`` ticks into a
        command loss (real time): 1 while held, then a linear ramp to 0."""
        if self.lockstep or self.command_ramp_periods == 0:
            return 1.0
        past = lost - self.command_hold_periods
        if past <= 0:
            return 1.0
        return max(0.0, 1.0 - past / self.command_ramp_periods)

    def _sensors(self, x: float, a: float, p: float, s: float, *, cycle: int) -> tuple[float, ...]:
        """The sensors' readings of cycle ``cycle`` (stuck, spiked as injected)."""
        inj = self._faults
        if inj.stuck is None and inj.spike is None:
            return x, a, p, s
        values = dict(zip(CHANNELS, (x, a, p, s), strict=True))
        if inj.stuck is not None and cycle >= inj.stuck_at:
            if self._stuck_value is None:
                self._stuck_value = values[inj.stuck]
                self._count("stuck")
            values[inj.stuck] = self._stuck_value
        if inj.spike is not None and cycle % inj.spike_every == 0:
            size = inj.spike_size if inj.spike_size is not None else CHANNELS[inj.spike]
            values[inj.spike] += size
            self._count("spike")
        return tuple(values.values())

    def _fault(self, code: FaultCode, *, detail: int = 0) -> None:
        """Latch a fault: valve to zero, FAULT (or ESTOP) state, a FAULT frame."""
        self._u_held = self._u_taken = 0.0
        self._command = None
        self._release()
        self.state = DeviceState.ESTOP if code == FaultCode.ESTOP else DeviceState.FAULT
        self.fault_code = code
        self._emit(FAULT, (int(code), self.cycle & 0xFFFF, int(detail), int(self.state)))
        self._send_heartbeat()

    # ------------------------------------------------------------------ frames in
    def _on_frame(self, frame: RawFrame) -> None:
        inj = self._faults
        if (
            inj.command_drop
            and self.cycle >= inj.frames_from
            and self._rng.random() < inj.command_drop
        ):
            self._count("command_drop")
            return
        acct = self._acct
        cid, data, _, ok = frame
        # the rolling counters are judged for the owner's frames only: another
        # controller's frames interleave with counters of their own
        judge = True
        if cid == self._control_id:
            judge = (
                self.owner != 0
                and ok
                and len(data) == FRAME_LENGTH  # a short frame is judged corrupted below
                and control_owner(data) == self.owner
            )
        elif (
            cid == self._command_id
            and self.owner
            and ok
            and check_frame(cid, data)  # first: it checks the length too
            and command_session(data) != self._session
        ):
            acct.accept(frame, self._controller_ids, judge=False)
            self._on_foreign_command()
            return
        if acct.accept(frame, self._controller_ids, judge=judge):
            if cid == self._command_id:
                cycle16, u, _ = COMMAND.unpack(data)
                self._on_command(cycle16, u)
            elif cid == self._control_id:
                self._on_control(*CONTROL.unpack(data))
        if acct.fault:
            acct.clear_fault()
            if self.state == _ARMED:
                self._fault(FaultCode.LINK, detail=min(acct.stats.longest_bad_run, 0xFFFF))

    def _on_command(self, cycle16: int, u: float) -> None:
        st = self.stats
        cycle = unwrap(cycle16, 16, self.cycle)
        if cycle == self.cycle:
            st.commands += 1
            self._last_valid = time.monotonic()
            self._command = u
            if self.lockstep:
                self._tick()
        elif cycle == self.cycle - 1 and self.lockstep:
            # the driver did not get feedback k+1 and asks again: answer, do not tick
            st.repeats_answered += 1
            self._last_valid = time.monotonic()
            self._send_feedback()
        elif cycle < self.cycle:
            st.commands_late += 1
        else:
            st.commands_future += 1

    def _on_foreign_command(self) -> None:
        """A command of another session while armed: discarded (never a tick), counted;
        the first of a session is reported at once, the rest with the heartbeats."""
        self.stats.commands_foreign += 1
        self._foreign += 1
        if self._foreign == 1:
            self._send_owner()

    def _on_control(self, request: int, seq: int, owner: int = 0, nonce: int = 0) -> None:
        state = self.state
        result = AckResult.OK
        other = state == DeviceState.ARMED and owner != self.owner
        if other and request in (Request.ARM, Request.DISARM, Request.RESET):
            result = AckResult.REFUSED_OWNED
            self.stats.requests_refused_owned += 1
        elif request == Request.ARM:
            if not (owner and nonce):
                result = AckResult.UNKNOWN_REQUEST  # an ARM must name its owner and nonce
            elif state == DeviceState.DISARMED:
                if self.hydraulics.supply_low:
                    result = AckResult.REFUSED_INTERLOCK
                else:
                    self.state = DeviceState.ARMED
                    self._u_held = self._u_taken = 0.0
                    self._missed = 0
                    self._lost = 0
                    self._last_valid = time.monotonic()
                    self._own(owner, nonce)
            elif state == DeviceState.ARMED:
                if nonce != self._nonce:  # the owner armed again: a new session
                    self._own(owner, nonce)
            else:
                result = AckResult.REFUSED_STATE
        elif request == Request.DISARM:
            if state == DeviceState.ARMED:
                self.state = DeviceState.DISARMED
                self._u_held = self._u_taken = 0.0
                self._release()
            elif state != DeviceState.DISARMED:
                result = AckResult.REFUSED_STATE
        elif request == Request.ESTOP:
            if state != DeviceState.ESTOP:
                self._fault(FaultCode.ESTOP)
        elif request == Request.RESET:
            if state in (DeviceState.FAULT, DeviceState.ESTOP):
                if self.hydraulics.supply_low:
                    result = AckResult.REFUSED_INTERLOCK
                else:
                    self.state = DeviceState.DISARMED
                    self.fault_code = FaultCode.NONE
                    self._u_held = self._u_taken = 0.0
                    self._acct.clear_fault()
            elif state == DeviceState.ARMED:
                result = AckResult.REFUSED_STATE
        elif request != Request.PING:
            result = AckResult.UNKNOWN_REQUEST
        self._ack_seq, self._ack_result = seq, result
        if self.lockstep:
            # the last sample again, with the new state, before the acknowledgement: a
            # controller that just joined (or armed) starts from it
            self._send_feedback()
        self._send_heartbeat()

    def _own(self, owner: int, nonce: int) -> None:
        self.owner, self._nonce = owner, nonce
        self._session = nonce & SESSION_MASK
        self._owned_at = time.monotonic()
        self._foreign = 0
        # the owner's counters start here (another controller's may have come before)
        self._acct.resync()

    # ------------------------------------------------------------------ frames out
    def _send_owner(self) -> None:
        owned_for = int(time.monotonic() - self._owned_at) if self.owner else 0
        self._emit(OWNER, (self.owner, self._nonce, min(owned_for, 4095), min(self._foreign, 255)))

    def _send_heartbeat(self) -> None:
        self._send_owner()  # first: the answer to an ARM is judged by it
        self._emit(
            HEARTBEAT,
            (
                int(self.state),
                int(self.lockstep),
                int(self._ack_result),
                int(self.fault_code),
                self._ack_seq,
                self.cycle & 0xFFFF,
                self.period,
            ),
        )

    def _send_feedback(self) -> None:
        """Both feedback frames of the cycle, handed to the link at once (one wake-up of
        the receiver where the link can, :meth:`~drivers.link.FrameLink.send_many`)."""
        x, a, p, s, sat = self._sample
        refused, held = self._flags
        c8 = self.cycle & 0xFF
        if self._plain_frames and not self._held:
            # what _emit does for each without faults to inject, once for the pair (frames
            # a delay fault still holds go out through _emit's path, which releases them);
            # the state goes in as the enum, the flags as bools (ints in range: the same
            # bytes as int(state) and the rounded flags)
            counters = self._tx_counter
            mid, hid = self._motion_id, self._hydraulic_id
            cm = counters[mid] = (counters.get(mid, -1) + 1) & 0xF
            ch = counters[hid] = (counters.get(hid, -1) + 1) & 0xF
            batch = self._pack_feedback(
                c8, x, a, cm,
                c8, p, s, self.state, sat, refused, held, self.hydraulics.supply_low, ch,
            )  # fmt: skip
            st = self._acct.stats
            st.tx_frames += 2
            taken = self.link.send_many(batch)
            if taken != 2:
                st.tx_dropped += 2 - taken
            return
        motion = (c8, x, a)
        # the flags go in as bools (the encoder rounds them to 0/1: the same bytes)
        hydraulic = (c8, p, s, int(self.state), sat, refused, held, self.hydraulics.supply_low)
        batch = self._batch = []
        try:
            self._emit(FEEDBACK_MOTION, motion)
            self._emit(FEEDBACK_HYDRAULIC, hydraulic)
        finally:
            self._batch = None
        if batch:
            taken = self.link.send_many(batch)
            self.stats.tx_dropped += len(batch) - taken

    def _count(self, kind: str) -> None:
        inj = self.stats.injected
        inj[kind] = inj.get(kind, 0) + 1

    def _emit(self, layout, values: tuple) -> None:
        can_id = self.ids[layout.name]
        c = (self._tx_counter.get(can_id, -1) + 1) & 0xF
        self._tx_counter[can_id] = c
        data = layout.pack(values, c, can_id)
        st = self.stats
        inj = self.faults
        if inj.frame_faults and self.cycle >= inj.frames_from:
            rnd = self._rng.random
            if inj.drop and rnd() < inj.drop:
                self._count("drop")
                return
            if inj.corrupt and rnd() < inj.corrupt:
                bit = self._rng.randrange(64)
                buf = bytearray(data)
                buf[bit >> 3] ^= 1 << (bit & 7)
                data = bytes(buf)
                self._count("corrupt")
            if inj.delay and rnd() < inj.delay:
                self._held.setdefault(can_id, []).append([inj.delay_frames, data])
                self._count("delay")
                return
        self._transmit(can_id, data)
        if inj.duplicate and self.cycle >= inj.frames_from and self._rng.random() < inj.duplicate:
            self._count("duplicate")
            self._transmit(can_id, data)
        st.tx_frames += 1

    def _transmit(self, can_id: int, data: bytes) -> None:
        batch = self._batch
        if batch is not None:  # sent with the rest of the batch (_send_feedback)
            batch.append((can_id, data))
        elif not self.link.send(can_id, data):
            self.stats.tx_dropped += 1
        held = self._held.get(can_id)
        if held:
            due = []
            for item in held:
                item[0] -= 1
                if item[0] <= 0:
                    due.append(item)
            for item in due:
                held.remove(item)
                if batch is not None:
                    batch.append((can_id, item[1]))
                else:
                    self.link.send(can_id, item[1])
            if not held:
                del self._held[can_id]  # nothing held: the plain path may serve again
