"""Device URLs: one factory for every backend.

Grammar (docs/protocol.md, "Device URLs")::

    can:INTERFACE:CHANNEL[?OPTIONS]     the own protocol on any python-can interface, e.g.
                                        can:virtual:bench, can:socketcan:vcan0?node=2,
                                        can:pcan:PCAN_USBBUS1?bitrate=1000000
    serial:PORT[?OPTIONS]               the own protocol on a serial port or pyserial URL,
                                        e.g. serial:/dev/ttyUSB0?baud=921600, serial:COM3
    canopen:INTERFACE:CHANNEL?node=N[&OPTIONS]
                                        CiA 408 valve node(s) on a CANopen bus, e.g.
                                        canopen:socketcan:can0?node=32&eds=valve.eds
                                        (drivers.canopen_device)
    sim:TABLE[?OPTIONS]                 simulated servo controller, own protocol, in-process
    sim-canopen:TABLE[?OPTIONS]         simulated CiA 408 valve node(s), in-process

    OPTIONS = KEY=VALUE ("&" KEY=VALUE)*

The device layer knows its own backends (``can``, ``serial``, ``canopen``); every other
scheme is discovered from the ``stsi_hil.devices`` entry-point group (as python-can finds
its interfaces): an entry point ``NAME = "module:factory"`` makes ``NAME:`` a scheme, with
``factory(DeviceUrl, overrides) -> Device``. This package's own ``pyproject.toml``
declares ``sim`` and ``sim-canopen`` (both in :mod:`sim_backend`), so nothing here imports
upwards.

Options every own-protocol backend takes (the :class:`~drivers.stsi_device.StsiDevice`
keywords): ``open_timeout``, ``feedback_timeout``, ``ack_timeout``, ``retry_interval``,
``heartbeat_timeout`` (s), ``max_bad_run`` (frames), ``spike_threshold`` (m/s²),
``spike_sigma``, ``stuck_cycles``, ``moving_spool`` and ``monitor`` (0 switches the
plausibility checks off), ``node`` (own-protocol node number, 1 to 12: its identifiers),
``owner`` (this controller's owner id, 1 to 65535, default random: docs/protocol.md,
"Ownership").
``can:`` also takes ``send_timeout`` (s); every other option goes to ``can.Bus`` (numbers and
``true``/``false`` converted). ``serial:`` takes ``baud`` and pyserial's ``parity``,
``stopbits``, ``bytesize``, ``rtscts``, ``xonxoff``. ``canopen:`` options are listed in
:mod:`drivers.canopen_device`; ``sim:`` and ``sim-canopen:`` options in their modules.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from importlib import metadata
from urllib.parse import parse_qsl

from drivers.can_driver import CanDevice, CanLink
from drivers.errors import DriverUrlError, ProtocolError
from drivers.monitor import FeedbackMonitor
from drivers.protocol import ProtocolIds
from drivers.serial_driver import DEFAULT_BAUDRATE, SerialDevice, SerialLink

__all__ = [
    "BACKENDS",
    "ENTRY_POINT_GROUP",
    "backends",
    "DeviceUrl",
    "parse_url",
    "open_device",
    "open_link",
    "device_options",
    "owner_option",
    "as_float",
    "as_int",
    "as_bool",
    "protocol_ids",
    "split_can_target",
    "can_options",
    "bus_options",
]

#: the device layer's own schemes -> (module, factory name); the factory takes
#: (DeviceUrl, overrides) -> Device
BACKENDS: dict[str, tuple[str, str]] = {
    "can": ("drivers.registry", "_open_can"),
    "serial": ("drivers.registry", "_open_serial"),
    "canopen": ("drivers.canopen_device", "open_canopen"),
}
#: where other packages register device backends
ENTRY_POINT_GROUP = "stsi_hil.devices"


def backends() -> dict[str, object]:
    """Every known scheme: the own ones (as ``(module, name)``) and the registered entry
    points (as :class:`importlib.metadata.EntryPoint`); own schemes win."""
    found: dict[str, object] = {
        ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)
    }
    found.update(BACKENDS)
    return found


_DEVICE_FLOATS = (
    "open_timeout",
    "feedback_timeout",
    "ack_timeout",
    "retry_interval",
    "heartbeat_timeout",
)
_MONITOR_KEYS = ("spike_threshold", "spike_sigma", "stuck_cycles", "moving_spool", "monitor")
_SERIAL_KEYS = ("baud", "baudrate", "parity", "stopbits", "bytesize", "rtscts", "xonxoff")


@dataclass(frozen=True)
class DeviceUrl:
    """A parsed device URL.

    Attributes
    ----------
    url : str
        As given.
    scheme : str
        ``can``, ``serial``, ``canopen`` or a registered one (``sim``, ``sim-canopen``).
    target : str
        What follows the scheme up to ``?`` (``virtual:bench``, ``/dev/ttyUSB0``, ``nbut``).
    options : dict
        Query options as strings.
    """

    url: str
    scheme: str
    target: str
    options: dict[str, str] = field(default_factory=dict)

    def error(self, problem: str) -> DriverUrlError:
        return DriverUrlError(f"device URL {self.url!r}: {problem}")


def parse_url(url: str) -> DeviceUrl:
    """Split a device URL into scheme, target and options.

    Raises
    ------
    DriverUrlError
        One line naming the URL and what is wrong.
    """
    if not isinstance(url, str) or not url.strip():
        raise DriverUrlError(f"device URL {url!r}: empty")
    url = url.strip()
    scheme, sep, rest = url.partition(":")
    known = backends()
    if not sep or not scheme:
        raise DriverUrlError(
            f"device URL {url!r}: expected SCHEME:..., with SCHEME one of {', '.join(sorted(known))}"
        )
    if scheme not in known:
        raise DriverUrlError(
            f"device URL {url!r}: unknown scheme {scheme!r} (known: {', '.join(sorted(known))})"
        )
    target, _, query = rest.partition("?")
    if not target:
        raise DriverUrlError(f"device URL {url!r}: nothing after {scheme}:")
    options: dict[str, str] = {}
    if query:
        try:
            pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=True)
        except ValueError as err:
            raise DriverUrlError(f"device URL {url!r}: bad options {query!r}: {err}") from err
        for key, value in pairs:
            if key in options:
                raise DriverUrlError(f"device URL {url!r}: option {key!r} given twice")
            options[key] = value
    return DeviceUrl(url, scheme, target, options)


def as_float(u: DeviceUrl, key: str, value, *, positive: bool = False, minimum=None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise u.error(f"option {key}={value!r}: expected a number") from None
    if not math.isfinite(v) or (positive and v <= 0) or (minimum is not None and v < minimum):
        need = "positive" if positive else f">= {minimum}" if minimum is not None else "finite"
        raise u.error(f"option {key}={value!r}: must be {need}")
    return v


def as_int(u: DeviceUrl, key: str, value, *, minimum: int | None = None) -> int:
    try:
        v = int(str(value), 0) if not isinstance(value, int) else value
    except (TypeError, ValueError):
        raise u.error(f"option {key}={value!r}: expected a whole number") from None
    if minimum is not None and v < minimum:
        raise u.error(f"option {key}={value!r}: must be >= {minimum}")
    return v


def as_bool(u: DeviceUrl, key: str, value) -> bool:
    if isinstance(value, bool):
        return value
    s = str(value).lower()
    if s in ("1", "true", "yes", "on"):
        return True
    if s in ("0", "false", "no", "off"):
        return False
    raise u.error(f"option {key}={value!r}: expected true or false")


def _auto(value: str):
    """A query value as int, float, bool or str (for options passed through to python-can)."""
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(value)
        except ValueError:
            pass
    return value


def device_options(u: DeviceUrl, opts: dict) -> dict:
    """Pop the device options (timeouts, the monitor's, ``node``) from ``opts``."""
    out: dict = {}
    for key in _DEVICE_FLOATS:
        if key in opts:
            out[key] = as_float(u, key, opts.pop(key), positive=True)
    if "retry" in opts:
        out["retry_interval"] = as_float(u, "retry", opts.pop("retry"), positive=True)
    if "max_bad_run" in opts:
        out["max_bad_run"] = as_int(u, "max_bad_run", opts.pop("max_bad_run"), minimum=0)
    mon = {k: opts.pop(k) for k in _MONITOR_KEYS if k in opts}
    if "monitor" in mon and not as_bool(u, "monitor", mon.pop("monitor")):
        out["monitor"] = None
    else:
        kw = {}
        if "spike_threshold" in mon:
            kw["spike_threshold"] = as_float(
                u, "spike_threshold", mon["spike_threshold"], minimum=0
            )
        if "spike_sigma" in mon:
            kw["spike_sigma"] = as_float(u, "spike_sigma", mon["spike_sigma"], positive=True)
        if "stuck_cycles" in mon:
            kw["stuck_cycles"] = as_int(u, "stuck_cycles", mon["stuck_cycles"], minimum=0)
        if "moving_spool" in mon:
            kw["moving_spool"] = as_float(u, "moving_spool", mon["moving_spool"], minimum=0)
        out["monitor"] = FeedbackMonitor(**kw)
    ids = protocol_ids(u, opts)
    if ids is not None:
        out["ids"] = ids
    return out


def protocol_ids(u: DeviceUrl, opts: dict):
    """Pop ``node`` (the own protocol's node number) from ``opts``: its
    :class:`~drivers.protocol.ProtocolIds`, or None when not given."""
    if "node" not in opts:
        return None
    node = as_int(u, "node", opts.pop("node"), minimum=1)
    try:
        return ProtocolIds(node)
    except ProtocolError as err:
        raise u.error(f"option node={node}: {err}") from None


def owner_option(u: DeviceUrl, opts: dict) -> dict:
    """Pop ``owner`` (the own protocol's owner id) from ``opts``: ``{"owner": id}`` or
    ``{}`` (a random one)."""
    if "owner" not in opts:
        return {}
    owner = as_int(u, "owner", opts.pop("owner"), minimum=1)
    if owner > 0xFFFF:
        raise u.error(f"option owner={owner}: must be 1 to 65535")
    return {"owner": owner}


def split_can_target(u: DeviceUrl) -> tuple[str, str]:
    interface, sep, channel = u.target.partition(":")
    if not sep or not interface or not channel:
        raise u.error("expected can:INTERFACE:CHANNEL, e.g. can:socketcan:vcan0")
    return interface, channel


def bus_options(opts: dict) -> dict:
    """What is left of a CAN URL's options, for ``can.Bus`` (numbers and true/false
    converted)."""
    return {k: _auto(v) for k, v in opts.items()}


def can_options(u: DeviceUrl, opts: dict) -> dict:
    """Pop ``send_timeout`` from a ``can:`` URL's options; every other one goes to
    ``can.Bus``: the keywords of :class:`~drivers.can_driver.CanLink` after its
    interface and channel."""
    send_timeout = None
    if "send_timeout" in opts:
        send_timeout = as_float(u, "send_timeout", opts.pop("send_timeout"), minimum=0)
    return {"send_timeout": send_timeout, **bus_options(opts)}


def serial_options(u: DeviceUrl, opts: dict) -> tuple[int, dict]:
    """Pop the serial options: (baud rate, pyserial keywords)."""
    baud = DEFAULT_BAUDRATE
    for key in ("baud", "baudrate"):
        if key in opts:
            baud = as_int(u, key, opts.pop(key), minimum=1)
    ser = {}
    if "parity" in opts:
        ser["parity"] = opts.pop("parity").upper()[:1]
    for key in ("stopbits",):
        if key in opts:
            ser[key] = as_float(u, key, opts.pop(key), positive=True)
    if "bytesize" in opts:
        ser["bytesize"] = as_int(u, "bytesize", opts.pop("bytesize"), minimum=5)
    for key in ("rtscts", "xonxoff"):
        if key in opts:
            ser[key] = as_bool(u, key, opts.pop(key))
    return baud, ser


def _reject_unknown(u: DeviceUrl, opts: dict, known: str) -> None:
    if opts:
        raise u.error(f"unknown option(s) {', '.join(sorted(opts))} (known: {known})")


def _open_can(u: DeviceUrl, overrides: dict):
    interface, channel = split_can_target(u)
    opts = dict(u.options)
    kw = device_options(u, opts)
    kw.update(owner_option(u, opts))
    link = can_options(u, opts)
    kw.update(overrides)
    return CanDevice(
        interface, channel, send_timeout=link.pop("send_timeout"), bus_options=link, url=u.url, **kw
    ).open()


def _open_serial(u: DeviceUrl, overrides: dict):
    opts = dict(u.options)
    kw = device_options(u, opts)
    kw.update(owner_option(u, opts))
    baud, ser = serial_options(u, opts)
    known = _SERIAL_KEYS + _DEVICE_FLOATS + ("max_bad_run", "node", "owner")
    _reject_unknown(u, opts, ", ".join(known))
    kw.update(overrides)
    return SerialDevice(u.target, baudrate=baud, serial_options=ser, url=u.url, **kw).open()


def _factory(scheme: str, u: DeviceUrl):
    entry = backends()[scheme]
    try:
        if isinstance(entry, tuple):
            module, name = entry
            return getattr(importlib.import_module(module), name)
        return entry.load()
    except (ImportError, AttributeError) as err:
        raise u.error(f"backend {scheme!r} is not available: {err}") from err


def open_device(url: str, **overrides):
    """Open the device a URL names; returns an open :class:`~drivers.device.Device`.

    Parameters
    ----------
    url : str
        See the module docstring.
    **overrides
        :class:`~drivers.device.Device` keywords that win over the URL's options.

    Raises
    ------
    DriverUrlError
        The URL is malformed (one line naming it and the problem).
    DriverConnectionError
        The transport cannot be opened or no device answers.
    """
    u = parse_url(url)
    return _factory(u.scheme, u)(u, overrides)


def open_link(url: str):
    """Open the transport of a ``can:`` or ``serial:`` URL for the device side.

    Returns ``(link, options)``: a :class:`~drivers.link.FrameLink` that receives the
    controller's identifiers (of the URL's ``node``, default 1), and the options it did
    not use (``{"ids": ProtocolIds}`` when ``node`` was given).
    """
    u = parse_url(url)
    opts = dict(u.options)
    ids = protocol_ids(u, opts)
    extra = {} if ids is None else {"ids": ids}
    receive = (ids or ProtocolIds()).controller
    if u.scheme == "can":
        interface, channel = split_can_target(u)
        return CanLink(interface, channel, receive=receive, name=url, **can_options(u, opts)), extra
    if u.scheme == "serial":
        baud, ser = serial_options(u, opts)
        _reject_unknown(u, opts, ", ".join(_SERIAL_KEYS))
        return SerialLink(u.target, baudrate=baud, name=url, **ser), extra
    raise u.error("the device side needs a can: or serial: transport")
