"""Errors of the device layer.

Hierarchy (the ``stsi`` CLI turns every :class:`DriverError` into one line and exit
status 2)::

    DriverError
     ├── DriverUrlError(DriverError, ValueError)           a device URL is malformed
     ├── DriverConnectionError(DriverError, ConnectionError)
     │                                                     cannot open / no device answers
     ├── DriverTimeoutError(DriverError, TimeoutError)     an answer did not come in time
     ├── DriverStateError(DriverError, RuntimeError)       wrong state: closed, refused
     │    ├── DriverFaultError(DriverStateError)           a fault is latched (device or link)
     │    └── DriverOwnedError(DriverStateError)           another controller owns the device
     ├── DriverValueError(DriverError, ValueError)         a command value is not finite
     └── ProtocolError(DriverError, ValueError)            a frame cannot be encoded/decoded

Library errors (python-can, pyserial, OS) are wrapped with ``raise ... from err``.
"""

from __future__ import annotations

__all__ = [
    "DriverError",
    "DriverUrlError",
    "DriverConnectionError",
    "DriverTimeoutError",
    "DriverStateError",
    "DriverFaultError",
    "DriverOwnedError",
    "DriverValueError",
    "ProtocolError",
]


class DriverError(Exception):
    """Base of every error the device layer raises on purpose."""


class DriverUrlError(DriverError, ValueError):
    """A device URL is malformed or names an unknown backend or option."""


class DriverConnectionError(DriverError, ConnectionError):
    """The transport cannot be opened, or no device answers on it."""


class DriverTimeoutError(DriverError, TimeoutError):
    """An expected frame (feedback, acknowledgement) did not arrive in time."""


class DriverStateError(DriverError, RuntimeError):
    """The call is not allowed now: the device is closed or refused the request."""


class DriverFaultError(DriverStateError):
    """A fault is latched (reported by the device, or detected on the link)."""


class DriverOwnedError(DriverStateError):
    """Another controller owns the device (it armed it first): this one may not arm,
    disarm or command it."""


class DriverValueError(DriverError, ValueError):
    """A value given to the driver cannot be sent (not finite, wrong type)."""


class ProtocolError(DriverError, ValueError):
    """A frame cannot be encoded or decoded (wrong length, CRC, identifier)."""
