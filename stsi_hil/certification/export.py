"""Measured FRFs and coherence for modal-analysis tools: UFF58 (universal file format,
dataset 58, via pyuff) and CSV.

UFF58 records per FRF (the notes' measured pyuff facts): the FRF is function type 4,
complex128 ordinate, abscissa frequency (specific data type 18) in Hz, ordinate numerator
and denominator both displacement (type 8, length exponent 1: the ratio is m/m); the
coherence is its own record, function type 6, real. Response node 1 direction +X (table),
reference node 1 direction +X (the demanded displacement).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from stsi_hil.errors import InputDataError
from stsi_hil.io import atomic_path, atomic_write

__all__ = ["write_uff58", "write_frf_csv", "read_uff58"]


def _records(name: str, F, *, binary: bool) -> list[dict]:
    import pyuff

    f = np.asarray(F.frequency_hz, float)
    even = f.size > 1 and np.allclose(np.diff(f), f[1] - f[0], rtol=1e-9, atol=0)
    common = dict(
        binary=1 if binary else 0,
        id2=f"stsi-hil certification step {name}",
        id3="reference: demanded table displacement",
        id4="response: table displacement",
        rsp_node=1,
        rsp_dir=1,
        ref_node=1,
        ref_dir=1,
        abscissa_spacing=1 if even else 0,
        abscissa_min=float(f[0]) if even else 0.0,
        abscissa_inc=float(f[1] - f[0]) if even else 0.0,
        abscissa_spec_data_type=18,  # frequency
        abscissa_len_unit_exp=0,
        abscissa_force_unit_exp=0,
        abscissa_temp_unit_exp=0,
        abscissa_axis_units_lab="Hz",
        x=f,
    )
    frf = pyuff.prepare_58(
        id1=f"{name} FRF H1",
        func_type=4,
        ordinate_spec_data_type=8,  # displacement
        ordinate_len_unit_exp=1,
        ordinate_force_unit_exp=0,
        ordinate_temp_unit_exp=0,
        ordinate_axis_units_lab="m",
        orddenom_spec_data_type=8,
        orddenom_len_unit_exp=1,
        orddenom_force_unit_exp=0,
        orddenom_temp_unit_exp=0,
        orddenom_axis_units_lab="m",
        data=np.asarray(F.response, dtype=np.complex128),
        **common,
    )
    out = [frf]
    if F.coherence is not None:
        coh = pyuff.prepare_58(
            id1=f"{name} coherence",
            func_type=6,
            ordinate_spec_data_type=0,  # unknown/dimensionless
            ordinate_len_unit_exp=0,
            ordinate_force_unit_exp=0,
            ordinate_temp_unit_exp=0,
            ordinate_axis_units_lab="1",
            orddenom_spec_data_type=0,
            orddenom_len_unit_exp=0,
            orddenom_force_unit_exp=0,
            orddenom_temp_unit_exp=0,
            orddenom_axis_units_lab="1",
            data=np.asarray(F.coherence, dtype=np.float64),
            **common,
        )
        out.append(coh)
    return out


def write_uff58(path: str | Path, frfs: dict, *, binary: bool = False) -> Path:
    """Write every FRF (``{step name: MeasuredFRF}``) and its coherence to one UFF file.

    Parameters
    ----------
    path : str or Path
        ``.uff`` file; replaced atomically.
    frfs : dict
        Step name → FRF (frequency in Hz, complex response m/m, coherence).
    binary : bool
        Dataset 58b (binary) instead of ASCII.
    """
    import pyuff

    if not frfs:
        raise InputDataError(f"{path}: no measured FRF to export")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.unlink()  # pyuff appends to an existing file
        uf = pyuff.UFF(str(tmp))
        sets = [r for name, F in frfs.items() for r in _records(name, F, binary=binary)]
        uf.write_sets(sets, mode="add")
    return path


def read_uff58(path: str | Path) -> list[dict]:
    """The dataset-58 records of a UFF file (pyuff dictionaries)."""
    import pyuff

    uf = pyuff.UFF(str(path))
    return [s for s in uf.read_sets() if s.get("type") == 58]


def write_frf_csv(path: str | Path, name: str, F) -> Path:
    """CSV: ``frequency_hz, magnitude, phase_deg, real, imag, coherence`` per line."""
    path = Path(path)
    coh = F.coherence if F.coherence is not None else np.full(len(F.frequency_hz), np.nan)
    with atomic_write(path, newline="") as fh:
        fh.write(f"# stsi-hil measured FRF, step {name}: demanded -> table displacement (m/m)\n")
        w = csv.writer(fh)
        w.writerow(["frequency_hz", "magnitude", "phase_deg", "real", "imag", "coherence"])
        ph = np.degrees(np.angle(F.response))
        for f, H, p, c in zip(F.frequency_hz, F.response, ph, coh):
            w.writerow(
                [
                    f"{f:.6g}",
                    f"{abs(H):.8g}",
                    f"{p:.6g}",
                    f"{H.real:.8g}",
                    f"{H.imag:.8g}",
                    f"{c:.6g}",
                ]
            )
    return path
