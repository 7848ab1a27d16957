"""``stsi import``: a bus capture of a run (python-can's logger: ASC, BLF, candump log, …)
turned into a run log that ``stsi frf`` and ``stsi calibrate`` analyse::

    python -m can.logger -i socketcan -c can0 -f run.blf          # while the run runs
    stsi import run.blf --test nbut-random-frf --table nbut --specimen nbut-sdof
    stsi import valves.asc --device 'canopen:pcan:PCAN_USBBUS1?node=32,33&eds=valve.eds' \\
        --test nbut-random-frf --table nbut
    stsi frf run.h5

The bus does not carry the reference, the table or the gains: ``--test`` rebuilds the
reference (and checks every command against it); ``--table``/``--specimen``/``--set`` give
the rest. docs/data-formats.md, "Bus captures", says what comes from where.
"""

from __future__ import annotations

from stsi_hil.capture import bus_setup, import_capture, read_capture
from stsi_hil.commands import add_command, add_device, add_table_arguments, show
from stsi_hil.commands._args import input_file, output_file, positive_integer
from stsi_hil.commands._output import progress, wrote
from stsi_hil.errors import ProfileError
from stsi_hil.runlog import free_run_path
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system


def register(sub) -> None:
    p = add_command(
        sub,
        "import",
        "Turn a bus capture of a run (recorded with python-can's logger: Vector ASC or BLF, "
        "candump .log, PCAN .trc, python-can .csv) into a run log: the own protocol's "
        "feedback and commands, or a CANopen valve's SYNC/TPDO/RPDO traffic, with the "
        "reference rebuilt from the test profile.",
    )
    p.add_argument("capture", type=input_file, help="the capture file")
    p.add_argument(
        "--test",
        metavar="PROFILE",
        help="the test profile that ran: rebuilds the reference (the bus does not carry "
        "it) and checks every command against it; without it, a proportional loop's "
        "reference is recovered from the commands",
    )
    add_device(
        p,
        required=False,
        help_text="what was on the bus, as the run's device URL: can:… or serial:… with "
        "?node=N (own protocol), canopen:…?node=N[,M]&eds=PATH[&split=…] (CANopen valves), "
        "sim:… / sim-canopen:…; default: the own-protocol node whose feedback the capture "
        "holds",
    )
    add_table_arguments(
        p,
        table_required=False,
        table_help="table profile: gains, valve scaling, limits (default: a sim URL's)",
        specimen_help="specimen profile (default: a sim URL's, else bare)",
    )
    p.add_argument(
        "--run",
        type=positive_integer(),
        help="which armed run, when the capture holds several (1 = first)",
    )
    p.add_argument(
        "--out",
        type=output_file(),
        metavar="FILE",
        help="write the run log to FILE (default: CAPTURE.h5 next to the capture, or CAPTURE-1.h5 …); "
        "never overwritten",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_import)


def cmd_import(args) -> int:
    cap = read_capture(args.capture)
    setup = bus_setup(args.device, cap)
    table = args.table or setup.table
    if not table:
        raise ProfileError(
            "--table is required: the bus does not carry the table's gains and valve scaling"
        )
    if args.table and setup.table and args.table != setup.table:
        raise ProfileError(f"--table {args.table!r} differs from the device URL's {setup.table!r}")
    profile = load_test_profile(args.test) if args.test else None
    params = load_system(table, args.specimen or setup.specimen, args.overrides)
    if args.out is not None and args.out.exists():
        raise ProfileError(f"--out {args.out}: file exists; not overwriting a run log")
    out = args.out or free_run_path(cap.path.parent, cap.path.stem)
    with progress(args, f"importing {cap.path.name}"):
        summary = import_capture(cap, out, params, profile, setup, run=args.run)
    wrote(summary.get("run_log", out))
    show(summary, args.json, _print)
    return 0


def _print(s: dict) -> None:
    print(
        f"imported {s['cycles']} cycles of {s['protocol']} at {s['loop_rate_hz']:g} Hz "
        f"({s['running']} running from row {s['start_row']}, {s['final_state']}) from "
        f"{s['capture']} ({s['format']}, {s['frames']} frames) to {s['run_log']}"
    )
    print(f"reference: {s['reference']}")
