"""Helpers of the device-layer tests (imported by name; not fixtures)."""

from __future__ import annotations

import time


def run_p_loop(dev, gain: float, reference, *, fb=None):
    """Close the P loop through ``dev`` for len(reference) cycles; returns the feedbacks
    (the first one is the sample the loop started from)."""
    if fb is None:
        fb = dev.recv_feedback()
    out = [fb]
    for r in reference:
        dev.send_command(fb.cycle, gain * (r - fb.table_displacement))
        fb = dev.recv_feedback(fb.cycle + 1)
        out.append(fb)
    return out


def wait_for(predicate, dev, *, timeout: float = 5.0) -> bool:
    """Process frames until ``predicate()`` holds (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        dev.poll(0.01)
    return predicate()


def assert_one_line_error(proc, *needles: str) -> None:
    """Exit status 2, one line on stderr naming the problem, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
