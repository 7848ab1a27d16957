"""What a device reports, whatever the protocol: its state, the feedback of one cycle and
its faults (re-exported by :mod:`drivers.device`, whose :class:`~drivers.device.Device`
hands them out)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["DeviceState", "Feedback", "FaultReport"]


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
        ``EMCY_xxxx`` (CANopen error code), ``HEARTBEAT_LOST``, ``SYNC_LOST``,
        ``FOREIGN_COMMANDS`` (the own-protocol device discarded commands of another
        controller: docs/protocol.md, "Ownership"). Driver
        codes: ``LINK_ERRORS`` (a run of bad frames), ``IMPLAUSIBLE_FEEDBACK``
        (displacement and acceleration disagree: a spike), ``STUCK_SENSOR`` (displacement
        frozen while the valve is open), ``STALE_FEEDBACK`` (a PDO whose sample counter
        did not advance), ``SECOND_MASTER`` (another CANopen master on the bus:
        docs/canopen.md, "One master"), ``FAULTS_DROPPED`` (reports lost between two
        :meth:`~drivers.device.Device.take_faults`).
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
