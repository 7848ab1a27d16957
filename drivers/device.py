"""The device interface the controller talks to, whatever the protocol behind it.

:class:`Device` is the small interface every backend implements: the own wire protocol
(:class:`drivers.stsi_device.StsiDevice`, over CAN or serial) and CANopen CiA 408 valves
(:class:`drivers.canopen_device.CanopenDevice`). The controller sees only this module:
:class:`DeviceState`, :class:`Feedback`, :class:`FaultReport` and the methods below.

The loop, identical for every backend and both clocks::

    with open_device("sim:nbut?specimen=nbut-sdof") as dev:
        dev.arm()
        fb = dev.recv_feedback()                 # newest feedback; fb.cycle = k
        for _ in range(n):
            u = controller(fb)                   # normalized valve opening, ±1
            dev.send_command(fb.cycle, u)        # answers feedback k
            fb = dev.recv_feedback(fb.cycle + 1)
        dev.disarm()

Timing (docs/protocol.md, "Cycle"): feedback k is sampled at device time k·T; command k
takes effect at the device's tick k+1 and is held for one period (one period of
computation delay, as the model's digital loop). A lockstep device makes tick k+1 when
command k arrives; a real-time device ticks on its own clock (CANopen: on the host's SYNC)
and holds the previous command if command k is late.

A :class:`Device` belongs to one thread, except :meth:`Device.estop`, which any thread may
call.
"""

from __future__ import annotations

import abc
import collections
import math
import threading

from drivers.errors import DriverFaultError, DriverStateError, DriverValueError
from drivers.lifecycle import close_forgotten
from drivers.monitor import FeedbackMonitor
from drivers.reports import DeviceState, FaultReport, Feedback

__all__ = ["DeviceState", "Feedback", "FaultReport", "Device", "check_seconds"]

#: faults a device keeps (:attr:`Device.faults`); :meth:`Device.take_faults` counts past it
FAULT_HISTORY = 256


def check_seconds(url: str, **values: float) -> None:
    """Every value must be a positive, finite number of seconds (else one line naming it).

    Raises
    ------
    DriverValueError
    """
    for name, v in values.items():
        if not (v > 0 and math.isfinite(v)):
            raise DriverValueError(f"{url}: {name} must be a positive number of seconds")


