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
from stsi_hil.runlog import CHANNELS, RunLogError, RunLogInline, RunLogWriter, read_run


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


#: a plain h5py reader in its own process (the way the console or ``stsi frf`` follows a
#: live run): prints the rows it sees and whether they are the writer's, in order
_LIVE_READER = """
import sys, h5py, numpy as np
with h5py.File(sys.argv[1], "r", swmr=True) as fh:
    ds = fh["cycles/data"]
    ds.refresh()
    data = ds[()]
print(len(data), bool(np.array_equal(data[:, 3], np.arange(len(data), dtype=float))))
"""


def _live_rows(path) -> tuple[int, bool]:
    out = subprocess.run(
        [sys.executable, "-c", _LIVE_READER, str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.split()
    return int(out[0]), out[1] == "True"


@pytest.mark.parametrize("seed", range(3))
def test_a_live_reader_lags_at_most_0_05_s_and_the_close_writes_the_last_rows(tmp_path, seed):
    # seeded loop rates over the range a table runs at, row counts that rarely fill the
    # last chunk
    rng = np.random.default_rng(seed)
    rate = float(rng.uniform(50.0, 5000.0))
    n = int(rng.integers(int(2 * rate), int(3 * rate)))
    path = tmp_path / "live.h5"
    log = RunLogWriter(path, attrs={"loop_rate_hz": rate}, flush_interval=0.01)
    try:
        for k in range(n):
            log.append((k / rate, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
        time.sleep(0.3)  # many flush intervals: what the writer holds back stays held
        seen, in_order = _live_rows(path)
    finally:
        log.close()
    print(f"{rate:.0f} Hz: {n} rows handed over, a live reader saw {seen}")
    assert in_order and seen <= n
    assert (n - seen) / rate <= 0.05, (rate, n, seen)
    rec = read_run(path)  # closed: every row, the partial last chunk too
    assert rec.complete and len(rec) == n
    np.testing.assert_array_equal(rec.channels["table_displacement"], np.arange(n, dtype=float))


def test_a_log_flushed_often_stays_within_1_5_times_a_compact_copy(tmp_path):
    # SWMR never reuses freed space: a compressed chunk rewritten at every flush would
    # leave each old copy behind. Sensor-like rows: smooth signals on 16-bit ADC steps
    # with a seeded noise of a few steps; the compact copy is numpy's zip of the same rows
    rng = np.random.default_rng(7)
    rate, n = 1000.0, 20_000
    t = np.arange(n) / rate
    smooth = np.sin(2 * np.pi * np.outer(t, [0.0, 1.3, 2.1, 3.7, 0.4, 5.2, 1.9, 0.0]))
    lsb = 2.0 / 2**16
    rows = np.round((smooth + rng.normal(0.0, 3 * lsb, smooth.shape)) / lsb) * lsb
    rows[:, 0] = t
    rows[:, 7] = 2.0
    path = tmp_path / "run.h5"
    with RunLogWriter(path, attrs={"loop_rate_hz": rate}, flush_interval=0.001) as log:
        for k, row in enumerate(rows.tolist()):
            log.append(tuple(row))
            if k % 20 == 0:
                time.sleep(0.001)  # a flush every few dozen rows, as at 1 kHz in real time
    np.savez_compressed(tmp_path / "compact.npz", data=rows)
    size, compact = path.stat().st_size, (tmp_path / "compact.npz").stat().st_size
    print(f"run log {size} B, compact copy {compact} B: {size / compact:.2f}x")
    np.testing.assert_array_equal(np.column_stack(list(read_run(path).channels.values())), rows)
    assert size <= 1.5 * compact


# ---------------------------------------------------------------- the inline writer
def test_the_inline_writer_writes_whole_blocks_in_the_appending_call_and_every_row_at_close(
    tmp_path,
):
    # seeded loop rates and row counts: the block is whole chunks, the last one partial
    rng = np.random.default_rng(11)
    rate = float(rng.uniform(100.0, 4000.0))
    path = tmp_path / "inline.h5"
    log = RunLogInline(path, attrs={"loop_rate_hz": rate}, write_every=int(rng.integers(40, 90)))
    every = log.write_every
    assert every % log.chunk == 0 and every >= 40
    n = int(rng.integers(2 * every + 1, 3 * every - 1))
    try:
        for k in range(n):
            log.append((k / rate, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
            if k == 5:
                log.on_event({"time": k / rate, "kind": "state", "message": "RUNNING"})
        # no thread: the rows a reader in another process sees are the two blocks the
        # appends themselves wrote, whole and in order (a SIGKILL now loses < one block)
        seen, in_order = _live_rows(path)
        assert (seen, in_order) == (2 * every, True)
        assert log.samples == 2 * every
    finally:
        log.close(final_state="COMPLETE")
    rec = read_run(path)
    assert rec.complete and rec.final_state == "COMPLETE" and len(rec) == n
    np.testing.assert_array_equal(rec.channels["table_displacement"], np.arange(n, dtype=float))
    assert [e["kind"] for e in rec.events] == ["state"]


def test_an_inline_write_error_is_kept_not_raised_and_the_file_keeps_the_blocks_before(
    tmp_path, monkeypatch
):
    path = tmp_path / "inline.h5"
    log = RunLogInline(path, attrs={"loop_rate_hz": 1000.0})
    every = log.write_every
    for k in range(every):
        log.append((k * 1e-3, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
    orig = h5py.Dataset.flush

    def flush(ds):
        raise OSError(5, os.strerror(5))

    monkeypatch.setattr(h5py.Dataset, "flush", flush)
    for k in range(every, 3 * every):  # the loop goes on: nothing raised into it
        log.append((k * 1e-3, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
    monkeypatch.setattr(h5py.Dataset, "flush", orig)
    assert log.failed is not None and "Input/output error" in log.failure
    with pytest.raises(RunLogError, match="Input/output error"):
        log.close()
    with h5py.File(path, "r", swmr=True) as fh:  # a plain reader: the first block, whole
        assert not fh.attrs["complete"]
        data = fh["cycles/data"][()]
    assert data.shape[0] == log.samples == every
    np.testing.assert_array_equal(data[:, 3], np.arange(every, dtype=float))


def test_a_ctrl_c_inside_an_inline_write_is_raised_and_loses_no_row(tmp_path, monkeypatch):
    # A KeyboardInterrupt in the block's write (a library caller's Ctrl-C, a test's alarm)
    # is the caller's to handle, not a disk error: the log is not abandoned, and close()
    # writes every row, the interrupted block included, once each and in order.
    path = tmp_path / "inline.h5"
    log = RunLogInline(path, attrs={"loop_rate_hz": 1000.0}, write_every=64)
    orig = h5py.Dataset.flush
    calls = []

    def flush(ds):
        calls.append(1)
        if len(calls) == 2:  # the second block, after its rows are in the dataset
            raise KeyboardInterrupt
        return orig(ds)

    monkeypatch.setattr(h5py.Dataset, "flush", flush)
    n, interrupted = 300, 0
    for k in range(n):
        try:
            log.append((k * 1e-3, 0.0, 0.0, float(k), 0.0, 0.0, 0.0, 2.0))
        except KeyboardInterrupt:
            interrupted += 1
    monkeypatch.setattr(h5py.Dataset, "flush", orig)
    assert interrupted == 1 and log.failed is None
    log.close(final_state="ABORTED")
    rec = read_run(path)
    assert rec.complete and len(rec) == n
    np.testing.assert_array_equal(rec.channels["table_displacement"], np.arange(n, dtype=float))
