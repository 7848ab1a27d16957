"""Benchmark: calibration plus the whole candidate search on a 120 s, 1 kHz record.

Target: under 10 s on one core (the record's preparation, the nominal fit, the trace, every
candidate of the library in every variant with its global fit, the metric refits and the
time-domain check). The record comes from the independent referee
(:mod:`benchmarks.referee`: NBUT + 6.5 t / 7 Hz specimen, 1 kHz P loop with its computation
delay declared, an undeclared 3 ms transport delay, 40 dB SNR, 16-bit displacement);
generating it is not timed. Printed: the time of each candidate and its local solves.

Baseline, measured in the same run: one residual evaluation of a Jacobian batch
(n + 1 parameter sets) by the calibration's batched evaluator, against the same sets
evaluated one at a time by :func:`stsi_hil.model.frf`.

Run: python benchmarks/bench_calibration.py [--duration S] [--repeat N] [--quick]
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks._report import Row, add_quick, emit  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="record length (s)")
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions")
    add_quick(ap)
    args = ap.parse_args()
    if args.quick:
        args.duration, args.repeat = 30.0, 1

    from benchmarks.calibration_matrix import case_runs
    from benchmarks.referee import make_case
    from stsi_hil import model
    from stsi_hil.calibration import calibrate, prepare_runs
    from stsi_hil.calibration.fit import Problem, parse_free

    case = make_case(
        table="nbut",
        specimen="nbut-sdof",
        effect="transport_delay",
        effect_params={"tau": 3e-3},
        duration=args.duration,
        declared_errors={"Ka": 0.1, "Cl": -0.2, "Td": 0.2},
        seed=1,
        name="bench",
    )
    with tempfile.TemporaryDirectory() as d:
        ths, _res = case_runs(case, Path(d))
        totals, preps, cal = [], [], None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            runs = prepare_runs(ths)
            preps.append(time.perf_counter() - t0)
            cal = calibrate(runs)
            totals.append(time.perf_counter() - t0)
    print(
        f"record: {args.duration:g} s at 1000 Hz, {runs[0].frf.frequency_hz.size} displacement "
        f"lines + {runs[0].blocks[1].frequency_hz.size if len(runs[0].blocks) > 1 else 0} spool lines"
    )
    print(f"prepare (Welch FRFs, DFTs, samples): {min(preps):.3f} s")
    cand = sum(c.seconds for c in cal.candidates)
    print(f"nominal fit, trace, metric refits, time-domain check: {cal.seconds - cand:.3f} s")
    n_local = 0
    for c in cal.candidates:
        solves = f"{c.fit.n_local} local + {c.fit.n_screened} screening solves" if c.fit else "—"
        n_local += c.fit.n_local + c.fit.n_screened if c.fit else 0
        print(
            f"  candidate {c.name:22s} {c.seconds:7.3f} s  {solves:36s} ({c.variants_tried} "
            f"variant{'s' if c.variants_tried > 1 else ''})  {c.status}"
        )
    fits = [c for c in cal.candidates if c.time_fit]
    print(
        f"time-domain fits of a hard stop: {len(fits)}"
        + "".join(
            f"; {c.name}: {c.time_fit['evaluations']} plant runs, {c.time_fit['seconds']:.2f} s"
            for c in fits
        )
        + (" (no evidence of nonlinearity, or no stop within the spool)" if not fits else "")
    )
    print(
        f"named: {cal.effect}, tau = {1e3 * cal.fit_after.values.get('tau', float('nan')):.3f} ms "
        f"(truth 3 ms); {n_local} local solves in all"
    )

    # baseline: one Jacobian batch, batched vs one model.frf per set
    pr = Problem(runs, parse_free(None, runs))
    th0 = pr.theta0()
    X = np.repeat(th0[None, :], pr.n_params + 1, axis=0)
    X[1:] += np.eye(pr.n_params) * 1e-5
    f = runs[0].frf.frequency_hz
    fast, slow = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        for _ in range(20):
            pr.residual(X)
        fast.append((time.perf_counter() - t0) / 20)
        t0 = time.perf_counter()
        for row in X:
            q, _ = pr.system(row, 0)
            model.frf(q, f)
            model.frf(q, f, "spool")
        slow.append(time.perf_counter() - t0)
    emit(
        [
            Row(
                "bench_calibration",
                f"calibration + whole candidate search, {args.duration:g} s at 1 kHz",
                "s",
                totals,
                target=10.0,
                quick=args.quick,
                note=f"{len(cal.candidates)} candidates, {n_local} local solves",
            ),
            Row(
                "bench_calibration",
                "time per candidate (mean)",
                "s",
                [cand / max(len(cal.candidates), 1)],
                quick=args.quick,
            ),
            Row(
                "bench_calibration",
                f"one Jacobian batch ({X.shape[0]} sets, 2 outputs)",
                "ms",
                [1e3 * v for v in fast],
                baseline=[1e3 * v for v in slow],
                baseline_name="model.frf per set",
                quick=args.quick,
            ),
        ]
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
