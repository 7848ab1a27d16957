"""Earthquake records: readers of the layouts labs get (PEER ``.AT2`` in all its
layouts, COSMOS V1/V2, ESM/ITACA ASCII, K-NET ASCII, USGS SMC, text/CSV tables), a
synthetic Kanai–Tajimi generator, baseline-corrected integration to table displacement,
scaling.

:func:`read_record` tells the layouts apart by content (:data:`FORMATS`);
``docs/data-formats.md`` documents what each reader takes from its files. No record can
be downloaded here, so the shipped default motion is synthetic (:func:`kanai_tajimi`);
users bring their own files. Every reader error is an
:class:`~stsi_hil.errors.InputDataError` of one line naming the file, the line and the
problem.

Integration (:func:`acceleration_to_displacement`), in this order:

1. pad zeros at both ends, 1.5·order/f_c in total (Boore & Bommer 2005), so the
   acausal filter's transients stay inside the padded record;
2. zero-phase Butterworth high-pass at f_c (default 0.1 Hz), order ``order`` (forward and
   backward passes of order/2 each); it also removes any constant baseline offset;
3. integrate twice with the trapezoid rule;
4. subtract the cubic that brings the end displacement and velocity exactly to zero
   (the start is zero already): the baseline correction of what the filter left;
5. trim the padding back to where |d| first and last exceeds 1 % of its peak, and
   taper 0.5 s at each end with a half cosine so the table starts and ends at rest.

The returned acceleration is the second derivative of the returned displacement, so
the three histories stay consistent.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from stsi_hil.errors import InputDataError, UnitError
from stsi_hil.io import atomic_write
from stsi_hil.signals import parse_quantity
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.schema import SI_RANGE, known_profiles
from stsi_physics.units import DIMENSIONS, dimension_name, parse_unit

__all__ = [
    "Record",
    "Motion",
    "FORMATS",
    "record_format",
    "read_at2",
    "write_at2",
    "read_table",
    "write_table",
    "read_record",
    "kanai_tajimi",
    "acceleration_to_displacement",
    "record_displacement",
    "find_record",
]

_QUANTITIES = {"acceleration": "acceleration", "velocity": "velocity", "length": "displacement"}


@dataclass
class Record:
    """A uniformly sampled ground-motion history.

    Attributes
    ----------
    values : numpy.ndarray
        The history in SI (m/s², m/s or m).
    dt : float
        Sample interval (s).
    quantity : str
        ``acceleration``, ``velocity`` or ``displacement``.
    name : str
        Description (station, component, or the generator's parameters).
    source : str
        File it was read from, or ``synthetic``.
    unit : str
        Unit the file declared (the values are converted to SI).
    meta : dict
        Anything else (seed, generator parameters, header lines).
    """

    values: np.ndarray
    dt: float
    quantity: str = "acceleration"
    name: str = ""
    source: str = ""
    unit: str = "m/s^2"
    meta: dict = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        """Sample instants (s) from 0."""
        return np.arange(self.values.size) * self.dt

    @property
    def duration(self) -> float:
        return self.values.size * self.dt

    @property
    def peak(self) -> float:
        """Peak absolute value (SI)."""
        return float(np.max(np.abs(self.values))) if self.values.size else 0.0

    @property
    def pga(self) -> float:
        """Peak ground acceleration (m/s²); only for acceleration records."""
        if self.quantity != "acceleration":
            raise InputDataError(f"{self.source}: a {self.quantity} record has no PGA")
        return self.peak

    def scaled(self, factor: float) -> Record:
        """A copy with every value times ``factor``."""
        return replace(self, values=self.values * factor, meta={**self.meta, "scale": factor})


@dataclass
class Motion:
    """Consistent acceleration, velocity and displacement histories (SI), sampled at ``dt``."""

    acceleration: np.ndarray
    velocity: np.ndarray
    displacement: np.ndarray
    dt: float
    meta: dict = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.displacement.size) * self.dt


# ---------------------------------------------------------------------------- file text

# one number of a record's data: free format, or Fortran E/F fields that run together
# (``4.1843182E-03-2.9706252E-03``); D exponents as Fortran writes them
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?")
_GAP = re.compile(r"[\s,;]*")
_MAX_HEADER = 80  # header lines searched for a format's markers


def _record_lines(path: Path) -> list[str]:
    """The lines of a record file without their ends, whatever they are (LF, CR LF,
    CR CR LF, lone CR); UTF-8, or Latin-1 for the old 8-bit headers.

    ``str.splitlines`` would split CR CR LF into two lines (an empty one each time) and
    shift every line number, so the text is split at LF, and CRs are stripped.
    """
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputDataError(f"{path}: no such record file") from None
    except IsADirectoryError:
        raise InputDataError(f"{path}: is a folder, not a record file") from None
    except OSError as err:
        raise InputDataError(f"{path}: cannot read: {err.strerror}") from None
    if b"\0" in raw[:65536]:
        raise InputDataError(f"{path}: not a text record file (it holds NUL bytes)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    sep = "\n" if "\n" in text else "\r"
    lines = [ln.rstrip("\r") for ln in text.split(sep)]
    if lines and lines[-1] == "":
        lines.pop()  # the end of the last line, not a line
    return lines


def _numbers(line: str) -> list[float] | None:
    """The numbers of a data line (separated by blanks, commas or semicolons, or Fortran
    fields that touch), or None if anything else is on it."""
    out, pos = [], 0
    for m in _NUMBER.finditer(line):
        if _GAP.fullmatch(line, pos, m.start()) is None:
            return None
        out.append(float(m.group().replace("D", "E").replace("d", "e")))
        pos = m.end()
    if _GAP.fullmatch(line, pos) is None:
        return None
    return out


def _data_values(path: Path, lines: list[str], start: int) -> tuple[list[float], int, int]:
    """The numbers from line index ``start`` on, up to a trailer (``*** End Data ***``,
    ``End-of-data``, any text after the data), and the 1-based first and last data line.

    Raises
    ------
    InputDataError
        A line that is not numbers, with numbers after it (a broken value, not a trailer).
    """
    values: list[float] = []
    first = last = 0
    stop = None
    for i in range(start, len(lines)):
        text = lines[i].strip()
        if not text:
            continue
        nums = _numbers(text)
        if nums is None:
            if _NUMBER.match(text):  # starts as data: a broken value, not a trailer
                raise InputDataError(f"{path}: line {i + 1}: not a number: {_bad_token(text)!r}")
            if values and stop is None:
                stop = i  # a trailer (``*** End Data ***``, ``End-of-data``)
            elif stop is None and not (text.startswith("*") or text[0].isalpha()):
                stop = i
            # else a marker between the header and the data (``*** Begin data ***``)
            continue
        if stop is not None:
            bad = lines[stop].strip()
            raise InputDataError(f"{path}: line {stop + 1}: not a number: {_bad_token(bad)!r}")
        values.extend(nums)
        first = first or i + 1
        last = i + 1
    return values, first, last


def _bad_token(text: str) -> str:
    """The first blank-separated word of a line that is not a number (or numbers)."""
    for tok in re.split(r"[\s,;]+", text):
        if tok and _numbers(tok) is None:
            return tok[:40]
    return text[:40]


def _normal_unit(text: str) -> str:
    """A record file's unit text in this project's spelling (``cm/sec2`` -> ``cm/s^2``;
    ``gal`` is the seismologists' Gal, cm/s², not the US gallon)."""
    u = text.strip().strip("()[]").strip().lower()
    u = re.sub(r"\s+", "", u)
    if u in ("gal", "gals", "galileo"):
        return "cm/s^2"
    u = u.replace("sec", "s").replace("**", "^")
    u = re.sub(r"/s/s$", "/s^2", u)
    u = re.sub(r"/s2$", "/s^2", u)
    return u


def _unit_scale(unit: str, dim: str, path: Path, line: int | None) -> float:
    where = f"{path}: line {line}: " if line else f"{path}: "
    try:
        u = parse_unit(unit)
    except UnitError as err:
        raise InputDataError(f"{where}{err}") from None
    if tuple(u.dim) != tuple(DIMENSIONS[dim]):
        raise InputDataError(f"{where}unit {unit!r} is a {dimension_name(u.dim)}, expected a {dim}")
    return u.scale


_WANT = {"acceleration": "acceleration", "velocity": "velocity", "displacement": "length"}


@dataclass
class _Series:
    """What a reader found, before the caller's declarations and the conversion to SI."""

    values: list[float] | np.ndarray
    dt: float | None
    unit: str | None
    quantity: str
    name: str
    format: str
    meta: dict = field(default_factory=dict)
    unit_line: int | None = None  # where the unit was stated, for the messages
    unit_hint: str = ""  # what to say when the file states no unit


def _finish(path: Path, s: _Series, *, units: str | None, dt: float | None) -> Record:
    """The :class:`Record` of a series: declared ``units``/``dt`` win over the file's
    (``meta['overrides']`` says what they replaced); SI values, finite, at least 2."""
    overrides = {}
    unit = s.unit
    if units:
        declared = units.split(",")[-1].strip()
        if unit and _normal_unit(unit) != _normal_unit(declared):
            overrides["unit"] = f"file {unit}, declared {declared}"
        unit = declared
    if unit is None:
        raise InputDataError(
            f"{path}: {s.unit_hint or 'cannot tell the units'}: pass --record-units "
            "(e.g. g or cm/s^2)"
        )
    step = s.dt
    if dt is not None:
        if step is not None and abs(step - dt) > 1e-9 * dt:
            overrides["dt"] = f"file {step:g} s, declared {dt:g} s"
        step = dt
    if step is None or not (step > 0 and math.isfinite(step)):
        raise InputDataError(f"{path}: no sample interval: pass --record-dt (e.g. 0.005s)")
    quantity = s.quantity
    norm = _normal_unit(unit)
    try:
        dim = dimension_name(parse_unit(norm).dim)
    except UnitError as err:
        where = f"line {s.unit_line}: " if s.unit_line and not units else ""
        raise InputDataError(f"{path}: {where}unit {unit!r}: {err}") from None
    if units and dim in _QUANTITIES:
        quantity = _QUANTITIES[dim]  # a declared unit says what the record is
    if norm == "g" and quantity != "acceleration":
        where = f"line {s.unit_line}: " if s.unit_line else ""
        raise InputDataError(f"{path}: {where}a {quantity} record cannot be in units of g")
    scale = _unit_scale(norm, _WANT[quantity], path, None if units else s.unit_line)
    v = np.asarray(s.values, dtype=float)
    if v.size < 2:
        raise InputDataError(f"{path}: needs at least two samples, found {v.size}")
    if not np.all(np.isfinite(v)):
        raise InputDataError(f"{path}: values must be finite")
    if np.any(np.abs(v) > SI_RANGE[1]):
        raise InputDataError(f"{path}: values must be at most {SI_RANGE[1]:g} in magnitude")
    meta = {"format": s.format, **s.meta}
    if overrides:
        meta["overrides"] = overrides
    return Record(
        v * scale, float(step), quantity, name=s.name, source=str(path), unit=unit, meta=meta
    )


def _one_channel(path: Path, column, fmt: str) -> None:
    if column not in (None, 1, "1"):
        raise InputDataError(f"{path}: --record-column {column}: a {fmt} file holds one series")


# ---------------------------------------------------------------------------- PEER AT2

# ``NPTS=  4000, DT= .01000 SEC`` in either order, any case, any spacing, a trailing comma
_NPTS = re.compile(r"\bNPTS\s*=\s*(\d+)", re.I)
_DT = re.compile(r"\bDT\s*=\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?)", re.I)
# ``7997 0.0050 NPTS, DT`` (the numbers first)
_NPTS_FIRST = re.compile(
    r"^\s*(\d+)\s*,?\s+([-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?)\s*,?\s*NPTS\s*,?\s*DT\b", re.I
)
_AT2_UNITS = [
    (re.compile(r"\bUNITS?\s+(?:OF|ARE|IN|=|:)\s*\(?\s*G\b", re.I), "g"),
    (re.compile(r"\bIN\s+G\b|\(\s*G\s*\)", re.I), "g"),
    (re.compile(r"\bCM\s*/\s*S(?:EC)?\s*(?:/\s*S(?:EC)?|\^?\s*2|\*\*\s*2)", re.I), "cm/s^2"),
    (re.compile(r"\bGALS?\b", re.I), "cm/s^2"),
    (re.compile(r"\bM\s*/\s*S(?:EC)?\s*(?:/\s*S(?:EC)?|\^?\s*2|\*\*\s*2)", re.I), "m/s^2"),
    (re.compile(r"\bCM\s*/\s*S(?:EC)?\b", re.I), "cm/s"),
    (re.compile(r"\b(?:UNITS?\s+(?:OF|ARE|IN)|IN)\s*\(?\s*CM\b", re.I), "cm"),
]
_AT2_SUFFIX = {".AT2": "acceleration", ".VT2": "velocity", ".DT2": "displacement"}


def _npts_line(lines: list[str]) -> tuple[int, int, str] | None:
    """Index of the NPTS/DT line in the first lines, its NPTS and DT text."""
    for i, line in enumerate(lines[:_MAX_HEADER]):
        m = _NPTS_FIRST.match(line)
        if m:
            return i, int(m.group(1)), m.group(2)
        n, d = _NPTS.search(line), _DT.search(line)
        if n and d:
            return i, int(n.group(1)), d.group(1)
    return None


def _looks_at2(lines: list[str]) -> bool:
    return _npts_line(lines) is not None


def _at2_series(path: Path, lines: list[str]) -> _Series:
    found = _npts_line(lines)
    if found is None:
        first = next((i for i, ln in enumerate(lines) if ln.strip() and _numbers(ln)), None)
        if first:
            raise InputDataError(
                f"{path}: line {first}: expected the 'NPTS= n, DT= dt SEC' line before the "
                f"data, got {lines[first - 1].strip()[:60]!r}"
            )
        raise InputDataError(
            f"{path}: no 'NPTS= n, DT= dt' line in the first {_MAX_HEADER} lines: not a "
            "PEER record (for a text table, give --record-units and --record-dt)"
        )
    k, npts, dt_text = found
    dt = _float(dt_text, path, k + 1)
    if not (dt > 0 and math.isfinite(dt)):
        raise InputDataError(f"{path}: line {k + 1}: DT must be positive, got {dt_text}")
    head = lines[: k + 1]
    quantity = _AT2_SUFFIX.get(path.suffix.upper(), "acceleration")
    for line in head:
        words = re.findall(r"ACCELERATION|VELOCITY|DISPLACEMENT", line.upper())
        if words:
            quantity = words[0].lower()
            break
    unit = unit_line = None
    for i, line in enumerate(head, start=1):
        for rx, u in _AT2_UNITS:
            if rx.search(line):
                unit, unit_line = u, i
                break
        if unit:
            break
    hint = ""
    if unit is None:
        said = next(((i, h) for i, h in enumerate(head, 1) if "UNIT" in h.upper()), None)
        hint = (
            f"line {said[0]}: cannot tell the units from {said[1].strip()[:60]!r}"
            if said
            else f"cannot tell the units: no header line (1-{k + 1}) names them"
        )
    values, first, last = _data_values(path, lines, k + 1)
    if len(values) != npts:
        span = f" (lines {first}-{last})" if first else ""
        raise InputDataError(
            f"{path}: line {k + 1}: header says NPTS={npts} but the file holds "
            f"{len(values)} values{span}"
        )
    # a database banner first (PEER, PACIFIC ENGINEERING): the record's name is line 2
    banner = re.search(r"DATABASE|STRONG[- ]MOTION DATA|PROCESSING BY", head[0], re.I)
    name = (head[1] if banner and k >= 2 else head[0]).strip()
    return _Series(
        values,
        dt,
        unit,
        quantity,
        name,
        "PEER AT2",
        {"header": list(head), "npts": npts, "npts_line": k + 1, "data_lines": (first, last)},
        unit_line,
        hint,
    )


def read_at2(path: str | Path, *, units: str | None = None, dt: float | None = None) -> Record:
    """Read a PEER strong-motion record (``.AT2``, ``.VT2``, ``.DT2``), any of its layouts.

    The header is found by its content, not by a line count: it ends at the line that
    gives NPTS and DT (``NPTS=  4000, DT= .01000 SEC``, ``NPTS=  12000, dt=  .00500``,
    ``NPTS=  7814, DT= .0050 SEC,``, or ``7997 0.0050 NPTS, DT``), searched in the first
    lines. The units come from any header line (``UNITS OF G``, ``The units are (g)``,
    ``Acceleration in g``, ``CM/SEC/SEC``…), the quantity from the words ACCELERATION,
    VELOCITY, DISPLACEMENT (else the suffix). NPTS values follow, free format or Fortran
    fields (``5E15.7``, ``8F10.5``), after any marker line (``*** Begin data ***``) and
    up to a trailer (``*** End Data ***``); line ends LF, CR LF or CR CR LF.

    Parameters
    ----------
    units, dt : optional
        Declared units and sample interval; they win over the file's (``meta['overrides']``).

    Raises
    ------
    InputDataError
        No NPTS/DT line, unknown units, a value that is not a number (its line), or fewer
        or more values than NPTS.
    """
    path = Path(path)
    return _finish(path, _at2_series(path, _record_lines(path)), units=units, dt=dt)


# ---------------------------------------------------------------------------- ESM / ITACA

_ESM_KEY = re.compile(r"^([A-Z][A-Z0-9_/^.\-]*):\s?(.*)$")


def _looks_esm(lines: list[str]) -> bool:
    keys = {m.group(1) for ln in lines[:_MAX_HEADER] if (m := _ESM_KEY.match(ln.strip()))}
    return {"SAMPLING_INTERVAL_S", "NDATA"} <= keys


def _esm_series(path: Path, lines: list[str]) -> _Series:
    head: dict[str, tuple[str, int]] = {}
    start = None
    for i, line in enumerate(lines):
        m = _ESM_KEY.match(line.strip())
        if m:
            head[m.group(1)] = (m.group(2).strip(), i + 1)
            continue
        if line.strip() and _numbers(line.strip()) is not None:
            start = i
            break
    for key in ("SAMPLING_INTERVAL_S", "NDATA", "UNITS", "DATA_TYPE"):
        if not head.get(key, ("", 0))[0]:
            raise InputDataError(f"{path}: ESM header has no {key}")
    dt_text, dt_line = head["SAMPLING_INTERVAL_S"]
    dt = _float(dt_text, path, dt_line)
    n_text, n_line = head["NDATA"]
    try:
        ndata = int(n_text)
    except ValueError:
        raise InputDataError(f"{path}: line {n_line}: NDATA: not an integer: {n_text!r}") from None
    dtype, type_line = head["DATA_TYPE"]
    quantity = dtype.strip().lower()
    if quantity not in _WANT:
        raise InputDataError(
            f"{path}: line {type_line}: DATA_TYPE {dtype!r}: expected ACCELERATION, VELOCITY "
            "or DISPLACEMENT"
        )
    values, first, last = _data_values(path, lines, start if start is not None else len(lines))
    if len(values) != ndata:
        span = f" (lines {first}-{last})" if first else ""
        raise InputDataError(
            f"{path}: line {n_line}: NDATA={ndata} but the file holds {len(values)} values{span}"
        )
    unit, unit_line = head["UNITS"]
    name = " ".join(
        head[k][0] for k in ("EVENT_NAME", "NETWORK", "STATION_CODE", "STREAM") if k in head
    )
    stated = {}
    for key, (text, _) in head.items():
        if key.startswith(("PGA_", "PGV_", "PGD_")) and text:
            with contextlib.suppress(ValueError):
                stated[key] = float(text)
    return _Series(
        values,
        dt,
        unit,
        quantity,
        name,
        "ESM ASCII",
        {"header": {k: v for k, (v, _) in head.items()}, "stated": stated},
        unit_line,
    )


# ---------------------------------------------------------------------------- K-NET / KiK-net


def _looks_knet(lines: list[str]) -> bool:
    return bool(lines) and lines[0].startswith("Origin Time") and len(lines) > 17


def _knet_series(path: Path, lines: list[str]) -> _Series:
    head = {}
    for i, line in enumerate(lines[:17], start=1):
        key, value = line[:18].strip(), line[18:].strip()
        if not key:
            raise InputDataError(f"{path}: line {i}: expected a K-NET header key in columns 1-18")
        head[key] = (value, i)
    need = ("Sampling Freq(Hz)", "Scale Factor", "Dir.")
    for key in need:
        if key not in head:
            raise InputDataError(f"{path}: K-NET header has no {key!r} line")
    fs_text, fs_line = head["Sampling Freq(Hz)"]
    m = re.fullmatch(r"\s*([0-9.]+)\s*(?:Hz)?\s*", fs_text, re.I)
    if not m:
        raise InputDataError(f"{path}: line {fs_line}: Sampling Freq: {fs_text!r} is not a rate")
    fs = _float(m.group(1), path, fs_line)
    sf_text, sf_line = head["Scale Factor"]
    m = re.fullmatch(r"\s*([0-9.Ee+-]+)\s*\(\s*gal\s*\)\s*/\s*([0-9.Ee+-]+)\s*", sf_text, re.I)
    if not m:
        raise InputDataError(
            f"{path}: line {sf_line}: Scale Factor {sf_text!r}: expected 'N(gal)/M'"
        )
    scale = _float(m.group(1), path, sf_line) / _float(m.group(2), path, sf_line)
    values, first, last = _data_values(path, lines, 17)
    counts = np.asarray(values, dtype=float)
    # counts carry the recorder's offset: remove the record's mean after scaling
    acc = (counts - counts.mean()) * scale if counts.size else counts
    stated = {}
    if "Max. Acc. (gal)" in head:
        with contextlib.suppress(ValueError):
            stated["max_acc_gal"] = float(head["Max. Acc. (gal)"][0])
    name = " ".join(
        head[k][0] for k in ("Origin Time", "Station Code", "Dir.") if k in head and head[k][0]
    )
    return _Series(
        acc,
        1.0 / fs if fs > 0 else None,
        "cm/s^2",
        "acceleration",
        name,
        "K-NET ASCII",
        {
            "header": {k: v for k, (v, _) in head.items()},
            "stated": stated,
            "scale_gal_per_count": scale,
            "offset_counts": float(counts.mean()) if counts.size else 0.0,
        },
        sf_line,
    )


# ---------------------------------------------------------------------------- USGS SMC

_SMC_TYPES = {
    0: ("acceleration", "unknown"),
    1: ("acceleration", "uncorrected accelerogram"),
    2: ("acceleration", "corrected accelerogram"),
    3: ("velocity", "velocity"),
    4: ("displacement", "displacement"),
}
_SMC_UNITS = {"acceleration": "cm/s^2", "velocity": "cm/s", "displacement": "cm"}
_SMC_NO_INT, _SMC_NO_REAL = -32768, 1.0e38


def _looks_smc(lines: list[str], suffix: str) -> bool:
    if len(lines) < 28 or not re.match(r"^\s*\d\s+\S", lines[0]):
        return False
    return suffix.lower() == ".smc" or all(ln.startswith("*") for ln in lines[1:11])


def _fixed_ints(path: Path, lines: list[str], start: int, n_lines: int, width: int) -> list[int]:
    out = []
    for i in range(start, start + n_lines):
        line = lines[i] if i < len(lines) else ""
        for j in range(0, len(line.rstrip()), width):
            cell = line[j : j + width].strip()
            try:
                out.append(int(cell))
            except ValueError:
                raise InputDataError(
                    f"{path}: line {i + 1}: columns {j + 1}-{j + width}: not an integer: {cell!r}"
                ) from None
    return out


def _smc_series(path: Path, lines: list[str]) -> _Series:
    code = int(lines[0].split()[0])
    if code not in _SMC_TYPES:
        raise InputDataError(
            f"{path}: line 1: SMC data type {code} is not a time history (0-4: "
            "accelerogram, velocity, displacement)"
        )
    quantity, kind = _SMC_TYPES[code]
    ints = _fixed_ints(path, lines, 11, 6, 10)
    if len(ints) != 48:
        raise InputDataError(f"{path}: lines 12-17: expected 48 integers (8I10), got {len(ints)}")
    reals: list[float] = []
    for i in range(17, 27):
        nums = _numbers(lines[i]) if i < len(lines) else None
        if nums is None:
            raise InputDataError(f"{path}: line {i + 1}: expected 5 reals (5E15.7)")
        reals.extend(nums)
    if len(reals) != 50:
        raise InputDataError(f"{path}: lines 18-27: expected 50 reals (5E15.7), got {len(reals)}")
    n_comments, npts, rate = ints[15], ints[16], reals[1]
    if n_comments == _SMC_NO_INT or n_comments < 0:
        raise InputDataError(f"{path}: line 13: integer 16 (comment lines) is not given")
    if npts == _SMC_NO_INT or npts < 2:
        raise InputDataError(f"{path}: line 14: integer 17 (number of samples) is not given")
    if not (0 < rate < _SMC_NO_REAL):
        raise InputDataError(f"{path}: line 18: real 2 (samples per second) is not given")
    start = 27 + n_comments
    comments = lines[27:start]
    if code == 0:  # "unknown": the text and comments may still say what it is
        for line in lines[1:11] + comments:
            words = re.findall(r"ACCELERATION|VELOCITY|DISPLACEMENT", line.upper())
            if words:
                quantity = words[0].lower()
                break
    values, first, last = _data_values(path, lines, start)
    if len(values) != npts:
        span = f" (lines {first}-{last})" if first else ""
        raise InputDataError(
            f"{path}: line 14: integer 17 says {npts} samples but the file holds "
            f"{len(values)} values{span}"
        )
    stated = {}
    m = re.search(r"pk\s+mtn\s*=\s*(\S+)", " ".join(lines[1:11]), re.I)
    if m:
        with contextlib.suppress(ValueError):
            stated["peak"] = float(m.group(1))
    name = next(
        (c.strip("| ").strip() for c in comments if c.strip("| ").strip()), lines[0][1:].strip()
    )
    return _Series(
        values,
        1.0 / rate,
        _SMC_UNITS[quantity],
        quantity,
        name,
        f"USGS SMC ({kind})",
        {"stated": stated, "comments": [c.rstrip() for c in comments]},
        1,
    )


# ---------------------------------------------------------------------------- COSMOS V1/V2

_COSMOS_FIRST = re.compile(r"\(Format\s+v?(\d+\.\d+)\s+with\s+(\d+)\s+text\s+lines\)", re.I)
_COSMOS_BLOCK = re.compile(
    r"^\s*(\d+)\s+(Integer|Real)-header\s+values\s+follow\s+on\s+(\d+)\s+lines", re.I
)
_COSMOS_COMMENTS = re.compile(r"^\s*(\d+)\s+Comment\s+line", re.I)
_COSMOS_DATA = re.compile(
    r"^\s*(\d+)\s+(\w+)\s+pts\b.*?units\s*=\s*([^,(]+?)\s*(?:\((\d+)\))?\s*,\s*"
    r"Format\s*=\s*\(\s*(\d*)\s*[EFG](\d+)(?:\.\d+)?\s*\)",
    re.I,
)
_COSMOS_STAGES = {"raw": "V0", "uncorrected": "V1", "corrected": "V2"}


def _looks_cosmos(lines: list[str]) -> bool:
    return bool(lines) and _COSMOS_FIRST.search(lines[0]) is not None


def _fixed_values(path: Path, line: str, i: int, width: int) -> list[float]:
    out = []
    body = line.rstrip()
    for j in range(0, len(body), width):
        cell = body[j : j + width].strip()
        try:
            out.append(float(cell.replace("D", "E")))
        except ValueError:
            raise InputDataError(
                f"{path}: line {i + 1}: columns {j + 1}-{j + width}: not a number: {cell!r}"
            ) from None
    return out


def _cosmos_header_values(path: Path, lines: list[str], i: int):
    """The integer and real header values of a COSMOS channel whose integer-header line is
    ``lines[i]``: ``(ints, reals, i)``, ``i`` now the line after the real header."""
    ints: list[float] = []
    reals: list[float] = []
    for want, store in (("integer", ints), ("real", reals)):
        b = _COSMOS_BLOCK.match(lines[i]) if i < len(lines) else None
        if not b or b.group(2).lower() != want:
            raise InputDataError(
                f"{path}: line {i + 1}: expected the '{want.capitalize()}-header values "
                "follow on N lines' line"
            )
        count, n_lines = int(b.group(1)), int(b.group(3))
        for k in range(i + 1, i + 1 + n_lines):
            nums = _numbers(lines[k]) if k < len(lines) else None
            if nums is None:
                raise InputDataError(f"{path}: line {k + 1}: {want} header: not numbers")
            store.extend(nums)
        if len(store) != count:
            raise InputDataError(
                f"{path}: line {i + 1}: says {count} {want} values, lines {i + 2}-"
                f"{i + 1 + n_lines} hold {len(store)}"
            )
        i += 1 + n_lines
    return ints, reals, i


def _cosmos_values(path: Path, lines: list[str], i: int, d: re.Match):
    """The values of the COSMOS data block whose header line ``lines[i]`` matched ``d``:
    ``(values, number of data lines)``."""
    npts, quantity = int(d.group(1)), d.group(2).lower()
    per_line = int(d.group(5) or 1)
    width = int(d.group(6))
    head_line = i + 1
    n_lines = -(-npts // per_line)
    values: list[float] = []
    for k in range(i + 1, i + 1 + n_lines):
        if (
            k >= len(lines)
            or _COSMOS_FIRST.search(lines[k])
            or re.match(r"^\s*End-of-data", lines[k], re.I)
        ):
            raise InputDataError(
                f"{path}: line {head_line}: declares {npts} {quantity} points, the "
                f"data end after {len(values)} (line {k})"
            )
        values.extend(_fixed_values(path, lines[k], k, width))
    if len(values) != npts:
        raise InputDataError(
            f"{path}: line {head_line}: declares {npts} {quantity} points, lines "
            f"{head_line + 1}-{head_line + n_lines} hold {len(values)}"
        )
    return values, n_lines


def _cosmos_channels(path: Path, lines: list[str]) -> list[dict]:
    """Every data block of a COSMOS file (channels one after another, each with its text,
    integer, real and comment headers and one or more data blocks)."""
    chans = []
    i = 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        m = _COSMOS_FIRST.search(lines[i])
        if not m:
            raise InputDataError(
                f"{path}: line {i + 1}: expected a COSMOS text header "
                f"('... (Format v01.20 with 13 text lines)'), got {lines[i].strip()[:50]!r}"
            )
        n_text = int(m.group(2))
        text = lines[i : i + n_text]
        stage_word = lines[i][:25].strip().lower()
        stage = next((v for k, v in _COSMOS_STAGES.items() if stage_word.startswith(k)), "")
        if "spectr" in stage_word:
            raise InputDataError(f"{path}: line {i + 1}: a COSMOS V3 spectrum, not a time history")
        if stage == "V0" or "count" in stage_word:
            raise InputDataError(
                f"{path}: line {i + 1}: a COSMOS V0 record (raw counts): read its V1 or V2 file"
            )
        i += n_text
        ints, reals, i = _cosmos_header_values(path, lines, i)
        c = _COSMOS_COMMENTS.match(lines[i]) if i < len(lines) else None
        if not c:
            raise InputDataError(f"{path}: line {i + 1}: expected the 'N Comment line(s)' line")
        i += 1 + int(c.group(1))
        no_real = -999.0
        nd = re.search(r":\s*(-?\d+)\s*,\s*(-?[\d.]+)\s*$", " ".join(text))
        if nd:
            no_real = float(nd.group(2))
        while i < len(lines) and (d := _COSMOS_DATA.match(lines[i])):
            quantity, unit = d.group(2).lower(), d.group(3)
            head_line = i + 1
            values, n_lines = _cosmos_values(path, lines, i, d)
            i += 1 + n_lines
            if i < len(lines) and re.match(r"^\s*End-of-data", lines[i], re.I):
                i += 1
            dt_ms = reals[61] if len(reals) > 61 else no_real
            chans.append(
                dict(
                    values=values,
                    quantity=quantity,
                    unit=unit,
                    unit_code=d.group(4),
                    data_line=head_line,
                    dt=dt_ms / 1000.0 if dt_ms != no_real and dt_ms > 0 else None,
                    stage=stage,
                    station=text[4][28:34].strip() if len(text) > 4 else "",
                    network=text[4][25:27].strip() if len(text) > 4 else "",
                    azimuth=ints[53] if len(ints) > 53 else None,
                    stated_max=reals[63] if len(reals) > 63 and reals[63] != no_real else None,
                    title=text[0][:25].strip(),
                    event=text[1].strip() if len(text) > 1 else "",
                )
            )
        if i < len(lines) and lines[i].strip() and not _COSMOS_FIRST.search(lines[i]):
            raise InputDataError(
                f"{path}: line {i + 1}: expected a COSMOS data line 'N acceleration pts, ..., "
                f"units=..., Format=(...)', got {lines[i].strip()[:50]!r}"
            )
    if not chans:
        raise InputDataError(f"{path}: COSMOS file holds no data block")
    return chans


def _cosmos_series(path: Path, lines: list[str], column) -> _Series:
    chans = _cosmos_channels(path, lines)
    if column is None:
        accel = [c for c in chans if c["quantity"] == "acceleration"]
        if len(accel) > 1:
            listing = ", ".join(
                f"{k + 1} = {c['quantity']} {c['azimuth']} deg" for k, c in enumerate(chans)
            )
            raise InputDataError(
                f"{path}: {len(accel)} acceleration channels: choose one with --record-column N "
                f"({listing})"
            )
        chosen = (accel or chans)[0]
    else:
        try:
            k = int(column)
        except ValueError:
            names = [c["quantity"] for c in chans]
            if str(column).lower() not in names:
                raise InputDataError(
                    f"{path}: --record-column {column}: no such block (blocks: {', '.join(names)})"
                ) from None
            k = names.index(str(column).lower()) + 1
        if not 1 <= k <= len(chans):
            raise InputDataError(
                f"{path}: --record-column {column}: the file has {len(chans)} data blocks"
            )
        chosen = chans[k - 1]
    if chosen["quantity"] not in _WANT:
        raise InputDataError(
            f"{path}: line {chosen['data_line']}: {chosen['quantity']!r} data, expected "
            "acceleration, velocity or displacement"
        )
    name = (
        " ".join(s for s in (chosen["network"], chosen["station"], chosen["event"]) if s)
        or chosen["title"]
    )
    if chosen["azimuth"] is not None:
        name += f", {int(chosen['azimuth'])} deg"
    return _Series(
        chosen["values"],
        chosen["dt"],
        _normal_unit(chosen["unit"]),
        chosen["quantity"],
        name,
        f"COSMOS {chosen['stage'] or 'V1/V2'}",
        {
            "stated": {"max": chosen["stated_max"]} if chosen["stated_max"] is not None else {},
            "unit_code": chosen["unit_code"],
            "blocks": [f"{c['quantity']} ({c['unit']})" for c in chans],
        },
        chosen["data_line"],
    )


# ---------------------------------------------------------------------------- text / CSV

_HEAD_UNIT = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")
_UNITS_LINE = re.compile(r"^\s*#?\s*units?\s*[:=]\s*(.+)$", re.I)
_DT_LINE = re.compile(r"^\s*#?\s*dt\s*[:=]\s*(.+)$", re.I)
_TIME_NAMES = ("time", "t", "sec", "seconds", "secs", "s")


def _time_column(path: Path, names: list, col_units: list, listed, step) -> tuple[bool, list]:
    """Whether a text table's first column is time (by its title, the units given or the
    header's, else by there being no sample interval ``step``), and every column's unit."""
    ncol = len(names)
    time_col = False
    if ncol >= 2:
        if names[0].lower() in _TIME_NAMES:
            time_col = True
        elif listed and len(listed) in (2, ncol):
            time_col = _is_time_unit(listed[0])
        elif col_units[0] is not None:
            time_col = _is_time_unit(col_units[0])
        else:
            time_col = step is None
    if listed:
        if len(listed) == ncol:
            col_units = list(listed)
        elif time_col and len(listed) == 2:
            col_units = [listed[0]] + [listed[1]] * (ncol - 1)
        elif len(listed) == 1:
            col_units = ([col_units[0] or "s"] if time_col else []) + [listed[0]] * (
                ncol - int(time_col)
            )
        else:
            raise InputDataError(f"{path}: {ncol} columns but units for {len(listed)}: {listed}")
    return time_col, col_units


def _value_unit(path: Path, vunit: str, name: str, units: str | None):
    """The parsed unit of a text table's value column and its dimension name, checked
    against the quantity the column's title ``name`` says (unless ``units`` were given)."""
    if not vunit:
        raise InputDataError(
            f"{path}: no units: put them in the header, e.g. 'time (s), acceleration (g)' "
            "or '# units: s, g', or pass --record-units"
        )
    try:
        u = parse_unit(_normal_unit(vunit))
    except UnitError as err:
        raise InputDataError(f"{path}: value unit: {err}") from None
    dim = dimension_name(u.dim)
    if dim not in _QUANTITIES:
        raise InputDataError(
            f"{path}: value unit {vunit!r} is a {dim}, expected an acceleration, velocity or length"
        )
    said = _titled_quantity(name)
    if said and said != _QUANTITIES[dim] and not units:  # 'acceleration (cm)': a typo, not
        raise InputDataError(  # a displacement record to drive the table with
            f"{path}: column {name!r} is titled {said} but its unit {vunit!r} is "
            f"{'an' if dim[0] in 'aeiou' else 'a'} {dim}; fix the header or pass --record-units"
        )
    return u, dim


def read_table(
    path: str | Path,
    *,
    units: str | None = None,
    dt: float | None = None,
    column: int | str | None = None,
) -> Record:
    """Read a text or CSV record: a time column and one or more value columns, or value
    columns with a sample interval.

    Columns are separated by commas, semicolons, tabs or spaces; ``#`` starts a comment.
    Units come from ``units`` (``"g"`` for the values, ``"s,g"`` time and values, or one
    per column ``"s,g,g"``), else from the header: column titles with the unit in brackets
    (``time (s), FN (g), FP (g)``) or a line ``# units: s, g``. The first column is the
    time when its title or unit says so, or when no sample interval is declared (``dt`` or
    a ``# dt: 0.005 s`` line). ``column`` picks the value column (1-based, counting every
    column of the file, or a title) when there is more than one. The value's dimension
    says whether it is an acceleration, velocity or displacement record.

    Raises
    ------
    InputDataError
        Missing or unknown units, unreadable rows (with the line number), several value
        columns and no choice, fewer than two samples, or a non-uniform time step.
    """
    path = Path(path)
    data, row_lines, titles, head_units, head_dt = _table_rows(path, _record_lines(path))
    ncol = data.shape[1]
    names = [t[0] for t in titles] if len(titles) == ncol else [""] * ncol
    col_units: list[str | None] = [t[1] for t in titles] if len(titles) == ncol else [None] * ncol
    listed = [u.strip() for u in units.split(",")] if units else head_units
    step = dt if dt is not None else head_dt
    time_col, col_units = _time_column(path, names, col_units, listed, step)
    candidates = list(range(1, ncol)) if time_col else list(range(ncol))
    pick = _pick_column(path, column, candidates, names, col_units)
    vunit = col_units[pick]
    u, dim = _value_unit(path, vunit, names[pick], units)
    overrides = {}
    if time_col:
        tscale = _unit_scale(_normal_unit(col_units[0] or "s"), "time", path, None)
        file_step = _time_step(path, data[:, 0] * tscale, row_lines)
        if dt is not None and abs(dt - file_step) > 1e-6 * dt:
            overrides["dt"] = f"time column {file_step:g} s, declared {dt:g} s"
        step = dt if dt is not None else file_step
    elif step is None or not step > 0:
        raise InputDataError(
            f"{path}: no time column: needs a sample interval, a '# dt: 0.005 s' line or "
            "--record-dt"
        )
    meta = {"format": "text table", "column": pick + 1}
    if names[pick]:
        meta["column_name"] = names[pick]
    if overrides:
        meta["overrides"] = overrides
    label = f"{path.stem} {names[pick]}".strip() if ncol - int(time_col) > 1 else path.stem
    return Record(
        data[:, pick] * u.scale,
        float(step),
        _QUANTITIES[dim],
        name=label,
        source=str(path),
        unit=vunit,
        meta=meta,
    )


def _titled_quantity(title: str | None) -> str | None:
    """The quantity a column title names by its first word (``acceleration``, ``velocity``,
    ``displacement``), else None."""
    words = re.findall(r"[a-z]+", (title or "").lower())
    return words[0] if words and words[0] in _QUANTITIES.values() else None


def _is_time_unit(unit: str | None) -> bool:
    if not unit:
        return False
    try:
        return tuple(parse_unit(_normal_unit(unit)).dim) == tuple(DIMENSIONS["time"])
    except UnitError:
        return False


def _pick_column(path: Path, column, candidates: list[int], names, units) -> int:
    """The 0-based value column ``column`` names (1-based number or title)."""

    def describe(k: int) -> str:
        bits = [str(k + 1)]
        if names[k]:
            bits.append(names[k])
        if units[k]:
            bits.append(f"[{units[k]}]")
        return " ".join(bits)

    if column is None:
        if len(candidates) == 1:
            return candidates[0]
        listing = ", ".join(describe(k) for k in candidates)
        raise InputDataError(
            f"{path}: {len(candidates)} value columns ({listing}): choose one with "
            "--record-column N or NAME"
        )
    text = str(column).strip()
    if text.isdigit():
        k = int(text) - 1
    else:
        lowered = [n.lower() for n in names]
        if text.lower() not in lowered:
            raise InputDataError(
                f"{path}: --record-column {text}: no column of that name (columns: "
                f"{', '.join(describe(k) for k in range(len(names)))})"
            )
        k = lowered.index(text.lower())
    if k not in candidates:
        raise InputDataError(
            f"{path}: --record-column {text}: not a value column (value columns: "
            f"{', '.join(describe(k) for k in candidates)})"
        )
    return k


def _table_rows(path: Path, lines: list[str]):
    """The numbers of a text record (rows × columns), their line numbers, the column
    titles ``(name, unit)`` of the last header line, and the units and sample interval
    its header lines declare."""
    rows: list[list[float]] = []
    row_lines: list[int] = []
    titles: list[tuple[str, str | None]] = []
    title_line = 0
    head_units: list[str] | None = None
    head_dt: float | None = None
    for i, raw in enumerate(lines, start=1):
        line = raw.strip()
        um = _UNITS_LINE.match(line)
        if um and not rows:
            head_units = [u.strip() for u in re.split(r"[,;\t ]+", um.group(1)) if u.strip()]
            continue
        dm = _DT_LINE.match(line)
        if dm and not rows:
            head_dt, _ = parse_quantity(dm.group(1).strip(), "time", where=f"{path}: line {i}: dt ")
            continue
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        cells = [t for t in re.split(r"[,;\t]+|\s+", body) if t]
        try:
            vals = [float(t) for t in cells]
        except ValueError:
            if rows:
                raise InputDataError(f"{path}: line {i}: not numbers: {body[:60]!r}") from None
            titles, title_line = (_titles(body), i) if _titles(body) else (titles, title_line)
            continue
        if not rows and titles and re.search(r"[,;\t]", lines[title_line - 1]):
            if len(titles) != len(vals):  # column titles with separators: a real header
                raise InputDataError(
                    f"{path}: line {i}: {len(vals)} columns, the header (line {title_line}) "
                    f"names {len(titles)}"
                )
        if rows and len(vals) != len(rows[0]):
            raise InputDataError(
                f"{path}: line {i}: {len(vals)} columns, earlier rows have {len(rows[0])}"
            )
        rows.append(vals)
        row_lines.append(i)
    if len(rows) < 2:
        raise InputDataError(f"{path}: needs at least two samples, found {len(rows)}")
    data = np.asarray(rows, dtype=float)
    if not np.all(np.isfinite(data)):
        bad = row_lines[int(np.argwhere(~np.isfinite(data))[0, 0])]
        raise InputDataError(f"{path}: line {bad}: values must be finite")
    if np.any(np.abs(data) > SI_RANGE[1]):  # a value times its unit must stay finite
        bad = row_lines[int(np.argwhere(np.abs(data) > SI_RANGE[1])[0, 0])]
        raise InputDataError(f"{path}: line {bad}: values must be at most {SI_RANGE[1]:g}")
    return data, row_lines, titles, head_units, head_dt


def _titles(body: str) -> list[tuple[str, str | None]]:
    """Column titles ``name (unit)`` / ``name [unit]`` of a header line."""
    cells = re.split(r"\s*[,;\t]\s*", body) if re.search(r"[,;\t]", body) else None
    if cells is None:  # blank-separated: a title is a word with its unit attached
        cells = re.findall(r"[^\s(\[]+(?:\s*[\(\[][^\)\]]*[\)\]])?|[\(\[][^\)\]]*[\)\]]", body)
    out = []
    for c in cells:
        m = _HEAD_UNIT.search(c)
        name = _HEAD_UNIT.sub("", c).strip()
        out.append((name, m.group(1) if m else None))
    return out


def _time_step(path: Path, t: np.ndarray, row_lines: list[int]) -> float:
    """The sample interval of a time column (uniform within 1 %)."""
    d = np.diff(t)
    step = float(np.median(d))
    if not step > 0:
        raise InputDataError(f"{path}: time must increase")
    off = np.abs(d - step) > 0.01 * step
    if np.any(off):
        k = int(np.argmax(off))
        raise InputDataError(
            f"{path}: line {row_lines[k + 1]}: non-uniform time step "
            f"({d[k]:g} s, the record's step is {step:g} s)"
        )
    return float((t[-1] - t[0]) / (t.size - 1))  # the mean step: printed times are rounded


# ---------------------------------------------------------------------------- any record

#: The record layouts :func:`read_record` tells apart, by what their files hold.
FORMATS = {
    "PEER AT2": "PEER strong-motion database .AT2/.VT2/.DT2 (NGA-West2, the older layouts)",
    "COSMOS": "COSMOS V1/V2 (v01.20): text, integer, real and comment headers, data blocks",
    "ESM ASCII": "ESM / ITACA ASCII: KEY: value header lines, one value a line",
    "K-NET ASCII": "K-NET / KiK-net ASCII: 17 header lines, integer counts and a scale factor",
    "USGS SMC": "USGS SMC: text, 48 integer and 50 real header values, comments, data",
    "text table": "text/CSV: a time column and value columns, or values and a dt",
}


def record_format(path: str | Path) -> str:
    """The layout of a record file (a key of :data:`FORMATS`), by its content."""
    path = Path(path)
    return _sniff(path, _record_lines(path))


def _sniff(path: Path, lines: list[str]) -> str:
    if _looks_cosmos(lines):
        return "COSMOS"
    if _looks_knet(lines):
        return "K-NET ASCII"
    if _looks_esm(lines):
        return "ESM ASCII"
    if _looks_smc(lines, path.suffix):
        return "USGS SMC"
    if _looks_at2(lines) or path.suffix.upper() in _AT2_SUFFIX:
        return "PEER AT2"
    return "text table"


def read_record(
    path: str | Path,
    *,
    units: str | None = None,
    dt: float | None = None,
    column: int | str | None = None,
) -> Record:
    """Read a record file of any layout of :data:`FORMATS`, told apart by its content
    (the suffix only decides between a PEER file without an NPTS line and a text table).

    ``units`` and ``dt`` (``--record-units``, ``--record-dt``) declare the record's units
    and sample interval for any layout and win over what the file states
    (``meta['overrides']`` records what they replaced); ``column`` (``--record-column``)
    picks a value column of a text table or a channel of a COSMOS file.

    Raises
    ------
    InputDataError
        One line naming the file, the line (or record) and what is wrong.
    """
    path = Path(path)
    lines = _record_lines(path)
    kind = _sniff(path, lines)
    if kind == "PEER AT2" and not _looks_at2(lines) and (units or dt is not None):
        kind = "text table"  # a table that happens to be called .AT2
    if kind == "text table":
        return read_table(path, units=units, dt=dt, column=column)
    if kind == "COSMOS":
        series = _cosmos_series(path, lines, column)
    else:
        _one_channel(path, column, kind)
        series = {
            "PEER AT2": _at2_series,
            "ESM ASCII": _esm_series,
            "K-NET ASCII": _knet_series,
            "USGS SMC": _smc_series,
        }[kind](path, lines)
    return _finish(path, series, units=units, dt=dt)


def find_record(name: str) -> Path | None:
    """A record in the ``records/`` folder of a profile folder (a lab's first, then the
    shipped ones: :func:`stsi_physics.schema.profile_path`) by file name or stem, or None."""
    if "/" in name or "\\" in name:
        return None
    for stem, path, _ in known_profiles("records", "*"):
        if path.name == name or stem == name:
            return path
    return None


def _float(tok: str, path: Path, line: int) -> float:
    try:
        return float(tok.replace("D", "E").replace("d", "e"))
    except ValueError:
        raise InputDataError(f"{path}: line {line}: not a number: {tok!r}") from None


def write_at2(
    record: Record, path: str | Path, *, title: str = "PEER NGA STRONG MOTION DATABASE RECORD"
) -> None:
    """Write ``record`` in the NGA-West2 ``.AT2`` layout (values in g for accelerations,
    cm/s or cm otherwise), five values a line, atomically."""

    unit, word = {
        "acceleration": ("g", "G"),
        "velocity": ("cm/s", "CM/S"),
        "displacement": ("cm", "CM"),
    }[record.quantity]
    scale = parse_unit(unit).scale
    v = record.values / scale
    kind = record.quantity.upper()
    with atomic_write(path) as fh:
        fh.write(f"{title}\n{record.name or 'synthetic record'}\n")
        fh.write(f"{kind} TIME SERIES IN UNITS OF {word}\n")
        fh.write(f"NPTS={v.size:7d}, DT={record.dt:10.4f} SEC\n")
        for i in range(0, v.size, 5):
            fh.write("".join(f"{x:15.7E}" for x in v[i : i + 5]) + "\n")


def write_table(record: Record, path: str | Path, *, unit: str | None = None) -> None:
    """Write ``time (s), <quantity> (<unit>)`` CSV rows, atomically."""

    if unit is None:
        unit = {"acceleration": "g", "velocity": "m/s", "displacement": "m"}[record.quantity]
    scale = _unit_scale(
        unit,
        {"acceleration": "acceleration", "velocity": "velocity", "displacement": "length"}[
            record.quantity
        ],
        Path(str(path)),
        None,
    )
    with atomic_write(path, newline="") as fh:
        if record.name:
            fh.write(f"# {record.name}\n")
        fh.write(f"time (s),{record.quantity} ({unit})\n")
        for t, v in zip(record.time, record.values / scale + 0.0):  # + 0.0 turns -0 into 0
            fh.write(f"{t:.6f},{v:.9e}\n")


# ---------------------------------------------------------------------------- synthetic


def _filtered_noise(n: int, dt: float, seed: int, fg, zg, ff, zf) -> np.ndarray:
    """White noise through the Kanai–Tajimi ground filter and the Clough–Penzien high-pass."""
    rng = np.random.default_rng(seed)
    nfft = 2 * n  # half of it a zero pad, so the filter's wrap-around stays out of the record
    w = 2 * np.pi * np.fft.rfftfreq(nfft, dt)
    X = np.fft.rfft(rng.standard_normal(n), nfft)
    wg, wf = 2 * np.pi * fg, 2 * np.pi * ff
    H = (wg**2 + 2j * zg * wg * w) / (wg**2 - w**2 + 2j * zg * wg * w)
    H *= w**2 / (wf**2 - w**2 + 2j * zf * wf * w)
    return np.fft.irfft(X * H, nfft)[:n]


def _envelope(n: int, dt: float, t1: float, t2: float, duration: float) -> np.ndarray:
    """Jennings–Housner–Tsai envelope: (t/t1)², 1, then exp decay to 0.05 at the end."""
    t = np.arange(n) * dt
    env = np.ones(n)
    if t1 > 0:
        env[t < t1] = (t[t < t1] / t1) ** 2
    c = math.log(20.0) / (duration - t2)
    env[t > t2] = np.exp(-c * (t[t > t2] - t2))
    return env


def kanai_tajimi(
    duration: float = 20.0,
    *,
    pga: float = 0.3 * STANDARD_GRAVITY,
    dt: float = 0.005,
    seed: int = 0,
    fg: float = 2.5,
    zg: float = 0.6,
    ff: float | None = None,
    zf: float | None = None,
    rise: float | None = None,
    strong: float | None = None,
) -> Record:
    """Synthetic earthquake: Kanai–Tajimi filtered white noise in an envelope, scaled to PGA.

    The stationary part is white Gaussian noise shaped in the frequency domain by the
    Kanai–Tajimi ground filter (fg, zg) and the Clough–Penzien high-pass (ff, zf) that
    removes the unbounded low-frequency displacement; it is multiplied by the
    Jennings–Housner–Tsai envelope: (t/t1)² up to ``rise`` t1, 1 up to ``strong`` t2, then
    exp(−c·(t − t2)) with c such that the envelope is 0.05 at the end.

    Parameters
    ----------
    duration : float
        s.
    pga : float
        Peak ground acceleration (m/s²) the result is scaled to.
    dt : float
        Sample interval (s).
    seed : int
        Noise seed: the same seed gives the same record.
    fg, zg : float
        Ground filter frequency (Hz) and damping; default 2.5 Hz / 0.6 (firm ground).
    ff, zf : float, optional
        High-pass frequency (Hz) and damping; default fg/10 and zg (Clough–Penzien).
    rise, strong : float, optional
        Envelope times t1, t2 (s); default 10 % and 40 % of the duration.
    """
    for name, v in (("duration", duration), ("pga", pga), ("dt", dt), ("fg", fg), ("zg", zg)):
        if not (v > 0 and math.isfinite(v)):
            raise InputDataError(f"kanai-tajimi: {name} must be positive, got {v!r}")
    ff = fg / 10 if ff is None else ff
    zf = zg if zf is None else zf
    t1 = 0.1 * duration if rise is None else rise
    t2 = 0.4 * duration if strong is None else strong
    if not 0 <= t1 <= t2 < duration:
        raise InputDataError(
            f"kanai-tajimi: need 0 <= rise <= strong < duration, got {t1:g}, {t2:g}, {duration:g}"
        )
    n = int(round(duration / dt))
    if n < 16:
        raise InputDataError(f"kanai-tajimi: duration {duration:g} s at dt {dt:g} s is too short")
    a = _filtered_noise(n, dt, seed, fg, zg, ff, zf) * _envelope(n, dt, t1, t2, duration)
    a *= pga / np.max(np.abs(a))
    name = (
        f"synthetic Kanai-Tajimi, seed {seed}, fg {fg:g} Hz, zg {zg:g}, ff {ff:g} Hz, "
        f"PGA {pga / STANDARD_GRAVITY:.3g} g, {duration:g} s"
    )
    return Record(
        a,
        dt,
        "acceleration",
        name=name,
        source="synthetic",
        unit="m/s^2",
        meta=dict(seed=seed, fg=fg, zg=zg, ff=ff, zf=zf, rise=t1, strong=t2),
    )


# ---------------------------------------------------------------------------- integration


def acceleration_to_displacement(
    acceleration, dt: float, *, highpass_hz: float = 0.1, order: int = 4, taper: float = 0.5
) -> Motion:
    """Baseline-corrected double integration of an acceleration history.

    The steps are listed in the module docstring. Parameters: ``highpass_hz`` the
    high-pass corner f_c (Hz; 0 = no filter: padding and end correction only), ``order`` the
    total Butterworth order (even), ``taper`` the end taper length (s).

    Returns
    -------
    Motion
        Acceleration (m/s², the second derivative of the displacement), velocity (m/s)
        and displacement (m); ``meta['start']`` is the index where the input's first
        sample lies.
    """
    # scipy.signal costs about 0.7 s to import; of a run only an earthquake record needs it
    from scipy.signal import butter, sosfiltfilt

    a = np.asarray(acceleration, dtype=float)
    if a.size < 4 or not np.all(np.isfinite(a)):
        raise InputDataError("acceleration history must hold at least 4 finite samples")
    if order < 2 or order % 2:
        raise InputDataError(f"high-pass order must be even and >= 2, got {order}")
    fs = 1.0 / dt
    if highpass_hz > 0:
        if highpass_hz >= 0.5 * fs:
            raise InputDataError(f"high-pass {highpass_hz:g} Hz is at or above Nyquist")
        npad = int(math.ceil(0.5 * 1.5 * order / highpass_hz * fs))
    else:
        npad = int(round(1.0 * fs))
    a = np.concatenate([np.zeros(npad), a, np.zeros(npad)])
    if highpass_hz > 0:
        sos = butter(order // 2, highpass_hz, btype="highpass", fs=fs, output="sos")
        a = sosfiltfilt(sos, a, padtype=None)
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * dt)])
    d = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    # cubic Hermite correction: zero end displacement and velocity, start untouched
    T = (d.size - 1) * dt
    tau = np.arange(d.size) * dt / T
    dT, vT = d[-1], v[-1]
    h01 = 3 * tau**2 - 2 * tau**3
    h11 = tau**3 - tau**2
    d = d - (dT * h01 + vT * T * h11)
    # trim the padding back to the motion, then taper the ends to rest
    peak = np.max(np.abs(d))
    if peak > 0:
        idx = np.flatnonzero(np.abs(d) > 1e-2 * peak)
        ntap = int(round(taper * fs))
        i0 = max(0, min(idx[0], npad) - ntap)
        i1 = min(d.size, max(idx[-1] + 1, d.size - npad) + ntap)
        d = d[i0:i1] * _end_taper(i1 - i0, ntap)
    else:
        i0 = 0
    v = np.gradient(d, dt)
    acc = np.zeros_like(d)
    acc[1:-1] = (d[2:] - 2 * d[1:-1] + d[:-2]) / dt**2
    return Motion(acc, v, d, dt, meta=dict(start=npad - i0, highpass_hz=highpass_hz, order=order))


def _end_taper(n: int, m: int) -> np.ndarray:
    w = np.ones(n)
    m = min(m, n // 2)
    if m > 0:
        r = 0.5 * (1 - np.cos(np.pi * np.arange(m) / m))
        w[:m] = r
        w[n - m :] = r[::-1]
    return w


def record_displacement(
    record: Record, *, fs: float, highpass_hz: float = 0.1, order: int = 4
) -> tuple[np.ndarray, Motion]:
    """Table reference displacement (m) at ``fs`` from a record, and the motion at the
    record's own step.

    Accelerations and velocities are integrated (:func:`acceleration_to_displacement`,
    velocities are differentiated first); displacement records are used as they are,
    tapered. The displacement is resampled to ``fs`` with a cubic spline (it is smooth
    after the high-pass and integration).
    """
    from scipy.interpolate import CubicSpline  # imported with scipy.signal's cost (above)

    if record.quantity == "displacement":
        d = record.values - record.values[0]
        acc = np.gradient(np.gradient(d, record.dt), record.dt)
        motion = Motion(acc, np.gradient(d, record.dt), d, record.dt, meta=dict(start=0))
    else:
        acc = (
            record.values
            if record.quantity == "acceleration"
            else np.gradient(record.values, record.dt)
        )
        motion = acceleration_to_displacement(acc, record.dt, highpass_hz=highpass_hz, order=order)
    t = motion.time
    tn = np.arange(int(math.floor(t[-1] * fs + 1e-9)) + 1) / fs
    x = CubicSpline(t, motion.displacement, bc_type="clamped")(tn)
    return x, motion
