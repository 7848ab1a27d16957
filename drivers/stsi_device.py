"""The own wire protocol's device: :class:`StsiDevice` does the protocol (counters, CRC,
cycle numbers, acknowledgements, retries, timeouts, statistics, plausibility checks)
once; a transport implements only the frame movers ``_open_transport``,
``_close_transport``, ``_send_frame`` and ``_recv_frame``. :class:`LinkDevice` does that
for any :class:`~drivers.link.FrameLink`.

The identifiers are node-based (:class:`~drivers.protocol.ProtocolIds`): node ``n`` uses
the DBC's identifiers plus ``8·(n − 1)``, all inside a window the CANopen predefined
connection set leaves free, so the device can share a bus with CANopen nodes.

One owner per device (docs/protocol.md, "Ownership"): every request carries this
controller's owner id, an ARM also a fresh nonce; the device answers with an OWNER frame
naming the owner it accepted, and tags nothing but that session's commands as its own. A
second controller's ARM is refused (:class:`~drivers.errors.DriverOwnedError`, naming the
owner and since when).
"""

from __future__ import annotations

import abc
import bisect
import math
import os
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime

from drivers.device import Device, DeviceState, FaultReport, Feedback
from drivers.errors import (
    DriverConnectionError,
    DriverError,
    DriverOwnedError,
    DriverStateError,
    DriverTimeoutError,
)
from drivers.link import FrameLink, RawFrame
from drivers.protocol import (
    COMMAND,
    CONTROL,
    FAULT,
    FEEDBACK_HYDRAULIC,
    FEEDBACK_MOTION,
    HEARTBEAT,
    OWNER,
    SESSION_MASK,
    AckResult,
    FaultCode,
    FrameAccounting,
    ProtocolIds,
    Request,
    unwrap,
)
from drivers.stats import DeviceStats

__all__ = ["Heartbeat", "Ownership", "StsiDevice", "LinkDevice", "new_owner_id"]

