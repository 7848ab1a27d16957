"""``stsi calibrate``: fit the model to measured data, find the residual, name the missing effect."""

from __future__ import annotations

import json
import math
import shlex

from rich.console import Console
from rich.table import Table

from stsi_hil.calibration import calibrate, prepare_runs
from stsi_hil.calibration.batch import calibrate_files, group_files, run_map
from stsi_hil.calibration.report import overview_plot, write_report
from stsi_hil.commands import (
    add_band,
    add_choice,
    add_command,
    add_folder,
    add_table_arguments,
    show,
)
from stsi_hil.commands._args import alias, frequency, input_file, integer, number, output_file
from stsi_hil.commands._output import progress, wrote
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
    p.add_argument("data", nargs="*", type=input_file, metavar="DATA", help="measured data files")
    add_folder(
        p,
        "--batch",
        "calibrate every test in this folder (files NAME-L1, NAME-L2… are levels of one "
        "test) on dask.distributed; one result per test",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="with --batch: a running dask scheduler (default: a local cluster on 127.0.0.1)",
    )
    p.add_argument(
        "--workers",
        type=integer(1, 64),
        default=1,
        help="with --batch: local worker processes (default 1)",
    )
    add_table_arguments(
        p,
        table_required=False,
        table_help="table profile (wins over the files' '# table:' lines)",
        specimen_help="specimen profile (wins over the files' metadata)",
        set_help="override a nominal parameter: a value with a unit (Ka=1.2e-12m^5/N, as "
        "this command prints them) or a bare number in the profile's unit (repeatable)",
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
        "--candidates",
        help="effects to try, separated by ';' or ',' (default: the whole library); "
        "NAME:PARAM=LO:HI holds a parameter in a range (SI), e.g. specimen_mode:mode_hz=10:30",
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
        "--resolution",
        type=frequency(above=0),
        help="FRF frequency resolution (line spacing) from time histories (Hz), e.g. 0.25Hz",
    )
    add_band(p, "lowest frequency fitted (Hz), e.g. 0.5Hz", "highest frequency fitted (Hz)")
    p.add_argument("--no-spool", action="store_true", help="do not fit a logged spool position")
    level = p.add_argument(
        "--significance",
        dest="alpha",
        type=number(above=0, below=0.5),
        default=1e-3,
        help="significance level α of the χ² tests (default 0.001)",
    )
    alias(p, level, "--alpha")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        metavar="FILE",
        help="write an overview figure (Bode, residual, time overlay)",
    )
    add_folder(p, "--report", "write report.md, calibration.json, residual.csv and plots")
    p.set_defaults(func=cmd_calibrate)


def _candidates(text: str | None) -> list[str] | None:
    """``a,b`` or ``a:x=1:2,y=3:4;b``: names split at ';', or at ',' before a name."""
    if not text:
        return None
    out: list[str] = []
    for chunk in text.split(";"):
        for part in (t.strip() for t in chunk.split(",")):
            if not part:
                continue
            if out and "=" in part and ":" not in part.split("=", 1)[0]:
                out[-1] += "," + part  # another PARAM=LO:HI of the same candidate
            else:
                out.append(part)
    return out


