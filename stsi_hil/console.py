"""Operator console: a live view of the run and the keys that drive it.

The loop runs on its own thread (:meth:`RunEngine.run` with ``gated=True`` and
``hold_after=True``); the console runs on the main thread, redraws five times a second and
at once after a key (rich ``Live``) from the engine's
:class:`~stsi_hil.run.engine.LoopStatus`, its declared interlocks and two listeners — the
last cycles (:class:`RecentCycles`) and the events (:class:`EventLog`) — and reads keys
from the terminal in raw mode (not echoed).

What it shows, as the field's consoles do:

* per channel (reference, displacement, error, acceleration, pressure, command, spool):
  the value now and peak, valley, mean and rms over the last period of the test's lowest
  band frequency (bounded to 0.1 … 2 s), or the last second before the test runs;
* the limit detectors actually declared (a limit the table and test do not declare has
  no detector and is not shown), each with its value, peak, bound in engineering units
  and the action it takes;
* the device and hydraulic state: device state, supply pressure (the protocol's
  supply-low flag), the device's newest fault, the interlocks that acted;
* program time played, remaining and percent (never past the total; the time since
  arming is shown apart), the level, and whether the program is held;
* the events; and at the end a summary with the final state and position.

Keys:

* ``a`` arm (the table then holds position with the loop closed); ``s`` start;
* ``h`` hold / resume; ``+`` / ``-`` level step up / down, within the profile's
  ``[level]`` range and the table's limits;
* ``z`` return to zero (armed, before the start or after the run);
* ``Esc`` or ``Ctrl-C`` abort at any time (the program tapers to the test's mean, then the
  device disarms); in raw mode Ctrl-C arrives as a key and aborts the same way;
* ``E`` (shift-e) emergency stop: the device is e-stopped at once, no taper;
* ``q`` after the run: disarm and quit.

A key that does nothing in the current state says why. The console never touches the
device: it calls the engine's ``request_*`` methods.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import threading
import time
import tty

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from stsi_hil.run.engine import Phase, RunEngine
from stsi_hil.run.interlocks import Tier
from stsi_hil.run.listeners import EventLog, RecentCycles
from stsi_hil.safety import State

__all__ = ["run_with_console", "KEYS"]

_ESC, _CTRL_C = "\x1b", "\x03"

#: key -> what it does (the help line)
KEYS = {
    "a": "arm",
    "s": "start",
    "h": "hold/resume",
    "+": "level up",
    "-": "level down",
    "z": "return to zero",
    "Esc": "abort",
    "E": "e-stop",
    "q": "quit",
}


@contextlib.contextmanager
def _raw_keys(fd: int):
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)  # keys one by one, no echo; Ctrl-C still a signal in cbreak …
        attrs = termios.tcgetattr(fd)
        attrs[3] &= ~(termios.ISIG | termios.ECHO)  # … so turn signals off: Ctrl-C is 0x03
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def _keys(fd: int, timeout: float) -> list[str]:
    """Keys typed (an escape sequence — arrows, function keys — as one item)."""
    r, _, _ = select.select([fd], [], [], timeout)
    if not r:
        return []
    data = os.read(fd, 64).decode(errors="ignore")
    out, i = [], 0
    while i < len(data):
        ch = data[i]
        if ch == _ESC and i + 1 < len(data) and data[i + 1] in "[O":
            j = i + 2
            while j < len(data) and not data[j].isalpha() and data[j] != "~":
                j += 1
            out.append(data[i : j + 1])
            i = j + 1
        else:
            out.append(ch)
            i += 1
    return out


_STYLE = {
    State.DISARMED: "bold white on grey23",
    State.ARMED: "bold black on yellow",
    State.RUNNING: "bold white on green4",
    State.COMPLETE: "bold white on blue",
    State.ABORTING: "bold white on dark_orange3",
    State.TRIPPED: "bold white on red",
    State.HOLDING: "bold black on cyan",
    State.RETURNING: "bold black on yellow",
    State.ESTOPPED: "bold white on red3",
}
_ENDED = {"COMPLETE": State.COMPLETE, "ABORTED": State.ABORTING, "TRIPPED": State.TRIPPED}

#: channel -> (column in the run-log row, scale to shown unit, unit)
_CHANNELS = (
    ("reference", 1, 1e3, "mm"),
    ("displacement", 3, 1e3, "mm"),
    ("error", None, 1e3, "mm"),
    ("acceleration", 4, 1.0, "m/s²"),
    ("pressure", 5, 1e-6, "MPa"),
    ("command", 2, 100.0, "%"),
    ("spool", 6, 100.0, "%"),
)


class _View:
    """Builds the screen from the engine (console thread only)."""

    def __init__(self, c: RunEngine, recent: RecentCycles, events: EventLog):
        self.c = c
        self.recent = recent
        self.events = events
        self.message = ""
        self.started = time.monotonic()
        f = c.lowest_frequency
        period = 1.0 / f if f > 0 else 1.0
        self.window_s = min(max(period, 0.1), 2.0)
        self.window_text = (
            f"last {self.window_s:.3g} s (one period of {f:.3g} Hz)"
            if 0.1 <= period <= 2.0
            else f"last {self.window_s:.3g} s"
        )
        self._faults = ()
        self.quitting = False

    # -------------------------------------------------------------- parts
    def badge(self) -> Text:
        st = self.c.status
        ph = self.c.phase
        if st.final_state is not None:
            name = st.final_state
            style = _STYLE.get(_ENDED.get(name, st.state), "")
            return Text(f" {name} ", style=style)
        if ph == Phase.POST_HOLD:
            name = "ABORTED" if st.state == State.ABORTING else st.state.name
            return Text(f" {name} · holding, armed ", style=_STYLE.get(st.state, ""))
        return Text(f" {st.state.name} ", style=_STYLE.get(st.state, ""))

    def header(self) -> Panel:
        c, st = self.c, self.c.status
        head = Table.grid(expand=True)
        head.add_column()
        head.add_column(justify="right")
        head.add_row(
            Text(
                f"table {c.p.table_name}  specimen {c.p.specimen_name}  profile "
                f"{c.profile.name}  device {c.device_url}"
            ),
            self.badge(),
        )
        dev = st.device_state.name if st.device_state is not None else "—"
        supply = Text("supply pressure LOW", style="bold red") if st.supply_low else "supply ok"
        faults = self._device_faults()
        fault_txt = faults[-1].message if faults else "none"
        acted = [c.checks[i].name for i in sorted(self._tripped())]
        line = Text.assemble(
            f"device {dev} · ",
            supply,
            f" · device faults: {fault_txt} · interlocks: ",
            (", ".join(acted) + " acted") if acted else "ok",
        )
        return Panel(Group(head, line))

    def _device_faults(self):
        try:
            self._faults = self.c.dev.faults
        except RuntimeError:  # the driver appended while we copied: keep the last copy
            pass
        return [f for f in self._faults if f.source == "device"]

    def _tripped(self) -> set[int]:
        try:
            return set(self.c._tripped)
        except RuntimeError:
            return set()

    def progress(self) -> Group:
        st = self.c.status
        armed = max(st.time, 0.0)
        bar = ProgressBar(
            total=max(st.total_cycles, 1), completed=min(st.cycle, st.total_cycles), width=30
        )
        held = "  HELD" if st.held else ""
        text = Text(
            f"program {st.elapsed:.2f} / {st.total_cycles / st.fs:.2f} s "
            f"({st.percent:.1f} %)   remaining {st.remaining:.2f} s   level "
            f"{100 * st.level:.0f} %{held}"
        )
        stats = self.c.dev.stats
        loop = Text(
            f"armed for {armed:.2f} s   loop {self.c.fs:g} Hz   overruns {st.overruns}   "
            f"bus lost {stats.lost} corrupted {stats.corrupted}",
            style="dim",
        )
        line = Table.grid(padding=(0, 2))
        line.add_row(bar, text)
        return Group(line, loop)

    def channels(self) -> Table:
        st = self.c.status
        n = int(round(self.window_s * self.c.fs))
        w = self.recent.window(n)
        tab = Table(
            title=f"channels — peak, valley, mean, rms over the {self.window_text}",
            expand=True,
            show_edge=False,
        )
        for col in ("", "now", "peak", "valley", "mean", "rms (ac)"):
            tab.add_column(col, justify="right")
        now = {
            "reference": st.reference,
            "displacement": st.displacement,
            "error": st.error,
            "acceleration": st.acceleration,
            "pressure": st.pressure,
            "command": st.command,
            "spool": st.spool,
        }
        for name, col, scale, unit in _CHANNELS:
            if w.size:
                v = w[:, 1] - w[:, 3] if col is None else w[:, col]
                v = v * scale
                m = float(v.mean())
                cells = [f"{float(v.max()):.3f}", f"{float(v.min()):.3f}", f"{m:.3f}"]
                cells.append(f"{float(np.sqrt(np.mean((v - m) ** 2))):.3f}")
            else:
                cells = ["—"] * 4
            tab.add_row(f"{name} ({unit})", f"{now[name] * scale:.3f}", *cells)
        return tab

    def detectors(self) -> Table:
        c = self.c
        bank = c.interlocks
        tripped = self._tripped()
        tab = Table(title="limit detectors (declared)", expand=True, show_edge=False)
        for col in ("detector", "now", "peak", "bound", "action", "status"):
            tab.add_column(col, justify="right" if col in ("now", "peak", "bound") else "left")
        for i, chk in enumerate(c.checks):
            val = bank.signal(chk.signal)
            peak = bank.peak[i]
            if chk.unit:
                now_s, peak_s, bound_s = chk.number(val), chk.number(peak), chk.threshold
            else:  # a condition: yes or no
                now_s, peak_s, bound_s = ("yes" if val > chk.bound else "no", "", "")
            if chk.tier == Tier.TAPER:
                action = f"taper in {c.trip_window:.2g} s, disarm"
            elif chk.tier == Tier.CLOSE_VALVE:
                action = "close valve, disarm"
            elif chk.tier == Tier.ESTOP:
                action = "e-stop"
            else:
                action = "report"
            status = "TRIPPED" if i in tripped else ("over" if val > chk.bound else "ok")
            tab.add_row(f"{chk.name} ({chk.what})", now_s, peak_s, bound_s, action, status)
        return tab

    def event_pane(self) -> Table:
        tab = Table(title="events", expand=True, show_edge=False, show_header=False)
        tab.add_column("t", justify="right", width=9)
        tab.add_column("event")
        for e in self.events.recent(6):
            if e["kind"] == "os_realtime":
                continue
            tab.add_row(f"{e['time']:.3f} s", f"{e['kind']}: {e['message']}")
        return tab

    def prompt(self) -> Text:
        c, st = self.c, self.c.status
        ph = c.phase
        if ph == Phase.IDLE:
            keys = "[a] arm   [Esc/Ctrl-C] abort"
        elif ph == Phase.ARMING:
            keys = "arming …   [Esc/Ctrl-C] abort"
        elif ph == Phase.PRE_HOLD:
            keys = "armed: [s] start   [z] return to zero   [Esc/Ctrl-C] abort   [E] e-stop"
        elif ph == Phase.RETURN:
            keys = "returning …   [Esc/Ctrl-C] abort (halts the move)   [E] e-stop"
        elif ph == Phase.RUN:
            hold = "[h] resume" if st.held else "[h] hold"
            keys = f"running: {hold}   [+/-] level   [Esc/Ctrl-C] abort   [E] e-stop"
        elif ph in (Phase.STOP, Phase.SETTLE):
            keys = "stopping: tapering to the test's mean …   [E] e-stop"
        elif ph == Phase.POST_HOLD:
            x = st.displacement * 1e3
            keys = (
                f"run ended: {self.badge().plain.strip()} — holding at {x:.2f} mm: "
                "[z] return to zero   [q] disarm and quit   [E] e-stop"
            )
        else:
            keys = self.summary()
        return Text(keys, style="bold")

    def summary(self) -> str:
        st = self.c.status
        x = "—" if st.final_position is None else f"{st.final_position * 1e3:.2f} mm"
        trips = "; ".join(t.limit for t in self.c._trips) or "none"
        return (
            f"run ended: {st.final_state}   final position {x}   trips: {trips}   "
            f"log {self.c.run_path}   [q] quit"
        )

    def render(self) -> Group:
        parts = [
            self.header(),
            self.progress(),
            self.channels(),
            self.detectors(),
            self.event_pane(),
            self.prompt(),
        ]
        if self.message:
            parts.append(Text(self.message, style="italic"))
        return Group(*parts)


def _handle_key(c: RunEngine, view: _View, key: str) -> bool:
    """Act on one key; False when the console should close."""
    ph = c.phase
    why = None
    name = repr(key) if len(key) > 1 else key
    if key in (_ESC, _CTRL_C):
        c.request_abort("operator abort (console)")
        view.message = "abort requested"
        return True
    if key.startswith(_ESC):
        view.message = "arrow and function keys do nothing here; keys: " + _help()
        return True
    if key in ("a", "A"):
        why = c.request_arm()
        if why is None:
            view.message = "arming"
    elif key in ("s", "S"):
        why = c.request_start()
    elif key in ("h", "H"):
        st = c.status
        why = c.request_resume() if st.held or c._holding else c.request_hold()
    elif key in ("+", "="):
        why = c.request_level(+1)
    elif key in ("-", "_"):
        why = c.request_level(-1)
    elif key in ("z", "Z"):
        why = c.request_return("zero")
    elif key == "E":
        c.request_estop("operator e-stop (console key E)")
        view.message = "EMERGENCY STOP requested"
        return True
    elif key in ("q", "Q"):
        if ph == Phase.DONE:
            return False
        if ph == Phase.POST_HOLD:
            why = c.request_disarm()
            if why is None:
                view.quitting = True
        else:
            why = "the run is on: abort it first (Esc)"
    elif key in ("\r", "\n", " "):
        return True
    else:
        view.message = f"{name} is not a key here; keys: " + _help()
        return True
    view.message = f"{name} does nothing now: {why}" if why else f"{name}: done"
    return True


def _help() -> str:
    return ", ".join(f"{k} {v}" for k, v in KEYS.items())


def run_with_console(c: RunEngine, *, console: Console | None = None) -> dict:
    """Run ``c`` under the operator console; returns the run summary (a dict)."""
    console = console or Console()
    result: dict = {}
    failure: list[BaseException] = []
    recent = RecentCycles(int(2.0 * c.fs) + 1)
    events = EventLog()
    c.extra_listeners += [recent, events]
    c.hold_after = True

    def loop():
        try:
            result.update(c.run(gated=True).as_dict())
        except BaseException as err:  # shown by the console, re-raised after
            failure.append(err)

    th = threading.Thread(target=loop, name="control-loop")
    fd = sys.stdin.fileno()
    view = _View(c, recent, events)
    # one render a fifth of a second, and at once after a key: the loop thread shares the
    # interpreter, so the screen is drawn from this thread only, never more often
    period = 0.2
    with (
        _raw_keys(fd),
        Live(view.render(), console=console, auto_refresh=False, transient=False) as live,
    ):
        th.start()
        deadline = None
        next_draw = 0.0
        while True:
            keep = True
            keys = _keys(fd, max(0.0, min(period, next_draw - time.monotonic())))
            for key in keys:
                keep = _handle_key(c, view, key) and keep
            if not th.is_alive():
                th.join()
                if failure and not result:
                    view.message = f"the loop stopped: {failure[0]}"
                if deadline is None:  # never wait on a non-interactive session forever
                    deadline = time.monotonic() + 60.0
                if not keep or view.quitting or time.monotonic() > deadline:
                    live.update(view.render(), refresh=True)
                    break
            if keys or time.monotonic() >= next_draw:
                live.update(view.render(), refresh=True)
                next_draw = time.monotonic() + period
    th.join()
    if failure:
        raise failure[0]
    return result
