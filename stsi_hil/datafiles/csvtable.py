"""The CSV conventions every measured-data table follows (time histories, FRF tables).

``# key: value`` lines before the header carry the nominal configuration (:data:`META_KEYS`,
read into a :class:`DataConfig`; ``# set: NAME=VALUE`` lines repeat); the first line that
is neither a comment nor blank is the header, every column named ``name [unit]``; numbers
follow, comma separated. Every problem is an :class:`~stsi_hil.errors.InputDataError` (or,
for the profiles the metadata names, a :class:`~stsi_hil.errors.ProfileError`) of one line
naming the file, the line and the column or key.

A data file is no trusted input: its ``# table:`` and ``# specimen:`` lines name a shipped
profile or a ``.toml`` file (relative to the data file), nothing else, and every number
must be finite and at most :data:`~stsi_physics.schema.SI_RANGE`'s upper end in magnitude.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stsi_hil.errors import InputDataError, ProfileError, UnitError
from stsi_physics.parameters import SystemParameters
from stsi_physics.profiles import (
    apply_overrides,
    load_specimen,
    load_table,
    system_from_profiles,
)
from stsi_physics.schema import SI_RANGE, path_problem
from stsi_physics.units import DIMENSIONS, dimension_name, parse_unit, split_quantity

__all__ = [
    "META_KEYS",
    "DataConfig",
    "column_unit",
    "quantity",
    "dimension_text",
    "split_csv",
    "parse_header",
    "numbers",
    "integer",
    "data_config",
    "Metadata",
]

#: Metadata keys read from ``# key: value`` lines (other keys are kept as notes).
META_KEYS = {
    "table": "table profile name or .toml path (relative to the data file)",
    "specimen": "specimen profile name or .toml path (bare if absent)",
    "set": "parameter override NAME=VALUE in the profile's unit (repeatable)",
    "Gp": "proportional gain used in the test",
    "CF": "conversion factor used in the test, with unit (e.g. 1 V/in)",
    "loop_rate": "controller sample rate, with unit (e.g. 1000 Hz)",
    "computation_delay": "controller computation delay, with unit",
    "fs": "sample rate of a time history without a time column (Hz)",
    "period": "multisine period (s): the FRF is then estimated period by period",
    "output": "what an FRF table holds (table_displacement, spool, ...)",
    "n_averages": "independent averages behind an FRF table's coherence",
    "window": "window of the FRF estimate: hann (default) or none",
    "reference_rms": "rms reference displacement of the test behind an FRF table",
}
_META_LOWER = {k.lower(): k for k in META_KEYS} | {"sample_rate": "fs"}

_HEADER_COL = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*([^\]]*?)\s*\])?\s*$")
_META_LINE = re.compile(r"^#\s*([A-Za-z_][A-Za-z0-9_]*)\s*[:=]\s*(.*?)\s*$")


class Metadata(dict):
    """The ``# key: value`` lines of a data file (key -> text), with the line of each in
    :attr:`lines` and of each ``# set:`` line in :attr:`set_lines`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lines: dict[str, int] = {}
        self.set_lines: list[int] = []