def _check(args) -> None:
    if args.batch is None and not args.data:
        raise ProfileError("calibrate: give data files, or --batch DIR")
    if args.batch is not None and args.data:
        raise ProfileError("calibrate: give data files or --batch DIR, not both")
    if args.scheduler and args.batch is None:
        raise ProfileError("--scheduler: only with --batch")
    if not 1 <= args.workers <= 64:
        raise ProfileError(f"--workers: must be 1..64, got {args.workers}")
    for name in ("resolution", "f_min", "f_max"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            flag = "--" + name.replace("_", "-")
            raise ProfileError(f"{flag}: must be a positive number, got {v}")
    if args.f_min and args.f_max and args.f_min >= args.f_max:
        raise ProfileError(
            f"--f-min/--f-max: need f-min < f-max (fmin < fmax), got {args.f_min}, {args.f_max}"
        )
    if not 0 < args.alpha < 0.5:
        raise ProfileError(f"--significance: must be in (0, 0.5), got {args.alpha}")
    if not 0 <= args.max_effects <= 5:
        raise ProfileError(f"--max-effects: must be 0..5, got {args.max_effects}")


def _options(args) -> tuple[dict, dict]:
    prepare = dict(
        table=args.table,
        specimen=args.specimen,
        overrides=args.overrides,
        resolution=args.resolution,
        fmin=args.f_min,
        fmax=args.f_max,
        spool=not args.no_spool,
    )
    cal = dict(
        free=args.free,
        candidates=_candidates(args.candidates),
        max_effects=args.max_effects,
        alpha=args.alpha,
        domain=args.fit,
        weighting=args.weighting,
    )
    return prepare, cal


def cmd_calibrate(args) -> int:
    _check(args)
    if args.batch is not None:
        return _batch(args)
    items = []
    for path in args.data:
        items.extend(read_data(path))
    prepare, options = _options(args)
    with progress(args, "calibrating") as bar:
        runs = prepare_runs(items, **prepare)
        cal = calibrate(runs, **options, progress=bar.say)
    files = {}
    if args.plot:
        files["plot"] = str(overview_plot(cal, args.plot))
    if args.report:
        files.update(write_report(cal, args.report))
    wrote(*files.values())
    d = cal.as_dict()
    d["files"] = files
    show(d, args.json, _print, default=json_default)
    return 0


def _batch(args) -> int:
    """Every test of the folder on dask; one JSON line (``--json``) or one row per test."""
    groups = group_files(args.batch)
    prepare, options = _options(args)
    jobs = [
        {
            "name": name,
            "files": [str(f) for f in files],
            "prepare": prepare,
            "calibrate": options,
            "report": str(args.report) if args.report else None,
        }
        for name, files in groups.items()
    ]
    rows = []
    with progress(args, f"calibrating {len(jobs)} tests", total=len(jobs)) as bar:
        for _i, d, _t in run_map(
            calibrate_files, jobs, scheduler=args.scheduler, workers=args.workers
        ):
            if args.json:
                print(json.dumps(d, default=json_default), flush=True)
            rows.append(d)
            bar.advance()
    wrote(*(f for d in rows for f in d.get("files_written", {}).values()))
    if not args.json:
        _print_batch(sorted(rows, key=lambda d: d.get("name", "")))
    return 2 if rows and all("error" in d for d in rows) else 0


def _print_batch(rows: list[dict]) -> None:
    t = Table(title="calibrations")
    for col in ("test", "effect", "FRF error before → after (floor)", "unexplained", "note"):
        t.add_column(col)
    for d in rows:
        if "error" in d and "effect" not in d:
            t.add_row(d.get("name", "?"), "—", "—", "—", d["error"])
            continue
        t.add_row(
            d["name"],
            d["effect"] or "none",
            f"{d['error_before']:.4g} → {d['error_after']:.4g} ({d['noise_floor']:.4g})",
            "yes" if d["unexplained"] else "no",
            ", ".join(d["ambiguous_with"]),
        )
    Console().print(t)


def set_flags(parameters: dict) -> str:
    """The calibrated parameters as ``--set NAME=VALUEUNIT`` flags (6 digits, SI units the
    quantity parser reads back), quoted for a POSIX shell."""
    out = []
    for name, e in parameters.items():
        if e.get("value") is None:
            continue
        unit = "" if e["unit"] in ("", "1") else e["unit"]
        out.append("--set " + shlex.quote(f"{name}={e['value']:.6g}{unit}"))
    return " ".join(out)


def _print(d: dict) -> None:
    c = Console()
    eff = d["effect"] or "none found"
    if d["effect"] and d["variants"].get(d["effect"]):
        eff += " (" + ", ".join(f"{k}={v}" for k, v in d["variants"][d["effect"]].items()) + ")"
    c.print(
        f"[bold]missing effect:[/bold] {eff}"
        + (f" (as good: {', '.join(d['ambiguous_with'])})" if d["ambiguous_with"] else "")
    )
    res = d["residual"]
    if d["unexplained"]:
        c.print(
            f"[bold]unexplained:[/bold] the error stays above 2 × the noise floor; "
            f"{res.get('summary', '')}"
        )
    if d["trace"]:
        c.print(f"trace (calibrated nominal model): {d['trace']['summary']}")
    c.print(
        f"FRF error {d['error_profile']:.4g} (profile) → {d['error_before']:.4g} (calibrated) → "
        f"{d['error_after']:.4g} (with effect); noise floor {d['noise_floor']:.4g}"
    )
    if d["nrmse_time_before"] is not None:
        c.print(
            f"time NRMSE {d['nrmse_time_before']:.4g} → {d['nrmse_time_after']:.4g}; "
            f"noise floor {d['noise_floor_time']:.4g}"
        )
    td = d.get("time_domain")
    if td and "error" not in td:
        c.print(
            f"time domain (plant, measured reference): NRMSE profile {td['nrmse_profile']:.4g}, "
            f"calibrated {td['nrmse_before']:.4g}, with effect {td['nrmse_after']:.4g}; "
            f"floor {td['noise_floor']:.4g}"
            + ("  [bold red]WORSE than before[/bold red]" if td["worsened"] else "")
            + ("  [bold red]WORSE than the profile[/bold red]" if td["worse_than_profile"] else "")
        )
    elif td:
        c.print(f"time domain: not simulated ({td['error']})")
    if d.get("simulate_with"):
        c.print(f"switch it on: stsi simulate --effect {d['simulate_with']}")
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
    flags = set_flags(d["parameters"])
    if flags:
        # print(), not rich: one line, never wrapped, to copy into a command line
        c.file.flush()
        print(f"as flags (stsi model frf / simulate / run): {flags}", flush=True)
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
