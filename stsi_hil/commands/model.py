"""``stsi model``: the analytical model's FRF, indicators and parametric studies."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stsi_hil import model
from stsi_hil.commands import (
    add_band,
    add_command,
    add_subcommand,
    add_table_arguments,
    print_json,
    show,
)
from stsi_hil.commands._args import alias, integer, output_file, output_folder
from stsi_hil.commands._output import progress, wrote
from stsi_hil.errors import ProfileError
from stsi_hil.indicators import model_indicators
from stsi_hil.plots import MARK_FIELDS, bode, indicator_marks, quantity_label
from stsi_physics.profiles import load_system


def register(sub) -> None:
    p = add_command(sub, "model")
    msub = p.add_subparsers(dest="model_command", metavar="SUBCOMMAND", parser_class=type(p))
    msub.required = True

    f = add_subcommand(msub, "frf", "closed-loop FRF reference -> response, with indicators")
    add_table_arguments(f)
    response = f.add_argument(
        "--response",
        default="table_displacement",
        metavar="QUANTITY",
        help="the FRF's response: table_displacement (default), table_acceleration, "
        "specimen_relative, valve_command, spool, load_pressure",
    )
    alias(f, response, "--output")
    add_band(f, "lowest frequency (Hz; default 0.1)", "highest frequency (Hz; default 50)")
    f.set_defaults(f_min=0.1, f_max=50.0)
    f.add_argument(
        "--points", type=integer(), default=2000, help="number of log-spaced lines (2000)"
    )
    f.add_argument("--json", action="store_true", help="print a JSON object")
    f.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        metavar="FILE",
        help="write a Bode diagram (PNG/SVG/PDF)",
    )
    f.add_argument(
        "--csv",
        type=output_file(),
        metavar="FILE",
        help="write the FRF table: 'frequency [Hz], magnitude [UNIT], phase [deg]'",
    )
    f.set_defaults(func=cmd_frf)

    s = add_subcommand(msub, "sweep", "the thesis' parametric studies (Figs 4.4-4.9, 5.15-5.30)")
    s.add_argument(
        "--study",
        action="append",
        default=[],
        help="study name (repeatable; default: all). 'list' prints the names",
    )
    out = s.add_argument(
        "--out-dir",
        type=output_folder,
        default=Path("out/sweeps"),
        metavar="DIR",
        help="folder for the studies' plots and CSV tables (default out/sweeps)",
    )
    alias(s, out, "--out")
    s.add_argument("--points", type=integer(), default=60, help="values in each ratio sweep (60)")
    s.add_argument("--json", action="store_true", help="print the files written as JSON")
    s.set_defaults(func=cmd_sweep)


def _frequencies(args) -> np.ndarray:
    lo, hi = args.f_min, args.f_max
    if not (0 < lo < hi) or not np.isfinite(hi):
        raise ProfileError(
            f"--f-min/--f-max: need 0 < f-min < f-max (--fmin/--fmax), got {lo:g}, {hi:g} Hz"
        )
    if not 3 <= args.points <= 200_000:
        raise ProfileError(f"--points: need 3..200000 lines, got {args.points}")
    return np.geomspace(lo, hi, args.points)


def cmd_frf(args) -> int:
    p = load_system(args.table, args.specimen, args.overrides)
    f = _frequencies(args)
    response = args.response
    if response not in model.OUTPUTS:
        raise ProfileError(
            f"--response (--output): unknown response {response!r} "
            f"(choose from {', '.join(model.OUTPUTS)})"
        )
    disp = model.frf(p, f)
    H = disp if response == "table_displacement" else model.frf(p, f, response)
    ind = model_indicators(p, f, disp.response)
    if args.csv:
        # local: the FRF table module pulls in scipy.signal and h5py (≈ 1.5 s of start-up
        # measured with -X importtime), which `stsi model frf` without --csv never needs
        from stsi_hil.datafiles.frftable import write_frf_csv

        write_frf_csv(args.csv, H, output=response, meta=_csv_meta(p), polar=True)
    if args.plot:
        marks = indicator_marks(ind, list(MARK_FIELDS))
        quantity = quantity_label(response)
        bode(
            [(quantity, f, H.response)],
            args.plot,
            title=f"{system_title(p)}: model {quantity}",
            marks=marks if response == "table_displacement" else None,
            quantity=quantity.split(" (")[0],
        )
    wrote(args.csv, args.plot)
    summary = {
        "table": p.table_name,
        "specimen": p.specimen_name,
        "output": response,
        "overrides": args.overrides,
        "indicators": ind.as_dict(),
        "files": {k: str(v) for k, v in (("plot", args.plot), ("csv", args.csv)) if v},
    }
    show(summary, args.json, print_indicators)
    return 0


def _csv_meta(p) -> dict[str, str]:
    """The ``# key: value`` lines of a model FRF table: which system it is of."""
    meta = {"source": "stsi model frf", "table": p.table_name}
    if p.specimen_name not in (None, "", "bare", "none"):
        meta["specimen"] = p.specimen_name
    if p.loop_rate > 0:
        meta["loop_rate"] = f"{float(p.loop_rate)!r} Hz"
    return meta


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
    with progress(args, "parametric studies", total=len(names)) as bar:
        for n in names:
            bar.say(f"study {n}")
            written[n] = {
                k: str(v)
                for k, v in run_study(STUDIES[n], args.out_dir, n_sweep=args.points).items()
            }
            bar.advance()
            wrote(*written[n].values())
            if not args.json:
                print(f"{n}: {', '.join(written[n].values())}")
    if args.json:
        print_json(written)
    return 0
