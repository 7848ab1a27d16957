"""Benchmark: response spectra (Nigam–Jennings, sub-stepped) against independent packages.

Checks stsi_hil.certification.spectra.response_spectrum against eqsig (time-domain
Nigam–Jennings, no sub-stepping) and pyrotd (frequency-domain), and times all three on the
SRP 3.7.1 grid (0.1–50 Hz, 100 points per decade, 5 % damping). pyrotd computes the
absolute acceleration in the frequency domain on the record's periodic extension, so it is
also compared with both records padded with 80 s of zeros. eqsig is also given the
record linearly upsampled to ≥ 10 samples per period at 50 Hz — the same piecewise-linear
input, so it must agree with ours everywhere. eqsig and pyrotd are benchmark-only: install
them into the venv (``pip install eqsig pyrotd``); they are not project dependencies.

Run: python benchmarks/bench_spectra.py [--duration S] [--dt S] [--repeat N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _diff(name: str, f, ours, other) -> None:
    rel = ours / other - 1
    i = int(np.argmax(np.abs(rel)))
    bands = [(0.1, 1), (1, 10), (10, 50)]
    parts = []
    for lo, hi in bands:
        m = (f >= lo) & (f <= hi)
        parts.append(f"{lo:g}-{hi:g} Hz max {np.max(np.abs(rel[m])):.2e}")
    print(
        f"  vs {name:<26} max |rel diff| {abs(rel[i]):.2e} at {f[i]:.3g} Hz; "
        f"median {np.median(np.abs(rel)):.2e}; " + "; ".join(parts)
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="record length (s)")
    ap.add_argument("--dt", type=float, default=0.005, help="record step (s)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from stsi_hil.certification.spectra import response_spectrum, srp_frequencies
    from stsi_hil.records import kanai_tajimi

    try:
        import eqsig
        import pyrotd
    except ImportError as err:
        print(f"bench_spectra: needs eqsig and pyrotd in the venv ({err}); skipped")
        return 0
    rec = kanai_tajimi(duration=args.duration, dt=args.dt, seed=1)
    a, dt = rec.values, rec.dt
    f = srp_frequencies()
    zeta = 0.05
    response_spectrum(a[:100], dt, f[:2], damping=zeta)  # compile the kernel first
    t_ours, ours = _best(lambda: response_spectrum(a, dt, f, damping=zeta).psa, args.repeat)
    t_eq, eq = _best(
        lambda: eqsig.sdof.pseudo_response_spectra(a, dt, 1 / f, xi=zeta)[2], args.repeat
    )
    up = 10  # 100 samples per period at 20 Hz, 20 at 50 Hz for a 5 ms record
    t_up = np.arange((a.size - 1) * up + 1) * (dt / up)
    a_up = np.interp(t_up, np.arange(a.size) * dt, a)  # the same piecewise-linear input
    t_equp, equp = _best(
        lambda: eqsig.sdof.pseudo_response_spectra(a_up, dt / up, 1 / f, xi=zeta)[2], args.repeat
    )
    ours_up = response_spectrum(a_up, dt / up, f, damping=zeta).psa
    t_rot, rot = _best(lambda: pyrotd.calc_spec_accels(dt, a, f, zeta)["spec_accel"], args.repeat)
    print(
        f"record: Kanai-Tajimi {args.duration:g} s at dt {dt:g} s ({a.size} samples); "
        f"{f.size} oscillators 0.1-50 Hz, zeta {zeta:g}; eqsig {eqsig.__version__}, "
        f"pyrotd {pyrotd.__version__}"
    )
    lim = 1 / (10 * dt)
    low = f <= lim
    print(
        f"agreement (ours / other - 1); the record has >= 10 samples per period below {lim:g} Hz:"
    )
    _diff("eqsig, same record", f, ours, eq)
    print(
        f"    (f <= {lim:g} Hz only: max {np.max(np.abs(ours[low] / eq[low] - 1)):.2e}; above, eqsig does not sub-step)"
    )
    _diff(f"eqsig, both on record x{up}", f, ours_up, equp)
    _diff(f"eqsig x{up} (peak sampling)", f, ours, equp)
    _diff("pyrotd, record as is", f, ours, rot)
    # pyrotd works in the frequency domain on the record's periodic extension and returns
    # the absolute (not pseudo) acceleration: pad both with quiet time to compare
    pad = np.r_[a, np.zeros(int(80 / dt))]
    _diff(
        "pyrotd, both + 80 s of zeros",
        f,
        response_spectrum(pad, dt, f, damping=zeta).psa,
        pyrotd.calc_spec_accels(dt, pad, f, zeta)["spec_accel"],
    )
    print(f"time, best of {args.repeat}:")
    print(f"  ours (numba, sub-stepped) {t_ours * 1e3:8.1f} ms")
    print(
        f"  eqsig                     {t_eq * 1e3:8.1f} ms   ours is {t_eq / t_ours:5.1f}x faster"
    )
    print(
        f"  eqsig upsampled x{up:<2}       {t_equp * 1e3:8.1f} ms   ours is {t_equp / t_ours:5.1f}x faster"
    )
    print(
        f"  pyrotd                    {t_rot * 1e3:8.1f} ms   ours is {t_rot / t_ours:5.1f}x faster"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