_VALVE_LIMIT = COMMAND.signals["valve_command"].maximum
_DISPLACEMENT_RESOLUTION = FEEDBACK_MOTION.signals["table_displacement"].scale
#: real time: a loop that did not look for this many periods reads its backlog without
#: judging the gaps in it; after _RESYNC_PERIODS (well inside the +/-128 cycles the 8-bit
#: feedback cycle can tell apart) it also takes a fresh cycle reference
_QUIET_PERIODS = 4
_RESYNC_PERIODS = 64
#: real time: the 8-bit feedback cycle is unwrapped around the newest cycle received plus
#: the periods since, but never more than this many ahead of it. A device that stalled
#: resumes at the next cycle, not where the host's clock says (it does not burst the
#: missed ticks), and a backlog read late carries the late reading's times: a lead
#: without bound would pass the 128 cycles the 8-bit field tells apart and number
#: everything 256 ahead, so that the device reads every command as "not yet reached".
#: This bound leaves room both for a stall of any length and for up to 128 + 64 lost
#: feedback periods
_MAX_LEAD_PERIODS = 64
#: a heartbeat (16-bit cycle, unambiguous) more than this many cycles behind the newest
#: feedback's number means the numbering is wrong (the device sends a heartbeat after the
#: feedback of the same cycle): the driver re-anchors to the heartbeat. A wrong 8-bit
#: unwrap is at least 128 cycles off; the margin below that lets CAN arbitration queue a
#: heartbeat behind a few feedback frames without a false re-anchor
_REANCHOR_PERIODS = 32


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The last HEARTBEAT of the device.

    Attributes
    ----------
    state : DeviceState
    fault_code : FaultCode
        Latched device fault (``NONE`` when none).
    cycle : int
        Device cycle when sent.
    period : float
        Device loop period (s).
    lockstep : bool
        True for a lockstep clock (one tick per command).
    ack_sequence : int
        Sequence of the last request the device handled.
    ack_result : AckResult
    received : float
        Host monotonic time of reception (s).
    """

    state: DeviceState
    fault_code: FaultCode
    cycle: int
    period: float
    lockstep: bool
    ack_sequence: int
    ack_result: AckResult
    received: float


@dataclass(frozen=True, slots=True)
class Ownership:
    """The last OWNER frame of the device: who armed it.

    Attributes
    ----------
    owner : int
        Owner id of the controller whose ARM the device accepted (0 = not owned).
    nonce : int
        Nonce of that ARM.
    owned_for : int
        s since that ARM (saturates at 4095).
    foreign : int
        Commands of other controllers the device discarded since (saturates at 255).
    received : float
        Host monotonic time of reception (s).
    wall : float
        Host wall-clock time of reception (s since the epoch), for "since when".
    """

    owner: int
    nonce: int
    owned_for: int
    foreign: int
    received: float
    wall: float

    def since(self) -> str:
        """When the owner armed, as UTC wall-clock time (to the owned_for's second)."""
        t = datetime.fromtimestamp(self.wall - self.owned_for, UTC)
        more = "more than " if self.owned_for >= 4095 else ""
        return f"{t:%Y-%m-%d %H:%M:%S} UTC ({more}{self.owned_for} s ago)"


def new_owner_id() -> int:
    """A random owner id, 1 to 65535: one per driver instance, so that two controllers
    (two processes, or two devices in one) never share one by chance of configuration."""
    return int.from_bytes(os.urandom(2), "little") or 1


def _nonce() -> int:
    return int.from_bytes(os.urandom(2), "little") or 1


def _fmt_s(seconds: float) -> str:
    return f"{seconds:g} s"


class StsiDevice(Device):
    """The :class:`~drivers.device.Device` interface over the own wire protocol; transports
    implement the frame movers.

    Parameters
    ----------
    url : str
        The device URL (for messages and ``repr``).
    ids : ProtocolIds, optional
        The device's identifiers (default node 1, the DBC's).
    owner : int, optional
        This controller's owner id, 1 to 65535 (default :func:`new_owner_id`).
    **options
        The timeouts, ``max_bad_run`` and ``monitor`` of :class:`~drivers.device.Device`.
    """

    def __init__(
        self, url: str, *, ids: ProtocolIds | None = None, owner: int | None = None, **options
    ):
        super().__init__(url, **options)
        if owner is None:
            owner = new_owner_id()
        if isinstance(owner, bool) or not isinstance(owner, int) or not 1 <= owner <= 0xFFFF:
            raise DriverStateError(f"{url}: owner id {owner!r}: must be a whole number 1-65535")
        #: this controller's owner id (in every request; the device names its owner by it)
        self.owner_id = owner
        self.ids = ids or ProtocolIds()
        self._layouts = self.ids.by_id
        self._device_ids = self.ids.device
        self._motion_id = self.ids["FEEDBACK_MOTION"]
        self._hydraulic_id = self.ids["FEEDBACK_HYDRAULIC"]
        self._heartbeat_id = self.ids["HEARTBEAT"]
        self._fault_id = self.ids["FAULT"]
        self._command_id = self.ids["COMMAND"]
        self._control_id = self.ids["CONTROL"]
        self._owner_frame_id = self.ids["OWNER"]
        if self.monitor is not None and self.monitor.resolution is None:
            self.monitor.resolution = _DISPLACEMENT_RESOLUTION
        self._acct = FrameAccounting(max_bad_run=self.max_bad_run)
        self._acct.stats = DeviceStats()
        self._tx_lock = threading.Lock()
        self._tx_counter: dict[int, int] = {}
        self._reset_session()

    def _reset_session(self) -> None:
        self._heartbeat: Heartbeat | None = None
        self._device_fault_seen: FaultCode = FaultCode.NONE
        self._period = 0.0
        self._lockstep = False
        self._ref_cycle = 0
        self._ref_time = time.monotonic()
        #: a re-anchor renumbered the feedback: the next wanted cycle may be in the old one
        self._renumbered = False
        self._ref_known = False
        self._partial: dict[int, list] = {}
        self._ready: list[Feedback] = []
        self._delivered = -(1 << 62)
        self._last_delivered: Feedback | None = None
        self._last_command: tuple[int, float] | None = None
        self._command_time = 0.0
        self._seq = int.from_bytes(os.urandom(1), "little")
        self._state: DeviceState | None = None
        self._syncing = False
        self._draining = False
        self._last_look = time.monotonic()
        self._newest = -(1 << 62)
        self._nonce = 0  # of this controller's ARM (0 before one)
        self._session = 0
        self._ownership: Ownership | None = None
        self._owns = False  # the device accepted our ARM and has not ended it since
        self._foreign_seen = 0

    # ------------------------------------------------------------------ backend hooks
    @abc.abstractmethod
    def _open_transport(self) -> None:
        """Open the transport (backend)."""
        raise NotImplementedError

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Close the transport (backend); called once."""
        raise NotImplementedError

    @abc.abstractmethod
    def _send_frame(self, can_id: int, data: bytes) -> bool:
        """Send one 8-byte frame without blocking; False if the transport was full."""
        raise NotImplementedError

    @abc.abstractmethod
    def _recv_frame(self, timeout: float | None) -> RawFrame | None:
        """Receive one frame within ``timeout`` s, else None."""
        raise NotImplementedError

    # ------------------------------------------------------------------ lifecycle
    def _connect(self) -> None:
        self._open_transport()

    def _greet(self) -> None:
        """The device must answer a ping within ``open_timeout``."""
        try:
            self._request(Request.PING, timeout=self.open_timeout)
        except DriverTimeoutError as err:
            raise DriverConnectionError(
                f"{self.url}: no device answered within {_fmt_s(self.open_timeout)}"
            ) from err

    def _disconnect(self) -> None:
        """Disarm (best effort, when armed by us) and release the transport."""
        if self._state == DeviceState.ARMED and self._owns:
            try:
                self._send_control(Request.DISARM, self._next_seq())
            except DriverError:
                pass
        self._close_transport()

    # ------------------------------------------------------------------ status
    @property
    def stats(self) -> DeviceStats:
        """Frame and loop counters since open (or :meth:`reset`)."""
        return self._acct.stats  # type: ignore[return-value]

    @property
    def ownership(self) -> Ownership | None:
        """The last OWNER frame (None before the first)."""
        return self._ownership

    @property
    def owns(self) -> bool:
        """True while the device is armed by this controller (its ARM accepted, not ended
        since by a DISARM, an e-stop, a fault or another owner)."""
        return self._owns

    @property
    def heartbeat(self) -> Heartbeat | None:
        """The last heartbeat (None before the first)."""
        return self._heartbeat

    @property
    def identity(self) -> dict:
        """The own protocol carries no identity object: the node and what the HEARTBEAT
        says of the device's loop (docs/protocol.md section 4)."""
        hb = self._heartbeat
        out = {"protocol": "stsi-hil wire protocol, version 1", "node": self.ids.node}
        if hb is not None:
            out["loop_period_s"] = hb.period
            out["clock"] = "lockstep" if hb.lockstep else "realtime"
        return out

    @property
    def state(self) -> DeviceState | None:
        """The device state as of the newest frame processed (heartbeat, fault report or
        feedback; None before any)."""
        return self._state

    @property
    def online(self) -> bool:
        """True if a heartbeat arrived within ``heartbeat_timeout``."""
        hb = self._heartbeat
        return hb is not None and time.monotonic() - hb.received <= self.heartbeat_timeout

    @property
    def period(self) -> float:
        """Device loop period (s), from its heartbeat."""
        return self._period

    @property
    def lockstep(self) -> bool:
        """True if the device runs a lockstep clock."""
        return self._lockstep

    def poll(self, timeout: float = 0.0) -> int:
        """Process frames that have arrived (waiting up to ``timeout`` s for the first);
        returns how many."""
        self._check_open()
        if not self._lockstep and self._period > 0:
            self._catch_up(time.monotonic())
        n = 0
        frame = self._recv_frame(timeout)
        while frame is not None:
            self._handle(frame)
            n += 1
            if n >= 10_000:
                break
            frame = self._recv_frame(0.0)
        if n < 10_000:
            self._last_look = time.monotonic()
        return n

    # ------------------------------------------------------------------ requests
    def arm(self, *, timeout: float | None = None) -> None:
        """Arm the device as its owner.

        Raises
        ------
        DriverOwnedError
            Another controller owns the device (the message names it and since when).
        """
        self._raise_if_link_fault()
        if not self._owns:
            self._nonce = _nonce()
            self._session = self._nonce & SESSION_MASK
        hb = self._request(Request.ARM, timeout=timeout, expect=DeviceState.ARMED)
        self._owns = True
        self._foreign_seen = 0
        if not self._lockstep:
            # samples up to the arming tick still say DISARMED: the loop starts after them
            self._delivered = max(self._delivered, hb.cycle)
            self._ready = [fb for fb in self._ready if fb.cycle > hb.cycle]
        elif self._last_delivered is not None and not self._ready:
            # a lockstep device ticks only on a command: the feedback a previous run on
            # this driver took last is where the next run starts (the device answers
            # nothing new until it is commanded)
            self._ready = [self._last_delivered]
            self._delivered = self._last_delivered.cycle - 1
        if self.monitor is not None:
            self.monitor.reset()

    def disarm(self, *, timeout: float | None = None) -> None:
        """Ask the device to close the valve and ignore commands. A device another
        controller owns is left alone (this one holds nothing to disarm)."""
        if self._owned_by_other():
            return
        self._request(Request.DISARM, timeout=timeout, expect=DeviceState.DISARMED)
        self._owns = False

    def reset(self, *, timeout: float | None = None) -> None:
        """Clear a latched device fault or e-stop (device goes DISARMED) and the driver's
        link fault and counters' bad run."""
        self._request(Request.RESET, timeout=timeout, expect=DeviceState.DISARMED)
        self._link_fault = None
        self._acct.clear_fault()
        self._device_fault_seen = FaultCode.NONE

    def ping(self, *, timeout: float | None = None) -> Heartbeat:
        """Ask for a heartbeat; returns it."""
        return self._request(Request.PING, timeout=timeout)

    def estop(self, *, timeout: float = 0.2) -> bool:
        """Emergency stop: sent twice at once, then waits up to ``timeout`` s for the
        device to confirm. Never raises for a missing answer; returns True if confirmed.

        Callable from any thread; on the loop thread it also processes frames while
        waiting. Not from a signal handler: the handler may have interrupted a send on
        its thread that holds the transmit lock (an in-process device ticking in it).
        """
        if self._closed or not self._opened:
            raise DriverStateError(f"{self.url}: device is not open")
        seq = self._next_seq()
        self._send_control(Request.ESTOP, seq)
        self._send_control(Request.ESTOP, seq)
        self._owns = False
        deadline = time.monotonic() + timeout
        owner = threading.get_ident() == self._owner
        while True:
            hb = self._heartbeat
            if (
                hb is not None
                and hb.state == DeviceState.ESTOP
                and hb.received >= deadline - timeout
            ):
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if not owner:
                time.sleep(min(left, 1e-3))  # the loop thread processes the frames
                continue
            try:
                frame = self._recv_frame(min(left, self.retry_interval))
            except DriverError:
                return False
            if frame is not None:
                self._handle(frame)

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _send_control(self, request: Request, seq: int) -> None:
        nonce = self._nonce if request == Request.ARM else 0
        self._send(self._control_id, CONTROL, (int(request), seq, self.owner_id, nonce))

    def _owned_by_other(self) -> bool:
        own = self._ownership
        return (
            not self._owns
            and own is not None
            and own.owner not in (0, self.owner_id)
            and self._state == DeviceState.ARMED
        )

    def _owned_message(self, what: str) -> str:
        own = self._ownership
        if own is None or own.owner in (0, self.owner_id):
            who = "another controller"
        else:
            who = f"controller 0x{own.owner:04X} since {own.since()}"
        return (
            f"{self.url}: device node {self.ids.node} is owned by {who}; it refused {what} "
            f"from this controller (0x{self.owner_id:04X}): stop the other controller or "
            "wait until it disarms"
        )

    def _is_ours(self, since: float) -> bool | None:
        """Whether the device took our ARM, by the OWNER frame received since ``since``:
        True (owner and nonce ours), False (another owner), None (no word yet)."""
        own = self._ownership
        if own is None or own.received < since or own.owner == 0:
            return None
        return own.owner == self.owner_id and own.nonce == self._nonce

    def _request(
        self,
        request: Request,
        *,
        timeout: float | None,
        expect: DeviceState | None = None,
    ) -> Heartbeat:
        self._check_open()
        timeout = self.ack_timeout if timeout is None else timeout
        seq = self._next_seq()
        now = time.monotonic()
        deadline = now + timeout
        sent = now
        self._send_control(request, seq)
        resend = now + self.retry_interval
        while True:
            hb = self._heartbeat
            if hb is not None and hb.ack_sequence == seq and hb.received >= sent:
                if hb.ack_result == AckResult.REFUSED_OWNED:
                    raise DriverOwnedError(self._owned_message(request.name))
                if hb.ack_result != AckResult.OK:
                    why = (
                        f" (fault {hb.fault_code.name})" if hb.fault_code != FaultCode.NONE else ""
                    )
                    raise DriverStateError(
                        f"{self.url}: device refused {request.name}: {hb.ack_result.name} "
                        f"in state {hb.state.name}{why}"
                    )
                # an ARM is ours only if the device names us its owner: another
                # controller's request may have had the same sequence number
                if request == Request.ARM and not self._is_ours(sent):
                    pass
                elif expect is None or hb.state == expect:
                    return hb
            now = time.monotonic()
            if now >= deadline:
                if request == Request.ARM and self._is_ours(sent) is False:
                    raise DriverOwnedError(self._owned_message(request.name))
                raise DriverTimeoutError(
                    f"{self.url}: no answer to {request.name} within {_fmt_s(timeout)}"
                )
            if now >= resend:
                self._send_control(request, seq)
                self.stats.retransmissions += 1
                resend = now + self.retry_interval
            frame = self._recv_frame(max(0.0, min(deadline, resend) - now))
            if frame is not None:
                self._handle(frame)

    # ------------------------------------------------------------------ the loop
    def send_command(self, cycle: int, u: float) -> None:
        """Send the valve command answering feedback ``cycle``, tagged with this
        controller's session.

        Raises
        ------
        DriverOwnedError
            Another controller owns the device: nothing is sent.
        """
        u = self._command_value(cycle, u, _VALVE_LIMIT)
        if not self._owns and self._owned_by_other():
            raise DriverOwnedError(self._owned_message("commands"))
        self._last_command = (int(cycle), u)
        self._command_time = time.monotonic()
        self._send(self._command_id, COMMAND, (cycle & 0xFFFF, u, self._session))

    def recv_feedback(self, cycle: int | None = None, *, timeout: float | None = None) -> Feedback:
        """The feedback of ``cycle``, or the newest one.

        Parameters
        ----------
        cycle : int, optional
            Wanted cycle. Lockstep: exactly that one. Real time: that one or, if a
            newer cycle is already complete, the newest (check ``fb.cycle``): the wanted
            one was lost or late, or the loop fell behind and must catch up. None: the
            newest complete feedback not yet returned.
        timeout : float, optional
            s to wait (default ``feedback_timeout``). A lockstep device whose feedback
            does not come within ``retry_interval`` of the last command gets the command
            again (it answers a repeated command with the same feedback).

        Raises
        ------
        DriverTimeoutError
            Nothing new arrived in time.
        DriverFaultError
            A link fault is latched (a run of bad frames).
        """
        if self._closed or not self._opened:
            self._check_open()
        if self._lockstep and self._link_fault is None:
            # what has already arrived first (an in-process lockstep device answered
            # inside the send): no clock, no retry bookkeeping while frames are there
            fb = self._take(cycle) if self._ready else None
            if fb is None:
                frame = self._recv_frame(0.0)
                if frame is not None:
                    fb = self._take_arrived(cycle, frame)
            if fb is not None:
                self._last_look = time.monotonic()
                return fb
        timeout = self.feedback_timeout if timeout is None else timeout
        now = time.monotonic()
        deadline = now + timeout
        last = self._last_command
        retry = (
            self._lockstep
            and last is not None
            and (cycle is None or cycle == last[0] + 1)
            and self._delivered <= last[0]
        )
        retry_at = self._command_time + self.retry_interval if retry else math.inf
        if not self._lockstep:
            self._catch_up(now)
        while True:
            if self._link_fault is not None:
                self._raise_if_link_fault()
            fb = self._take(cycle)
            if fb is not None:
                self._last_look = time.monotonic()
                return fb
            now = time.monotonic()
            if now >= deadline:
                raise DriverTimeoutError(self._timeout_message(cycle, timeout))
            if now >= retry_at and last is not None:
                self.stats.retransmissions += 1
                self._send(self._command_id, COMMAND, (last[0] & 0xFFFF, last[1], self._session))
                retry_at = now + self.retry_interval
            frame = self._recv_frame(min(deadline, retry_at) - now)
            if frame is not None:
                self._handle(frame)

    def _take_arrived(self, cycle: int | None, frame: RawFrame) -> Feedback | None:
        """Lockstep, nothing ready: handle ``frame`` and what arrived after it (at most 64
        frames) until the feedback wanted is complete; it, or None.

        The common case, a cycle's two feedback frames in order and in sequence, is
        accounted and assembled at once (:meth:`FrameAccounting.next_good` and
        :meth:`~FrameAccounting.take_pair`; no :attr:`_partial` slot); the first frame of anything else, and both of a pair
        whose cycles are not the next one's, take :meth:`_handle`'s path frame by frame,
        in the same order, with the same counts."""
        n = 0
        acct = self._acct
        # the second frame is taken from the link only after the first is known good and
        # next in its sequence: handled alone, such a frame cannot latch the link fault,
        # so the second is never taken and then left unhandled by a fault's early return
        if (
            frame[0] == self._motion_id
            and not self._partial
            and not self._syncing
            and not self._draining
            and not acct.fault
            and (c1 := acct.next_good(frame, self._device_ids)) >= 0
        ):
            second = self._recv_frame(0.0)
            c2 = (
                acct.next_good(second, self._device_ids)
                if second is not None and second[0] == self._hydraulic_id
                else -1
            )
            if c2 >= 0:
                acct.take_pair(frame[0], c1, second[0], c2)
                motion = FEEDBACK_MOTION.unpack(frame[1])
                hydraulic = FEEDBACK_HYDRAULIC.unpack(second[1])
                t = second[2]
                ref = self._ref_cycle
                # unwrap(motion[0], 8, ref), inlined
                cycle_m = ref + ((motion[0] - ref + 128) & 0xFF) - 128
                # the same cycle (unwrapped alike), after the last delivered and not
                # behind the reference
                if cycle_m > self._delivered and cycle_m >= ref and hydraulic[0] == motion[0]:
                    # what _on_feedback does for the two frames in a row: the
                    # reference moves to the cycle at the second's time
                    self._ref_cycle = cycle_m
                    self._ref_time = t
                    self._ref_known = True
                    self._assemble(cycle_m, motion, hydraulic, t)
                    ready = self._ready
                    if (
                        len(ready) == 1
                        and not self._renumbered
                        and (cycle is None or cycle == cycle_m)
                    ):
                        # _take's common case: the one wanted, alone
                        fb = ready.pop()
                        self._delivered = cycle_m
                        self._last_delivered = fb
                        return fb
                else:
                    # not the next cycle's pair: _handle's path for each (the
                    # accounting is done)
                    self._on_feedback(0, motion, frame[2])
                    self._on_feedback(1, hydraulic, t)
                # (the motion frame alone completes nothing: no take between them)
                fb = self._take(cycle)
                if fb is not None:
                    return fb
                n = 2
                frame = self._recv_frame(0.0)
            else:
                # the first on its own, then the second (if any) as the next frame
                self._handle(frame)
                if self._link_fault is not None:
                    return None
                fb = self._take(cycle)
                if fb is not None:
                    return fb  # not reached: the motion frame alone completes nothing
                n = 1
                frame = second
        while frame is not None:
            self._handle(frame)
            if self._link_fault is not None:
                return None
            fb = self._take(cycle)
            n += 1
            if fb is not None or n >= 64:
                return fb
            frame = self._recv_frame(0.0)
        return None

    def _timeout_message(self, cycle: int | None, timeout: float) -> str:
        what = "new feedback" if cycle is None else f"feedback for cycle {cycle}"
        hb = self._heartbeat
        if hb is None:
            tail = "no heartbeat either"
        else:
            age = time.monotonic() - hb.received
            tail = f"device {hb.state.name}, last heartbeat {age:.3g} s ago"
        sim_error = getattr(self.simulator, "error", None)
        if sim_error is not None:
            tail += f"; the simulated device stopped: {sim_error}"
        return f"{self.url}: no {what} within {_fmt_s(timeout)} ({tail})"

    def _take(self, cycle: int | None) -> Feedback | None:
        ready = self._ready
        if not ready:
            return None
        newest = ready[-1]
        if cycle is not None and self._renumbered:
            # the caller still counts in the numbering the re-anchor replaced: the
            # newest feedback, in the device's own numbering, is the next one
            self._renumbered = False
            cycle = None
        if cycle is not None:
            if newest.cycle < cycle:
                # only older ones: the caller moved past them
                self.stats.feedback_skipped += len(ready)
                ready.clear()
                return None
            if self._lockstep:
                if newest.cycle == cycle and len(ready) == 1:  # the one wanted, alone
                    ready.clear()
                    self._delivered = cycle
                    self._last_delivered = newest
                    return newest
                i = bisect.bisect_left(ready, cycle, key=_cycle_of)
                fb = ready[i]
                self.stats.feedback_skipped += i
                del ready[: i + 1]
                self._delivered = fb.cycle
                self._last_delivered = fb
                return fb
        # real time: the newest one, so that a loop that fell behind catches up
        self.stats.feedback_skipped += len(ready) - 1
        ready.clear()
        self._delivered = newest.cycle
        self._last_delivered = newest
        return newest

    def _drain(self) -> None:
        """Process every frame already received (real time: find the newest feedback)."""
        for _ in range(1000):
            frame = self._recv_frame(0.0)
            if frame is None:
                return
            self._handle(frame)

    def _catch_up(self, now: float) -> None:
        """Real time: read what arrived since the driver last looked.

        A loop that looks every period just drains. One that did not look for more than
        a few periods finds a backlog with gaps of its own making (a bounded receive
        queue overflows, a pty buffer fills): those are not judged against the link
        (counters restart after the backlog). After more than :data:`_RESYNC_PERIODS`
        the 8-bit feedback cycle is ambiguous too: the backlog's feedback is discarded
        and a ping gives a fresh cycle reference.
        """
        gap = now - self._last_look
        if gap <= _QUIET_PERIODS * self._period:
            self._drain()
            return
        self.stats.resyncs += 1
        ping = gap > _RESYNC_PERIODS * self._period
        self._syncing = ping
        self._draining = True
        try:
            for _ in range(1_000_000):
                frame = self._recv_frame(0.0)
                if frame is None:
                    break
                self._handle(frame)
            self._draining = False
            self._acct.resync()
            if ping:
                self._ready.clear()
                self._partial.clear()
                self._request(Request.PING, timeout=self.ack_timeout)
        finally:
            self._syncing = self._draining = False
        self._last_look = time.monotonic()

    # ------------------------------------------------------------------ frames
    def _send(self, can_id: int, layout, values: tuple) -> None:
        with self._tx_lock:
            c = (self._tx_counter.get(can_id, -1) + 1) & 0xF
            self._tx_counter[can_id] = c
            data = layout.pack(values, c, can_id)
            ok = self._send_frame(can_id, data)
        st = self._acct.stats
        st.tx_frames += 1
        if not ok:
            st.tx_dropped += 1

    def _latch_link_fault(self) -> None:
        st = self.stats
        report = FaultReport(
            source="driver",
            code="LINK_ERRORS",
            cycle=self._ref_cycle,
            detail=st.bad_run,
            message=(
                f"link fault: {max(st.bad_run, st.longest_bad_run)} bad frames in a row (lost "
                f"{st.lost}, repeated {st.repeated}, late {st.late}, corrupted {st.corrupted} "
                "since the device was opened); the driver disarmed the device. Check the cable "
                "and the bus termination, then reset the device"
            ),
            received=time.monotonic(),
        )
        self._link_fault = self._report(report)
        # a loop that cannot trust its feedback must not keep the valve open
        try:
            self._send_control(Request.DISARM, self._next_seq())
        except DriverError:
            pass

    def _handle(self, frame: RawFrame) -> None:
        acct = self._acct
        # a backlog (draining): its gaps are not the link's, the counters are not judged
        if acct.accept(frame, self._device_ids, judge=not self._draining):
            cid, data, t = frame.can_id, frame.data, frame.timestamp
            if cid == self._motion_id:
                self._on_feedback(0, FEEDBACK_MOTION.unpack(data), t)
            elif cid == self._hydraulic_id:
                self._on_feedback(1, FEEDBACK_HYDRAULIC.unpack(data), t)
            elif cid == self._heartbeat_id:
                self._on_heartbeat(HEARTBEAT.unpack(data), t)
            elif cid == self._fault_id:
                self._on_fault(FAULT.unpack(data), t)
            elif cid == self._owner_frame_id:
                self._on_owner(OWNER.unpack(data), t)
        if acct.fault and self._link_fault is None and not self._draining:
            self._latch_link_fault()

    def _reference(self, t: float) -> int:
        """The cycle the device most likely sends at host time ``t``: the newest one
        received plus the periods since, at most :data:`_MAX_LEAD_PERIODS` ahead."""
        if self._lockstep or self._period <= 0:
            return self._ref_cycle
        lead = int(round((t - self._ref_time) / self._period))
        return self._ref_cycle + min(max(lead, 0), _MAX_LEAD_PERIODS)

    def _set_reference(self, cycle: int, t: float) -> None:
        self._ref_cycle = cycle
        self._ref_time = t
        self._ref_known = True

    def _on_feedback(self, part: int, values: tuple, t: float) -> None:
        if self._syncing:
            self.stats.stale += 1
            return
        ref = self._ref_cycle if self._lockstep else self._reference(t)
        cycle = unwrap(values[0], 8, ref)
        if cycle <= self._delivered:
            self.stats.stale += 1
            return
        if cycle >= self._ref_cycle:
            self._set_reference(cycle, t)
        partial = self._partial
        slot = partial.get(cycle)
        if slot is None:
            slot = partial[cycle] = [None, None]
        slot[part] = values
        motion, hydraulic = slot
        if motion is None or hydraulic is None:
            return
        del partial[cycle]
        if len(partial) > 4:
            for c in [c for c in partial if c < cycle - 4]:
                del partial[c]
                self.stats.feedback_incomplete += 1
        self._assemble(cycle, motion, hydraulic, t)

    def _assemble(self, cycle: int, motion: tuple, hydraulic: tuple, t: float) -> None:
        """A cycle's feedback complete: the :class:`Feedback` (judged by the monitor)
        into :attr:`_ready`, in cycle order."""
        _, x, a = motion
        _, p, s, state, sat, refused, held, low = hydraulic
        period = self._period
        device_state = _STATES.get(state) or DeviceState(state)
        fb = _new_feedback(
            cycle,
            cycle * period,
            x,
            a,
            p,
            s,
            device_state,
            sat == 1,
            refused == 1,
            held == 1,
            low == 1,
            t,
        )
        if cycle >= self._newest:
            self._newest = cycle
            self._state = device_state
        if held or refused:
            st = self.stats
            st.commands_held += held
            st.commands_refused += refused
        mon = self.monitor
        if mon is not None:  # _check_plausibility, one call less
            events = mon.check(fb, period)
            if events:
                self._report_findings(fb, events)
            fb = mon.accepted
        ready = self._ready
        if not ready or ready[-1].cycle < cycle:
            ready.append(fb)
        else:
            i = bisect.bisect_left(ready, cycle, key=_cycle_of)
            if i < len(ready) and ready[i].cycle == cycle:
                ready[i] = fb  # the device sent this cycle again with a newer state
            else:
                ready.insert(i, fb)
        if len(ready) > 256:
            self.stats.feedback_skipped += len(ready) - 256
            del ready[:-256]

    def _on_heartbeat(self, values: tuple, t: float) -> None:
        state, lockstep, result, fault, ack_seq, cycle16, period = values
        cycle = unwrap(cycle16, 16, self._reference(t)) if self._ref_known else cycle16
        self._period = period
        self._lockstep = bool(lockstep)
        fresh = not self._syncing or ack_seq == self._seq
        if fresh and (cycle >= self._ref_cycle or not self._ref_known):
            self._set_reference(cycle, t)
        elif fresh and not self._lockstep and cycle < self._ref_cycle - _REANCHOR_PERIODS:
            self._reanchor(cycle, t)
        try:
            st, fc, ar = DeviceState(state), FaultCode(fault), AckResult(result)
        except ValueError:
            self.stats.corrupted += 1  # a value the protocol does not define
            return
        self._heartbeat = Heartbeat(st, fc, cycle, period, bool(lockstep), ack_seq, ar, t)
        self._state = st
        if st != DeviceState.ARMED:
            self._owns = False  # disarm, e-stop, a fault: the ownership ended with it
        if fc != FaultCode.NONE and fc != self._device_fault_seen:
            # the FAULT frame may have been lost: the heartbeat still tells
            self._device_fault_seen = fc
            self._report(FaultReport("device", fc.name, cycle, 0, f"device reports {fc.name}", t))
        elif fc == FaultCode.NONE:
            self._device_fault_seen = FaultCode.NONE

    def _reanchor(self, cycle: int, t: float) -> None:
        """The device's heartbeat says ``cycle`` while the feedback was numbered further
        ahead (a wrong 8-bit unwrap, or a device that restarted): take the device's
        number. Feedback numbered ahead of it is dropped, and cycles after it are new
        again, so that the next feedback and the commands answering it carry the
        device's own cycle numbers."""
        self.stats.resyncs += 1
        self._renumbered = True
        self._set_reference(cycle, t)
        self._delivered = min(self._delivered, cycle)
        self._newest = min(self._newest, cycle)
        self._ready = [fb for fb in self._ready if fb.cycle <= cycle]
        self._partial = {c: v for c, v in self._partial.items() if c <= cycle}

    def _on_owner(self, values: tuple, t: float) -> None:
        owner, nonce, owned_for, foreign = values
        self._ownership = own = Ownership(owner, nonce, owned_for, foreign, t, time.time())
        if not self._owns:
            return
        if owner != self.owner_id or nonce != self._nonce:
            self._owns = False  # ended (a fault, an e-stop) and perhaps taken since
        elif foreign > self._foreign_seen:
            n, self._foreign_seen = foreign - self._foreign_seen, foreign
            more = "+" if foreign >= 255 else ""
            self._report(
                FaultReport(
                    "device",
                    "FOREIGN_COMMANDS",
                    self._ref_cycle,
                    foreign,
                    f"device node {self.ids.node} discarded {n} command(s) of another "
                    f"controller ({foreign}{more} since this one (0x{self.owner_id:04X}) "
                    f"armed {own.owned_for} s ago): another controller is on the bus",
                    t,
                )
            )

    def _on_fault(self, values: tuple, t: float) -> None:
        code, cycle16, detail, state = values
        cycle = unwrap(cycle16, 16, self._reference(t))
        try:
            fc = FaultCode(code)
            name = fc.name
        except ValueError:
            fc, name = None, f"CODE_{code}"
        if fc is not None and fc == self._device_fault_seen:
            try:
                self._state = DeviceState(state)
            except ValueError:
                pass
            return  # already reported through the heartbeat
        if fc is not None:
            self._device_fault_seen = fc
        try:
            self._state = DeviceState(state)
            state_name = self._state.name
        except ValueError:
            state_name = str(state)
        self._report(
            FaultReport(
                "device",
                name,
                cycle,
                detail,
                f"device fault {name} at cycle {cycle} (detail {detail}), now {state_name}",
                t,
            )
        )


def _cycle_of(fb: Feedback) -> int:
    return fb.cycle


def _feedback_maker():
    """``Feedback(...)`` at half the cost: the frozen dataclass's ``__init__`` sets each
    field through ``object.__setattr__``; this sets the same slots through their
    descriptors (the same object, equal to one the constructor makes)."""
    names = Feedback.__slots__
    setters = [getattr(Feedback, name).__set__ for name in names]
    args = ", ".join(names)
    body = "\n".join(f"    _s{i}(fb, {name})" for i, name in enumerate(names))
    src = f"def new_feedback({args}):\n    fb = _new(Feedback)\n{body}\n    return fb\n"
    scope = {"_new": object.__new__, "Feedback": Feedback}
    scope.update({f"_s{i}": f for i, f in enumerate(setters)})
    exec(src, scope)  # noqa: S102 - own constants
    return scope["new_feedback"]


_new_feedback = _feedback_maker()


#: DeviceState by value, for the feedback path (a dict lookup costs less than the enum
#: call); ``.get(v) or DeviceState(v)``: BOOT (0) is falsy and takes the call, as does a
#: value the protocol does not define, which DeviceState refuses
_STATES = {int(st): st for st in DeviceState}


class LinkDevice(StsiDevice):
    """A :class:`Device` over any :class:`~drivers.link.FrameLink`.

    Parameters
    ----------
    url : str
        For messages.
    link_factory : callable
        ``() -> FrameLink``, called by :meth:`open`.
    **options
        Keyword options of :class:`StsiDevice`.
    """

    def __init__(self, url: str, link_factory, **options):
        super().__init__(url, **options)
        self._link_factory = link_factory
        self._link: FrameLink | None = None

    @property
    def link(self) -> FrameLink | None:
        """The transport (None before open)."""
        return self._link

    @property
    def device_seconds(self) -> float:
        link = self._link
        return 0.0 if link is None else link.far_seconds_of()

    def _open_transport(self) -> None:
        try:
            self._link = self._link_factory()
        except DriverError:
            raise
        except Exception as err:  # the library's own errors, wrapped once here
            raise DriverConnectionError(f"{self.url}: cannot open: {err}") from err
        self._send_frame = self._link.send  # type: ignore[method-assign]
        self._recv_frame = self._link.recv  # type: ignore[method-assign]

    def _close_transport(self) -> None:
        if self._link is not None:
            self._link.close()

    def _send_frame(self, can_id: int, data: bytes) -> bool:
        raise DriverStateError(f"{self.url}: device is not open")

    def _recv_frame(self, timeout: float | None) -> RawFrame | None:
        raise DriverStateError(f"{self.url}: device is not open")
