"""Measured FRFs as UFF58 (universal file format, dataset 58) records, via pyuff.

An FRF is function type 4 (complex), its coherence function type 6 (real); ``key=value``
words in the ID lines carry the configuration (``table=``, ``n_averages=``, ``output=``…).
This is the project's one UFF58 reader and writer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyuff

from stsi_hil.datafiles import csvtable
from stsi_hil.datafiles.csvtable import META_KEYS, data_config
from stsi_hil.errors import InputDataError
from stsi_hil.frf import FRF, OUTPUTS
from stsi_hil.io import atomic_path
from stsi_hil.measure import line_correlation, random_error

__all__ = ["read_uff58", "uff58_records", "write_uff58"]

_UFF_OUTPUT = {8: "table_displacement", 12: "table_acceleration", 15: "load_pressure"}
_UFF_TYPE = {v: k for k, v in _UFF_OUTPUT.items()}


def _id_fields(rec: dict) -> dict[str, str]:
    out = {}
    for k in ("id1", "id2", "id3", "id4", "id5"):
        for tok in str(rec.get(k, "") or "").split():
            if "=" in tok:
                a, b = tok.split("=", 1)
                out[a] = b
    return out


def _coherence(r: dict, cohs: list[dict], keep: np.ndarray) -> np.ndarray | None:
    """The coherence record that goes with FRF record ``r`` (same node, direction, lines)."""
    coh = None
    for c in cohs:
        cx = np.asarray(c["x"], dtype=float)
        if (
            c.get("rsp_node") == r.get("rsp_node")
            and c.get("rsp_dir") == r.get("rsp_dir")
            and cx.size == keep.size
            and np.allclose(cx, np.asarray(r["x"], dtype=float))
        ):
            coh = np.clip(np.real(np.asarray(c["data"]))[keep], 0.0, 1.0)
    return coh


def _record_frf(path: Path, where: str, r: dict, cohs: list[dict]) -> FRF:
    f = np.asarray(r["x"], dtype=float)
    H = np.asarray(r["data"], dtype=complex)
    if f.size < 3 or f.size != H.size:
        raise InputDataError(f"{where}: needs at least 3 lines of frequency and response")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(H))):
        raise InputDataError(f"{where}: NaN or infinite value")
    if np.any(np.diff(f) <= 0) or f[0] < 0:
        raise InputDataError(f"{where}: frequencies must increase")
    keep = f > 0
    idf = _id_fields(r)
    output = idf.get("output") or _UFF_OUTPUT.get(
        int(r.get("ordinate_spec_data_type", 8)), "table_displacement"
    )
    if output not in OUTPUTS:
        raise InputDataError(f"{where}: unknown output {output!r}")
    coh = _coherence(r, cohs, keep)
    n_avg = csvtable.integer(f"{where}: n_averages=", idf.get("n_averages", "0"))
    if coh is None or n_avg < 1:
        raise InputDataError(
            f"{where}: no noise information: add a coherence record (function type 6) "
            "and 'n_averages=N' in an ID line"
        )
    sets = [idf[k] for k in sorted(idf) if k.startswith("set")]
    return FRF(
        f[keep],
        H[keep],
        output,
        coh,
        random_error(np.clip(coh, 1e-12, 1 - 1e-6), n_avg),
        n_avg,
        "uff58",
        kappa=line_correlation(idf.get("window", "hann").lower()),
        source=str(path),
        config=data_config(path, {k: v for k, v in idf.items() if k in META_KEYS}, sets),
        meta=dict(idf),
    )


def read_uff58(path: str | Path) -> list[FRF]:
    """Read measured FRFs (function type 4) and coherences (type 6) from a UFF58 file.

    ``key=value`` words in the ID lines carry the configuration (``table=``, ``specimen=``,
    ``n_averages=``, ``output=``, ``window=``, ``Gp=``); responses are SI.

    Raises
    ------
    InputDataError
        Unreadable file, no FRF record, a record without noise information.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputDataError(f"{src}: no such file")
    try:
        # a value pyuff cannot combine (inf * 1j) warns there; the check below names it
        with np.errstate(invalid="ignore", over="ignore"):
            sets = pyuff.UFF(src).read_sets()
    except Exception as err:  # pyuff raises bare Exceptions of many kinds
        raise InputDataError(
            f"{src}: not a readable UFF file ({type(err).__name__}: {err})"
        ) from None
    if isinstance(sets, dict):
        sets = [sets]
    recs = [s for s in sets if int(s.get("type", 0)) == 58]
    frfs = [(i, r) for i, r in enumerate(recs) if int(r.get("func_type", 0)) == 4]
    cohs = [r for r in recs if int(r.get("func_type", 0)) == 6]
    if not frfs:
        raise InputDataError(f"{src}: no FRF record (UFF58, function type 4)")
    return [_record_frf(path, f"{src}: record {i + 1}", r, cohs) for i, r in frfs]


