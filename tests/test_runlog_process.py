"""The run log's writer process (:class:`stsi_hil.runlog.RunLogProcess`): the loop hands
cycles over a shared-memory ring, a separate process does every HDF5 call.

Real processes and real signals: the writer process is stopped (SIGSTOP) to fill its
ring, killed (SIGKILL) mid-run to see the run trip, and the controller's own process is
SIGKILLed to see the writer keep every row it had been handed. Files are read back with
:func:`stsi_hil.runlog.read_run` and plain h5py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from drivers.registry import open_device
from stsi_hil.controller import Controller
from stsi_hil.run.listeners import Listener
from stsi_hil.runlog import CHANNELS, RunLogError, RunLogProcess, read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

DEVICE = "sim:nbut?specimen=nbut-sdof"


def _row(k: int, rate: float = 1000.0) -> tuple:
    return (k / rate, 1e-6 * k, 0.1, float(k), 0.0, 1e5, 0.01, 2.0)


def _wait_gone(pid: int, timeout: float = 30.0) -> None:
    """Until process ``pid`` (not our child) has exited."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.02)
    raise AssertionError(f"process {pid} still runs after {timeout} s")


def test_rows_events_and_the_end_reach_the_file_through_the_process(tmp_path):
    path = tmp_path / "run.h5"
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(3001, len(CHANNELS)))  # an odd count: a partial last chunk
    with RunLogProcess(path, attrs={"table": "nbut", "loop_rate_hz": 1000.0}) as log:
        for r in rows.tolist():
            log.append(tuple(r))
        log.event(1.25, "state", "RUNNING")
        log.on_event({"time": 2.5, "kind": "trip", "message": "x" * 2000, "check": "a"})
        log.end_reason = {"check": "a", "time_s": 2.5, "message": "tripped"}
    assert log.samples == 3001 and log.failure is None and log.dropped == 0
    rec = read_run(path)
    np.testing.assert_array_equal(np.column_stack([rec.channels[c] for c in CHANNELS]), rows)
    assert rec.attrs["table"] == "nbut" and not rec.complete
    assert rec.end_reason == {"check": "a", "time_s": 2.5, "message": "tripped"}
    assert rec.events[0] == {"time": 1.25, "kind": "state", "message": "RUNNING"}
    assert rec.events[1]["check"] == "a" and rec.events[1]["message"].endswith("...")
    log.close()  # idempotent
    assert log.start_cost_s is not None and log.start_cost_s > 0


def test_a_full_ring_drops_counts_and_reports_cycles(tmp_path):
    path = tmp_path / "run.h5"
    log = RunLogProcess(path, attrs={"loop_rate_hz": 1000.0}, ring_seconds=0.0)
    cap = log.capacity  # the smallest ring: 64 chunks
    while log.start_cost_s is None:  # the writer has the file open
        time.sleep(0.01)
    os.kill(log.writer_pid, signal.SIGSTOP)  # a writer that stops taking rows
    try:
        for k in range(cap + 500):
            log.append(_row(k))
        assert log.dropped == 500
        assert "500 cycles dropped" in log.failure and f"ring of {cap} cycles" in log.failure
    finally:
        os.kill(log.writer_pid, signal.SIGCONT)
    with pytest.raises(RunLogError, match="500 cycles dropped"):
        log.close(final_state="TRIPPED")
    with h5py.File(path, "r") as fh:  # the file says so too, and holds what was kept
        assert fh.attrs["dropped_cycles"] == 500
        assert fh["cycles/data"].shape[0] == cap
    np.testing.assert_array_equal(read_run(path).channels["table_displacement"], np.arange(cap))


class _KillWriter(Listener):
    """Kills the run's writer process (SIGKILL) at cycle ``at``, once it has written rows
    to ``path`` (a lockstep loop outruns a writer still starting on a busy machine)."""

    def __init__(self, at: int, path):
        self.at, self.n, self.path = at, 0, path

    def on_cycle(self, row):
        self.n += 1
        if self.n == self.at:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:  # a live reader (refused while the writer opens the file)
                    with h5py.File(self.path, "r", swmr=True) as fh:
                        if fh["cycles/data"].shape[0] > 0:
                            break
                except OSError:
                    pass
                time.sleep(0.05)
            for pid in _children_running("_writer_process"):
                os.kill(pid, signal.SIGKILL)


def _children_running(word: str) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and word.encode() in cmd:
            out.append(int(d))
    return out


