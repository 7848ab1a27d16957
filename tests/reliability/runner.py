"""Run the real ``stsi`` command line on one input and judge what it did.

Two ways to run it, both a separate process with its own exit status and its own stdout
and stderr file descriptors:

* :func:`run_subprocess`: ``python -m stsi_hil.cli ...``, a fresh interpreter;
* :func:`run_forked`: a child forked from this process after the command modules are
  imported, calling :func:`stsi_hil.cli.main` (the same code ``stsi`` runs, without the
  second of start-up per case; what the fuzzer uses to run many cases).

:func:`judge` holds the rules every bad input must meet (the project's brief): exit status
2, exactly one line on stderr naming the file and the key, line or flag, no traceback, no
hang, and no file created or changed in the case's folder.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Outcome", "tree_hashes", "run_subprocess", "run_forked", "judge", "preload"]


@dataclass
class Outcome:
    """What one run of the command line did."""

    argv: list[str]
    rc: int | None
    stdout: str
    stderr: str
    seconds: float
    timed_out: bool = False
    changed: list[str] = field(default_factory=list)

    @property
    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]

    def last_line(self) -> str:
        lines = self.error_lines
        return lines[-1][:300] if lines else ""


def tree_hashes(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under ``folder`` (relative path -> digest); folders as ``/``."""
    out: dict[str, str] = {}
    for root, dirs, files in os.walk(folder):
        for d in dirs:
            out[os.path.relpath(os.path.join(root, d), folder) + "/"] = "dir"
        for f in files:
            p = os.path.join(root, f)
            rel = os.path.relpath(p, folder)
            if os.path.islink(p) or not os.path.isfile(p):
                out[rel] = "special"
                continue
            h = hashlib.sha256()
            with open(p, "rb") as fh:
                for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                    h.update(block)
            out[rel] = h.hexdigest()
    return out


def changed_files(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """Paths created, removed or changed between two :func:`tree_hashes`."""
    keys = set(before) | set(after)
    return sorted(k for k in keys if before.get(k) != after.get(k))


def run_subprocess(
    argv: list[str], cwd: Path, timeout: float, watch: Path | None = None
) -> Outcome:
    """``python -m stsi_hil.cli ARGV`` in ``cwd``; ``watch`` (default ``cwd``) is hashed
    before and after."""
    watch = watch or cwd
    before = tree_hashes(watch)
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "stsi_hil.cli", *argv],
            cwd=cwd,
            capture_output=True,
            text=True,
            errors="replace",
            timeout=timeout,
            stdin=subprocess.DEVNULL,
        )
        out = Outcome(argv, proc.returncode, proc.stdout, proc.stderr, time.monotonic() - t0)
    except subprocess.TimeoutExpired as err:
        text = err.stderr.decode(errors="replace") if isinstance(err.stderr, bytes) else ""
        out = Outcome(argv, None, "", text or "", time.monotonic() - t0, timed_out=True)
    out.changed = changed_files(before, tree_hashes(watch))
    return out


_PRELOADED = False


def preload() -> None:
    """Import the CLI and every command module once, before forking children."""
    global _PRELOADED
    if _PRELOADED:
        return
    from stsi_hil.commands import COMMANDS

    importlib.import_module("stsi_hil.cli")
    for module, _ in COMMANDS.values():
        importlib.import_module(f"stsi_hil.commands.{module}")
    _PRELOADED = True


def _child(argv: list[str], cwd: Path, out_fd: int, err_fd: int) -> None:  # pragma: no cover
    """In the forked child: run the CLI's main with fresh stdio; never returns."""
    rc = 1
    try:
        os.chdir(cwd)
        os.dup2(out_fd, 1)
        os.dup2(err_fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115 - lives as long as the child
        sys.stdout = io.TextIOWrapper(open(1, "wb", closefd=False), write_through=True)  # noqa: SIM115
        sys.stderr = io.TextIOWrapper(open(2, "wb", closefd=False), write_through=True)  # noqa: SIM115
        signal.signal(signal.SIGINT, signal.default_int_handler)
        from stsi_hil.cli import main

        try:
            rc = int(main(list(argv)) or 0)
        except SystemExit as e:  # argparse's exits
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:  # what the interpreter would print and exit 1 with
            traceback.print_exc()
            rc = 1
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(rc)


def run_forked(argv: list[str], cwd: Path, timeout: float, watch: Path | None = None) -> Outcome:
    """:func:`stsi_hil.cli.main` in a child forked from this process (see module doc)."""
    preload()
    watch = watch or cwd
    before = tree_hashes(watch)
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        sys.stdout.flush()
        sys.stderr.flush()
        t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child
            _child(argv, cwd, fo.fileno(), fe.fileno())
        timed_out = False
        status = None
        while True:
            done, st = os.waitpid(pid, os.WNOHANG)
            if done:
                status = st
                break
            if time.monotonic() - t0 > timeout:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                timed_out = True
                break
            time.sleep(0.005)
        seconds = time.monotonic() - t0
        fo.seek(0)
        fe.seek(0)
        stdout = fo.read().decode(errors="replace")
        stderr = fe.read().decode(errors="replace")
    rc = None if status is None else os.waitstatus_to_exitcode(status)
    out = Outcome(argv, rc, stdout, stderr, seconds, timed_out=timed_out)
    out.changed = changed_files(before, tree_hashes(watch))
    return out


def judge(
    out: Outcome,
    *,
    needles: tuple[str, ...] = (),
    must_refuse: bool = True,
    accept: tuple[int, ...] = (0,),
) -> str | None:
    """None if the run held the rules, else why it did not (one short phrase).

    Parameters
    ----------
    needles : tuple of str
        Text the one error line must hold (the file's name, the key, the flag).
    must_refuse : bool
        The input is bad: only a one-line refusal (exit 2) holds. Otherwise an accepting
        exit status of ``accept`` holds too.
    """
    if out.timed_out:
        return f"hang (killed after {out.seconds:.0f} s)"
    if "Traceback (most recent call last)" in out.stderr:
        return "traceback: " + out.last_line()
    if out.rc is None or out.rc < 0:
        return f"crash (rc {out.rc})"
    if out.rc == 2:
        lines = out.error_lines
        if len(lines) != 1:
            return f"{len(lines)} lines on stderr: " + " | ".join(lines[-3:])[:300]
        missing = [n for n in needles if n not in lines[0]]
        if missing:
            return f"message does not name {missing}: {lines[0][:300]}"
        if out.changed:
            return f"refused but files changed: {out.changed[:5]}"
        return None
    if not must_refuse and out.rc in accept:
        return None
    if out.rc in accept:
        return "accepted a bad input: " + (out.last_line() or out.stdout[-200:].strip())
    return f"exit status {out.rc}: " + out.last_line()
