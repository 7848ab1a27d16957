"""Serial transport on pyserial: the protocol's 8-byte messages in COBS frames with CRC-16.

Frame on the wire (docs/protocol.md, "Serial framing")::

    COBS( id_hi id_lo | d0 .. d7 | crc16_hi crc16_lo ) 0x00

``d0..d7`` are the CAN payload, rolling counter and CRC-8 included, so a device speaks
one message format on both transports. CRC-16/CCITT-FALSE covers identifier and payload.

Ports: anything pyserial opens (``/dev/ttyUSB0``, ``COM3``, ``socket://127.0.0.1:PORT``,
``loop://``), or ``pty``: this side creates a pseudo-terminal pair, keeps the master and
publishes the slave's path (:attr:`SerialLink.pty_path`) for the other side to open —
a null-modem cable in software, used by ``stsi sim --bus serial:pty``.

A port is opened with an exclusive lock (pyserial's ``exclusive=True``: POSIX ``flock``):
a second program that opens it is told the port is in use, instead of two readers
splitting one device's frames between them (docs/protocol.md, "Ownership").

Writes never block: on a port with a file descriptor (POSIX) the link writes without
blocking and keeps at most the unwritten rest of one frame; further frames are dropped
(counted) until the port drains, so a peer that stops reading cannot stall the loop.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import time

import serial

from drivers.errors import DriverConnectionError
from drivers.link import FrameLink, RawFrame
from drivers.protocol import SerialDeframer, encode_serial_frame
from drivers.stsi_device import LinkDevice

__all__ = ["SerialLink", "SerialDevice", "DEFAULT_BAUDRATE"]

DEFAULT_BAUDRATE = 921_600


def _set_raw(fd: int) -> None:
    # POSIX-only modules, for the pseudo-terminal: importing the driver stays portable
    import termios
    import tty

    try:
        tty.setraw(fd, termios.TCSANOW)
    except termios.error:
        pass  # not a terminal (pipe, socket): nothing to configure


class SerialLink(FrameLink):
    """Protocol frames over a serial port.

    Parameters
    ----------
    port : str
        pyserial port or URL, or ``"pty"`` for a new pseudo-terminal pair.
    baudrate : int
        Bit rate (ignored by ptys and sockets).
    name : str, optional
        For messages (default ``serial:PORT``).
    fd : int, optional
        Use this already open file descriptor instead of opening ``port`` (the link
        owns and closes it).
    **serial_options
        Passed to ``serial.serial_for_url`` (``parity``, ``stopbits``, ...);
        ``exclusive`` defaults to True.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        name: str | None = None,
        fd: int | None = None,
        **serial_options,
    ):
        super().__init__(name or f"serial:{port}")
        self.port = port
        self.baudrate = int(baudrate)
        self.pty_path: str | None = None
        self._serial = None
        self._fd: int | None = None
        self._pty_slave: int | None = None
        self._deframer = SerialDeframer()
        self._rxq: collections.deque[RawFrame] = collections.deque()
        self._txbuf = bytearray()
        self._read_timeout: float | None = -1.0
        try:
            if fd is not None:
                self._fd = fd
                _set_raw(fd)
                os.set_blocking(fd, False)
            elif port == "pty":
                master, slave = os.openpty()
                _set_raw(slave)
                os.set_blocking(master, False)
                self._fd, self._pty_slave = master, slave
                self.pty_path = os.ttyname(slave)
            else:
                serial_options.setdefault("exclusive", True)
                try:
                    self._serial = serial.serial_for_url(
                        port,
                        baudrate=self.baudrate,
                        timeout=0,
                        write_timeout=0.01,
                        **serial_options,
                    )
                except (serial.SerialException, ValueError, OSError) as err:
                    if getattr(err, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK):
                        raise DriverConnectionError(
                            f"{self.name}: port {port} is in use: another program (another "
                            "controller?) has it open and locked; stop it first"
                        ) from err
                    raise DriverConnectionError(f"{self.name}: cannot open: {err}") from err
                try:
                    self._fd = self._serial.fileno()
                except (AttributeError, NotImplementedError, OSError, serial.SerialException):
                    self._fd = None  # a URL handler without a descriptor (loop://)
        except BaseException:
            self._closed = True
            raise

    # ------------------------------------------------------------------ sending
    def _flush(self) -> bool:
        buf = self._txbuf
        while buf:
            try:
                n = os.write(self._fd, buf)
            except BlockingIOError:
                return False
            except OSError as err:
                raise DriverConnectionError(f"{self.name}: write failed: {err.strerror}") from err
            del buf[:n]
        return True

    def _send(self, can_id: int, data: bytes) -> bool:
        frame = encode_serial_frame(can_id, data)
        if self._fd is None:
            try:
                self._serial.write(frame)
            except serial.SerialTimeoutException:
                return False
            except serial.SerialException as err:
                raise DriverConnectionError(f"{self.name}: write failed: {err}") from err
            return True
        if self._txbuf and not self._flush():
            return False  # the port is not draining: drop, never wait
        self._txbuf += frame
        self._flush()  # what does not fit now waits for the next call
        return True

    # ------------------------------------------------------------------ receiving
    def _read(self, timeout: float | None) -> bytes:
        if self._fd is None:
            if timeout != self._read_timeout:
                self._serial.timeout = timeout
                self._read_timeout = timeout
            try:
                first = self._serial.read(1)
                if first:
                    return first + self._serial.read(self._serial.in_waiting)
                return b""
            except Exception as err:
                raise DriverConnectionError(f"{self.name}: read failed: {err}") from err
        try:
            ready, _, _ = select.select([self._fd], [], [], timeout)
        except InterruptedError:
            return b""
        if not ready:
            return b""
        try:
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as err:  # EIO: the other side of a pty hung up
            raise DriverConnectionError(
                f"{self.name}: the port was closed by the other side ({err.strerror})"
            ) from err
        if not chunk:
            raise DriverConnectionError(f"{self.name}: the port was closed by the other side")
        return chunk

    def _recv(self, timeout: float | None) -> RawFrame | None:
        rxq = self._rxq
        if rxq:
            return rxq.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._txbuf:
                self._flush()
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            chunk = self._read(wait)
            if chunk:
                now = time.monotonic()
                for f in self._deframer.feed(chunk):
                    if f is None:
                        rxq.append(RawFrame(-1, b"", now, False))
                    else:
                        rxq.append(RawFrame(f[0], f[1], now))
                if rxq:
                    return rxq.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _close(self) -> None:
        if self._serial is not None:
            self._serial.close()
        else:
            if self._fd is not None:
                os.close(self._fd)
            if self._pty_slave is not None:
                os.close(self._pty_slave)


class SerialDevice(LinkDevice):
    """The device interface over a serial port (``serial:PORT?baud=N`` URLs).

    Parameters
    ----------
    port : str
        pyserial port or URL.
    baudrate : int
        Bit rate.
    serial_options : dict, optional
        Passed to pyserial.
    **options
        Keyword options of :class:`~drivers.stsi_device.StsiDevice`.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        serial_options: dict | None = None,
        url: str | None = None,
        **options,
    ):
        url = url or f"serial:{port}"
        serial_options = dict(serial_options or {})

        def factory() -> SerialLink:
            return SerialLink(port, baudrate=baudrate, name=url, **serial_options)

        super().__init__(url, factory, **options)
