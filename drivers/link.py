"""Frame transports: the only part a backend implements.

A :class:`FrameLink` moves ``(identifier, 8 data bytes)`` frames, nothing more. Counters,
CRCs, timeouts, the state machine and statistics live once in
:class:`drivers.device.Device` (controller side) and in the simulated device; both run over
any link. Sending never waits on a slow receiver: a transport that cannot take a frame at
once drops it and counts it in :attr:`FrameLink.tx_dropped`.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

from drivers.errors import DriverStateError
from drivers.lifecycle import close_forgotten

__all__ = ["RawFrame", "FrameLink", "EXTENDED_FLAG"]

#: Added to the identifier of 29-bit frames so they can never match a protocol identifier.
EXTENDED_FLAG = 1 << 31


class RawFrame(NamedTuple):
    """A frame as the transport delivered it.

    Attributes
    ----------
    can_id : int
        11-bit identifier (29-bit ones carry :data:`EXTENDED_FLAG`).
    data : bytes
        Payload (8 bytes for protocol frames).
    timestamp : float
        Host monotonic time of reception (s).
    ok : bool
        False when the transport itself saw an error (CAN error frame, serial CRC-16 or
        COBS failure); ``can_id`` and ``data`` are then meaningless.
    """

    can_id: int
    data: bytes
    timestamp: float
    ok: bool = True


class FrameLink(abc.ABC):
    """Base of every transport: lifecycle plus the two frame movers.

    Subclasses implement :meth:`_send`, :meth:`_recv` and :meth:`_close`.
    """

    def __init__(self, name: str):
        self.name = name
        self.tx_dropped = 0
        self._closed = False

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}{', closed' if self._closed else ''})"

    @property
    def closed(self) -> bool:
        return self._closed

    def send(self, can_id: int, data: bytes) -> bool:
        """Queue one frame; False (and ``tx_dropped`` + 1) if the transport is full."""
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        if self._send(can_id, data):
            return True
        self.tx_dropped += 1
        return False

    def recv(self, timeout: float | None) -> RawFrame | None:
        """The next frame, or None after ``timeout`` seconds (0 = poll, None = wait)."""
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        return self._recv(timeout)

    def close(self) -> None:
        """Release the transport (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        close_forgotten(self, not getattr(self, "_closed", True))

    @abc.abstractmethod
    def _send(self, can_id: int, data: bytes) -> bool:
        """Hand one frame to the transport without blocking; False if it cannot take it."""

    @abc.abstractmethod
    def _recv(self, timeout: float | None) -> RawFrame | None:
        """Wait up to ``timeout`` s for one frame."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the transport."""