def uff58_records(
    frf: FRF,
    *,
    output: str = "table_displacement",
    ids: dict[str, str] | None = None,
    binary: bool = False,
) -> list[dict]:
    """A measured FRF and its coherence as UFF58 records (pyuff dictionaries): the FRF as
    function type 4 (complex128), the coherence as function type 6, explicit unit exponents."""
    words = dict(ids or {})
    words.setdefault("output", output)
    if frf.n_averages:
        words.setdefault("n_averages", str(int(frf.n_averages)))
    text = " ".join(f"{k}={v}" for k, v in words.items())
    # ID lines hold 80 characters: spread the words over lines 4 and 5
    id4, id5 = text[:80], text[80:160]
    if len(text) > 80:
        cut = text[:80].rfind(" ")
        id4, id5 = text[:cut], text[cut + 1 : cut + 81]
    dtype = _UFF_TYPE.get(output, 0)
    common = dict(
        binary=1 if binary else 0,
        id1="stsi-hil measured FRF",
        id2=output,
        id3="reference: table displacement",
        id4=id4,
        id5=id5,
        rsp_node=1,
        rsp_dir=1,
        ref_node=1,
        ref_dir=1,
        abscissa_spacing=0,
        abscissa_spec_data_type=18,
        abscissa_len_unit_exp=0,
        abscissa_force_unit_exp=0,
        abscissa_temp_unit_exp=0,
        abscissa_axis_units_lab="Hz",
        # a length (or length/time²) over the reference length: exponent 1 over 1
        ordinate_len_unit_exp=1 if dtype else 0,
        ordinate_force_unit_exp=0,
        ordinate_temp_unit_exp=0,
        orddenom_spec_data_type=8,
        orddenom_len_unit_exp=1,
        orddenom_force_unit_exp=0,
        orddenom_temp_unit_exp=0,
        z_axis_spec_data_type=0,
        z_axis_len_unit_exp=0,
        z_axis_force_unit_exp=0,
        z_axis_temp_unit_exp=0,
        z_axis_value=0.0,
        x=np.asarray(frf.frequency_hz, dtype=float),
    )
    recs = [
        pyuff.prepare_58(
            func_type=4,
            ordinate_spec_data_type=dtype,
            ordinate_axis_units_lab="SI",
            orddenom_axis_units_lab="m",
            data=np.asarray(frf.response, dtype=np.complex128),
            **common,
        )
    ]
    if frf.coherence is not None:
        recs.append(
            pyuff.prepare_58(
                func_type=6,
                ordinate_spec_data_type=0,
                ordinate_axis_units_lab="1",
                orddenom_axis_units_lab="1",
                data=np.asarray(frf.coherence, dtype=float),
                **common,
            )
        )
    return recs


def write_uff58(
    path: str | Path,
    frfs,
    *,
    output: str = "table_displacement",
    ids: dict[str, str] | None = None,
    binary: bool = False,
) -> Path:
    """Write measured FRFs and their coherence as UFF58 records to one file (atomically).

    ``frfs`` is one :class:`~stsi_hil.frf.FRF` or a ``{name: FRF}`` dict (each record's ID
    line then carries ``step=name``).
    """
    items = frfs.items() if isinstance(frfs, dict) else [(None, frfs)]
    recs = []
    for name, frf in items:
        words = dict(ids or {})
        if name is not None:
            words["step"] = name
        recs += uff58_records(frf, output=output, ids=words, binary=binary)
    if not recs:
        raise InputDataError(f"{path}: no measured FRF to export")
    with atomic_path(path) as tmp:
        tmp.unlink(missing_ok=True)  # pyuff appends to an existing file
        pyuff.UFF(str(tmp)).write_sets(recs, mode="add")
    return Path(path)
