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
import enum
import warnings
from dataclasses import dataclass

__all__ = ["DeviceState", "Feedback", "FaultReport", "Device"]


class DeviceState(enum.IntEnum):
    """The device state the loop acts on (the own protocol's HEARTBEAT.state; CiA 408
    device states are mapped onto it, docs/canopen.md)."""

    BOOT = 0
    DISARMED = 1
    ARMED = 2
    FAULT = 3
    ESTOP = 4


@dataclass(frozen=True, slots=True)
class Feedback:
    """The device's measurement of one cycle (SI).

    Attributes
    ----------
    cycle : int
        Device cycle k (unwrapped from the wire's low bits).
    timestamp : float
        Device time of the sample, k·period (s).
    table_displacement : float
        m.
    table_acceleration : float
        m/s², absolute.
    load_pressure : float
        Pa.
    spool : float
        Measured spool position, fraction of full opening.
    state : DeviceState
        Device state at the sample.
    saturated, command_refused, command_held, supply_low : bool
        Status bits (docs/protocol.md, FEEDBACK_HYDRAULIC; docs/canopen.md).
    received : float
        Host monotonic time when the last frame of the cycle arrived (s).
    """

    cycle: int
    timestamp: float
    table_displacement: float
    table_acceleration: float
    load_pressure: float
    spool: float
    state: DeviceState
    saturated: bool
    command_refused: bool
    command_held: bool
    supply_low: bool
    received: float


@dataclass(frozen=True, slots=True)
class FaultReport:
    """One fault, reported by the device (``source="device"``) or found by the driver.

    Attributes
    ----------
    source : str
        ``"device"`` (a FAULT frame, a heartbeat's fault code, a CANopen EMCY) or
        ``"driver"``.
    code : str
        Device codes: the own protocol's :class:`~drivers.protocol.FaultCode` names, or
        ``EMCY_xxxx`` (CANopen error code), ``HEARTBEAT_LOST``, ``SYNC_LOST``. Driver
        codes: ``LINK_ERRORS`` (a run of bad frames), ``IMPLAUSIBLE_FEEDBACK``
        (displacement and acceleration disagree: a spike), ``STUCK_SENSOR`` (displacement
        frozen while the valve is open), ``STALE_FEEDBACK`` (a PDO whose sample counter
        did not advance).
    cycle : int
        Cycle at which it was raised.
    detail : int
        Code-specific number.
    message : str
        One line for a person.
    received : float
        Host monotonic time (s).
    """

    source: str
    code: str
    cycle: int
    detail: int
    message: str
    received: float


class Device(abc.ABC):
    """A servovalve controller as the loop sees it.

    Every backend gives: the lifecycle (:meth:`open`, :meth:`close`, a with-block), the
    requests (:meth:`arm`, :meth:`disarm`, :meth:`reset`, :meth:`estop`), the cycle
    (:meth:`send_command`, :meth:`recv_feedback`, :meth:`poll`) and the status
    (:attr:`state`, :attr:`period`, :attr:`lockstep`, :attr:`online`, :attr:`faults`,
    :attr:`link_fault`, :attr:`stats`, :attr:`identity`).

    Parameters
    ----------
    url : str
        The device URL (for messages and ``repr``).
    """

    def __init__(self, url: str):
        self.url = url
        self._opened = False
        self._closed = False
        #: resources closed with the device (an in-process simulator, its bus)
        self._owned: list = []
        #: the in-process simulated device of a simulator URL (None for real devices)
        self.simulator = None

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
    @abc.abstractmethod
    def open(self) -> Device:
        """Open the transport and wait for the device to answer.

        Raises
        ------
        DriverConnectionError
            If the transport cannot be opened or no device answers.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Disarm (best effort, when armed) and release the transport; idempotent."""

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Device:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        if getattr(self, "_opened", False) and not getattr(self, "_closed", True):
            warnings.warn(f"{self!r} was not closed", ResourceWarning, stacklevel=2)
            try:
                self.close()
            except Exception:  # interpreter shutdown: nothing left to report to
                pass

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

        Raises
        ------
        DriverValueError
            If ``u`` is not a finite number.
        DriverFaultError
            If a link fault is latched.
        """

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
    @abc.abstractmethod
    def faults(self) -> tuple[FaultReport, ...]:
        """Every fault reported since open (device and driver), oldest first."""

    @property
    @abc.abstractmethod
    def link_fault(self) -> FaultReport | None:
        """The latched link fault, if any (cleared by :meth:`reset`)."""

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
