"""``stsi run``: execute a test profile on a device, with the operator console or unattended."""

from __future__ import annotations

import sys

from drivers.registry import open_device
from stsi_hil.commands import add_command, add_device_arguments, print_json
from stsi_hil.commands._args import integer, output_file, reference
from stsi_hil.console import run_with_console
from stsi_hil.controller import Controller, abort_on_signals, system_for_device
from stsi_hil.errors import ProfileError
from stsi_hil.runlog import default_run_path
from stsi_hil.testprofile import load_test_profile


def register(sub) -> None:
    p = add_command(sub, "run")
    p.add_argument(
        "profile", type=reference, help="test profile name (profiles/tests) or .toml path"
    )
    add_device_arguments(p)
    p.add_argument(
        "--out", type=output_file(), help="run log file (default runs/<profile>-<time>.h5)"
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
    p.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    tp = load_test_profile(args.profile)
    p = system_for_device(args.device, args.table, args.specimen, args.overrides)
    out = args.out or default_run_path("runs", tp.name)
    if out.exists():
        raise ProfileError(f"--out {out}: file exists; not overwriting a run log")
    interactive = not args.no_console and sys.stdin.isatty() and sys.stdout.isatty()
    if not interactive and not args.yes:
        raise ProfileError(
            "unattended run (no console or no terminal) needs --yes to arm and start"
        )
    # pre-flight happens in Controller() before the device is armed; open the device after
    # the profile and table are known to be good
    with open_device(args.device) as dev:
        c = Controller(
            dev,
            p,
            tp,
            run_path=out,
            realtime=True if args.realtime else None,
            rt_priority=args.rt_priority,
            device_url=args.device,
        )
        if interactive:
            summary = run_with_console(c)
        else:
            with abort_on_signals(c):
                summary = c.run().as_dict()
    if c.arm_refused is not None:
        # another controller owns the device: nothing ran; one line, no empty run log
        out.unlink(missing_ok=True)
        raise c.arm_refused
    if args.json:
        print_json(summary)
    else:
        trips = "; ".join(summary["trips"] + summary.get("errors", [])) or "none"
        print(
            f"{summary['state']}: {summary['samples']} cycles logged to {summary['run_file']}; trips: {trips}"
        )
    return 0 if summary["state"] == "COMPLETE" else 1
