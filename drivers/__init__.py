"""Device layer: the wire protocol, the :class:`Device` interface and its backends.

``open_device(url)`` opens any backend::

    from drivers import open_device

    with open_device("sim:nbut?specimen=nbut-sdof") as dev:
        dev.arm()
        fb = dev.recv_feedback()
        dev.send_command(fb.cycle, 0.01)
        fb = dev.recv_feedback(fb.cycle + 1)

Nothing here imports :mod:`stsi_hil`; only the ``sim:`` backend imports :mod:`sim_backend`,
lazily.
"""

from drivers.device import Device, DeviceStats, FaultReport, Feedback, FeedbackMonitor, Heartbeat
from drivers.errors import (
    DriverConnectionError,
    DriverError,
    DriverFaultError,
    DriverStateError,
    DriverTimeoutError,
    DriverUrlError,
    DriverValueError,
    ProtocolError,
)
from drivers.protocol import AckResult, DeviceState, FaultCode, Request
from drivers.registry import BACKENDS, open_device, open_link, parse_url

__all__ = [
    "open_device",
    "open_link",
    "parse_url",
    "BACKENDS",
    "Device",
    "DeviceStats",
    "Feedback",
    "Heartbeat",
    "FaultReport",
    "FeedbackMonitor",
    "DeviceState",
    "FaultCode",
    "Request",
    "AckResult",
    "DriverError",
    "DriverUrlError",
    "DriverConnectionError",
    "DriverTimeoutError",
    "DriverStateError",
    "DriverFaultError",
    "DriverValueError",
    "ProtocolError",
]
