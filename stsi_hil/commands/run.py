"""``stsi run``: execute a test profile on a device, with the operator console or unattended."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from drivers.registry import open_device
from stsi_hil.commands import add_command, add_test_arguments, print_json
from stsi_hil.commands._args import integer, output_file, quantity
from stsi_hil.commands._output import progress, wrote
from stsi_hil.console import run_with_console
from stsi_hil.controller import Controller, abort_on_signals, system_for_device
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.run.engine import NAMED_POSITIONS, resolve_position
from stsi_hil.runlog import default_run_path, read_run
from stsi_hil.safety import Limits
from stsi_hil.signals import parse_quantity
from stsi_hil.testprofile import load_test_profile

#: exit status when the run log could not be written (0 complete, 1 stopped early, 2 bad
#: input): the run was tripped and the JSON summary went to stderr
EXIT_LOG_FAILED = 3
#: free bytes a run log needs to start (its header and first chunks)
MIN_FREE_BYTES = 256 * 1024


def register(sub) -> None:
    p = add_command(sub, "run")
    add_test_arguments(p)
    p.add_argument(
        "--out",
        type=output_file(),
        metavar="FILE",
        help="write the run log to FILE (default runs/<profile>-<time>.h5)",
    )
    p.add_argument("--yes", action="store_true", help="arm and start without asking")
    p.add_argument("--no-console", action="store_true", help="no live console (unattended)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the loop in real time (default: lockstep devices run as fast as they answer)",
    )
    p.add_argument(
        "--rt-priority",
        type=integer(1, 99),
        help="ask for SCHED_FIFO at this priority, 1-99 (real time)",
    )
    p.add_argument(
        "--level",
        type=quantity("dimensionless", "%"),
        metavar="LEVEL",
        help="start at this level of the test (%%; within its [level] range and the "
        "limits), e.g. 50 or 50%%",
    )
    p.add_argument(
        "--start-at",
        metavar="POSITION",
        help="before the start, move to zero or a length (e.g. 10mm) at the table's return "
        "speed, so that the test runs about it (default: about where the table stands)",
    )
    p.add_argument(
        "--return-to",
        metavar="POSITION",
        help=f"unattended: after the run, move to {' or '.join(NAMED_POSITIONS)} or a length "
        "(e.g. -20mm) at the table's return speed, then disarm",
    )
    p.set_defaults(func=cmd_run)


def _position(text: str | None):
    """``--return-to``: a named position, or a length with its unit (SI m)."""
    if text is None or text in NAMED_POSITIONS:
        return text
    return parse_quantity(
        text, "length", where=f"--return-to (one of {', '.join(NAMED_POSITIONS)} or a length): "
    )[0]


def cmd_run(args) -> int:
    tp = load_test_profile(args.profile)
    p = system_for_device(args.device, args.table, args.specimen, args.overrides)
    out = args.out or default_run_path("runs", tp.name)
    if out.exists():
        raise ProfileError(f"--out {out}: file exists; not overwriting a run log")
    _check_out_folder(out, explicit=args.out is not None)
    interactive = not args.no_console and sys.stdin.isatty() and sys.stdout.isatty()
    if not interactive and not args.yes:
        raise ProfileError(
            "unattended run (no console or no terminal) needs --yes to arm and start"
        )
    level = None if args.level is None else args.level / 100.0
    if level is not None:
        lo, hi = tp.level["min"], tp.level["max"]
        if not lo <= args.level <= hi:
            raise ProfileError(
                f"--level {args.level:g} %: outside {tp.path}'s [level] range {lo:g} … {hi:g} %"
            )
    stroke = Limits.for_table(p, **tp.limits).stroke
    target = _position(args.return_to)
    if target is not None and target != "start":
        resolve_position(target, stroke)
    start_at = _position(args.start_at)
    if start_at is not None:
        resolve_position(start_at, stroke)
    # the profile, table, level and target are checked (and pre-flight happens in
    # Controller() before the device is armed): only then is the device opened
    with open_device(args.device) as dev:
        c = Controller(
            dev,
            p,
            tp,
            run_path=out,
            realtime=True if args.realtime else None,
            rt_priority=args.rt_priority,
            device_url=args.device,
            level=level,
            start_at=start_at,
            return_to=target,
        )
        if interactive:
            summary = run_with_console(c)
        else:
            with abort_on_signals(c), progress(args, f"running {tp.name}", poll=_poll(c)):
                summary = c.run().as_dict()
    if c.arm_refused is not None:
        # another controller owns the device: nothing ran; one line, no empty run log
        out.unlink(missing_ok=True)
        raise c.arm_refused
    if summary.get("log_error"):
        # the run log is short of the run: the summary must survive somewhere else
        print(json.dumps(summary, indent=1, default=str), file=sys.stderr)
        print(
            f"{summary['state']}: the run log {summary['run_file']} could not be written "
            f"({summary['log_error']}); it keeps the first {summary['samples']} cycles and "
            "complete = False. The run was stopped; this summary is the rest of its record.",
            file=sys.stderr,
        )
        return EXIT_LOG_FAILED
    wrote(summary["run_file"])
    if args.json:
        print_json(summary)
    else:
        rec = read_run(summary["run_file"])
        trips = "; ".join(summary["trips"] + summary.get("errors", [])) or "none"
        x = summary.get("final_position_m")
        where = "" if x is None else f"; the table stands at {x * 1e3:.2f} mm"
        print(
            f"{summary['state']}: {summary['samples']} cycles logged to {summary['run_file']} "
            f"({_running(rec)} running){where}; trips: {trips}"
        )
    return 0 if summary["state"] == "COMPLETE" else 1


def _poll(c):
    """How far the run is, read from the controller's status (the loop thread only
    counts; the progress thread reads)."""

    def poll(bar) -> None:
        st = c.status
        bar.update(completed=min(st.cycle, st.total_cycles), total=max(st.total_cycles, 1))

    return poll


def _check_out_folder(out: Path, *, explicit: bool) -> None:
    """Refuse, before the device is opened, a run log that cannot be created: a folder
    that is missing (``--out``) or not a folder, or a disk without room for a start."""
    folder = out.parent
    where = f"--out {out}" if explicit else f"run log {out}"
    if folder.exists() and not folder.is_dir():
        raise ProfileError(f"{where}: {folder} is not a folder")
    if not folder.exists():
        if explicit:
            raise ProfileError(f"{where}: the folder {folder} does not exist; create it first")
        ancestor = next((a for a in folder.parents if a.exists()), Path("."))
        if not ancestor.is_dir():
            raise ProfileError(f"{where}: {ancestor} is not a folder")
        folder = ancestor
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    if free < MIN_FREE_BYTES:
        raise ProfileError(
            f"{where}: {free / 1024:.0f} KiB free on the disk of {folder}; a run log needs "
            f"at least {MIN_FREE_BYTES // 1024} KiB to start. Free disk space or choose "
            "another --out"
        )


def _running(rec) -> str:
    try:
        sl = rec.running()
    except InputDataError:
        return "none"
    return f"{(sl.stop - sl.start) / rec.fs:.2f} s"