class Device(abc.ABC):
    """A servovalve controller as the loop sees it.

    Every backend gives: the lifecycle (:meth:`open`, :meth:`close`, a with-block), the
    requests (:meth:`arm`, :meth:`disarm`, :meth:`reset`, :meth:`estop`), the cycle
    (:meth:`send_command`, :meth:`recv_feedback`, :meth:`poll`) and the status
    (:attr:`state`, :attr:`period`, :attr:`lockstep`, :attr:`online`, :attr:`faults`,
    :meth:`take_faults`, :attr:`link_fault`, :attr:`stats`, :attr:`identity`).

    The base class does what every backend does the same way: the open/close lifecycle
    around three hooks (:meth:`_connect`, :meth:`_greet`, :meth:`_disconnect`), the fault
    log, the link-fault latch, the command value check and the plausibility monitor.

    Parameters (every backend takes them; ``device_options`` reads them from a URL)
    ----------
    url : str
        The device URL (for messages and ``repr``).
    open_timeout : float
        s to wait for the device's first answer when opening.
    feedback_timeout : float
        Default s :meth:`recv_feedback` waits.
    ack_timeout : float
        Default s a request (arm, disarm, reset, ping) waits for its answer.
    retry_interval : float
        s after which an unanswered request, or (lockstep) a command whose feedback does
        not come, is sent again (where the protocol repeats anything).
    heartbeat_timeout : float
        s without a heartbeat after which :attr:`online` is False.
    max_bad_run : int
        Consecutive bad frames (lost, repeated, late, corrupted, stale) that latch a link
        fault; 0 disables.
    monitor : FeedbackMonitor, True or None
        Plausibility checks: True (default) for a :class:`~drivers.monitor.FeedbackMonitor`
        with its defaults, None or False to switch them off.
    """

    def __init__(
        self,
        url: str,
        *,
        open_timeout: float = 2.0,
        feedback_timeout: float = 1.0,
        ack_timeout: float = 1.0,
        retry_interval: float = 0.01,
        heartbeat_timeout: float = 1.0,
        max_bad_run: int = 5,
        monitor: FeedbackMonitor | bool | None = True,
    ):
        self.url = url
        check_seconds(
            url,
            open_timeout=open_timeout,
            feedback_timeout=feedback_timeout,
            ack_timeout=ack_timeout,
            retry_interval=retry_interval,
            heartbeat_timeout=heartbeat_timeout,
        )
        if int(max_bad_run) != max_bad_run or max_bad_run < 0:
            raise DriverValueError(f"{url}: max_bad_run must be a whole number >= 0")
        self.open_timeout = float(open_timeout)
        self.feedback_timeout = float(feedback_timeout)
        self.ack_timeout = float(ack_timeout)
        self.retry_interval = float(retry_interval)
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.max_bad_run = int(max_bad_run)
        #: the plausibility monitor, or None
        self.monitor: FeedbackMonitor | None = (
            FeedbackMonitor() if monitor is True else monitor or None
        )
        self._opened = False
        self._closed = False
        #: resources closed with the device (an in-process simulator, its bus)
        self._owned: list = []
        #: the in-process simulated device of a simulator URL (None for real devices)
        self.simulator = None
        self._fault_lock = threading.Lock()
        self._faults: collections.deque[FaultReport] = collections.deque(maxlen=FAULT_HISTORY)
        self._faults_reported = 0  # since open, the ones the history dropped included
        self._faults_taken = 0
        self._link_fault: FaultReport | None = None
        self._owner = threading.get_ident()

    def __repr__(self) -> str:
        status = "closed" if self._closed else "open" if self._opened else "new"
        return f"{type(self).__name__}({self.url!r}, {status})"

    def own(self, resource) -> None:
        """Close ``resource`` (anything with ``close()``) when the device closes."""
        self._owned.append(resource)

    def _close_owned(self) -> None:
        for res in reversed(self._owned):
            res.close()
        self._owned.clear()

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Device:
        """Open the transport and wait for the device to answer.

        Raises
        ------
        DriverConnectionError
            If the transport cannot be opened or no device answers (the device is closed
            again, with everything it owns).
        """
        if self._closed:
            raise DriverStateError(f"{self.url}: device is closed; open a new one")
        if self._opened:
            return self
        self._connect()
        self._opened = True
        self._owner = threading.get_ident()
        try:
            self._greet()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Put the device in its safe state (best effort) and release the transport and
        everything the device owns; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._opened:
                self._disconnect()
        finally:
            self._close_owned()

    @abc.abstractmethod
    def _connect(self) -> None:
        """Open the transport (backend); nothing is open yet if it raises."""

    @abc.abstractmethod
    def _greet(self) -> None:
        """First contact once the transport is open (backend): wait for the device's
        answer, configure it. If it raises, :meth:`close` runs."""

    @abc.abstractmethod
    def _disconnect(self) -> None:
        """Best-effort safe state of the device, then release the transport (backend);
        called once, only after :meth:`_connect` succeeded."""

    def _check_open(self) -> None:
        if self._closed:
            raise DriverStateError(f"{self.url}: device is closed")
        if not self._opened:
            raise DriverStateError(f"{self.url}: device is not open (use open() or a with-block)")

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Device:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        close_forgotten(
            self, getattr(self, "_opened", False) and not getattr(self, "_closed", True)
        )

    # ------------------------------------------------------------------ requests
    @abc.abstractmethod
    def arm(self, *, timeout: float | None = None) -> None:
        """Ask the device to follow valve commands.

        Raises
        ------
        DriverFaultError
            If a link fault is latched (call :meth:`reset`).
        DriverStateError
            If the device refuses (fault or e-stop latched, interlock active).
        DriverTimeoutError
            If the device does not answer.
        """

    @abc.abstractmethod
    def disarm(self, *, timeout: float | None = None) -> None:
        """Ask the device to close the valve and ignore commands."""

    @abc.abstractmethod
    def reset(self, *, timeout: float | None = None) -> None:
        """Clear a latched device fault or e-stop (device goes DISARMED) and the driver's
        link fault."""

    @abc.abstractmethod
    def estop(self, *, timeout: float = 0.2) -> bool:
        """Emergency stop; never raises for a missing answer; True if confirmed. Callable
        from any thread."""

    # ------------------------------------------------------------------ the cycle
    @abc.abstractmethod
    def send_command(self, cycle: int, u: float) -> None:
        """Send the valve command (normalized opening, ±1) that answers feedback ``cycle``.

        Parameters
        ----------
        cycle : int
            The cycle of the feedback this command was computed from.
        u : float
            Normalized valve opening (±1 = full opening); values beyond ±1 are saturated
            (counted in ``stats.commands_clamped``).

        Raises
        ------
        DriverValueError
            If ``u`` is not a finite number.
        DriverFaultError
            If a link fault is latched.
        """

    def _command_value(self, cycle: int, u, limit: float = 1.0) -> float:
        """``u`` as a float saturated to ±``limit`` (counted); the checks of
        :meth:`send_command` (open, no link fault, a finite number)."""
        if self._closed or not self._opened:
            self._check_open()
        if self._link_fault is not None:
            self._raise_if_link_fault()
        try:
            u = float(u)
        except (TypeError, ValueError) as err:
            raise DriverValueError(
                f"{self.url}: valve command for cycle {cycle} is not a number: {u!r}"
            ) from err
        if not -limit <= u <= limit:  # beyond the limit, or not a finite number
            if not math.isfinite(u):
                raise DriverValueError(f"{self.url}: valve command for cycle {cycle} is {u!r}")
            self.stats.commands_clamped += 1
            u = math.copysign(limit, u)
        mon = self.monitor
        if mon is not None:
            mon.command(u, cycle)  # the spool check follows the valve's lag
        return u

    @abc.abstractmethod
    def recv_feedback(self, cycle: int | None = None, *, timeout: float | None = None) -> Feedback:
        """The feedback of ``cycle`` (lockstep: exactly that one; real time: that one or
        a newer one), or the newest one not yet returned.

        Raises
        ------
        DriverTimeoutError
            Nothing new arrived in time.
        DriverFaultError
            A link fault is latched.
        """

    @abc.abstractmethod
    def poll(self, timeout: float = 0.0) -> int:
        """Process what has arrived (waiting up to ``timeout`` s for the first); returns
        how many frames."""

    # ------------------------------------------------------------------ status
    @property
    @abc.abstractmethod
    def state(self) -> DeviceState | None:
        """The device state as of the newest frame processed (None before any)."""

    @property
    @abc.abstractmethod
    def period(self) -> float:
        """Device loop period (s)."""

    @property
    @abc.abstractmethod
    def lockstep(self) -> bool:
        """True if the device makes one tick per command."""

    @property
    @abc.abstractmethod
    def online(self) -> bool:
        """True if the device's heartbeat is current."""

    @property
    def faults(self) -> tuple[FaultReport, ...]:
        """Faults reported since open (device and driver), oldest first: the last
        :data:`FAULT_HISTORY`."""
        with self._fault_lock:
            return tuple(self._faults)

    def take_faults(self) -> tuple[FaultReport, ...]:
        """The faults reported since the previous call (device and driver), oldest first;
        each is handed out once.

        What a run engine logs as events: call it every cycle and once more after
        disarming, so that a cause that arrives after the loop stopped (an EMCY after a
        feedback timeout) still reaches the run's record. If more than
        :data:`FAULT_HISTORY` came between two calls, the oldest of them are gone; the
        first fault returned then says how many were lost (``detail``, code
        ``FAULTS_DROPPED``).
        """
        with self._fault_lock:
            new = self._faults_reported - self._faults_taken
            self._faults_taken = self._faults_reported
            if new <= 0:
                return ()
            kept = tuple(self._faults)[-new:] if new <= len(self._faults) else tuple(self._faults)
        lost = new - len(kept)
        if lost > 0:
            head = kept[0]
            gap = FaultReport(
                "driver",
                "FAULTS_DROPPED",
                head.cycle,
                lost,
                f"{lost} fault reports were dropped before this one (more than "
                f"{FAULT_HISTORY} since the last look)",
                head.received,
            )
            return (gap, *kept)
        return kept

    def _report(self, fault: FaultReport) -> FaultReport:
        """Record a fault (any thread)."""
        with self._fault_lock:
            self._faults.append(fault)
            self._faults_reported += 1
        return fault

    @property
    def link_fault(self) -> FaultReport | None:
        """The latched link fault, if any (cleared by :meth:`reset`)."""
        return self._link_fault

    def _raise_if_link_fault(self) -> None:
        f = self._link_fault
        if f is not None:
            raise DriverFaultError(f"{self.url}: {f.message}")

    def _check_plausibility(self, fb: Feedback, period: float) -> Feedback:
        """Run the plausibility monitor on a new feedback: its findings become driver
        faults (``detail``: the channel, :data:`drivers.monitor.CHANNELS`) and
        ``stats.stuck`` / ``stats.implausible``. Returns the feedback to hand on (a
        rejected displacement sample replaced by its prediction)."""
        mon = self.monitor
        if mon is None:
            return fb
        events = mon.check(fb, period)
        if events:
            self._report_findings(fb, events)
        return mon.accepted

    def _report_findings(self, fb: Feedback, events: list[tuple[str, str, int]]) -> None:
        """The monitor's findings on ``fb`` (:meth:`FeedbackMonitor.check`'s reports) as
        driver faults and counts (:meth:`_check_plausibility`)."""
        st = self.stats
        for code, message, detail in events:
            if code == "STUCK_SENSOR":
                st.stuck += 1
            else:
                st.implausible += 1
            self._report(FaultReport("driver", code, fb.cycle, detail, message, fb.received))

    @property
    def device_seconds(self) -> float:
        """CPU s an in-process simulated device spent inside this driver's calls made from
        the calling thread (a lockstep ``sim:`` device ticks inside the send of the
        command): the device's work, not the controller's; waits for the GIL or the CPU
        and other threads' sends are not in it. 0 for a device that runs elsewhere. A
        loop timing its own work subtracts the change over its cycle."""
        return 0.0

    @property
    @abc.abstractmethod
    def stats(self):
        """Frame and loop counters (a :class:`~drivers.stats.DeviceStats`)."""

    @property
    def identity(self) -> dict:
        """What the device reported about itself (plain values, for a report's
        traceability): the protocol, its node and whatever identity its protocol carries.
        Empty before :meth:`open`; backends without identity objects report only that."""
        return {}
