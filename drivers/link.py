"""Frame transports: the only part a backend implements.

A :class:`FrameLink` moves ``(identifier, 8 data bytes)`` frames, nothing more. Counters,
CRCs, timeouts, the state machine and statistics live once in
:class:`drivers.device.Device` (controller side) and in the simulated device; both run over
any link. Sending never waits on a slow receiver: a transport that cannot take a frame at
once drops it and counts it in :attr:`FrameLink.tx_dropped`.

:class:`MemoryLink` is the in-process transport of ``sim:`` devices: two ends in one
process hand each other the same 8-byte frames a bus would carry (every CRC and rolling
counter is still checked and judged on the far side), without a bus's per-frame message
objects, copies and queue wake-ups. :class:`DirectLink` is its lockstep form: the
device's end takes each frame in the sender's thread, so a lockstep device steps inside
the controller's send and its feedback is waiting when the controller asks for it (no
thread wake-up per cycle).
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

__all__ = ["RawFrame", "FrameLink", "MemoryLink", "DirectLink", "EXTENDED_FLAG"]

_thread_time = time.thread_time
_monotonic = time.monotonic
_get_ident = threading.get_ident
_new_frame = tuple.__new__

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
        #: CPU s (``time.thread_time``) the far end's frame handler used inside this end's
        #: sends, from every thread (a :class:`DirectLink` device stepping in the sender's
        #: thread: its work, not the sender's; waits for the GIL or the CPU are not in
        #: it); 0 on links whose far end runs elsewhere
        self.far_seconds = 0.0
        self._far_by_thread: dict[int, float] = {}
        self._closed = False

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}{', closed' if self._closed else ''})"

    @property
    def closed(self) -> bool:
        return self._closed

    def far_seconds_of(self, thread: int | None = None) -> float:
        """:attr:`far_seconds` of the sends made from one thread (its
        ``threading.get_ident()``; default the calling thread)."""
        return self._far_by_thread.get(threading.get_ident() if thread is None else thread, 0.0)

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

    #: True if frames sent to this end can be handed to a handler in the sender's thread
    #: (:meth:`attach`; :class:`DirectLink`). A bus or a serial line cannot: its sender
    #: runs elsewhere
    hands_over = False
    #: the re-entrant lock held around every handler call (links that hand over): the
    #: handler's owner may take it to keep its other threads' work from running between
    #: them, and need not take a lock of its own inside the handler; None here
    handler_lock: threading.RLock | None = None

    def attach(self, handler) -> None:
        """Hand every frame received from now on to ``handler(frame)`` in the sender's
        thread, instead of queuing it for :meth:`recv` (links whose :attr:`hands_over`
        is True).

        Raises
        ------
        DriverStateError
            The link cannot, or it is closed.
        """
        raise DriverStateError(f"{self.name}: this link cannot hand frames over")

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

    # send, send_many and recv: FrameLink's, with the transport's part written in (one
    # Python call less per frame on the in-process path; the same checks and results)
    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        peer = self._peer
        if peer is None or peer._closed:
            return True  # nobody listening: the frame is lost, the sender does not know
        if peer._deliver(self, can_id, data):
            return True
        self.tx_dropped += 1
        return False

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> int:
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        peer = self._peer
        if peer is None or peer._closed:
            return sum(1 for _ in frames)
        return peer._deliver_many(self, frames)

    def recv(self, timeout: float | None) -> RawFrame | None:
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        inbox = self._inbox
        if inbox:
            return inbox.popleft()
        return self._recv(timeout)

    def _send(self, can_id: int, data: bytes) -> bool:
        # FrameLink's transport part, for completeness: send above does it in place
        peer = self._peer
        if peer is None or peer._closed:
            return True
        return peer._deliver(self, can_id, data)

    def _deliver(self, sender: MemoryLink, can_id: int, data: bytes) -> bool:
        """Take one frame from ``sender`` (the receiving end's part of a send)."""
        inbox = self._inbox
        if len(inbox) >= self.capacity:
            return False
        inbox.append(_new_frame(RawFrame, (can_id, data, _monotonic(), True)))
        wake = self._wake
        if wake.locked():
            self._give(wake)
        return True

    def _deliver_many(self, sender: MemoryLink, frames: Iterable[tuple[int, bytes]]) -> int:
        inbox = self._inbox
        room = self.capacity - len(inbox)
        now = _monotonic()
        taken = 0
        for can_id, data in frames:
            if taken < room:
                inbox.append(_new_frame(RawFrame, (can_id, data, now, True)))
                taken += 1
            else:
                sender.tx_dropped += 1
        if taken:
            wake = self._wake
            if wake.locked():  # a receiver may be waiting: wake it
                self._give(wake)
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


class DirectLink(MemoryLink):
    """The device end of an in-process link whose device steps in the sender's thread.

    Made by :meth:`pair` with a plain :class:`MemoryLink` controller end. Once the device
    has :meth:`attach`-ed its frame handler, a frame the controller sends is handed to it
    there and then, in the controller's thread: a lockstep device ticks inside the
    controller's send and its feedback is already in the controller's inbox when the
    controller asks for it, with no thread wake-up on either side. The bytes are the
    ones sent (the receiver checks their CRC and counter as from any link); the frames
    the device sends go to the controller's inbox as on a :class:`MemoryLink`.

    Handler calls are serialized (one at a time, whichever thread sends). A frame sent to
    this end from inside its own handler (the same thread) does not recurse: it is
    queued and handed over when the handler returns, in order. Time spent in the handler
    (its CPU time in that thread) is added to the sender's :attr:`~FrameLink.far_seconds`
    and to that thread's :meth:`~FrameLink.far_seconds_of`. Before a handler is
    attached, and after :meth:`close`, the end behaves as a :class:`MemoryLink` end
    (frames queue for :meth:`recv`; to a closed end they are lost).
    """

    def __init__(self, name: str, *, capacity: int = 65536):
        super().__init__(name, capacity=capacity)
        self._handler = None
        self._serial = self.handler_lock = threading.RLock()  # one handler call at a time
        self._depth = 0  # > 0 inside the handler (on the thread that holds _serial)
        self._pending: deque[RawFrame] = deque()

    @classmethod
    def pair(cls, name_device: str, name_controller: str, *, capacity: int = 65536):
        """The device end (a :class:`DirectLink`) and the controller end (a
        :class:`MemoryLink`), connected."""
        a, b = cls(name_device, capacity=capacity), MemoryLink(name_controller, capacity=capacity)
        a._peer, b._peer = b, a
        return a, b

    hands_over = True

    @property
    def handler(self):
        """The attached frame handler (None before :meth:`attach`)."""
        return self._handler

    def attach(self, handler) -> None:
        """Hand every frame to ``handler(frame)`` in the sender's thread from now on;
        frames queued before are handed over first, in order."""
        if self._closed:
            raise DriverStateError(f"{self.name}: link is closed")
        with self._serial:
            self._handler = handler
            while self._inbox:
                self._hand_over(handler, self._inbox.popleft(), self._peer)

    def _hand_over(self, handler, frame: RawFrame, sender) -> None:
        with self._serial:
            if self._depth:  # sent from inside the handler: after it returns
                self._pending.append(frame)
                return
            self._depth = 1
            t = _thread_time()  # the handler's CPU in this thread, not GIL waits
            try:
                handler(frame)
                pending = self._pending
                while pending:
                    handler(pending.popleft())
            finally:
                far = _thread_time() - t  # read first: what follows is the sender's
                self._depth = 0
                if self._pending:
                    self._pending.clear()
                if sender is not None:  # the sender's far_seconds, total and per thread
                    sender.far_seconds += far
                    by, thread = sender._far_by_thread, _get_ident()
                    by[thread] = by.get(thread, 0.0) + far

    def _deliver(self, sender: MemoryLink, can_id: int, data: bytes) -> bool:
        handler = self._handler
        if handler is None:
            return super()._deliver(sender, can_id, data)
        # the tuple made directly: a NamedTuple's own __new__ is a Python call
        self._hand_over(handler, _new_frame(RawFrame, (can_id, data, _monotonic(), True)), sender)
        return True

    def _deliver_many(self, sender: MemoryLink, frames: Iterable[tuple[int, bytes]]) -> int:
        if self._handler is None:
            return super()._deliver_many(sender, frames)
        taken = 0
        for can_id, data in frames:
            taken += self._deliver(sender, can_id, data)
        return taken

    def _close(self) -> None:
        with self._serial:
            self._handler = None
        super()._close()
