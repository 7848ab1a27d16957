"""Benchmark: response spectra (Nigam–Jennings, sub-stepped, Hermite peak) against eqsig and
pyrotd, on a real record and on a synthetic one.

Figures (emitted through ``_report.emit``):

* agreement with **eqsig** ``sdof.pseudo_response_spectra`` given the record linearly
  upsampled to ≥ 200 samples per period (the same piecewise-linear input; its sampled
  peak is then within 1.2e-4): target ≤ 0.1 %, on the whole El Centro
  1940 record (tests/data/records) from 0.1 Hz to its Nyquist frequency;
* agreement with **pyrotd** (frequency domain, band-limited interpolation) where the record
  has ≥ 40 samples per period, both padded with 400 s of zeros (no target: a second
  method, not the same input);
* time of the SRP 3.7.1 grid (0.1–50 Hz, 100 points a decade, 5 %) on a 20 s synthetic
  record at 5 ms, against eqsig on the same record (same-run baseline).

Run: python benchmarks/bench_spectra.py [--quick] [--repeat N]
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

import numpy as np
from _report import Row, add_quick, emit

RECORD = (
    Path(__file__).resolve().parent.parent / "tests" / "data" / "records" / "elCentro_Peknold.AT2"
)
G = 9.80665


def _read_at2(path: Path) -> tuple[np.ndarray, float]:
    lines = path.read_bytes().decode("ascii").replace("\r", "").split("\n")
    i, dt = next(
        (i, float(m.group(2)))
        for i, line in enumerate(lines)
        if (m := re.search(r"NPTS\s*=\s*(\d+)\s*,\s*DT\s*=\s*([0-9.Ee+-]+)", line, re.I))
    )
    vals = [float(x) for line in lines[i + 1 :] for x in line.split()]
    return np.asarray(vals) * G, dt


def _times(fn, repeat: int) -> tuple[list[float], object]:
    out, ts = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return ts, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    repeat = 1 if args.quick else args.repeat

    from stsi_hil.certification.spectra import response_spectrum, srp_frequencies
    from stsi_hil.records import kanai_tajimi

    try:
        import eqsig
        import pyrotd
    except ImportError as err:  # test dependencies; a plain install may lack them
        print(f"bench_spectra: needs eqsig and pyrotd (pip install '.[test]'): {err}")
        return 1
    pyrotd.processes = 1
    zeta = 0.05
    a, dt = _read_at2(RECORD)
    n_f = 12 if args.quick else 40
    f = np.geomspace(0.1, 0.5 / dt, n_f)
    ours = response_spectrum(a, dt, f, damping=zeta).psa  # also compiles the kernel
    t = np.arange(a.size) * dt
    ref = []
    for chunk in np.array_split(f, 6):
        up = max(1, int(np.ceil(200 * dt * chunk.max())))
        tu = np.arange((a.size - 1) * up + 1) * (dt / up)
        ref.append(
            eqsig.sdof.pseudo_response_spectra(np.interp(tu, t, a), dt / up, 1 / chunk, zeta)[2]
        )
    rel_eq = float(np.max(np.abs(ours / np.concatenate(ref) - 1)))
    pad = np.r_[a, np.zeros(int(400 / dt))]
    pad = pad if pad.size % 2 == 0 else np.r_[pad, 0.0]
    fl = np.geomspace(0.1, 1 / (40 * dt), n_f)
    rot = pyrotd.calc_spec_accels(dt, pad, fl, zeta, osc_type="psa")["spec_accel"]
    rel_rot = float(np.max(np.abs(response_spectrum(pad, dt, fl, damping=zeta).psa / rot - 1)))

    dur = 5.0 if args.quick else 20.0
    rec = kanai_tajimi(duration=dur, dt=0.005, seed=1)
    grid = srp_frequencies()
    t_ours, _ = _times(lambda: response_spectrum(rec.values, rec.dt, grid, damping=zeta), repeat)
    t_eq, _ = _times(
        lambda: eqsig.sdof.pseudo_response_spectra(rec.values, rec.dt, 1 / grid, zeta), repeat
    )
    note = "quick: fewer oscillators, 5 s record" if args.quick else ""
    emit(
        [
            Row(
                "bench_spectra",
                f"max |PSA/eqsig - 1|, El Centro 1940 (1559 x 0.02 s), {n_f} osc. 0.1-25 Hz",
                "%",
                [100 * rel_eq],
                target=0.1,
                note="eqsig on the record upsampled to >= 200 samples a period",
                quick=args.quick,
            ),
            Row(
                "bench_spectra",
                f"max |PSA/pyrotd - 1|, El Centro + 400 s zeros, {n_f} osc. 0.1-1.25 Hz",
                "%",
                [100 * rel_rot],
                note="frequency-domain method: band-limited, not linear, interpolation",
                quick=args.quick,
            ),
            Row(
                "bench_spectra",
                f"SRP grid ({grid.size} osc.), {dur:g} s synthetic record at 5 ms",
                "s",
                t_ours,
                baseline=t_eq,
                baseline_name="eqsig pseudo_response_spectra, same record",
                note=note,
                quick=args.quick,
            ),
        ]
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
