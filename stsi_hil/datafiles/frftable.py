"""Measured FRF tables (CSV): frequency, the complex response (real/imag or
magnitude/phase) and its noise (random error, or coherence with the averages behind it).

The response is per metre of reference displacement of the output the table names
(``# output:``, a key of :data:`stsi_hil.frf.OUTPUTS`); ``docs/data-formats.md`` has the
format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stsi_hil.datafiles import csvtable
from stsi_hil.errors import InputDataError
from stsi_hil.frf import FRF, OUTPUTS
from stsi_hil.io import atomic_write, read_text_lines
from stsi_hil.measure import line_correlation, random_error
from stsi_physics.units import DIMENSIONS

__all__ = ["FRF_COLUMNS", "read_frf_csv", "write_frf_csv"]

#: FRF-table columns: name -> meaning (units in docs/data-formats.md).
FRF_COLUMNS = {
    "frequency": "line frequency (Hz)",
    "real": "real part of H",
    "imag": "imaginary part of H",
    "magnitude": "|H| (or dB)",
    "phase": "phase of H (deg or rad)",
    "coherence": "ordinary coherence γ² (0..1)",
    "random_error": "normalized random error σ/|H| of the line",
    "amplitude": "reference displacement amplitude of a sine dwell at this line",
}


class _Table:
    """The parsed columns of an FRF table, with the file, header line and rows for messages."""

    def __init__(self, src: str, hline: int, cols, data: np.ndarray, rownum, output: str):
        self.src, self.hline, self.rownum, self.output = src, hline, rownum, output
        self.names = [c[0] for c in cols]
        self.unit = dict(cols)
        self.col = {n: data[:, j] for j, n in enumerate(self.names)}

    def where(self, name: str) -> str:
        return f"line {self.hline}, column {self.names.index(name) + 1} ({name})"

    def scaled(self, name: str, dim) -> np.ndarray:
        """Column ``name`` in SI, its unit checked against ``dim``."""
        u = self.unit[name] or "1"
        pu = csvtable.column_unit(self.src, self.where(name), u)
        if tuple(pu.dim) != tuple(dim):
            raise InputDataError(
                f"{self.src}: {self.where(name)}: unit {u!r} does not fit "
                f"(expected {csvtable.dimension_text(dim)} for output {self.output})"
            )
        return self.col[name] * pu.scale

    def first_line(self, bad: np.ndarray, offset: int = 0) -> int:
        return self.rownum[int(np.nonzero(bad)[0][0]) + offset]


def _check_columns(src: str, hline: int, names: list[str]) -> bool:
    """Known columns, frequency and one complete form of H; True for real/imag."""
    for j, name in enumerate(names, start=1):
        if name not in FRF_COLUMNS:
            raise InputDataError(
                f"{src}: line {hline}, column {j}: unknown column {name!r} (known: {', '.join(FRF_COLUMNS)})"
            )
    if "frequency" not in names:
        raise InputDataError(f"{src}: missing column 'frequency' (header on line {hline})")
    cart = "real" in names or "imag" in names
    polar = "magnitude" in names or "phase" in names
    for req in (("real", "imag") if cart else ()) + (("magnitude", "phase") if polar else ()):
        if req not in names:
            both = (
                "give either real/imag or magnitude/phase columns, or both complete: "
                if cart and polar
                else ""
            )
            raise InputDataError(f"{src}: {both}missing column {req!r} (header on line {hline})")
    if not (cart or polar):
        raise InputDataError(
            f"{src}: missing columns real/imag or magnitude/phase (header on line {hline})"
        )
    return cart


def _frequencies(t: _Table) -> np.ndarray:
    f = (
        t.scaled("frequency", DIMENSIONS["frequency"])
        if t.unit["frequency"]
        else t.col["frequency"]
    )
    if np.any(f <= 0):
        raise InputDataError(f"{t.src}: line {t.first_line(f <= 0)}: frequency must be positive")
    if np.any(np.diff(f) <= 0):
        line = t.first_line(np.diff(f) <= 0, 1)
        raise InputDataError(f"{t.src}: line {line}: frequencies must increase")
    return f


#: how closely magnitude/phase must agree with real/imag in a table that has both (the
#: certification export's, for spreadsheets): 8 and 6 significant digits are written
_BOTH_FORMS_RTOL = 1e-4


def _response(t: _Table, cart: bool) -> np.ndarray:
    hdim = OUTPUTS[t.output][0]
    if cart:
        H = t.scaled("real", hdim) + 1j * t.scaled("imag", hdim)
        if "magnitude" in t.col:  # both forms: the polar one must say the same
            bad = np.abs(_polar(t, hdim) - H) > _BOTH_FORMS_RTOL * np.abs(H) + 1e-300
            if np.any(bad):
                raise InputDataError(
                    f"{t.src}: line {t.first_line(bad)}: magnitude/phase disagree with "
                    "real/imag (give one form, or both of the same H)"
                )
        return H
    return _polar(t, hdim)


def _polar(t: _Table, hdim) -> np.ndarray:
    if (t.unit["magnitude"] or "").strip() == "dB":
        mag = 10 ** (t.col["magnitude"] / 20)
    else:
        mag = t.scaled("magnitude", hdim)
    if np.any(mag < 0):
        raise InputDataError(
            f"{t.src}: line {t.first_line(mag < 0)}: magnitude must not be negative"
        )
    pu = t.unit["phase"] or ""
    if pu not in ("deg", "rad"):
        raise InputDataError(f"{t.src}: {t.where('phase')}: unit must be deg or rad, got {pu!r}")
    ph = np.radians(t.col["phase"]) if pu == "deg" else t.col["phase"]
    return mag * np.exp(1j * ph)


def _noise(t: _Table, meta: dict[str, str]):
    """Coherence, random error and independent averages of the table."""
    coh = t.scaled("coherence", DIMENSIONS["dimensionless"]) if "coherence" in t.col else None
    if coh is not None and np.any((coh < 0) | (coh > 1)):
        i = int(np.nonzero((coh < 0) | (coh > 1))[0][0])
        raise InputDataError(
            f"{t.src}: line {t.rownum[i]}, column {t.names.index('coherence') + 1} (coherence): {coh[i]:g} is outside 0..1"
        )
    n_avg = 0
    place = csvtable.meta_places(meta)["n_averages"]
    if "n_averages" in meta:
        n_avg = csvtable.integer(f"{t.src}: {place}: ", meta["n_averages"])
        if n_avg < 1:
            raise InputDataError(f"{t.src}: {place}: must be at least 1")
    if "random_error" in t.col:
        eps = t.scaled("random_error", DIMENSIONS["dimensionless"])
        if np.any(eps <= 0):
            raise InputDataError(
                f"{t.src}: line {t.first_line(eps <= 0)}: random_error must be positive"
            )
    elif coh is not None and n_avg:
        eps = random_error(np.clip(coh, 1e-12, 1 - 1e-6), n_avg)
    else:
        raise InputDataError(
            f"{t.src}: no noise information: give a random_error column, or a coherence column "
            "and a '# n_averages: N' line"
        )
    if coh is None:
        coh = 1.0 / (1.0 + 2 * max(n_avg, 1) * eps**2)
    return coh, eps, n_avg


def read_frf_csv(path: str | Path) -> FRF:
    """Read a measured FRF table (CSV; format in ``docs/data-formats.md``).

    Raises
    ------
    InputDataError
        Missing or conflicting columns (a table may give both real/imag and magnitude/phase
        when they agree), unknown unit, NaN, non-increasing frequencies,
        coherence outside [0, 1], no noise information — naming file, line and column.
    """
    path = Path(path)
    src = str(path)
    meta, sets, (hline, cells), rows, rownum = csvtable.split_csv(read_text_lines(path), src)
    cols = csvtable.parse_header(src, hline, cells)
    names = [c[0] for c in cols]
    cart = _check_columns(src, hline, names)
    where = csvtable.meta_places(meta)
    output = meta.get("output", "table_displacement")
    if output not in OUTPUTS:
        raise InputDataError(
            f"{src}: {where['output']}: unknown output {output!r} (known: {', '.join(OUTPUTS)})"
        )
    if len(rows) < 3:
        raise InputDataError(f"{src}: only {len(rows)} lines; an FRF table needs at least 3")
    t = _Table(src, hline, cols, csvtable.numbers(src, rows, rownum, names), rownum, output)
    f = _frequencies(t)
    H = _response(t, cart)
    coh, eps, n_avg = _noise(t, meta)
    ref_rms = None
    if "reference_rms" in meta:
        ref_rms = csvtable.quantity(
            src, where["reference_rms"], meta["reference_rms"], DIMENSIONS["length"]
        )
    try:
        kappa = line_correlation(meta.get("window", "hann").strip().lower())
    except InputDataError as err:
        raise InputDataError(f"{src}: {where['window']}: {err}") from None
    return FRF(
        f,
        H,
        output,
        coh,
        eps,
        n_avg,
        meta.get("estimator", "table"),
        kappa=kappa,
        source=src,
        config=csvtable.data_config(path, meta, sets),
        meta=meta,
        amplitude=t.scaled("amplitude", DIMENSIONS["length"]) if "amplitude" in names else None,
        reference_rms=ref_rms,
    )


def write_frf_csv(
    path: str | Path,
    frf: FRF,
    *,
    output: str = "table_displacement",
    meta: dict[str, str] | None = None,
    sets: list[str] | None = None,
    polar: bool = False,
) -> Path:
    """Write a measured FRF table (SI response; atomically)."""
    m = dict(meta or {})
    m.setdefault("output", output)
    if frf.n_averages:
        m.setdefault("n_averages", str(int(frf.n_averages)))
    hunit = OUTPUTS[output][1]
    cols = ["frequency [Hz]"]
    data = [frf.frequency_hz]
    if polar:
        cols += [f"magnitude [{hunit}]", "phase [deg]"]
        data += [np.abs(frf.response), np.degrees(np.unwrap(np.angle(frf.response)))]
    else:
        cols += [f"real [{hunit}]", f"imag [{hunit}]"]
        data += [frf.response.real, frf.response.imag]
    if frf.coherence is not None:
        cols.append("coherence [1]")
        data.append(frf.coherence)
    if frf.random_error is not None:
        cols.append("random_error [1]")
        data.append(frf.random_error)
    with atomic_write(path, newline="") as fh:
        fh.write("# stsi-hil measured FRF\n")
        for k, v in m.items():
            fh.write(f"# {k}: {v}\n")
        for o in sets or ():
            fh.write(f"# set: {o}\n")
        fh.write(",".join(cols) + "\n")
        np.savetxt(fh, np.column_stack(data), delimiter=",", fmt="%.10g")
    return Path(path)
