"""Earthquake records: readers (PEER NGA ``.AT2``, two-column text/CSV), a synthetic
Kanai–Tajimi generator, baseline-corrected integration to table displacement, scaling.

No record can be downloaded here, so the shipped default motion is synthetic
(:func:`kanai_tajimi`); users bring their own files. Every reader error is an
:class:`~stsi_hil.errors.InputDataError` naming the file, the line and the problem.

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

import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from stsi_hil.errors import InputDataError, UnitError
from stsi_hil.io import atomic_write, read_text_lines
from stsi_hil.signals import parse_quantity
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.schema import SI_RANGE, profile_dir
from stsi_physics.units import DIMENSIONS, dimension_name, parse_unit

__all__ = [
    "Record",
    "Motion",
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


# ---------------------------------------------------------------------------- AT2

_NPTS_NEW = re.compile(r"NPTS\s*=\s*(\d+)\s*,?\s*DT\s*=\s*([-+0-9.EeDd]+)", re.I)
_NPTS_OLD = re.compile(r"^\s*(\d+)\s+([-+0-9.EeDd]+)\s+NPTS\s*,\s*DT", re.I)
_AT2_UNITS = [
    (re.compile(r"UNITS?\s+OF\s+G\b", re.I), "g"),
    (re.compile(r"CM\s*/\s*S(EC)?\s*(/\s*S(EC)?|\^?2|\*\*2)", re.I), "cm/s^2"),
    (re.compile(r"\bM\s*/\s*S(EC)?\s*(/\s*S(EC)?|\^?2|\*\*2)", re.I), "m/s^2"),
    (re.compile(r"CM\s*/\s*S(EC)?\b", re.I), "cm/s"),
    (re.compile(r"UNITS?\s+OF\s+CM\b", re.I), "cm"),
]


def read_at2(path: str | Path) -> Record:
    """Read a PEER NGA record (``.AT2``, also ``.VT2``/``.DT2``).

    Format: four header lines (title; event, date, station, component; "ACCELERATION TIME
    SERIES IN UNITS OF G"; ``NPTS=  7807, DT=   .0050 SEC`` — or the older
    ``7807  0.0050  NPTS, DT``), then NPTS values, free-format, usually five a line.

    Raises
    ------
    InputDataError
        If the header is not NGA's, the units are unknown, or the value count differs
        from NPTS.
    """
    path = Path(path)
    lines = read_text_lines(path, "record file")
    if len(lines) < 4:
        raise InputDataError(
            f"{path}: not a PEER NGA record: needs 4 header lines, has {len(lines)} lines"
        )
    head = lines[:4]
    m = _NPTS_NEW.search(head[3]) or _NPTS_OLD.search(head[3])
    if not m:
        raise InputDataError(
            f"{path}: line 4: expected 'NPTS= n, DT= dt SEC', got {head[3].strip()!r}"
        )
    npts = int(m.group(1))
    dt = _float(m.group(2), path, 4)
    if not (dt > 0 and math.isfinite(dt)):
        raise InputDataError(f"{path}: line 4: DT must be positive, got {m.group(2)}")
    quantity = "acceleration"
    for q in ("VELOCITY", "DISPLACEMENT"):
        if q in head[2].upper():
            quantity = q.lower()
    unit = None
    for rx, u in _AT2_UNITS:
        if rx.search(head[2]):
            unit = u
            break
    if unit is None:
        raise InputDataError(f"{path}: line 3: cannot tell the units from {head[2].strip()!r}")
    want = {"acceleration": "acceleration", "velocity": "velocity", "displacement": "length"}[
        quantity
    ]
    if unit == "g" and quantity != "acceleration":
        raise InputDataError(f"{path}: line 3: a {quantity} record cannot be in units of g")
    scale = _unit_scale(unit, want, path, 3)
    values = []
    for i, line in enumerate(lines[4:], start=5):
        for tok in line.replace(",", " ").split():
            values.append(_float(tok, path, i))
    if len(values) != npts:
        raise InputDataError(
            f"{path}: header says NPTS={npts} but the file holds {len(values)} values"
        )
    v = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(v)):
        raise InputDataError(f"{path}: values must be finite")
    if np.any(np.abs(v) > SI_RANGE[1]):
        raise InputDataError(f"{path}: values must be at most {SI_RANGE[1]:g} in magnitude")
    return Record(
        v * scale,
        dt,
        quantity,
        name=head[1].strip(),
        source=str(path),
        unit=unit,
        meta={"header": [h.rstrip("\n") for h in head]},
    )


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


# ---------------------------------------------------------------------------- text / CSV

_HEAD_UNIT = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")
_UNITS_LINE = re.compile(r"^\s*#?\s*units?\s*[:=]\s*(.+)$", re.I)
_DT_LINE = re.compile(r"^\s*#?\s*dt\s*[:=]\s*(.+)$", re.I)


def read_table(path: str | Path, *, units: str | None = None, dt: float | None = None) -> Record:
    """Read a two-column (time, value) text or CSV record, or one column with a ``dt``.

    Columns are separated by commas, semicolons, tabs or spaces; ``#`` starts a comment.
    Units come from ``units`` (the value's unit, e.g. ``"g"``; or ``"s,g"`` for both
    columns), else from the header: a column title with the unit in brackets
    (``time (s), acceleration (g)``) or a line ``# units: s, g``. A single column needs
    ``dt`` or a header line ``# dt: 0.005 s``. The value's dimension says whether it is an
    acceleration, velocity or displacement record.

    Raises
    ------
    InputDataError
        Missing or unknown units, unreadable rows (with the line number), fewer than two
        samples, or a non-uniform time step.
    """
    path = Path(path)
    data, row_lines, head_units, head_dt = _table_rows(path)
    ncol = data.shape[1]
    unit_list = [u.strip() for u in units.split(",")] if units else head_units
    if not unit_list:
        raise InputDataError(
            f"{path}: no units: put them in the header, e.g. 'time (s), acceleration (g)' "
            "or '# units: s, g', or pass --record-units"
        )
    if ncol == 2 and len(unit_list) == 1:
        unit_list = ["s", unit_list[0]]
    if len(unit_list) < ncol:
        raise InputDataError(f"{path}: {ncol} columns but units for {len(unit_list)}: {unit_list}")
    unit_list = unit_list[-ncol:]
    vunit = unit_list[-1]
    try:
        u = parse_unit(vunit)
    except UnitError as err:
        raise InputDataError(f"{path}: value unit: {err}") from None
    dim = dimension_name(u.dim)
    if dim not in _QUANTITIES:
        raise InputDataError(
            f"{path}: value unit {vunit!r} is a {dim}, expected an acceleration, velocity or length"
        )
    if ncol == 2:
        step = _time_step(
            path, data[:, 0] * _unit_scale(unit_list[0], "time", path, None), row_lines
        )
    else:
        step = dt if dt is not None else head_dt
        if step is None or not step > 0:
            raise InputDataError(
                f"{path}: one column needs a sample interval: a '# dt: 0.005 s' line or --record-dt"
            )
    return Record(
        data[:, -1] * u.scale,
        float(step),
        _QUANTITIES[dim],
        name=path.stem,
        source=str(path),
        unit=vunit,
    )


def _table_rows(path: Path):
    """The numbers of a text record (rows × 1 or 2), their line numbers, and the units and
    sample interval its header lines declare."""
    rows: list[list[float]] = []
    row_lines: list[int] = []
    head_units: list[str] | None = None
    head_dt: float | None = None
    for i, raw in enumerate(read_text_lines(path, "record file"), start=1):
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
        try:
            vals = [float(t) for t in re.split(r"[,;\t ]+", body) if t]
        except ValueError:
            if rows:
                raise InputDataError(f"{path}: line {i}: not numbers: {body[:60]!r}") from None
            head_units = _HEAD_UNIT.findall(body) or head_units
            continue
        if len(vals) not in (1, 2):
            raise InputDataError(f"{path}: line {i}: expected 1 or 2 columns, got {len(vals)}")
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
    return data, row_lines, head_units, head_dt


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


def read_record(path: str | Path, *, units: str | None = None, dt: float | None = None) -> Record:
    """Read a record file by its kind: NGA (``.AT2``/``.VT2``/``.DT2`` or an NGA header)
    or text/CSV."""
    path = Path(path)
    if path.suffix.upper() in (".AT2", ".VT2", ".DT2"):
        return read_at2(path)
    lines = read_text_lines(path, "record file")
    if lines and "PEER" in lines[0].upper() and len(lines) > 3 and "NPTS" in lines[3].upper():
        return read_at2(path)
    return read_table(path, units=units, dt=dt)


def find_record(name: str) -> Path | None:
    """A shipped record in ``profiles/records/`` by file name or stem, or None."""
    folder = profile_dir() / "records"
    if not folder.is_dir() or "/" in name or "\\" in name:
        return None
    for cand in sorted(folder.iterdir()):
        if cand.name == name or cand.stem == name:
            return cand
    return None


def _float(tok: str, path: Path, line: int) -> float:
    try:
        return float(tok.replace("D", "E").replace("d", "e"))
    except ValueError:
        raise InputDataError(f"{path}: line {line}: not a number: {tok!r}") from None


def _unit_scale(unit: str, dim: str, path: Path, line: int | None) -> float:
    where = f"{path}: line {line}: " if line else f"{path}: "
    try:
        u = parse_unit(unit)
    except UnitError as err:
        raise InputDataError(f"{where}{err}") from None
    if tuple(u.dim) != tuple(DIMENSIONS[dim]):
        raise InputDataError(f"{where}unit {unit!r} is a {dimension_name(u.dim)}, expected a {dim}")
    return u.scale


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