@dataclass
class DataConfig:
    """The nominal configuration a data file names.

    Attributes
    ----------
    table, specimen : str or None
        Profile names or paths (paths already resolved against the data file's folder).
    overrides : list of str
        ``NAME=VALUE`` in the profile's declared unit (``# set:`` lines).
    si : dict
        Values given with their own unit, converted to SI: ``Gp``, ``CF`` (V/m),
        ``loop_rate`` (Hz), ``computation_delay`` (s).
    source : str
        The data file (messages about the profiles it names start with it).
    where : dict
        Where each metadata key stands in it (``"line 3: # table"``), for the messages;
        ``where["set"]`` is the list of the ``# set:`` lines' places.
    """

    table: str | None = None
    specimen: str | None = None
    overrides: list[str] = field(default_factory=list)
    si: dict[str, float] = field(default_factory=dict)
    source: str = ""
    where: dict = field(default_factory=dict)

    def _named(self, key: str, load):
        """``load()``, its profile error prefixed with the data file and ``key``'s line."""
        if not self.source:
            return load()
        try:
            return load()
        except ProfileError as err:
            place = self.where.get(key, f"# {key}")
            raise ProfileError(f"{self.source}: {place}: {err}") from None

    def system(
        self, *, table: str | None = None, specimen: str | None = None, overrides=()
    ) -> SystemParameters:
        """The nominal :class:`~stsi_physics.parameters.SystemParameters`; arguments win over
        the file. A profile error from what the file names names the file and its line.

        Raises
        ------
        InputDataError
            If neither the file nor the arguments name a table.
        """
        t = table or self.table
        if not t:
            raise InputDataError(
                "no table profile: give --table or a '# table: NAME' line in the data file"
            )
        s = specimen if specimen is not None else self.specimen
        tp = load_table(t) if table else self._named("table", lambda: load_table(t))
        sp = (
            load_specimen(s)
            if specimen is not None
            else self._named("specimen", lambda: load_specimen(s))
        )
        places = self.where.get("set") or ["# set"] * len(self.overrides)
        for item, place in zip(self.overrides, places):
            label = f"{self.source}: {place}" if self.source else "# set"
            apply_overrides(tp, sp, [item], where=label)
        if overrides:
            apply_overrides(tp, sp, list(overrides))
        p = system_from_profiles(tp, sp)
        changes = {
            k: v for k, v in self.si.items() if k in ("Gp", "CF", "loop_rate", "computation_delay")
        }
        return p.with_(**changes) if changes else p


def column_unit(src: str, where: str, unit: str):
    """The parsed unit of a column or metadata value."""
    try:
        return parse_unit(unit)
    except UnitError as err:
        raise InputDataError(f"{src}: {where}: unknown unit {unit!r} ({err})") from None


def quantity(
    src: str, where: str, text: str, dim: tuple, *, default_unit: str | None = None
) -> float:
    """A ``# key: value`` quantity (``1000 Hz``) of dimension ``dim`` in SI."""
    q = split_quantity(text)
    if q is None:
        raise InputDataError(f"{src}: {where}: {text!r} is not a number with a unit")
    value, unit = q[0], q[1] or default_unit
    if not math.isfinite(value):
        raise InputDataError(f"{src}: {where}: value must be finite")
    if unit is None:
        if tuple(dim) != (0, 0, 0, 0):
            raise InputDataError(f"{src}: {where}: {text!r} needs a unit")
        return value
    u = column_unit(src, where, unit)
    if tuple(u.dim) != tuple(dim):
        raise InputDataError(
            f"{src}: {where}: unit {unit!r} does not fit (expected {dimension_text(dim)})"
        )
    return value * u.scale


def dimension_text(dim) -> str:
    """``a frequency``, ``a voltage``… (the exponents spelled out for an unnamed one)."""
    name = dimension_name(dim)
    return f"a {name}" if name in DIMENSIONS else name


def split_csv(lines: list[str], src: str):
    """Metadata (a :class:`Metadata`), ``# set:`` values, header (line number, cells) and
    data rows (line numbers, text)."""
    meta = Metadata()
    sets: list[str] = []
    header = None
    rows: list[str] = []
    rownum: list[int] = []
    for i, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            if header is not None:
                continue  # comments inside the data are ignored
            m = _META_LINE.match(s)
            if m:
                key = _META_LOWER.get(m.group(1).lower(), m.group(1))
                if key == "set":
                    sets.append(m.group(2))
                    meta.set_lines.append(i)
                else:
                    meta[key] = m.group(2)
                    meta.lines[key] = i
            continue
        if header is None:
            header = (i, [c.strip() for c in s.split(",")])
        else:
            rows.append(s)
            rownum.append(i)
    if header is None:
        raise InputDataError(f"{src}: no header line (expected column names like 'time [s]')")
    return meta, sets, header, rows, rownum


def parse_header(src: str, line: int, cells: list[str]) -> list[tuple[str, str | None]]:
    """``(name, unit)`` of each header cell ``name [unit]`` (unit None when absent)."""
    out = []
    seen = set()
    for j, c in enumerate(cells, start=1):
        m = _HEADER_COL.match(c)
        if not m:
            raise InputDataError(
                f"{src}: line {line}, column {j}: cannot read {c!r} (write 'name [unit]')"
            )
        name = m.group(1).lower()
        if name in seen:
            raise InputDataError(f"{src}: line {line}, column {j}: column {name!r} appears twice")
        seen.add(name)
        out.append((name, m.group(2)))
    return out


