"""Frame transports: the only part a backend implements.

A :class:`FrameLink` moves ``(identifier, 8 data bytes)`` frames, nothing more. Counters,
CRCs, timeouts, the state machine and statistics live once in
:class:`drivers.device.Device` (controller side) and in the simulated device; both run over
any link. Sending never waits on a slow receiver: a transport that cannot take a frame at
once drops it and counts it in :attr:`FrameLink.tx_dropped`.

:class:`MemoryLink` is the in-process transport of ``sim:`` devices: two ends in one
process hand each other the same 8-byte frames a bus would carry (every CRC and rolling
counter is still checked and judged on the far side), without a bus's per-frame message
objects, copies and queue wake-ups.
"""

from __future__ import annotations

import abc
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import NamedTuple

from drivers.errors import DriverStateError
from drivers.lifecycle import close_forgotten

__all__ = ["RawFrame", "FrameLink", "MemoryLink", "EXTENDED_FLAG"]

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

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> int:
        """Queue several frames in order, the receiver woken once for all (where the
        transport can: one cycle's feedback frames); returns how many it took (the others
        are counted in ``tx_dropped``)."""
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        return self._send_many(frames)

    def _send_many(self, frames: Iterable[tuple[int, bytes]]) -> int:
        """Default: one :meth:`send` per frame."""
        taken = 0
        for can_id, data in frames:
            taken += self.send(can_id, data)
        return taken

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


class MemoryLink(FrameLink):
    """One end of an in-process link: frames sent here are received at the other end.

    Made in pairs by :meth:`pair`. Each end has an inbox (a deque: appending and popping
    are atomic, no lock on the path) and a wake-up flag, a plain lock that the sender
    releases when the receiver may be waiting on it: a receiver that finds frames waiting
    takes them without waiting, and :meth:`send_many` wakes it once for a batch. The
    frames are the ``bytes`` the sender encoded (immutable: nothing is copied); the
    timestamp is the host time the frame entered the inbox. A frame sent to a closed end
    is lost, as on a bus with nobody listening; a full inbox drops it (``tx_dropped``).

    Parameters
    ----------
    name : str
        For messages.
    capacity : int
        Frames an inbox holds before the sender drops.
    """

    def __init__(self, name: str, *, capacity: int = 65536):
        super().__init__(name)
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = int(capacity)
        self._inbox: deque[RawFrame] = deque()
        # unlocked = "a frame may have arrived": taken (acquired) by the receiver before
        # it waits, given (released) by a sender that finds it taken
        self._wake = threading.Lock()
        self._peer: MemoryLink | None = None

    @classmethod
    def pair(cls, name_a: str, name_b: str, *, capacity: int = 65536):
        """Two connected ends: what ``a`` sends, ``b`` receives, and the other way round."""
        a, b = cls(name_a, capacity=capacity), cls(name_b, capacity=capacity)
        a._peer, b._peer = b, a
        return a, b

    @property
    def peer(self) -> MemoryLink | None:
        """The other end."""
        return self._peer

    @staticmethod
    def _give(wake: threading.Lock) -> None:
        if wake.locked():
            try:
                wake.release()
            except RuntimeError:  # another sender gave it first
                pass

    def _send(self, can_id: int, data: bytes) -> bool:
        peer = self._peer
        if peer is None or peer._closed:
            return True  # nobody listening: the frame is lost, the sender does not know
        inbox = peer._inbox
        if len(inbox) >= peer.capacity:
            return False
        inbox.append(RawFrame(can_id, data, time.monotonic()))
        self._give(peer._wake)
        return True

    def _send_many(self, frames: Iterable[tuple[int, bytes]]) -> int:
        peer = self._peer
        if peer is None or peer._closed:
            return sum(1 for _ in frames)
        inbox, room = peer._inbox, peer.capacity - len(peer._inbox)
        now = time.monotonic()
        taken = dropped = 0
        for can_id, data in frames:
            if taken < room:
                inbox.append(RawFrame(can_id, data, now))
                taken += 1
            else:
                dropped += 1
        self.tx_dropped += dropped
        if taken:
            self._give(peer._wake)
        return taken

    def _recv(self, timeout: float | None) -> RawFrame | None:
        inbox = self._inbox
        if inbox:
            return inbox.popleft()
        if timeout is not None and timeout <= 0:
            return None
        wake = self._wake
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wake.acquire(False)  # an old wake-up, for frames already taken
            if inbox:
                return inbox.popleft()
            if deadline is None:
                wake.acquire()
            else:
                left = deadline - time.monotonic()
                if left <= 0 or not wake.acquire(True, left):
                    return inbox.popleft() if inbox else None
            if inbox:
                return inbox.popleft()
            if self._closed:
                return None

    def _close(self) -> None:
        self._inbox.clear()
        self._give(self._wake)  # a receiver waiting on this end returns
