"""``stsi model``: the analytical model's FRF, indicators and parametric studies."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from stsi_hil import model
from stsi_hil.commands import (
    add_command,
    add_profiles_option,
    add_table_arguments,
    print_json,
    show,
)
from stsi_hil.commands._args import output_file, output_folder
from stsi_hil.errors import ProfileError
from stsi_hil.indicators import model_indicators
from stsi_hil.io import atomic_write
from stsi_hil.plots import MARK_FIELDS, bode, indicator_marks, quantity_label
from stsi_physics.profiles import load_system


def register(sub) -> None:
    p = add_command(sub, "model")
    msub = p.add_subparsers(dest="model_command", metavar="SUBCOMMAND", parser_class=type(p))
    msub.required = True

    f = msub.add_parser("frf", help="closed-loop FRF reference -> output, with indicators")
    add_table_arguments(f)
    add_profiles_option(f)
    f.add_argument(
        "--output",
        default="table_displacement",
        help="table_displacement (default), table_acceleration, specimen_relative, "
        "valve_command, spool, load_pressure",
    )
    f.add_argument("--fmin", type=float, default=0.1, help="lowest frequency (Hz)")
    f.add_argument("--fmax", type=float, default=50.0, help="highest frequency (Hz)")
    f.add_argument("--points", type=int, default=2000, help="number of log-spaced lines")
    f.add_argument("--json", action="store_true", help="print a JSON object")
    f.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        help="write a Bode diagram (PNG/SVG/PDF)",
    )
    f.add_argument("--csv", type=output_file(), help="write frequency_hz,magnitude,phase_deg rows")
    f.set_defaults(func=cmd_frf)

    s = msub.add_parser("sweep", help="the thesis' parametric studies (Figs 4.4-4.9, 5.15-5.30)")
    s.add_argument(
        "--study",
        action="append",
        default=[],
        help="study name (repeatable; default: all). 'list' prints the names",
    )
    s.add_argument("--out", type=output_folder, default=Path("out/sweeps"), help="output folder")
    s.add_argument("--points", type=int, default=60, help="values in each ratio sweep")
    s.add_argument("--json", action="store_true", help="print the files written as JSON")
    add_profiles_option(s)
    s.set_defaults(func=cmd_sweep)


def _frequencies(args) -> np.ndarray:
    if not (0 < args.fmin < args.fmax) or not np.isfinite(args.fmax):
        raise ProfileError(f"--fmin/--fmax: need 0 < fmin < fmax, got {args.fmin}, {args.fmax}")
    if not 3 <= args.points <= 200_000:
        raise ProfileError(f"--points: need 3..200000 lines, got {args.points}")
    return np.geomspace(args.fmin, args.fmax, args.points)


def cmd_frf(args) -> int:
    p = load_system(args.table, args.specimen, args.overrides)
    f = _frequencies(args)
    if args.output not in model.OUTPUTS:
        raise ProfileError(
            f"--output: unknown output {args.output!r} (choose from {', '.join(model.OUTPUTS)})"
        )
    disp = model.frf(p, f)
    H = disp if args.output == "table_displacement" else model.frf(p, f, args.output)
    ind = model_indicators(p, f, disp.response)
    if args.csv:
        with atomic_write(args.csv, newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frequency_hz", "magnitude", "phase_deg"])
            for fi, m, ph in zip(f, H.magnitude, H.phase_deg):
                w.writerow([f"{fi:.10g}", f"{m:.10g}", f"{ph:.6f}"])
    if args.plot:
        marks = indicator_marks(ind, list(MARK_FIELDS))
        quantity = quantity_label(args.output)
        bode(
            [(quantity, f, H.response)],
            args.plot,
            title=f"{system_title(p)}: model {quantity}",
            marks=marks if args.output == "table_displacement" else None,
            quantity=quantity.split(" (")[0],
        )
    summary = {
        "table": p.table_name,
        "specimen": p.specimen_name,
        "output": args.output,
        "overrides": args.overrides,
        "indicators": ind.as_dict(),
        "files": {k: str(v) for k, v in (("plot", args.plot), ("csv", args.csv)) if v},
    }
    show(summary, args.json, print_indicators)
    return 0


def system_title(p) -> str:
    """``NBUT + nbut-sdof`` or ``nbut bare table``: what a figure shows, in words."""
    if p.specimen_name in (None, "", "bare", "none"):
        return f"{p.table_name}, bare table"
    return f"{p.table_name} + {p.specimen_name}"


def print_indicators(summary: dict) -> None:
    # rich only for the table printed to a terminal: importing it is about 0.1 s of the
    # ~0.2 s CPU 'stsi model frf --json' takes (-X importtime, bench_model startup)
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{summary['table']} + {summary['specimen']}: closed-loop indicators")
    t.add_column("indicator")
    t.add_column("value", justify="right")
    units = {"hz": "Hz", "db": "dB", "deg": "°"}
    for k, v in summary["indicators"].items():
        unit = units.get(k.rsplit("_", 1)[-1], "")
        t.add_row(
            k, "—" if v is None else (str(v) if isinstance(v, bool) else f"{v:.4g} {unit}".strip())
        )
    c = Console()
    c.print(t)
    for k, v in summary["files"].items():
        c.print(f"{k}: {v}")


def cmd_sweep(args) -> int:
    # the studies (and what they import) only for 'stsi model sweep', not every model command
    from stsi_hil.studies import STUDIES, run_study

    if args.study == ["list"]:
        for name, st in STUDIES.items():
            print(f"{name:18s} {st.figures:24s} {st.table} + {st.specimen}, varies {st.quantity}")
        return 0
    names = args.study or list(STUDIES)
    unknown = [n for n in names if n not in STUDIES]
    if unknown:
        raise ProfileError(f"--study: unknown study {unknown[0]!r} (known: {', '.join(STUDIES)})")
    if not 3 <= args.points <= 5000:
        raise ProfileError(f"--points: need 3..5000, got {args.points}")
    written = {}
    for n in names:
        written[n] = {
            k: str(v) for k, v in run_study(STUDIES[n], args.out, n_sweep=args.points).items()
        }
        if not args.json:
            print(f"{n}: {', '.join(written[n].values())}")
    if args.json:
        print_json(written)
    return 0
