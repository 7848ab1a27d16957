"""Storage faults: a run log that cannot be written stops the run, never the process.

The faults are real: a size-limited tmpfs mounted at test time in a private mount
namespace (``unshare -m``; skipped with the reason where mounting is not allowed) gives
ENOSPC, and a file-size limit (``RLIMIT_FSIZE``, needs no privilege) gives EFBIG, both from
the kernel to HDF5's own writes. The file left behind is read with plain h5py, and its
time channel is judged against the loop rate, not against the writer's own count alone.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import shlex
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from drivers.registry import open_device
from stsi_hil.controller import Controller
from stsi_hil.run.listeners import Listener
from stsi_hil.runlog import RunLogError, RunLogWriter, read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, run_cli

DEVICE = "sim:nbut?specimen=nbut-sdof"
#: nbut-sine-7hz logs about 0.6 MB in its 10 s (compressed chunks): a 384 KiB disk fills
#: about half-way through
HALF_RUN_DISK = "384k"
#: and a 300 kB file-size limit stops it about half-way
HALF_RUN_LOG_BYTES = 300_000


def _mount_reason() -> str | None:
    """Why a tmpfs cannot be mounted here (None when it can)."""
    try:
        p = subprocess.run(
            ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"unshare not usable: {err}"
    if p.returncode:
        return f"cannot mount a tmpfs in a private mount namespace: {p.stderr.strip()}"
    return None


MOUNT = _mount_reason()
needs_mount = pytest.mark.skipif(MOUNT is not None, reason=str(MOUNT))


def _on_small_disk(tmp_path: Path, size: str, script: str) -> subprocess.CompletedProcess:
    """Run ``script`` (sh) with a fresh ``size`` tmpfs mounted at ``tmp_path/disk``; what
    it copies to ``tmp_path`` outlives the namespace."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = f"mount -t tmpfs -o size={size} tmpfs {shlex.quote(str(disk))}"
    sh = f"{mount} && cd {shlex.quote(str(tmp_path))} && {script}"
    return subprocess.run(
        ["unshare", "-m", "sh", "-c", sh],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PY=sys.executable),
    )


def _stsi_run(out: str) -> str:
    return (
        f'"$PY" -m stsi_hil.cli run nbut-sine-7hz --device {shlex.quote(DEVICE)} --yes '
        f"--no-console --out {out}"
    )


def _summary(stderr: str) -> dict:
    """The JSON summary a failed run log leaves on stderr."""
    return json.JSONDecoder().raw_decode(stderr[stderr.index("{") :])[0]


def _check_the_log_left_behind(path: Path, summary: dict) -> None:
    with h5py.File(path, "r", swmr=True) as fh:  # a plain reader
        assert not fh.attrs["complete"]
        data = fh["cycles/data"][()]
        names = json.loads(fh["cycles/data"].attrs["channels"])
    # every cycle the summary says was written is there, and nothing else
    assert data.shape[0] == summary["samples"] > 1000
    # cycles are 1 ms apart at the 1 kHz loop rate, no all-zero row the write never filled
    np.testing.assert_allclose(np.diff(data[:, names.index("time")]), 1e-3, atol=1e-9)
    assert not np.any(np.all(data == 0.0, axis=1)[1:])


