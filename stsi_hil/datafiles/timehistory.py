"""Measured time histories: CSV files and this project's HDF5 run logs, in SI.

A time history has a ``reference`` and a ``table_displacement`` column and any of the other
:data:`CHANNELS` (``x_*`` columns are kept as extra channels); the sample rate comes from a
``time [s]`` column or a ``# fs: 1000 Hz`` line. ``docs/data-formats.md`` has the format.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stsi_hil.datafiles import csvtable
from stsi_hil.datafiles.csvtable import DataConfig
from stsi_hil.errors import InputDataError
from stsi_hil.io import atomic_write, read_text_lines
from stsi_hil.runlog import read_run
from stsi_physics.units import DIMENSIONS, SI_UNITS, dimension_name, parse_unit

__all__ = [
    "CHANNELS",
    "TimeHistory",
    "read_time_history_csv",
    "write_time_history_csv",
    "read_run_log",
]

#: Time-history columns: name -> (dimension exponents over m, kg, s, V; meaning).
CHANNELS: dict[str, tuple[tuple[int, int, int, int], str]] = {
    "time": (DIMENSIONS["time"], "sample instant"),
    "reference": (DIMENSIONS["length"], "reference table displacement r"),
    "table_displacement": (DIMENSIONS["length"], "measured table displacement x_t"),
    "table_acceleration": (DIMENSIONS["acceleration"], "measured table acceleration a_t"),
    "valve_command": (DIMENSIONS["voltage"], "controller output v (V)"),
    "command": (DIMENSIONS["dimensionless"], "valve command u, fraction of full opening"),
    "spool": (DIMENSIONS["dimensionless"], "measured spool position, fraction of full opening"),
    "load_pressure": (DIMENSIONS["pressure"], "actuator load pressure P_L"),
    "specimen_relative": (DIMENSIONS["length"], "specimen top displacement relative to the table"),
    "specimen_acceleration": (DIMENSIONS["acceleration"], "specimen top absolute acceleration"),
    # the further histories `stsi simulate` writes
    "table_velocity": (DIMENSIONS["velocity"], "table velocity"),
    "saturated": (DIMENSIONS["dimensionless"], "1 while the valve flow is limited"),
    "specimen_relative_fixed_base": (DIMENSIONS["length"], "specimen_relative on rigid ground"),
    "foundation_displacement": (DIMENSIONS["length"], "reaction-mass displacement"),
}
_REQUIRED = ("reference", "table_displacement")


@dataclass
class TimeHistory:
    """A measured time history in SI.

    Attributes
    ----------
    source : str
        File it came from.
    fs : float
        Sample rate (Hz).
    channels : dict of numpy.ndarray
        Keys of :data:`CHANNELS` (and ``x_*`` extras), SI, equal lengths; ``time`` always.
    config : DataConfig
    meta : dict
        Every ``# key: value`` line as text.
    """

    source: str
    fs: float
    channels: dict[str, np.ndarray]
    config: DataConfig = field(default_factory=DataConfig)
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.channels["reference"].size)

    @property
    def duration(self) -> float:
        """Record length (s)."""
        return self.n_samples / self.fs


def read_time_history_csv(path: str | Path) -> TimeHistory:
    """Read a CSV time history (format in ``docs/data-formats.md``).

    Raises
    ------
    InputDataError
        Missing column, unknown column or unit, NaN, uneven or decreasing time steps,
        no sample rate, fewer than 16 samples — naming file, line and column.
    """
    path = Path(path)
    src = str(path)
    meta, sets, (hline, cells), rows, rownum = csvtable.split_csv(read_text_lines(path), src)
    cols = csvtable.parse_header(src, hline, cells)
    _check_columns(src, hline, cols)
    if len(rows) < 16:
        raise InputDataError(f"{src}: only {len(rows)} samples; a time history needs at least 16")
    channels = _channels(
        src, hline, cols, csvtable.numbers(src, rows, rownum, [c[0] for c in cols])
    )
    fs = _sample_rate(src, meta, channels, rownum)
    if "time" not in channels:
        channels["time"] = np.arange(len(rows)) / fs
    if "period" in meta:
        where = csvtable.meta_places(meta)["period"]
        per = csvtable.quantity(src, where, meta["period"], DIMENSIONS["time"], default_unit="s")
        n = per * fs
        if per <= 0 or abs(n - round(n)) > 1e-6 * n:
            raise InputDataError(
                f"{src}: {where}: {meta['period']} is not a whole number of samples"
            )
    return TimeHistory(src, float(fs), channels, csvtable.data_config(path, meta, sets), meta)


def _check_columns(src: str, hline: int, cols: list[tuple[str, str | None]]) -> None:
    if cols and cols[0][0] == "frequency":
        raise InputDataError(
            f"{src}: this is an FRF table (first column 'frequency'), not a time history"
        )
    for j, (name, unit) in enumerate(cols, start=1):
        if name.startswith("x_"):
            continue
        if name not in CHANNELS:
            raise InputDataError(
                f"{src}: line {hline}, column {j}: unknown column {name!r} "
                f"(known: {', '.join(CHANNELS)}; prefix extra channels with 'x_')"
            )
        if unit is None or unit == "":
            raise InputDataError(
                f"{src}: line {hline}, column {j} ({name}): no unit (write '{name} [unit]')"
            )
    names = [c[0] for c in cols]
    for req in _REQUIRED:
        if req not in names:
            raise InputDataError(f"{src}: missing column {req!r} (header on line {hline})")


def _channels(src: str, hline: int, cols, data: np.ndarray) -> dict[str, np.ndarray]:
    """Every column in SI (``x_*`` extras as they are)."""
    channels: dict[str, np.ndarray] = {}
    for j, (name, unit) in enumerate(cols):
        if name.startswith("x_"):
            channels[name] = data[:, j].copy()
            continue
        dim = CHANNELS[name][0]
        u = csvtable.column_unit(src, f"line {hline}, column {j + 1} ({name})", unit)
        if tuple(u.dim) != tuple(dim):
            raise InputDataError(
                f"{src}: line {hline}, column {j + 1} ({name}): unit {unit!r} does not fit "
                f"(expected {csvtable.dimension_text(dim)})"
            )
        channels[name] = data[:, j] * u.scale
    return channels


def _sample_rate(src: str, meta: dict, channels: dict, rownum: list[int]) -> float:
    """The sample rate from the time column and/or the ``# fs:`` line (they must agree)."""
    fs_meta = None
    where = csvtable.meta_places(meta)["fs"]
    if "fs" in meta:
        fs_meta = csvtable.quantity(
            src, where, meta["fs"], DIMENSIONS["frequency"], default_unit="Hz"
        )
        if fs_meta <= 0:
            raise InputDataError(f"{src}: {where}: sample rate must be positive")
    if "time" not in channels:
        if fs_meta is None:
            raise InputDataError(
                f"{src}: no sample rate: give a 'time [s]' column or a '# fs: ... Hz' line"
            )
        return fs_meta
    dt = np.diff(channels["time"])
    if np.any(dt <= 0):
        i = int(np.nonzero(dt <= 0)[0][0]) + 1
        raise InputDataError(f"{src}: line {rownum[i]}: time does not increase")
    step = float(np.median(dt))
    off = np.abs(dt - step) > 0.01 * step
    if off.any():
        i = int(np.nonzero(off)[0][0]) + 1
        raise InputDataError(
            f"{src}: line {rownum[i]}: uneven time step {dt[i - 1]:.6g} s "
            f"(the record's step is {step:.6g} s)"
        )
    fs = 1.0 / step
    if fs_meta is not None and abs(fs - fs_meta) > 1e-4 * fs_meta:
        raise InputDataError(
            f"{src}: {where}: {fs_meta:g} Hz disagrees with the time column ({fs:.6g} Hz)"
        )
    return fs if fs_meta is None else fs_meta


