"""``stsi certify``: run a certification profile on a device; report; exit 0 pass, 1 fail, 2 error."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from stsi_hil.certification.export import write_frf_csv
from stsi_hil.certification.report import write_report
from stsi_hil.certification.sequence import load_certification, run_certification
from stsi_hil.commands import add_command, add_device_arguments, add_folder, print_json
from stsi_hil.commands._args import reference
from stsi_hil.datafiles.uff58 import write_uff58
from stsi_hil.errors import ProfileError


def register(sub) -> None:
    p = add_command(
        sub,
        "certify",
        (
            "Run every step of a certification profile (profiles/certification) on the "
            "device, evaluate the criteria and write an HTML + JSON report. Exit status: "
            "0 all criteria pass, 1 a criterion fails or is not run, 2 error (bad input, or "
            "a step could not be run)."
        ),
    )
    p.add_argument("profile", type=reference, help="certification profile name or .toml path")
    add_device_arguments(
        p,
        device_required=False,
        device_help="device URL (default: the profile's [certification] device)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_folder(
        p,
        "--report",
        "write certification.html, certification.json, frf.uff and frf-<step>.csv here",
    )
    add_folder(
        p,
        "--runs",
        "folder for the steps' HDF5 run logs (default DIR/runs with --report, else runs/)",
    )
    p.set_defaults(func=cmd_certify)


def cmd_certify(args) -> int:
    cp = load_certification(args.profile)
    url = args.device or cp.device
    if not url:
        raise ProfileError(f"{cp.path}: no --device given and the profile names no device")
    if args.report is not None and args.report.exists() and not args.report.is_dir():
        raise ProfileError(f"--report {args.report}: exists and is not a folder")
    runs = args.runs or (
        args.report / "runs"
        if args.report
        else Path("runs") / f"certify-{cp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    result = run_certification(
        cp,
        device_url=url,
        run_dir=runs,
        table=args.table,
        specimen=args.specimen,
        overrides=args.overrides,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )
    summary = result.as_dict()
    if args.report is not None:
        paths = write_report(result, args.report)
        frfs = {s.name: s.data.frf for s in result.steps if s.data and s.data.frf is not None}
        if frfs:
            write_uff58(args.report / "frf.uff", frfs)
            for name, F in frfs.items():
                write_frf_csv(args.report / f"frf-{name}.csv", name, F)
        summary["report"] = {k: str(v) for k, v in paths.items()}
    if args.json:
        print_json(summary)
    else:
        w = max(len(o["name"]) for o in summary["criteria"]) if summary["criteria"] else 10
        for o in summary["criteria"]:
            m = "—" if o["measured"] is None else f"{o['measured']:.4g} {o['unit']}"
            print(f"{o['outcome']:8s} {o['name']:<{w}}  {m:>14}  limit {o['limit']}")
        c = summary["counts"]
        print(
            f"{summary['verdict']}: {c['PASS']} passed, {c['FAIL']} failed, {c['NOT RUN']} not run; "
            f"run logs in {runs}"
            + (f"; report {summary['report']['html']}" if "report" in summary else "")
        )
    return result.exit_status
