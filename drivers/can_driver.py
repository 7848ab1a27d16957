"""CAN transport on python-can: any interface python-can has (``virtual``, ``socketcan``,
``pcan``, ``kvaser``, ``vector``, ``slcan``, ``remote``, ...).

Sending never blocks on a slow receiver: python-can's ``virtual`` bus blocks ``send()``
when a receiver's bounded queue (``rx_queue_size``) is full, so every send passes a
timeout (0 on ``virtual``) and a frame that does not fit is dropped and counted.
"""

from __future__ import annotations

import time

from drivers.errors import DriverConnectionError, DriverError
from drivers.link import EXTENDED_FLAG, FrameLink, RawFrame
from drivers.protocol import ProtocolIds
from drivers.stsi_device import LinkDevice

__all__ = ["CanLink", "CanDevice"]


class CanLink(FrameLink):
    """Protocol frames over a python-can bus.

    Parameters
    ----------
    interface : str
        python-can interface name.
    channel : str
        Channel of that interface (``vcan0``, ``PCAN_USBBUS1``, a virtual channel name).
    receive : frozenset of int, optional
        Identifiers this side receives; given to the interface as acceptance filters
        (hardware filtering), except on ``virtual``.
    send_timeout : float, optional
        Longest a send may wait for room in the transmit queue (s); default 0 on
        ``virtual``, 1 ms otherwise.
    name : str, optional
        For messages (default ``can:INTERFACE:CHANNEL``).
    **bus_options
        Passed to ``can.Bus`` (``bitrate``, ``rx_queue_size``, ...).
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        *,
        receive: frozenset[int] | None = None,
        send_timeout: float | None = None,
        name: str | None = None,
        **bus_options,
    ):
        super().__init__(name or f"can:{interface}:{channel}")
        # python-can's interface plugins cost ~30 ms to import (-X importtime); the device
        # registry imports this module, and only a CAN link needs them
        import can

        self._can = can
        self.interface = interface
        self.channel = channel
        if receive is not None and interface != "virtual":
            bus_options.setdefault(
                "can_filters",
                [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(receive)],
            )
        try:
            self.bus = can.Bus(interface=interface, channel=channel, **bus_options)
        except (can.CanError, ImportError, OSError, ValueError, TypeError, KeyError) as err:
            self._closed = True
            raise DriverConnectionError(
                f"{self.name}: cannot open CAN interface {interface!r} channel {channel!r}: {err}"
            ) from err
        if send_timeout is None:
            send_timeout = 0.0 if interface == "virtual" else 1e-3
        self.send_timeout = float(send_timeout)
        self._message = can.Message
        self._operation_error = can.CanOperationError

    def _send(self, can_id: int, data: bytes) -> bool:
        msg = self._message(arbitration_id=can_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg, timeout=self.send_timeout)
        except self._operation_error:
            return False  # queue full or transmit buffer busy: drop, never wait
        except self._can.CanError as err:
            raise DriverConnectionError(f"{self.name}: send failed: {err}") from err
        return True

    def _recv(self, timeout: float | None) -> RawFrame | None:
        try:
            msg = self.bus.recv(timeout)
        except self._can.CanError as err:
            raise DriverConnectionError(f"{self.name}: receive failed: {err}") from err
        if msg is None:
            return None
        now = time.monotonic()
        if msg.is_error_frame:
            return RawFrame(-1, b"", now, False)
        can_id = msg.arbitration_id
        if msg.is_extended_id:
            can_id |= EXTENDED_FLAG
        if msg.is_remote_frame:
            can_id |= EXTENDED_FLAG  # never a protocol frame
        return RawFrame(can_id, bytes(msg.data), now)

    def _close(self) -> None:
        try:
            self.bus.shutdown()
        except self._can.CanError as err:  # pragma: no cover - hardware dependent
            raise DriverError(f"{self.name}: shutdown failed: {err}") from err


class CanDevice(LinkDevice):
    """The device interface over CAN (``can:INTERFACE:CHANNEL?options`` URLs).

    Parameters
    ----------
    interface, channel : str
        python-can interface and channel.
    bus_options : dict, optional
        Passed to ``can.Bus``.
    send_timeout : float, optional
        See :class:`CanLink`.
    **options
        Keyword options of :class:`~drivers.stsi_device.StsiDevice` (``ids`` chooses the
        node's identifiers).
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        *,
        bus_options: dict | None = None,
        send_timeout: float | None = None,
        url: str | None = None,
        **options,
    ):
        url = url or f"can:{interface}:{channel}"
        bus_options = dict(bus_options or {})
        receive = (options.get("ids") or ProtocolIds()).device

        def factory() -> CanLink:
            return CanLink(
                interface,
                channel,
                receive=receive,
                send_timeout=send_timeout,
                name=url,
                **bus_options,
            )

        super().__init__(url, factory, **options)
