"""``stsi frf``: the measured FRF of a run log, its coherence and indicators, against the model."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from stsi_hil import model
from stsi_hil.commands import add_command, print_json
from stsi_hil.commands._args import frequency, input_file, output_file
from stsi_hil.commands._output import progress, wrote
from stsi_hil.commands.model import print_indicators, system_title
from stsi_hil.datafiles import csvtable
from stsi_hil.datafiles.frftable import write_frf_csv
from stsi_hil.datafiles.timehistory import read_time_history_csv
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.indicators import indicators
from stsi_hil.measure import run_frf
from stsi_hil.plots import bode, bode_compare, indicator_marks, quantity_label
from stsi_hil.runlog import RunRecord, read_run
from stsi_physics.profiles import load_system
from stsi_physics.units import DIMENSIONS


def register(sub) -> None:
    p = add_command(sub, "frf")
    p.add_argument(
        "run",
        type=input_file,
        help="run log: HDF5 (stsi run, stsi simulate, compensation and certification runs) "
        "or a CSV time history (stsi simulate --out x.csv, docs/data-formats.md)",
    )
    p.add_argument(
        "--method", choices=("welch", "multisine"), help="default: the test profile's [frf] method"
    )
    p.add_argument(
        "--resolution",
        type=frequency(above=0),
        help="Welch frequency resolution (Hz), e.g. 0.25Hz",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        metavar="FILE",
        help="write measured vs model Bode diagram with coherence",
    )
    p.add_argument(
        "--csv",
        type=output_file(),
        metavar="FILE",
        help="write the FRF table: 'frequency [Hz], magnitude [m/m], phase [deg], coherence "
        "[1], random_error [1]' with '# table:' lines (stsi calibrate reads it back)",
    )
    p.add_argument(
        "--no-model", action="store_true", help="do not compare with the analytical model"
    )
    p.set_defaults(func=cmd_frf)


def read_any_run(path: Path) -> RunRecord:
    """An HDF5 run log, or a CSV time history as the run record it describes (its
    ``# table:``, ``# specimen:``, ``# Gp:`` lines; a ``# period:`` line asks for the
    multisine estimate, as a periodic reference in a run log does)."""
    if path.suffix.lower() not in (".csv", ".txt"):
        return read_run(path)
    th = read_time_history_csv(path)
    cfg, si = th.config, th.config.si
    attrs = {
        "table": cfg.table or "",
        "specimen": cfg.specimen or "bare",
        "loop_rate_hz": th.fs,
        "gains": json.dumps({k: si[k] for k in ("Gp", "CF") if k in si}),
    }
    if "period" in th.meta:
        period = csvtable.quantity(
            str(path), "# period", th.meta["period"], DIMENSIONS["time"], default_unit="s"
        )
        per = int(round(period * th.fs))
        attrs["frf"] = json.dumps({"method": "multisine"})
        attrs["reference_meta"] = json.dumps({"period_samples": per})
    return RunRecord(path=path, channels=th.channels, attrs=attrs)


def _periodless_multisine(rec) -> bool:
    def js(key):
        v = rec.attrs.get(key, "{}")
        return json.loads(v) if isinstance(v, str) else dict(v)

    return js("frf").get("method") == "multisine" and "period_samples" not in js("reference_meta")


def _model_for_run(rec):
    table, specimen = rec.attrs.get("table"), rec.attrs.get("specimen")
    if not table:
        return None
    try:
        p = load_system(table, None if specimen in (None, "", "bare") else specimen)
    except ProfileError:
        return None
    return p.with_(loop_rate=rec.fs, Gp=rec.gains.get("Gp", p.Gp))


def _against_model(m, p) -> dict:
    """The measured FRF ``m`` against the model of system ``p``: the model's indicators and
    the largest magnitude (dB) and phase (deg) differences where coherence > 0.95."""
    Hm = model.frf(p, m.frequency_hz).response
    good = m.coherence > 0.95
    d_db = 20 * np.log10(np.abs(m.response) / np.abs(Hm))
    d_deg = np.degrees(np.angle(m.response / Hm))
    return {
        "indicators": indicators(m.frequency_hz, Hm, stable=None).as_dict(),
        "lines_coherence_above_0.95": int(good.sum()),
        "max_abs_db_where_coherent": float(np.max(np.abs(d_db[good]))) if good.any() else None,
        "max_abs_deg_where_coherent": float(np.max(np.abs(d_deg[good]))) if good.any() else None,
    }


def _plot(args, rec, m, ind, p) -> None:
    """The Bode plot of ``--plot``: the measured FRF, against the model when there is one."""
    marks = indicator_marks(ind, ("−3 dB bandwidth", "−180° crossover", "notch"))
    quantity = quantity_label(m.output)
    if p is not None:
        bode_compare(
            m,
            model.frf(p, m.frequency_hz).response,
            args.plot,
            title=f"{system_title(p)}: {quantity}, measured vs model ({args.run.name})",
            marks=marks,
            model_label="model (digital loop)",
        )
    else:
        bode(
            [
                (
                    f"measured ({m.estimator}, {m.n_averages} averages)",
                    m.frequency_hz,
                    m.response,
                )
            ],
            args.plot,
            title=f"{rec.attrs.get('table')}: {quantity}, measured ({args.run.name})",
            coherence=(m.frequency_hz, m.coherence),
            marks=marks,
            quantity=quantity.split(" (")[0],
        )


def _csv_meta(args, rec, m) -> dict[str, str]:
    """The ``# key: value`` lines of ``--csv``: what the FRF is of, so that ``stsi
    calibrate`` reads the table with no flags."""
    meta = {"source": f"stsi frf {args.run.name}", "estimator": m.estimator}
    for key in ("table", "specimen"):
        v = rec.attrs.get(key)
        if v and v != "bare":
            meta[key] = str(v)
    meta["loop_rate"] = f"{rec.fs!r} Hz"
    gains = rec.gains
    if "Gp" in gains:
        meta["Gp"] = repr(float(gains["Gp"]))
    meta["window"] = "none" if m.estimator == "multisine" else "hann"
    return meta


def cmd_frf(args) -> int:
    if args.resolution is not None and not args.resolution > 0:
        raise InputDataError(f"--resolution must be positive, got {args.resolution}")
    rec = read_any_run(args.run)
    method = args.method
    if method is None and _periodless_multisine(rec):
        # a compensation run keeps its profile's [frf] but runs a computed drive, no period
        method = "welch"
        print(
            f"{args.run}: the run asks for a multisine FRF but records no reference period "
            "(a compensation drive?): estimating with Welch",
            file=sys.stderr,
        )
    with progress(args, f"FRF of {args.run.name}"):
        m = run_frf(rec, method=method, resolution=args.resolution)
    ind = indicators(m.frequency_hz, m.response)
    summary = {
        "run": str(args.run),
        "table": rec.attrs.get("table"),
        "specimen": rec.attrs.get("specimen"),
        "method": m.estimator,
        "averages": m.n_averages,
        "lines": int(m.frequency_hz.size),
        "indicators": ind.as_dict(),
    }
    p = None if args.no_model else _model_for_run(rec)
    if p is not None:
        summary["model"] = _against_model(m, p)
    if args.csv:
        write_frf_csv(args.csv, m, output=m.output, meta=_csv_meta(args, rec, m), polar=True)
        summary["csv"] = str(args.csv)
    if args.plot:
        _plot(args, rec, m, ind, p)
        summary["plot"] = str(args.plot)
    wrote(args.csv, args.plot)
    if args.json:
        print_json(summary)
    else:
        print_indicators(
            {
                "table": summary["table"],
                "specimen": summary["specimen"],
                "indicators": summary["indicators"],
                "files": {},
            }
        )
        if "model" in summary:
            mm = summary["model"]
            print(
                f"against the model: {mm['lines_coherence_above_0.95']} lines with coherence > 0.95, "
                f"max |Δ| {mm['max_abs_db_where_coherent']:.3f} dB, {mm['max_abs_deg_where_coherent']:.2f}°"
            )
    return 0