def write_time_history_csv(
    path: str | Path,
    channels: dict[str, np.ndarray],
    *,
    units: dict[str, str] | None = None,
    meta: dict[str, str] | None = None,
    sets: list[str] | None = None,
    digits: int = 9,
) -> Path:
    """Write a CSV time history (atomically). ``channels`` are SI; ``units`` per column
    (default SI); ``time`` first if present."""
    units = dict(units or {})
    names = list(channels)
    if "time" in names:
        names.remove("time")
        names.insert(0, "time")
    scale = []
    header = []
    for n in names:
        u = units.get(n) or (SI_UNITS[dimension_name(CHANNELS[n][0])] if n in CHANNELS else "1")
        scale.append(parse_unit(u).scale)
        header.append(f"{n} [{u}]")
    data = np.column_stack([np.asarray(channels[n], float) / s for n, s in zip(names, scale)])
    with atomic_write(path, newline="") as fh:
        fh.write("# stsi-hil time history\n")
        for k, v in (meta or {}).items():
            fh.write(f"# {k}: {v}\n")
        for o in sets or ():
            fh.write(f"# set: {o}\n")
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt=f"%.{digits}g")
    return Path(path)


def read_run_log(path: str | Path) -> TimeHistory:
    """Read this project's HDF5 run log (:func:`stsi_hil.runlog.read_run`) as a
    :class:`TimeHistory`: the cycles the controller ran the profile in (state RUNNING),
    the configuration from the attributes.

    Raises
    ------
    InputDataError
        Not a run log, too few running cycles, or a controller the model does not
        describe (integral, derivative or feed-forward terms).
    """
    path = Path(path)
    rec = read_run(path)
    sl = rec.running(min_cycles=16, purpose="to calibrate")
    ch = {k: np.asarray(v[sl], dtype=float) for k, v in rec.channels.items()}
    out = {k: v for k, v in ch.items() if k in CHANNELS}
    for name, v in out.items():
        if not np.all(np.isfinite(v)):
            i = int(np.nonzero(~np.isfinite(v))[0][0])
            raise InputDataError(f"{path}: channel {name!r}, cycle {i}: value is NaN or infinite")
    attrs = dict(rec.attrs)

    def js(key):
        v = attrs.get(key)
        if isinstance(v, str):
            try:
                return json.loads(v)
            except ValueError:
                return {}
        return v if isinstance(v, dict) else {}

    gains = rec.gains
    extra = [k for k in ("Ki", "Kd", "Kvf", "Kaf") if float(gains.get(k, 0.0) or 0.0) != 0.0]
    if extra:
        raise InputDataError(
            f"{path}: the run used {', '.join(extra)}; calibration models the thesis' "
            "proportional loop only"
        )
    si: dict[str, float] = {"loop_rate": float(rec.fs)}
    for k in ("Gp", "CF"):
        if gains.get(k):
            si[k] = float(gains[k])
    spec = attrs.get("specimen") or None
    cfg = DataConfig(
        table=attrs.get("table") or None,
        specimen=None if spec in ("bare", "none") else spec,
        si=si,
        source=str(path),
        where={"table": "attribute table", "specimen": "attribute specimen"},
    )
    meta = {k: str(v) for k, v in attrs.items() if k != "profile"}
    rmeta = js("reference_meta")
    # a periodic reference is estimated period by period unless the run asked for Welch
    if rmeta.get("period_samples") and js("frf").get("method") != "welch":
        meta["period"] = f"{int(rmeta['period_samples']) / rec.fs!r} s"
    return TimeHistory(str(path), float(rec.fs), out, cfg, meta)
