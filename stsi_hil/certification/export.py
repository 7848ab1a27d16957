"""Measured FRFs and coherence of a certification for modal-analysis tools and
spreadsheets: a plain CSV per step (:func:`write_frf_csv`). The UFF58 export of every step
is :func:`stsi_hil.datafiles.uff58.write_uff58`, the project's one UFF58 writer: the FRF is
function type 4, complex128 ordinate, abscissa frequency (specific data type 18) in Hz,
ordinate numerator and denominator both displacement (type 8, length exponent 1: the ratio
is m/m); the coherence is its own record, function type 6, real. Response node 1
direction +X (table), reference node 1 direction +X (the demanded displacement).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from stsi_hil.io import atomic_write

__all__ = ["write_frf_csv"]


def write_frf_csv(path: str | Path, name: str, F) -> Path:
    """CSV with ``name [unit]`` headers: ``frequency [Hz], magnitude [m/m], phase [deg],
    real [m/m], imag [m/m], coherence [1], random_error [1]`` per line (both forms of H, for
    spreadsheets; :func:`stsi_hil.datafiles.frftable.read_frf_csv` reads it back and checks
    that they agree). One comment line, then the header: the rows start on line 3."""
    path = Path(path)
    n = len(F.frequency_hz)
    coh = F.coherence if F.coherence is not None else np.full(n, np.nan)
    eps = F.random_error if F.random_error is not None else np.full(n, np.nan)
    with atomic_write(path, newline="") as fh:
        fh.write(f"# stsi-hil measured FRF of certification step {name}, demanded -> table\n")
        w = csv.writer(fh)
        w.writerow(
            [
                "frequency [Hz]",
                "magnitude [m/m]",
                "phase [deg]",
                "real [m/m]",
                "imag [m/m]",
                "coherence [1]",
                "random_error [1]",
            ]
        )
        ph = np.degrees(np.angle(F.response))
        for f, H, p, c, e in zip(F.frequency_hz, F.response, ph, coh, eps):
            w.writerow(
                [
                    f"{f:.10g}",
                    f"{abs(H):.10g}",
                    f"{p:.10g}",
                    f"{H.real:.10g}",
                    f"{H.imag:.10g}",
                    f"{c:.10g}",
                    f"{e:.10g}",
                ]
            )
    return path
