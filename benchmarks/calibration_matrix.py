"""The randomized validation matrix of effect discovery, judged by the independent referee.

Every case comes from :func:`benchmarks.referee.validation_matrix` (seed 2026: 360 cases
over 16 classes, 60 of them without an effect; see ``benchmarks/referee/README.md``): the
referee's own plant, sampled-data controller and integrator, with random true parameters,
declared parameters off by up to ±50 %, sensor noise at 20–60 dB, 30–240 s records at
500 Hz–4 kHz. Each case is calibrated as a user would: the referee's declared profiles
(TOML, the thesis' units) and its time histories with their ``#`` metadata, through
``stsi_hil.datafiles`` and ``stsi calibrate``'s own functions. The cases run on
:mod:`dask.distributed` (a loopback LocalCluster, or ``--scheduler ADDRESS``), results
appended to a JSON-lines file as they finish (a run can be resumed).

Reported (and written into docs/calibration.md between the ``referee-matrix`` markers):
the confusion matrix, recall per class with its 95 % Wilson interval, the null
false-positive rate with its interval, the distribution of error after / noise floor over
the named cases, time-domain NRMSE before/after, and the shortfalls against the targets
(recall ≥ 90 % per class, null false positives ≤ 5 %, error after ≤ 1.5 × floor in ≥ 90 %
of named cases).

Run::

    python benchmarks/calibration_matrix.py --out matrix.jsonl --workers 2   # all 360
    python benchmarks/calibration_matrix.py --select half_sample_delay,null --no-write
    python benchmarks/calibration_matrix.py --throughput 8     # 8 short cases on 1 and 2 workers
    python benchmarks/calibration_matrix.py --quick            # 3 short cases, 1 worker
    python benchmarks/calibration_matrix.py --report matrix.jsonl   # tables from a run
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter, defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks._report import Row, add_quick, emit  # noqa: E402

BEGIN, END = "<!-- referee-matrix:begin -->", "<!-- referee-matrix:end -->"
CHANNELS = (
    "time",
    "reference",
    "table_displacement",
    "table_acceleration",
    "valve_command",
    "spool",
    "load_pressure",
)
#: Targets of issue 12.
RECALL_TARGET, NULL_FP_TARGET, FLOOR_RATIO, FLOOR_SHARE = 0.90, 0.05, 1.5, 0.90
NO_EFFECT = ("null", "zero_computation_delay")
#: Classes whose effect is nonlinear: docs/calibration.md (§6, §10.3) claims them only with
#: amplitude evidence, i.e. runs at two or more levels (or a distortion index above 3).
NONLINEAR = ("friction", "flow_saturation", "flow_nonlinearity", "flow_saturation_orifice")


def claimed(row: dict) -> bool:
    """Whether the docs call the case detectable: every case of a linear class (its
    magnitude is drawn within the declared detectable range), a nonlinear one only when it
    was recorded at two or more levels."""
    return row["klass"] not in NONLINEAR or row.get("levels", 1) >= 2


def time_unexplained(row: dict, ratio: float = 2.0) -> bool:
    """The time-domain NRMSE of the final model above ``ratio`` × its floor (the
    calibration's own flag since the time domain joined it; recomputed for rows of older
    runs)."""
    a, f = row.get("nrmse_after"), row.get("nrmse_floor")
    return bool(a is not None and f and a > ratio * f)


def case_runs(case, folder: Path):
    """The case as the analyst gets it: declared profiles written as TOML into ``folder``,
    the time histories with the metadata their CSV files would carry (in memory: the CSV
    round trip itself is checked in tests/test_referee.py)."""
    from benchmarks.referee import generate
    from benchmarks.referee.generate import csv_meta, declared_specimen_toml, declared_table_toml
    from stsi_hil.datafiles import csvtable
    from stsi_hil.datafiles.timehistory import TimeHistory

    res = generate(case)
    tname = f"{case.name}.table.toml"
    (folder / tname).write_text(declared_table_toml(f"{case.name}-declared", case.declared))
    stext = declared_specimen_toml(f"{case.name}-declared", case.declared["specimen"])
    sname = None
    if stext:
        sname = f"{case.name}.specimen.toml"
        (folder / sname).write_text(stext)
    out = []
    for i, run in enumerate(res["runs"]):
        meta = csv_meta(case, tname, sname, i)
        src = folder / f"{case.name}-L{i + 1}.csv"
        ch = {k: np.asarray(run[k], dtype=float) for k in CHANNELS}
        cfg = csvtable.data_config(src, meta, [])
        out.append(TimeHistory(str(src), float(case.declared["loop_rate"]), ch, cfg, meta))
    return out, res


def judge(case_dict: dict) -> dict:
    """Generate one case, calibrate it, and score the answer (runs on a worker).
    ``case_dict["spool"] = False`` leaves the spool channel out (``--no-spool``)."""
    from benchmarks.referee.cases import Case
    from stsi_hil.calibration import calibrate, prepare_runs

    case_dict = dict(case_dict)
    spool = case_dict.pop("spool", True)
    case = Case.from_dict(case_dict)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        runs, res = case_runs(case, Path(d))
        t_gen = time.perf_counter() - t0
        cal = calibrate(prepare_runs(runs, spool=spool), free=list(case.declared["free"]))
    td = cal.time_domain or {}
    row = {
        "name": case.name,
        "spool": spool,
        "klass": case.klass,
        "expected": case.expected,
        "named": cal.effect,
        "variant": cal.variants.get(cal.effect, {}) if cal.effect else {},
        "ambiguous_with": cal.ambiguous_with,
        "unexplained": cal.unexplained,
        "correct": cal.effect == case.expected,
        "error_before": cal.error_before,
        "error_after": cal.error_after,
        "noise_floor": cal.noise_floor,
        "nrmse_profile": td.get("nrmse_profile"),
        "nrmse_before": td.get("nrmse_before"),
        "nrmse_after": td.get("nrmse_after"),
        "nrmse_floor": td.get("noise_floor"),
        "worsened": td.get("worsened"),
        "worse_than_profile": td.get("worse_than_profile"),
        "time_domain_error": td.get("error"),
        "table": case.table,
        "specimen": case.specimen_kind,
        "loop_rate": case.loop_truth["loop_rate"],
        "computation_delay": case.loop_truth["computation_delay"],
        "declared_computation_delay": case.declared["computation_delay"],
        "levels": len(case.excitation["levels"]),
        "duration": case.excitation.get("duration"),
        "snr_db": res["noise_floor"].get("snr_db"),
        "magnitude": {k: v for k, v in case.magnitude.items() if isinstance(v, (int, float, str))},
        "effect_params": {
            k: v for k, v in case.effect_params.items() if isinstance(v, (int, float, str))
        },
        "fitted": {k: cal.fit_after.values[k] for k in cal.fit_after.values},
        "rejections": {
            c.name: c.reason for c in cal.candidates if c.status == "rejected" and c.reason
        },
        "seconds_generate": t_gen,
        "seconds_calibrate": cal.seconds,
        "local_solves": sum(c.fit.n_local for c in cal.candidates if c.fit is not None),
    }
    return row


# ------------------------------------------------------------------ statistics


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def markdown(rows: list[dict], *, seconds: float | None = None) -> str:
    """The tables of a matrix run (module docstring)."""
    from benchmarks.referee.cases import CLASS_COUNTS

    classes = [k for k in CLASS_COUNTS if any(r["klass"] == k for r in rows)]
    names = sorted({r["named"] or "none" for r in rows} | {r["expected"] or "none" for r in rows})
    names = ["none"] + [n for n in names if n != "none"]
    lines = []
    n_ok = sum(r["correct"] for r in rows)
    lines.append(
        f"{len(rows)} cases of the referee's matrix (seed 2026), {n_ok} named correctly "
        f"({_pct(n_ok / max(len(rows), 1))})"
        + (f"; {seconds / 60:.0f} min of wall time" if seconds else "")
        + ".\n"
    )
    lines.append(
        "**Confusion matrix** (rows: class of the case; columns: effect named, `none` = "
        "no effect named; the expected name of each class in bold)\n"
    )
    short = {n: n.replace("_", " ") for n in names}
    lines.append("| class \\ named | " + " | ".join(short[n] for n in names) + " | n |")
    lines.append("| --- |" + " --- |" * (len(names) + 1))
    for k in classes:
        rk = [r for r in rows if r["klass"] == k]
        cnt = Counter(r["named"] or "none" for r in rk)
        exp = rk[0]["expected"] or "none"
        cells = []
        for n in names:
            v = str(cnt[n]) if cnt[n] else "·"
            cells.append(f"**{v}**" if n == exp else v)
        lines.append(f"| {k.replace('_', ' ')} | " + " | ".join(cells) + f" | {len(rk)} |")
    lines.append("")
    lines.append(
        "**Per class** (recall = share named correctly, 95 % Wilson interval; "
        "ambiguous = the right name among the equal explanations; error after / floor = "
        "the FRF metric of the named model over the noise floor, median; unexplained = "
        "error above 2 × floor left)\n"
    )
    lines.append(
        "| class | n | recall | 95 % interval | right name ambiguous | unexplained | "
        "error after / floor, median | target met |"
    )
    lines.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
    short_of = []
    for k in classes:
        rk = [r for r in rows if r["klass"] == k]
        ok = sum(r["correct"] for r in rk)
        lo, hi = wilson(ok, len(rk))
        amb = sum((not r["correct"]) and r["expected"] in (r["ambiguous_with"] or []) for r in rk)
        unex = sum(bool(r["unexplained"]) or time_unexplained(r) for r in rk)
        ratio = np.median([r["error_after"] / r["noise_floor"] for r in rk])
        met = ok / len(rk) >= (1 - NULL_FP_TARGET if k in NO_EFFECT else RECALL_TARGET)
        lines.append(
            f"| {k.replace('_', ' ')} | {len(rk)} | {_pct(ok / len(rk))} | "
            f"{_pct(lo)}–{_pct(hi)} | {amb} | {unex} | {ratio:.2f} | {'yes' if met else '**no**'} |"
        )
        if not met:
            short_of.append((k, rk))
    lines.append("")
    nl = [k for k in classes if k in NONLINEAR]
    if nl:
        lines.append(
            "**Nonlinear classes within the documented claim** (recorded at two or more "
            "levels; at one level the docs claim nothing: an equivalent linear gain is a "
            "change of CF·G_p, C_t or C_l there, §10.3), and what the single-level cases "
            "answered (unexplained = FRF error above 2 × its floor or time-domain NRMSE "
            "above 2 × its floor)\n"
        )
        lines.append(
            "| class | n claimed | recall, claimed | 95 % interval | n one level | named | "
            "flagged unexplained |"
        )
        lines.append("| --- | --- | --- | --- | --- | --- | --- |")
        for k in nl:
            rk = [r for r in rows if r["klass"] == k and claimed(r)]
            one = [r for r in rows if r["klass"] == k and not claimed(r)]
            ok = sum(r["correct"] for r in rk)
            lo, hi = wilson(ok, len(rk))
            rec = f"{_pct(ok / len(rk))} | {_pct(lo)}–{_pct(hi)}" if rk else "— | —"
            lines.append(
                f"| {k.replace('_', ' ')} | {len(rk)} | {rec} | {len(one)} | "
                f"{sum(r['named'] is not None for r in one)} | "
                f"{sum(bool(r['unexplained']) or time_unexplained(r) for r in one)} |"
            )
        lines.append("")
    nulls = [r for r in rows if r["klass"] in NO_EFFECT]
    if nulls:
        fp = sum(r["named"] is not None for r in nulls)
        lo, hi = wilson(fp, len(nulls))
        lines.append(
            f"**False positives without an effect** (null and zero-computation-delay cases): "
            f"{fp} of {len(nulls)} = {_pct(fp / len(nulls))} (95 % interval {_pct(lo)}–"
            f"{_pct(hi)}; target ≤ 5 %).\n"
        )
    named = [r for r in rows if r["named"] is not None and r["correct"]]
    if named:
        q = np.array([r["error_after"] / r["noise_floor"] for r in named])
        within = float(np.mean(q <= FLOOR_RATIO))
        lines.append(
            f"**Error after / noise floor** over the {len(named)} correctly named cases: "
            f"median {np.median(q):.2f}, 90th percentile {np.percentile(q, 90):.2f}, max "
            f"{q.max():.2f}; ≤ 1.5 × floor in {_pct(within)} (target ≥ 90 %).\n"
        )
        edges = [0, 1.1, 1.25, 1.5, 2, 3, 5, np.inf]
        hist = np.histogram(q, bins=edges)[0]
        lines.append(
            "| error after / floor | "
            + " | ".join(
                f"{a:g}–{b:g}" if np.isfinite(b) else f"> {a:g}" for a, b in zip(edges, edges[1:])
            )
            + " |"
        )
        lines.append("| --- |" + " --- |" * (len(edges) - 1))
        lines.append("| cases | " + " | ".join(str(h) for h in hist) + " |\n")
    td = [r for r in rows if r.get("nrmse_after") is not None]
    if td:
        worse = sum(bool(r["worsened"]) for r in td)
        worse_p = sum(bool(r["worse_than_profile"]) for r in td)
        ratio = np.array([r["nrmse_after"] / r["nrmse_floor"] for r in td if r["nrmse_floor"]])
        lines.append(
            f"**Time domain** (the plant with the named effect, driven by the measured "
            f"reference, against the measured output; {len(td)} cases): NRMSE after / its "
            f"floor median {np.median(ratio):.2f}, 90th percentile "
            f"{np.percentile(ratio, 90):.2f}; the calibration worsened it in {worse} cases, "
            f"left it worse than the profile in {worse_p}.\n"
        )
    if short_of:
        lines.append("**Short of the target**, with the answers given:\n")
        for k, rk in short_of:
            bad = [r for r in rk if not r["correct"]]
            cnt = Counter(r["named"] or "none" for r in bad)
            lines.append(
                f"- {k.replace('_', ' ')}: {len(bad)} of {len(rk)} wrong "
                f"({', '.join(f'{v}× {n}' for n, v in cnt.most_common())})"
            )
        lines.append("")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ running


def _cases(args):
    from benchmarks.referee import validation_matrix
    from benchmarks.referee.cases import CLASS_COUNTS

    if args.issue:
        from benchmarks.referee.cases import issue_examples

        return issue_examples()
    if args.quick:
        counts = {"null": 1, "transport_delay": 1, "specimen_mode": 1}
        cases = validation_matrix(seed=args.seed, counts=counts)
        for c in cases:  # seconds, not minutes
            c.excitation["duration"] = min(c.excitation["duration"], 30.0)
        return cases
    cases = validation_matrix(seed=args.seed)
    if args.select:
        keep = []
        for part in args.select.split(","):
            part = part.strip()
            if part in CLASS_COUNTS:
                keep += [c for c in cases if c.klass == part]
            elif "-" in part:
                a, b = (int(x) for x in part.split("-"))
                keep += cases[a : b + 1]
            else:
                keep.append(cases[int(part)])
        cases = keep
    by = defaultdict(list)
    for c in cases:
        by[c.klass].append(c)
    if args.per_class:
        by = {k: v[: args.per_class] for k, v in by.items()}
    # round robin over the classes: a run stopped early still covers every class
    return [
        v[i]
        for i in range(max(map(len, by.values()), default=0))
        for v in by.values()
        if i < len(v)
    ]


def _run(cases, out: Path | None, *, workers: int, scheduler: str | None, say=print, spool=True):
    from stsi_hil.calibration.batch import run_map

    done = {}
    if out is not None and out.exists():
        for line in out.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[r["name"]] = r
    todo = [c for c in cases if c.name not in done]
    t0 = time.perf_counter()
    rows = [done[c.name] for c in cases if c.name in done]
    fh = open(out, "a", encoding="utf-8") if out is not None else None  # noqa: SIM115
    try:
        dicts = [{**c.to_dict(), "spool": spool} for c in todo]
        for i, row, t in run_map(judge, dicts, scheduler=scheduler, workers=workers):
            if "error" in row and "klass" not in row:
                row = {"name": todo[i].name, "klass": todo[i].klass, "failed": row["error"]}
                say(f"FAILED {row['name']}: {row['failed']}")
                continue
            rows.append(row)
            if fh:
                fh.write(json.dumps(row) + "\n")
                fh.flush()
            say(
                f"{'ok ' if row['correct'] else 'BAD'} {row['name']:34s} -> {row['named']!s:22s}"
                f" error {row['error_before']:.4f} -> {row['error_after']:.4f} "
                f"(floor {row['noise_floor']:.4f}) {row['seconds_calibrate']:.1f} s "
                f"[{len(rows)}/{len(cases)}, {t:.0f} s]"
            )
    finally:
        if fh:
            fh.close()
    return rows, time.perf_counter() - t0


def _throughput(cases, scheduler) -> list[Row]:
    """The same cases on 1 and on 2 local workers, same run: cases per minute."""
    rates = {}
    for w in (1, 2):
        _rows, dt = _run(cases, None, workers=w, scheduler=scheduler, say=lambda _s: None)
        rates[w] = 60.0 * len(cases) / dt
        print(f"{w} worker(s): {len(cases)} cases in {dt:.1f} s = {rates[w]:.2f} cases/min")
    return [
        Row(
            "calibration_matrix",
            f"matrix throughput, 2 local workers ({len(cases)} referee cases)",
            "cases/min",
            [rates[2]],
            higher_is_better=True,
            baseline=[rates[1]],
            baseline_name="1 worker",
        )
    ]


def _write_docs(md: str) -> int:
    doc = ROOT / "docs" / "calibration.md"
    text = doc.read_text()
    if BEGIN not in text or END not in text:
        print(f"{doc}: no {BEGIN} markers; not written", file=sys.stderr)
        return 1
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    from stsi_hil.io import atomic_write

    with atomic_write(doc) as fh:
        fh.write(head + BEGIN + "\n" + md + END + tail)
    print(f"wrote {doc}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--seed", type=int, default=2026, help="matrix seed (default 2026)")
    ap.add_argument("--select", help="classes and/or index ranges, e.g. null,0-9")
    ap.add_argument("--per-class", type=int, help="at most this many cases of each class")
    ap.add_argument("--workers", type=int, default=2, help="local dask workers (default 2)")
    ap.add_argument("--scheduler", help="a running dask scheduler instead of a LocalCluster")
    ap.add_argument("--out", type=Path, help="JSON-lines results (appended; resumes)")
    ap.add_argument("--report", type=Path, help="only print the tables of an earlier --out")
    ap.add_argument(
        "--throughput", type=int, metavar="N", help="time N cases on 1 and on 2 workers"
    )
    ap.add_argument("--write", action="store_true", help="write the tables into docs")
    ap.add_argument("--issue", action="store_true", help="the six cases of issue 12 instead")
    ap.add_argument("--no-spool", action="store_true", help="leave the spool channel out")
    args = ap.parse_args()
    if args.report:
        rows = [json.loads(s) for s in args.report.read_text().splitlines() if s.strip()]
        md = markdown(rows)
        print(md)
        return _write_docs(md) if args.write else 0
    cases = _cases(args)
    if args.throughput:
        # the cheapest records (samples × levels), one per class first: a throughput
        # figure in minutes, not hours
        cost = sorted(
            cases,
            key=lambda c: (
                c.excitation["duration"] * c.loop_truth["loop_rate"] * len(c.excitation["levels"])
            ),
        )
        pick, seen = [], set()
        for c in cost:
            if c.klass not in seen:
                pick.append(c)
                seen.add(c.klass)
        pick = (pick + [c for c in cost if c not in pick])[: args.throughput]
        emit(_throughput(pick, args.scheduler))
        return 0
    rows, dt = _run(
        cases,
        args.out,
        workers=1 if args.quick else args.workers,
        scheduler=args.scheduler,
        spool=not args.no_spool,
    )
    md = case_table(rows) if args.issue or args.no_spool else markdown(rows, seconds=dt)
    print(md)
    ok = sum(r["correct"] for r in rows)
    emit(
        [
            Row(
                "calibration_matrix",
                f"named correctly, {len(rows)} referee cases",
                "%",
                [100.0 * ok / max(len(rows), 1)],
                target=90.0,
                higher_is_better=True,
                quick=args.quick,
            ),
            Row(
                "calibration_matrix",
                "wall time per case",
                "s",
                [dt / max(len(rows), 1)],
                quick=args.quick,
                note=f"{1 if args.quick else args.workers} worker(s)",
            ),
        ]
    )
    if args.write and not (args.quick or args.issue or args.no_spool):
        return _write_docs(md)
    return 0


def case_table(rows: list[dict]) -> str:
    """One row per case: what was in it, what was named, errors and time-domain NRMSE."""
    lines = [
        "| case | in the data | named (as good) | error before → after (floor) | "
        "time NRMSE profile / before / after (floor) | fitted |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        truth = ", ".join(
            f"{k} {v:.3g}" for k, v in r["effect_params"].items() if isinstance(v, float)
        )
        named = (r["named"] or "none") + (" ✓" if r["correct"] else " ✗")
        if r["ambiguous_with"]:
            named += f" ({', '.join(r['ambiguous_with'])})"
        if r["unexplained"]:
            named += ", unexplained"
        keys = {
            "tau": ("τ", 1e3, "ms"),
            "mode_hz": ("f", 1, "Hz"),
            "foundation_hz": ("f_f", 1, "Hz"),
            "Mf": ("M_f", 1e-3, "t"),
            "mode_mass": ("m", 1e-3, "t"),
            "supply_pressure": ("P_s", 1e-6, "MPa"),
            "max_opening": ("stop", 1, ""),
            "valve_fn": ("f_v", 1, "Hz"),
            "sensor_filter_hz": ("f_c", 1, "Hz"),
        }
        fit = ", ".join(
            f"{lab} {r['fitted'][k] * sc:.3g} {u}".strip()
            for k, (lab, sc, u) in keys.items()
            if k in r["fitted"]
        )
        nt = (
            f"{r['nrmse_profile']:.4f} / {r['nrmse_before']:.4f} / {r['nrmse_after']:.4f} "
            f"({r['nrmse_floor']:.4f})"
            if r.get("nrmse_after") is not None
            else "—"
        )
        lines.append(
            f"| {r['name']} | {r['klass'].replace('_', ' ')}: {truth or '—'} | {named} | "
            f"{r['error_before']:.4f} → {r['error_after']:.4f} ({r['noise_floor']:.4f}) | "
            f"{nt} | {fit or '—'} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