def numbers(src: str, rows: list[str], rownum: list[int], names: list[str]) -> np.ndarray:
    """The data rows as a float array (rows × columns), finite."""
    ncol = len(names)
    try:
        data = np.loadtxt(rows, delimiter=",", dtype=float, ndmin=2)
        if data.shape[1] != ncol:
            raise ValueError
    except ValueError:
        for text, ln in zip(rows, rownum):
            cells = text.split(",")
            if len(cells) != ncol:
                raise InputDataError(
                    f"{src}: line {ln}: expected {ncol} values, got {len(cells)}"
                ) from None
            for j, c in enumerate(cells):
                try:
                    float(c)
                except ValueError:
                    raise InputDataError(
                        f"{src}: line {ln}, column {j + 1} ({names[j]}): {c.strip()!r} is not a number"
                    ) from None
        raise InputDataError(f"{src}: cannot read the numbers") from None
    bad = ~np.isfinite(data)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise InputDataError(
            f"{src}: line {rownum[i]}, column {j + 1} ({names[j]}): value is NaN or infinite"
        )
    big = np.abs(data) > SI_RANGE[1]
    if big.any():
        i, j = np.argwhere(big)[0]
        raise InputDataError(
            f"{src}: line {rownum[i]}, column {j + 1} ({names[j]}): {data[i, j]:g} is out of "
            f"range (at most {SI_RANGE[1]:g} in magnitude)"
        )
    return data


def integer(where: str, text: str) -> int:
    """A whole number given as text, at most 18 digits (``where`` leads the message)."""
    if len(text.strip().lstrip("+-")) > 18:
        raise InputDataError(f"{where}{text[:30]!r}: too many digits (at most 18)")
    try:
        return int(text)
    except ValueError:
        raise InputDataError(f"{where}{text[:30]!r} is not an integer") from None


def data_config(src: Path, meta: dict[str, str], sets: list[str]) -> DataConfig:
    """The nominal configuration the metadata lines name (profile paths resolved against
    the file's folder)."""
    s = str(src)
    where = meta_places(meta)
    if len(where["set"]) != len(sets):  # metadata without line numbers (a UFF file's)
        where["set"] = ["# set"] * len(sets)

    def profile(key):
        v = meta.get(key)
        if not v:
            return None
        problem = path_problem(v)
        if problem:
            raise InputDataError(f"{s}: {where[key]}: {v[:40]!r} {problem}")
        if v.endswith(".toml") or "/" in v or "\\" in v:
            if not v.endswith(".toml"):
                raise InputDataError(
                    f"{s}: {where[key]}: {v[:60]!r} is neither a shipped {key} profile name "
                    "nor a .toml file"
                )
            p = Path(v)
            return str(p if p.is_absolute() else src.parent / p)
        return v

    si: dict[str, float] = {}
    for key, dim in (
        ("Gp", (0, 0, 0, 0)),
        ("CF", DIMENSIONS["conversion"]),
        ("loop_rate", DIMENSIONS["frequency"]),
        ("computation_delay", DIMENSIONS["time"]),
    ):
        if key not in meta:
            continue
        si[key] = quantity(s, where[key], meta[key], dim)
        if key in ("Gp", "CF", "loop_rate") and si[key] <= 0:
            raise InputDataError(f"{s}: {where[key]}: must be positive")
        if key == "computation_delay" and si[key] < 0:
            raise InputDataError(f"{s}: {where[key]}: must not be negative")
    for o, place in zip(sets, where["set"]):
        if "=" not in o:
            raise InputDataError(f"{s}: {place}: expected NAME=VALUE, got {o!r}")
    return DataConfig(
        table=profile("table"),
        specimen=profile("specimen"),
        overrides=sets,
        si=si,
        source=s,
        where=where,
    )


def meta_places(meta: dict) -> dict:
    """``key -> "line N: # key"`` for the messages (``"# key"`` where the line is not known;
    ``"set"`` -> the list for the ``# set:`` lines)."""
    lines = getattr(meta, "lines", {})
    places = {k: (f"line {lines[k]}: # {k}" if k in lines else f"# {k}") for k in META_KEYS}
    places.update({k: f"line {n}: # {k}" for k, n in lines.items()})
    set_lines = getattr(meta, "set_lines", [])
    places["set"] = [f"line {n}: # set" for n in set_lines]
    return places