def test_a_writer_process_that_dies_trips_the_run_with_its_reason(tmp_path):
    p = load_system("nbut", "nbut-sdof")
    out = tmp_path / "run.h5"
    with open_device(DEVICE) as dev:
        c = Controller(dev, p, load_test_profile("nbut-sine-7hz"), run_path=out)
        c.log_writer = "process"
        c.extra_listeners.append(_KillWriter(at=2500, path=out))
        res = c.run()
    assert res.state == "TRIPPED", res.trips
    assert res.trips[0].startswith("run_log"), res.trips  # the first trip: the cause
    assert "writer process ended (killed by signal 9)" in res.log_error, res.log_error
    assert "tapering to the test's mean" in res.trips[0]
    assert abs(res.final_position_m) <= 0.1e-3  # the taper reached the mean
    rec = read_run(out)  # what the writer wrote before it died opens, 1 ms apart
    assert not rec.complete and 0 < len(rec) <= 2500 + 64 * 32  # the whole ring at most
    np.testing.assert_allclose(np.diff(rec.channels["time"]), 1e-3, atol=1e-9)


def test_sigkill_of_the_controller_leaves_every_row_it_handed_over(tmp_path):
    path = tmp_path / "killed.h5"
    progress = tmp_path / "progress"
    # a controller paced at 1 kHz, reporting (after each row is in the ring) how far it got
    code = textwrap.dedent(f"""
        import time
        from stsi_hil.runlog import RunLogProcess
        log = RunLogProcess({str(path)!r}, attrs={{"loop_rate_hz": 1000.0}})
        t0 = time.monotonic()
        k = 0
        while True:
            while time.monotonic() < t0 + k * 1e-3:
                pass
            log.append((k * 1e-3, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
            k += 1
            if k % 10 == 0:
                with open({str(progress)!r} + ".tmp", "w") as fh:
                    fh.write(f"{{k}} {{log.writer_pid}}")
                import os
                os.replace({str(progress)!r} + ".tmp", {str(progress)!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if progress.exists() and int(progress.read_text().split()[0]) >= 1500:
                break
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    appended, writer = map(int, progress.read_text().split())
    _wait_gone(writer)  # the writer notices the pipe's end, writes the ring, exits
    rec = read_run(path)
    n = len(rec)
    print(f"SIGKILL: {appended} appended (reported), {n} on disk")
    assert n >= appended  # every row reported handed over is there (and a few later)
    np.testing.assert_array_equal(rec.channels["table_displacement"], np.arange(n, dtype=float))
    assert not rec.complete and rec.end_reason["check"] == "controller_lost"


def test_the_writer_ignores_ctrl_c_and_never_reruns_the_callers_script(tmp_path):
    # a script without the main guard: a spawn-started child would run it again
    script = tmp_path / "unguarded.py"
    marks = tmp_path / "marks"
    script.write_text(
        textwrap.dedent(f"""
        import os, signal, time
        from stsi_hil.runlog import RunLogProcess
        with open({str(marks)!r}, "a") as fh:
            fh.write("x")
        log = RunLogProcess({str(tmp_path / "run.h5")!r}, attrs={{"loop_rate_hz": 100.0}})
        for k in range(50):
            log.append(({"k"} / 100, 0, 0, 0, 0, 0, 0, 2.0))
        while log.start_cost_s is None:
            time.sleep(0.01)
        os.kill(log.writer_pid, signal.SIGINT)  # what Ctrl-C sends the whole group
        time.sleep(0.2)
        print(log.failure)
        log.close(final_state="COMPLETE")
    """)
    )
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None" and marks.read_text() == "x"
    rec = read_run(tmp_path / "run.h5")
    assert rec.complete and len(rec) == 50 and rec.final_state == "COMPLETE"


def test_an_existing_file_or_a_bad_folder_is_refused_before_a_process_starts(tmp_path):
    path = tmp_path / "run.h5"
    path.write_bytes(b"keep me")
    with pytest.raises(RunLogError, match="exists already"):
        RunLogProcess(path)
    assert path.read_bytes() == b"keep me"
    (tmp_path / "afile").write_text("x")
    with pytest.raises(RunLogError, match="cannot make its folder"):
        RunLogProcess(tmp_path / "afile" / "sub" / "run.h5")
    assert not _children_running("_writer_process")


def test_a_run_through_the_process_matches_the_thread_writers_log(tmp_path):
    # the same lockstep run (the simulated device is deterministic) through both writers
    p = load_system("nbut", "nbut-sdof")
    recs = {}
    for writer in ("thread", "process"):
        with open_device(DEVICE) as dev:
            c = Controller(
                dev, p, load_test_profile("nbut-sine-7hz"), run_path=tmp_path / f"{writer}.h5"
            )
            c.log_writer = writer
            res = c.run()
        assert res.state == "COMPLETE" and res.log_error is None
        recs[writer] = (read_run(tmp_path / f"{writer}.h5"), res)
    (a, ra), (b, rb) = recs["thread"], recs["process"]
    assert len(a) == len(b) == ra.samples == rb.samples
    for ch in ("time", "reference", "state"):  # what the engine computes, not sensor noise
        np.testing.assert_array_equal(a.channels[ch], b.channels[ch])
    assert a.complete and b.complete and b.final_state == "COMPLETE"
    assert [e["kind"] for e in b.events] == [e["kind"] for e in a.events]
    assert json.loads(b.attrs["gains"]) == json.loads(a.attrs["gains"])
