"""The operator console, driven through a real pseudo-terminal as an operator would."""

import os
import pty
import re
import select
import subprocess
import sys
import time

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


def test_console_arms_starts_and_aborts_on_escape(tmp_path):
    out = tmp_path / "run.h5"
    term = Terminal(
        _stsi(
            "run",
            "nbut-sine-7hz",
            "--device",
            # host-paced at 1 kHz against a lockstep device: its 1 s watchdog rides out the
            # stalls of a loaded test machine that a real-time device's 20 ms one would not
            "sim:nbut?specimen=nbut-sdof",
            "--realtime",
            "--out",
            str(out),
        ),
        cwd=tmp_path,
    )
    try:
        term.wait_for(r"\[a\] arm")
        term.wait_for(r"DISARMED")
        term.send("a")
        term.wait_for(r"armed: \[s\] start")
        term.wait_for(r" ARMED ")
        term.send("s")
        term.wait_for(r"RUNNING")
        time.sleep(1.0)
        term.send("\x1b")  # Escape
        term.wait_for(r"run ended: ABORTED", timeout=30)
        term.send("q")
        assert term.proc.wait(timeout=20) == 1  # not COMPLETE
    finally:
        term.close()
    rec = read_run(out)
    kinds = [e["kind"] for e in rec.events]
    assert "abort" in kinds and rec.complete
    assert rec.attrs["final_state"] == "ABORTING"
    assert 500 < len(rec) < 10_000  # stopped well before the 10 s profile's end


def test_console_ctrl_c_aborts_too(tmp_path):
    out = tmp_path / "run.h5"
    term = Terminal(
        _stsi(
            "run",
            "nbut-sine-7hz",
            "--device",
            # host-paced at 1 kHz against a lockstep device: its 1 s watchdog rides out the
            # stalls of a loaded test machine that a real-time device's 20 ms one would not
            "sim:nbut?specimen=nbut-sdof",
            "--realtime",
            "--out",
            str(out),
        ),
        cwd=tmp_path,
    )
    try:
        term.wait_for(r"\[a\] arm")
        term.send("a")
        term.wait_for(r"armed: \[s\] start")
        term.send("s")
        term.wait_for(r"RUNNING")
        time.sleep(0.5)
        term.send("\x03")  # Ctrl-C in raw mode
        term.wait_for(r"run ended: ABORTED", timeout=30)
        term.send("q")
        assert term.proc.wait(timeout=20) == 1
    finally:
        term.close()
    assert any(e["kind"] == "abort" for e in read_run(out).events)
