"""The operator console, driven through a real pseudo-terminal as an operator would."""

import os
import pty
import re
import select
import subprocess
import sys
import time

import pytest

from stsi_hil.runlog import read_run

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]")


class Terminal:
    """A child process on a pty; collects its screen output as plain text."""

    def __init__(self, args, cwd):
        self.master, slave = pty.openpty()
        os.set_blocking(self.master, False)
        env = dict(os.environ, COLUMNS="120", LINES="40", TERM="xterm-256color")
        self.proc = subprocess.Popen(
            args,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            cwd=cwd,
            env=env,
            close_fds=True,
            start_new_session=True,
        )
        os.close(slave)
        self.text = ""

    def read(self, seconds=0.2):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.05)
            if r:
                try:
                    self.text += ANSI.sub("", os.read(self.master, 65536).decode(errors="ignore"))
                except OSError:
                    break
        return self.text

    def wait_for(self, pattern, timeout=60):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.read(0.1)
            if re.search(pattern, self.text):
                return True
        raise AssertionError(f"{pattern!r} not on screen; last output:\n{self.text[-2000:]}")

    def send(self, keys: str):
        os.write(self.master, keys.encode())

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        os.close(self.master)


def _stsi(*args):
    return [sys.executable, "-m", "stsi_hil.cli", *args]


def _start_run(out):
    """Start ``stsi run`` on a pty, arm and start it from the keyboard; returns the terminal."""
    # host-paced at 1 kHz against a lockstep device: its 1 s watchdog rides out the stalls of
    # a loaded test machine that a real-time device's 20 ms one would not
    term = Terminal(
        _stsi(
            "run",
            "nbut-sine-7hz",
            "--device",
            "sim:nbut?specimen=nbut-sdof",
            "--realtime",
            "--out",
            str(out),
        ),
        cwd=out.parent,
    )
    term.wait_for(r"\[a\] arm", timeout=180)  # start-up imports are slow on a loaded machine
    term.wait_for(r"DISARMED")
    term.send("a")
    term.wait_for(r"armed: \[s\] start")
    term.wait_for(r" ARMED ")
    term.send("s")
    term.wait_for(r"RUNNING")
    return term


@pytest.mark.parametrize("key", ["\x1b", "\x03"], ids=["escape", "ctrl-c"])
def test_console_arms_starts_and_aborts(tmp_path, key):
    out = tmp_path / "run.h5"
    term = _start_run(out)
    try:
        time.sleep(1.0)
        term.send(key)  # Escape, or Ctrl-C (a key in raw mode)
        term.wait_for(r"run ended: ABORTED", timeout=30)
        term.send("q")
        assert term.proc.wait(timeout=20) == 1  # not COMPLETE
    finally:
        term.close()
    rec = read_run(out)
    assert any(e["kind"] == "abort" for e in rec.events) and rec.complete
    assert rec.attrs["final_state"] == "ABORTED"
    assert 500 < len(rec) < 10_000  # stopped well before the 10 s profile's end
