"""The operator console, driven through a real pseudo-terminal as an operator would."""

import os
import pty
import re
import select
import subprocess
import sys
import threading
import time

import pytest

from stsi_hil.runlog import read_run

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]")


class Terminal:
    """A child process on a pty; a reader thread collects its screen output as plain text,
    as a terminal would (a child writing to a pty nobody reads blocks)."""

    def __init__(self, args, cwd, env=None):
        self.master, slave = pty.openpty()
        self.slave = slave
        env = dict(os.environ, COLUMNS="120", LINES="60", TERM="xterm-256color", **(env or {}))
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
        self.text = ""
        self.raw = b""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_all, daemon=True)
        self._reader.start()

    def _read_all(self):
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if r:
                try:
                    data = os.read(self.master, 65536)
                except OSError:
                    return
                if not data:
                    return
                with self._lock:
                    self.raw += data
                    self.text += ANSI.sub("", data.decode(errors="ignore"))

    def read(self, seconds=0.2):
        time.sleep(seconds)
        with self._lock:
            return self.text

    def mark(self) -> int:
        """Position in the output from which :meth:`wait_for` may look (``since``)."""
        with self._lock:
            return len(self.text)

    def wait_for(self, pattern, timeout=60, since=0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                m = re.search(pattern, self.text[since:])
            if m:
                return m
            time.sleep(0.05)
        with self._lock:
            tail = self.text[-3000:]
        raise AssertionError(f"{pattern!r} not on screen; last output:\n{tail}")

    def send(self, keys: str):
        os.write(self.master, keys.encode())

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        self._stop.set()
        self._reader.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)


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