def _check_the_stop(proc: subprocess.CompletedProcess, words: str) -> dict:
    assert proc.returncode == 3, (proc.returncode, proc.stdout, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "free()" not in proc.stderr
    summary = _summary(proc.stderr)
    assert summary["state"] == "TRIPPED"
    assert words in summary["log_error"]
    assert len(summary["trips"]) == 1 and summary["trips"][0].startswith("run_log")
    assert "tapering to the test's mean" in summary["trips"][0]
    # the taper brought the table back to the test's mean (0) before the disarm
    assert abs(summary["final_position_m"]) <= 0.1e-3
    last = proc.stderr.strip().splitlines()[-1]
    assert "could not be written" in last and "complete = False" in last
    return summary


@needs_mount
def test_a_disk_that_fills_mid_run_trips_the_run_and_keeps_what_was_written(tmp_path):
    proc = _on_small_disk(
        tmp_path,
        HALF_RUN_DISK,
        f"{_stsi_run('disk/run.h5')}; rc=$?; cp disk/run.h5 left.h5; exit $rc",
    )
    summary = _check_the_stop(proc, "No space left on device")
    _check_the_log_left_behind(tmp_path / "left.h5", summary)


def test_a_file_size_limit_mid_run_trips_the_run_and_keeps_what_was_written(tmp_path):
    # EFBIG from the kernel, no privilege needed (Python ignores SIGXFSZ)
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (HALF_RUN_LOG_BYTES, HALF_RUN_LOG_BYTES))

    out = tmp_path / "run.h5"
    proc = subprocess.run(
        [sys.executable, "-m", "stsi_hil.cli", "run", "nbut-sine-7hz", "--device", DEVICE]
        + ["--yes", "--no-console", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )
    summary = _check_the_stop(proc, "File too large")
    _check_the_log_left_behind(out, summary)


@needs_mount
def test_a_full_disk_is_refused_before_the_device_opens_and_leaves_no_file(tmp_path):
    fill = "dd if=/dev/zero of=disk/fill bs=4k 2>/dev/null; "
    proc = _on_small_disk(
        tmp_path, "512k", fill + f"{_stsi_run('disk/run.h5')}; rc=$?; ls disk; exit $rc"
    )
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "--out disk/run.h5" in lines[0] and "KiB free" in lines[0]
    assert proc.stdout.split() == ["fill"]  # no run log, not even an empty one


@needs_mount
def test_a_run_log_that_cannot_start_on_a_full_disk_is_removed(tmp_path):
    # the writer itself (below the command's free-space check): HDF5's first flush fails
    code = (
        "from stsi_hil.runlog import RunLogWriter, RunLogError\n"
        "import os\n"
        "try:\n"
        "    RunLogWriter('disk/run.h5')\n"
        "except RunLogError as err:\n"
        "    print(err)\n"
        "print(sorted(os.listdir('disk')))\n"
    )
    proc = _on_small_disk(
        tmp_path,
        "256k",
        f'dd if=/dev/zero of=disk/fill bs=4k 2>/dev/null; "$PY" -c {shlex.quote(code)}',
    )
    assert proc.returncode == 0, proc.stderr
    first, listing = proc.stdout.strip().splitlines()
    assert first.startswith("disk/run.h5: cannot create run log: No space left on device")
    assert listing == "['fill']"


@pytest.mark.parametrize("parent", ["missing/run.h5", "afile/run.h5"])
def test_out_under_a_missing_or_non_folder_parent_is_refused_before_the_device(tmp_path, parent):
    (tmp_path / "afile").write_text("not a folder")
    # a device that cannot open: the refusal must come first, naming --out
    device = ["--device", "serial:/dev/nonexistent-port", "--table", "nbut"]
    proc = run_cli(
        "run", "nbut-sine-7hz", *device, "--yes", "--no-console", "--out", parent, cwd=tmp_path
    )
    assert_one_line_error(proc, "--out", parent)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_the_writer_names_a_folder_it_cannot_make(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(
        RunLogError, match=r"afile/sub/run.h5: cannot make its folder .*afile/sub: Not a directory"
    ):
        RunLogWriter(tmp_path / "afile" / "sub" / "run.h5")


# ---------------------------------------------------------------- EIO, injected
# A real EIO needs a failing block device: a device-mapper ``error`` target (no
# device-mapper in this kernel: /dev/mapper/control is missing) or a loop device whose
# backing store fails (loop devices are a host-wide resource: not created by a test). The
# error is therefore injected where the kernel's would surface: h5py's own flush of the
# run log's datasets raises OSError(EIO) once the run has logged ``EIO_AFTER_ROWS`` rows.
EIO_AFTER_ROWS = 3000


@pytest.mark.parametrize("code", [errno.EIO, errno.ENOSPC])
def test_an_injected_write_error_mid_run_trips_the_run_and_keeps_what_was_written(
    tmp_path, monkeypatch, code
):
    class Rows(Listener):
        n = 0

        def on_cycle(self, row):
            Rows.n += 1

    orig = h5py.Dataset.flush

    def flush(ds):
        if Rows.n >= EIO_AFTER_ROWS:
            raise OSError(code, os.strerror(code))
        return orig(ds)

    monkeypatch.setattr(h5py.Dataset, "flush", flush)
    p = load_system("nbut", "nbut-sdof")
    tp = load_test_profile("nbut-sine-7hz")
    out = tmp_path / "run.h5"
    with open_device(DEVICE) as dev:
        c = Controller(dev, p, tp, run_path=out)
        c.extra_listeners.append(Rows())
        res = c.run()
    monkeypatch.undo()
    assert res.state == "TRIPPED" and res.trips[0].startswith("run_log"), res.trips
    assert os.strerror(code) in res.log_error, res.log_error
    assert "tapering to the test's mean" in res.trips[0]
    assert abs(res.final_position_m) <= 0.1e-3  # the taper reached the mean, the table rests
    # the file holds whole flushed chunks up to the failure: readable, complete = False,
    # 1 ms apart, no unwritten rows
    rec = read_run(out)
    assert not rec.complete and 0 < len(rec) == res.samples <= EIO_AFTER_ROWS + 200
    np.testing.assert_allclose(np.diff(rec.channels["time"]), 1e-3, atol=1e-9)
    _check_the_log_left_behind(out, {"samples": res.samples})


# ---------------------------------------------------------------- the writer process
# A real-time run writes its log from a writer process (RunLogProcess): the same kernel
# errors reach that process's HDF5 calls and come back through the shared status word.
# The run is the same lockstep one as above, its writer forced to the process.
_PROCESS_RUN = """
import json, sys
from drivers.registry import open_device
from stsi_hil.controller import Controller
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system
with open_device(sys.argv[2]) as dev:
    c = Controller(dev, load_system("nbut", "nbut-sdof"), load_test_profile("nbut-sine-7hz"),
                   run_path=sys.argv[1])
    c.log_writer = "process"
    res = c.run()
print(json.dumps({"state": res.state, "trips": res.trips, "log_error": res.log_error,
                  "samples": res.samples, "final_position_m": res.final_position_m}))
"""


def _check_the_process_stop(proc: subprocess.CompletedProcess, words: str) -> dict:
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "free()" not in proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["state"] == "TRIPPED"
    assert words in summary["log_error"], summary["log_error"]
    assert len(summary["trips"]) == 1 and summary["trips"][0].startswith("run_log")
    assert "tapering to the test's mean" in summary["trips"][0]
    assert abs(summary["final_position_m"]) <= 0.1e-3
    return summary


def test_a_file_size_limit_stops_the_writer_process_and_trips_the_run(tmp_path):
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (HALF_RUN_LOG_BYTES, HALF_RUN_LOG_BYTES))

    out = tmp_path / "run.h5"
    proc = subprocess.run(
        [sys.executable, "-c", _PROCESS_RUN, str(out), DEVICE],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,  # inherited by the writer process
    )
    summary = _check_the_process_stop(proc, "File too large")
    _check_the_log_left_behind(out, summary)


@needs_mount
def test_a_disk_that_fills_stops_the_writer_process_and_trips_the_run(tmp_path):
    code = shlex.quote(_PROCESS_RUN)
    proc = _on_small_disk(
        tmp_path,
        HALF_RUN_DISK,
        f'"$PY" -c {code} disk/run.h5 {shlex.quote(DEVICE)}; rc=$?; cp disk/run.h5 left.h5; '
        "exit $rc",
    )
    summary = _check_the_process_stop(proc, "No space left on device")
    _check_the_log_left_behind(tmp_path / "left.h5", summary)
