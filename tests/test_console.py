"""The operator console, driven through a real pseudo-terminal as an operator would."""

import os
import pty
import re
import select
import subprocess
import sys
import termios
import threading
import time

import numpy as np
import pytest

from stsi_hil import model
from stsi_hil.runlog import read_run
from stsi_physics.profiles import load_system

from clisupport import REPO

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


def _start_run(out, profile="nbut-sine-7hz", *extra):
    """Start ``stsi run`` on a pty, arm and start it from the keyboard; returns the terminal."""
    # host-paced at 1 kHz against a lockstep device: its watchdog (5 s here) rides out the
    # stalls of a loaded test machine that a real-time device's 20 ms one would not
    term = Terminal(
        _stsi(
            "run",
            profile,
            "--device",
            "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5",
            "--realtime",
            "--out",
            str(out),
            *extra,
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


def _numbers(line: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+\.\d+", line)]


def _last_line(text: str, start: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip().startswith(start)]
    assert lines, f"no line starting with {start!r}"
    return lines[-1]


def test_console_shows_what_a_lab_console_shows_and_its_keys_say_why(tmp_path):
    out = tmp_path / "run.h5"
    # nbut-sine-7hz, 60 s long: time for every key on a loaded machine
    text = (REPO / "profiles/tests/nbut-sine-7hz.toml").read_text()
    (tmp_path / "sine.toml").write_text(text.replace("value = 10, unit", "value = 60, unit"))
    term = _start_run(out, str(tmp_path / "sine.toml"), "--start-at", "10mm")
    try:
        # keys are not echoed: the console turned echo (and signals) off on its terminal
        lflag = termios.tcgetattr(term.master)[3]
        assert not lflag & termios.ECHO and not lflag & termios.ISIG
        term.wait_for(r"program [3-9]\.\d\d / 60\.00 s", timeout=60)
        text = term.read(0.5)
        # per channel over the last period of the test's lowest (here: only) frequency
        assert "peak, valley, mean, rms over the last 0.143 s (one period of 7 Hz)" in text
        # at 7 Hz, the specimen's notch, the table moves 2 mm × |H(7 Hz)| about 10 mm; the
        # analytical model's |H| is the referee
        H = model.frf(load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0), [7.0]).response
        amp = 2.0 * abs(H[0])  # mm
        now, peak, valley, mean, rms = _numbers(_last_line(text, "displacement (mm)"))
        assert peak - 10.0 == pytest.approx(amp, rel=0.2)
        assert valley - 10.0 == pytest.approx(-amp, rel=0.2)
        assert mean == pytest.approx(10.0, abs=0.01)
        assert rms == pytest.approx(amp / 2**0.5, rel=0.2)
        ref = _numbers(_last_line(text, "reference (mm)"))
        assert ref[1] - 10.0 == pytest.approx(2.0, abs=0.05)  # the 2 mm demand
        # the declared limit detectors with bounds and actions; none where none is declared
        stroke = _last_line(text, "stroke (displacement + braking distance)")
        assert "125.0 mm" in stroke and "taper in 0.25 s, disarm" in stroke and "ok" in stroke
        assert "close valve, disarm" in _last_line(text, "feedback_timeout")
        assert "5 cycles" in _last_line(text, "feedback_timeout")
        assert "acceleration (acceleration)" not in text  # NBUT declares no acceleration limit
        assert "device ARMED · supply ok · device faults: none · interlocks: ok" in text
        # keys that do nothing now say why
        mark = term.mark()
        term.send("+")
        term.wait_for(
            r"\+ does nothing now: level 110 % is outside the profile's range", since=mark
        )
        term.send("z")
        term.wait_for(r"z does nothing now: the program is running or stopping", since=mark)
        term.send("k")
        term.wait_for(r"k is not a key here; keys: a arm, s start", since=mark)
        term.send("q")
        term.wait_for(r"q does nothing now: the run is on: abort it first", since=mark)
        # a level step down, a hold and a resume
        term.send("-")
        term.wait_for(r"level 90 % \(over 1 s\)", since=mark)
        term.send("h")
        term.wait_for(r"hold at t = .* settles to its running mean", since=mark)
        term.wait_for(r"level 90 %  HELD", since=mark)
        term.send("h")
        term.wait_for(r"resume at t = .* continues", since=mark)
        time.sleep(1.5)
        term.send("\x1b")
        term.wait_for(r"run ended: ABORTED · holding, armed — holding at 10\.\d\d mm", timeout=30)
        mark = term.mark()
        term.send("z")  # return to zero, after the run
        term.wait_for(r"at 0\.00 mm \(reference\); holding", timeout=60, since=mark)
        term.send("q")
        end = term.wait_for(r"run ended: ABORTED +final position (-?\d+\.\d\d) mm", since=mark)
        assert abs(float(end.group(1))) <= 0.1  # |x| <= 0.1 mm after the return to zero
        assert term.proc.wait(timeout=30) == 1
        assert termios.tcgetattr(term.master)[3] & termios.ECHO  # the terminal got echo back
    finally:
        term.close()
    text = term.text
    # program time never past its total, and percent consistent with it
    for played, total, pct in re.findall(
        r"program (\d+\.\d\d) / (\d+\.\d\d) s \((\d+\.\d) %\)", text
    ):
        assert float(played) <= float(total) and float(pct) <= 100.0
        assert float(pct) == pytest.approx(100 * float(played) / float(total), abs=0.15)
    rec = read_run(out)
    assert rec.final_state == "ABORTED" and rec.origin == pytest.approx(0.010, abs=1e-12)
    kinds = [e["kind"] for e in rec.events]
    for k in ("return", "level", "hold", "resume", "abort"):
        assert k in kinds, (k, kinds)
    assert abs(rec.channels["table_displacement"][-1]) <= 0.1e-3


def test_console_estop_is_not_an_abort(tmp_path):
    out = tmp_path / "run.h5"
    term = _start_run(out)
    try:
        time.sleep(1.0)
        term.send("E")
        term.wait_for(r"run ended: ESTOPPED", timeout=30)
        term.wait_for(r"estop: estop at t = .* EMERGENCY STOP")
        term.send("q")
        assert term.proc.wait(timeout=30) == 1
    finally:
        term.close()
    rec = read_run(out)
    assert rec.final_state == "ESTOPPED"
    assert not any(e["kind"] == "abort" for e in rec.events)
    msg = [e["message"] for e in rec.events if e["kind"] == "estop"][0]
    assert "device e-stopped" in msg and "not tapered" in msg


def test_escape_during_the_random_frf_test_keeps_the_table_in_its_envelope(tmp_path):
    # the report: Escape 5 s into nbut-random-frf drove the table to -15.5 mm and
    # left it at -13.4 mm. The referee for the test's own envelope is the offline plant
    # simulation of the whole test (numba kernels; no bus, no engine)
    from sim_backend.plant import simulate_closed_loop
    from stsi_hil.testprofile import load_test_profile

    tp = load_test_profile("nbut-random-frf")
    ref = tp.reference(1000.0).displacement
    sim = simulate_closed_loop(load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0), ref)
    own_exc = np.max(np.abs(sim["table_displacement"] - ref.mean()))
    own_acc = np.max(np.abs(sim["table_acceleration"]))
    out = tmp_path / "run.h5"
    term = _start_run(out, "nbut-random-frf")
    try:
        term.wait_for(r"program [5-9]\.\d\d / 128\.00 s", timeout=60)
        term.send("\x1b")
        term.wait_for(r"run ended: ABORTED", timeout=60)
        term.send("q")
        assert term.proc.wait(timeout=30) == 1
    finally:
        term.close()
    ch = read_run(out).channels
    st, x, a = ch["state"], ch["table_displacement"], ch["table_acceleration"]
    k0 = int(np.argmax(st == 4))
    assert np.max(np.abs(x[k0:])) <= max(1.1 * own_exc, 0.5e-3)
    assert np.max(np.abs(a[k0:])) <= 1.1 * own_acc
    assert abs(x[-1]) <= 0.1e-3  # back at the test's mean, where it started
