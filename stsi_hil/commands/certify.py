"""``stsi certify``: run a certification profile on a device; report; exit 0 pass, 1 fail, 2 error."""

from __future__ import annotations

import datetime
import sys
import time
from pathlib import Path

from stsi_hil.certification.export import write_frf_csv
from stsi_hil.certification.report import write_report
from stsi_hil.certification.sequence import load_certification, run_certification
from stsi_hil.commands import add_command, add_device_arguments, add_folder, print_json
from stsi_hil.commands._args import reference
from stsi_hil.commands._output import progress, progress_enabled, wrote
from stsi_hil.datafiles.uff58 import run_ids, write_uff58
from stsi_hil.errors import ProfileError
from stsi_hil.runlog import read_run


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
        "write certification.html, .json, .pdf (with a Chromium), frf.uff and frf-<step>.csv here",
    )
    add_folder(
        p,
        "--runs",
        "folder for the steps' HDF5 run logs (default DIR/runs with --report, else runs/)",
    )
    lab = p.add_argument_group("report facts (over the profile's [report] section)")
    for flag, what in (
        ("--laboratory", "name of the laboratory"),
        ("--operator", "who runs the test"),
        ("--approver", "who authorizes the report"),
    ):
        lab.add_argument(flag, metavar="NAME", help=what)
    lab.add_argument(
        "--test-date",
        metavar="YYYY-MM-DD",
        help="date the transducers' calibration is checked against (default: today, UTC)",
    )
    p.add_argument(
        "--no-pdf",
        action="store_true",
        help="with --report: do not print certification.pdf (default: printed when a "
        "Chromium is installed)",
    )
    p.set_defaults(func=cmd_certify)


def cmd_certify(args) -> int:
    test_date = None
    if args.test_date is not None:
        try:
            test_date = datetime.date.fromisoformat(args.test_date)
        except ValueError:
            raise ProfileError(f"--test-date {args.test_date!r}: expected YYYY-MM-DD") from None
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
    with progress(args, f"certifying {cp.name}") as bar:

        def say(line: str) -> None:
            # the steps' lines: on the bar when one is drawn, else on stderr
            if progress_enabled(args):
                bar.say(line)
            elif not args.quiet:
                print(line, file=sys.stderr, flush=True)

        result = run_certification(
            cp,
            device_url=url,
            run_dir=runs,
            table=args.table,
            specimen=args.specimen,
            overrides=args.overrides,
            progress=say,
            report={
                k: v
                for k in ("laboratory", "operator", "approver")
                if (v := getattr(args, k)) is not None
            },
            test_date=test_date,
        )
    wrote(*(s.run_file for s in result.steps if getattr(s, "run_file", None)))
    summary = result.as_dict(base=args.report)
    if args.report is not None:
        paths = write_report(result, args.report, pdf=False if args.no_pdf else None)
        if "pdf" not in paths and not args.no_pdf:
            print(
                "no Chromium found: certification.pdf not written (apt-get install chromium)",
                file=sys.stderr,
            )
        frfs = {s.name: s.data.frf for s in result.steps if s.data and s.data.frf is not None}
        if frfs:  # each step's configuration in its ID lines: the file describes itself
            runs_read = {s.name: read_run(s.run_file) for s in result.steps if s.name in frfs}
            ids = {name: run_ids(rec) for name, rec in runs_read.items()}
            write_uff58(args.report / "frf.uff", frfs, step_ids=ids)
            paths["uff58"] = args.report / "frf.uff"
            for name, F in frfs.items():
                paths[f"frf-{name}"] = write_frf_csv(args.report / f"frf-{name}.csv", name, F)
        summary["report"] = {k: v.name for k, v in paths.items()}
        wrote(*paths.values())
    if args.json:
        print_json(summary)
    else:
        w = max(len(o["name"]) for o in summary["criteria"]) if summary["criteria"] else 10
        for o in summary["criteria"]:
            m = o["measurands"][0]
            u = m["uncertainty"]
            unit = "" if m["unit"] == "1" else f" {m['unit']}"
            val = "—" if m["value"] is None else f"{m['value']:.4g}{unit}"
            if u:
                val += f" ± {1.96 * u['standard']:.2g}"
            flag = " (within uncertainty)" if "uncertainty" in o["conformity"] else ""
            print(f"{o['outcome']:8s} {o['name']:<{w}}  {val:>20}  limit {o['limit_text']}{flag}")
        c = summary["counts"]
        print(
            f"{summary['verdict']}: {c['PASS']} passed, {c['FAIL']} failed, {c['NOT RUN']} not run; "
            f"run logs in {runs}"
            + (f"; report in {args.report}" if args.report is not None else "")
            + (" [SIMULATED DEVICE]" if summary["simulated"] else "")
        )
    return result.exit_status
