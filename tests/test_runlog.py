"""HDF5 run logs: written off the loop thread, readable after SIGKILL."""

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

from stsi_hil.errors import InputDataError
from stsi_hil.runlog import CHANNELS, RunLogError, RunLogWriter, read_run


def test_round_trip_with_attributes_and_events(tmp_path):
    path = tmp_path / "run.h5"
    with RunLogWriter(
        path, attrs={"table": "nbut", "gains": {"Gp": 1.67}, "loop_rate_hz": 1000.0}
    ) as log:
        for k in range(2500):
            log.append((k / 1000, 1e-3 * k, 0.1, 2e-3, 0.0, 1e5, 0.01, 2))
        log.event(1.25, "state", "RUNNING")
    rec = read_run(path)
    assert len(rec) == 2500 and rec.complete and rec.fs == 1000.0
    np.testing.assert_allclose(rec.channels["reference"], 1e-3 * np.arange(2500))
    assert rec.attrs["table"] == "nbut"
    assert rec.events == [{"time": 1.25, "kind": "state", "message": "RUNNING"}]
    with h5py.File(path) as fh:  # readable by a plain reader, 1.10 format
        assert json.loads(fh["cycles/data"].attrs["channels"]) == list(CHANNELS)
        assert fh["cycles/data"].shape == (2500, len(CHANNELS))


def test_never_overwrites(tmp_path):
    path = tmp_path / "run.h5"
    path.write_bytes(b"keep me")
    with pytest.raises(RunLogError, match="exists already"):
        RunLogWriter(path)
    assert path.read_bytes() == b"keep me"


def test_reader_names_a_non_run_file(tmp_path):
    bad = tmp_path / "x.h5"
    bad.write_text("not hdf5")
    with pytest.raises(InputDataError, match="x.h5"):
        read_run(bad)


def test_sigkill_mid_run_leaves_a_readable_file_missing_at_most_0_1_s(tmp_path):
    path = tmp_path / "killed.h5"
    progress = tmp_path / "progress"
    # A real writer process paced at 1 kHz that reports how far it has got; we SIGKILL it.
    code = textwrap.dedent(f"""
        import time
        from stsi_hil.runlog import RunLogWriter
        log = RunLogWriter({str(path)!r}, attrs={{"loop_rate_hz": 1000.0}})
        t0 = time.monotonic()
        k = 0
        while True:
            target = t0 + k * 1e-3
            while time.monotonic() < target:
                pass
            log.append((k * 1e-3, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
            k += 1
            if k % 10 == 0:
                with open({str(progress)!r}, "w") as fh:
                    fh.write(str(k))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if (
                progress.exists()
                and progress.read_text().strip()
                and int(progress.read_text() or 0) >= 1500
            ):
                break
            time.sleep(0.01)
        appended = int(progress.read_text())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    rec = read_run(path)
    assert not rec.complete
    n = len(rec)
    # at most 0.1 s (100 cycles at 1 kHz) of what had been appended is missing
    print(f"SIGKILL: {appended} appended, {n} on disk, lost {appended - n} cycles")
    assert n >= appended - 100, (n, appended)
    np.testing.assert_array_equal(rec.channels["table_displacement"], np.arange(n, dtype=float))


def test_a_long_event_message_stays_readable(tmp_path):
    path = tmp_path / "run.h5"
    with RunLogWriter(path) as log:
        log.append((0.0, 0, 0, 0, 0, 0, 0, 0))
        log.event(0.0, "error", "x" * 1000)
    ev = read_run(path).events
    assert (
        ev[0]["kind"] == "error"
        and ev[0]["message"].startswith("xxx")
        and ev[0]["message"].endswith("...")
    )
