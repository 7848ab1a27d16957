"""``stsi calibrate``: fit the model to measured data, find the residual, name the missing effect."""

from __future__ import annotations

import math

from rich.console import Console
from rich.table import Table

from stsi_hil.calibration import calibrate, prepare_runs
from stsi_hil.calibration.report import overview_plot, write_report
from stsi_hil.commands import add_choice, add_command, add_folder, add_table_arguments, show
from stsi_hil.commands._args import input_file, integer, number, output_file, positive_number
from stsi_hil.datafiles import read_data
from stsi_hil.errors import ProfileError
from stsi_hil.io import json_default


def register(sub) -> None:
    p = add_command(
        sub,
        "calibrate",
        "Calibrate the table model on measured time histories, FRF tables (CSV, "
        "UFF58) or run logs; report the residual against the noise floor and the missing "
        "effect, if the data show one (docs/calibration.md).",
    )
    p.add_argument("data", nargs="+", type=input_file, metavar="DATA", help="measured data files")
    add_table_arguments(
        p,
        table_required=False,
        table_help="table profile (wins over the files' '# table:' lines)",
        specimen_help="specimen profile (wins over the files' metadata)",
        set_help="override a nominal parameter, in the profile's unit (repeatable)",
    )
    p.add_argument(
        "--free",
        action="append",
        default=None,
        metavar="NAMES",
        help="free symbols, comma separated, optional bounds NAME=LO:HI as factors of the "
        "nominal value (default Ka,Cl,Gp,Td,Ct; Gp stands for the loop gain CF*Gp)",
    )
    p.add_argument(
        "--candidates", help="effects to try, comma separated (default: the whole library)"
    )
    p.add_argument(
        "--max-effects",
        type=integer(0, 5),
        default=1,
        help="name at most this many effects (iterating; 0-5)",
    )
    add_choice(p, "--fit", ("frf", "time"), "fit the measured FRF (default) or the time histories")
    add_choice(
        p,
        "--weighting",
        ("complex", "log"),
        "FRF residual: complex (default) or log-magnitude and phase",
    )
    p.add_argument(
        "--resolution", type=positive_number(), help="FRF line spacing from time histories (Hz)"
    )
    p.add_argument("--fmin", type=positive_number(), help="lowest frequency fitted (Hz)")
    p.add_argument("--fmax", type=positive_number(), help="highest frequency fitted (Hz)")
    p.add_argument("--no-spool", action="store_true", help="do not fit a logged spool position")
    p.add_argument(
        "--alpha",
        type=number(above=0, below=0.5),
        default=1e-3,
        help="significance level (default 0.001)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        help="write an overview figure (Bode, residual, time overlay)",
    )
    add_folder(p, "--report", "write report.md, calibration.json, residual.csv and plots")
    p.set_defaults(func=cmd_calibrate)


def _check(args) -> None:
    for name in ("resolution", "fmin", "fmax"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ProfileError(f"--{name}: must be a positive number, got {v}")
    if args.fmin and args.fmax and args.fmin >= args.fmax:
        raise ProfileError(f"--fmin/--fmax: need fmin < fmax, got {args.fmin}, {args.fmax}")
    if not 0 < args.alpha < 0.5:
        raise ProfileError(f"--alpha: must be in (0, 0.5), got {args.alpha}")
    if not 0 <= args.max_effects <= 5:
        raise ProfileError(f"--max-effects: must be 0..5, got {args.max_effects}")


def cmd_calibrate(args) -> int:
    _check(args)
    items = []
    for path in args.data:
        items.extend(read_data(path))
    runs = prepare_runs(
        items,
        table=args.table,
        specimen=args.specimen,
        overrides=args.overrides,
        resolution=args.resolution,
        fmin=args.fmin,
        fmax=args.fmax,
        spool=not args.no_spool,
    )
    cands = None
    if args.candidates:
        cands = [c.strip() for c in args.candidates.split(",") if c.strip()]
    cal = calibrate(
        runs,
        free=args.free,
        candidates=cands,
        max_effects=args.max_effects,
        alpha=args.alpha,
        domain=args.fit,
        weighting=args.weighting,
    )
    files = {}
    if args.plot:
        files["plot"] = str(overview_plot(cal, args.plot))
    if args.report:
        files.update(write_report(cal, args.report))
    d = cal.as_dict()
    d["files"] = files
    show(d, args.json, _print, default=json_default)
    return 0


def _print(d: dict) -> None:
    c = Console()
    eff = d["effect"] or "none found"
    c.print(
        f"[bold]missing effect:[/bold] {eff}"
        + (f" (nearly as good: {', '.join(d['ambiguous_with'])})" if d["ambiguous_with"] else "")
    )
    c.print(
        f"FRF error {d['error_profile']:.4g} (profile) → {d['error_before']:.4g} (calibrated) → "
        f"{d['error_after']:.4g} (with effect); noise floor {d['noise_floor']:.4g}"
    )
    if d["nrmse_time_before"] is not None:
        c.print(
            f"time NRMSE {d['nrmse_time_before']:.4g} → {d['nrmse_time_after']:.4g}; "
            f"noise floor {d['noise_floor_time']:.4g}"
        )
    tb, ta = d["test_before"], d["test_after"]
    c.print(
        f"χ² test: before {tb['statistic']:.3g}/dof (p = {tb['p_value']:.2g}), after "
        f"{ta['statistic']:.3g}/dof (p = {ta['p_value']:.2g}), α = {tb['alpha']:g}"
    )
    t = Table(title="parameters")
    for col in ("symbol", "value", "± 1σ", "nominal", "unit", "notes"):
        t.add_column(col)
    for name, e in {**d["parameters"], **d["effect_parameters"]}.items():
        t.add_row(
            name,
            f"{e['value']:.5g}",
            "—" if e["std"] is None else f"{e['std']:.2g}",
            "—" if e["nominal"] is None else f"{e['nominal']:.5g}",
            e["unit"],
            "; ".join(e["flags"]),
        )
    c.print(t)
    t = Table(title="candidates")
    for col in ("effect", "status", "FRF error", "ΔBIC", "reason"):
        t.add_column(col)
    for cand in d["candidates"]:
        t.add_row(
            cand["name"],
            cand["status"],
            "—" if cand["error"] is None else f"{cand['error']:.4g}",
            "—" if cand["delta_bic"] is None else f"{cand['delta_bic']:+.1f}",
            cand["reason"],
        )
    c.print(t)
    for k, v in d.get("files", {}).items():
        c.print(f"{k}: {v}")
