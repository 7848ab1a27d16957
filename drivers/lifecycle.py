"""What the device layer's objects share about their lifecycle."""

from __future__ import annotations

import warnings

__all__ = ["close_forgotten"]


def close_forgotten(obj, still_open: bool) -> None:
    """From ``__del__``: warn (``ResourceWarning``) and close ``obj`` when it was left
    open, so a forgotten link or device does not keep its port or bus."""
    if not still_open:
        return
    warnings.warn(f"{obj!r} was not closed", ResourceWarning, stacklevel=3)
    try:
        obj.close()
    except Exception:  # interpreter shutdown: nothing left to report to
        pass
