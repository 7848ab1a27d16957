"""The one profile schema and its TOML loader.

Every profile (table, specimen, test, certification) is a TOML file whose keys are declared
the same way: a :data:`Section` maps each key to ``(kind, required, meaning)``. The kind of
a key is

* a dimension of :data:`stsi_physics.units.DIMENSIONS` (``"mass"``, ``"frequency"``, …):
  a value with its unit, ``{ value = 6.5, unit = "t" }`` (an optional ``note`` may go
  with it), checked against the dimension and converted to SI; it must not be negative,
  and must be positive when the key is declared positive;
* ``"in:UNIT"``: a number expressed in ``UNIT`` (``"in:Hz"``, ``"in:%"``, ``"in:dB"``), given
  with any unit of the same dimension and converted to ``UNIT``; ratios (``in:1``), levels
  (``in:dB``) and accelerations in g (``in:g``) may be written as bare numbers;
* ``"text"``, ``"integer"``, ``"number"``, ``"flag"``, ``"table"``: a plain TOML value
  (numbers finite and not negative; a table is read later against its own declaration);
* ``"date"``: a TOML local date, unquoted (``calibration_due = 2026-03-31``);
* a tuple of words: one of them.

Sections are written as text tables (:func:`declare`), one key a line::

    Mt   mass    required  table mass
    law  log|linear  optional  the same time per octave, or per hertz

:func:`read_section` reads one TOML table against its declaration; every problem is a
:class:`~stsi_physics.errors.ProfileError` of one line naming the file, the section and the
key (``path: [parameters] Ka: unit 'kip/in' is a stiffness, expected a compressibility``).
"""

from __future__ import annotations

import datetime
import math
import os
import tomllib
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from stsi_physics.errors import ProfileError, UnitError
from stsi_physics.units import dimension_name, parse_unit, to_si

__all__ = [
    "Declaration",
    "Section",
    "declare",
    "Quantity",
    "PROFILE_PATH_ENV",
    "PROFILE_FOLDERS",
    "profile_dir",
    "add_profile_dirs",
    "profile_path",
    "known_profiles",
    "resolve",
    "read_toml",
    "check_sections",
    "check_keys",
    "read_quantity",
    "read_value",
    "read_section",
]

#: ``(kind, required, meaning)`` of one key (module docstring).
Declaration = tuple[object, bool, str]
#: key -> declaration, for one TOML table.
Section = dict[str, Declaration]


def declare(table: str) -> Section:
    """A :data:`Section` from a text table: ``name kind required|optional meaning`` a line
    (a kind ``a|b|c`` is one of those words)."""
    out: Section = {}
    for line in table.strip().splitlines():
        name, kind, need, meaning = line.split(None, 3)
        if need not in ("required", "optional"):
            raise ValueError(f"declaration of {name!r}: {need!r} is neither required nor optional")
        out[name] = (tuple(kind.split("|")) if "|" in kind else kind, need == "required", meaning)
    return out


_PLAIN = {"text": str, "integer": int, "number": float, "flag": bool, "table": dict}
# units whose bare numbers are customary in a profile: ratios, levels in dB, accelerations in g
_BARE_UNITS = ("1", "dB", "g")
_QUANTITY_KEYS = {"value", "unit", "note"}


@dataclass(frozen=True)
class Quantity:
    """One profile value: SI value, the unit it was declared in, and where it came from."""

    si: float | np.ndarray
    unit: str
    source: str

    @property
    def declared(self) -> float | np.ndarray:
        """The value in the declared unit."""
        return self.si / parse_unit(self.unit).scale


#: Environment variable naming a lab's own profile folders (``os.pathsep``-separated),
#: searched before the shipped ones.
PROFILE_PATH_ENV = "STSI_PROFILE_PATH"
#: The kinds of profile, by the sub-folder of a profile folder that holds them.
PROFILE_FOLDERS = {
    "tables": "table",
    "specimens": "specimen",
    "tests": "test",
    "certification": "certification",
    "records": "record",
}
# folders added on the command line (``stsi --profiles DIR``), searched first
_ADDED: list[Path] = []


def profile_dir() -> Path:
    """The shipped profile folder: the package data ``stsi_profiles`` (the repository's
    top-level ``profiles/``, installed under that name; an editable install maps it to the
    checkout's folder)."""
    try:
        root = resources.files("stsi_profiles")
    except ModuleNotFoundError:  # a checkout on sys.path without an install
        return Path(__file__).resolve().parents[1] / "profiles"
    if not isinstance(root, Path):  # pragma: no cover - only a zipped install gets here
        raise ProfileError(f"the shipped profiles are not a folder ({root}); install unzipped")
    return root


def add_profile_dirs(dirs: Iterable[str | Path]) -> None:
    """Search these folders first (in order), before :data:`PROFILE_PATH_ENV` and the
    shipped profiles: what ``stsi --profiles DIR`` does.

    Raises
    ------
    ProfileError
        A folder that does not exist.
    """
    for d in dirs:
        p = Path(d).expanduser()
        if not p.is_dir():
            raise ProfileError(f"--profiles {d}: no such folder")
        if p not in _ADDED:
            _ADDED.append(p)


def profile_path() -> list[tuple[Path, str]]:
    """The folders searched for a profile by name, first match wins, each with where it
    came from: ``--profiles`` folders, then :data:`PROFILE_PATH_ENV`'s, then ``shipped``.

    Raises
    ------
    ProfileError
        A folder of :data:`PROFILE_PATH_ENV` that does not exist.
    """
    out = [(p, "--profiles") for p in _ADDED]
    for part in os.environ.get(PROFILE_PATH_ENV, "").split(os.pathsep):
        if not part.strip():
            continue
        p = Path(part.strip()).expanduser()
        if not p.is_dir():
            raise ProfileError(f"{PROFILE_PATH_ENV}: {part}: no such folder")
        out.append((p, PROFILE_PATH_ENV))
    out.append((profile_dir(), "shipped"))
    seen: set[Path] = set()
    unique = []
    for p, origin in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((p, origin))
    return unique


def known_profiles(folder: str, pattern: str = "*.toml") -> list[tuple[str, Path, str]]:
    """Every profile of one kind on the search path: ``(name, file, origin)``, sorted by
    name and, for one name, in search order (the first is the one a name finds)."""
    found = []
    for rank, (root, origin) in enumerate(profile_path()):
        sub = root / folder
        if sub.is_dir():
            for q in sub.glob(pattern):
                if q.is_file() and not q.name.startswith((".", "_")):
                    found.append((q.stem, rank, q, origin))
    return [(n, q, o) for n, _, q, o in sorted(found, key=lambda t: (t[0], t[1], t[2].name))]


def resolve(name_or_path: str | Path, folder: str, what: str) -> Path:
    """The file of a profile given by name (``FOLDER/NAME.toml`` in the first folder of
    :func:`profile_path` that has it) or by path.

    Raises
    ------
    ProfileError
        No such file, or an unknown name (the known ones listed).
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file() or "/" in str(name_or_path):
        if not p.is_file():
            raise ProfileError(f"{p}: no such {what} profile file")
        return p
    for root, _ in profile_path():
        cand = root / folder / f"{name_or_path}.toml"
        if cand.is_file():
            return cand
    known = sorted({n for n, _, _ in known_profiles(folder)})
    raise ProfileError(
        f"unknown {what} profile {str(name_or_path)!r} (known: {', '.join(known)};"
        " or give a path to a .toml file, or add a folder with --profiles DIR or "
        f"{PROFILE_PATH_ENV})"
    )


def read_toml(path: Path) -> tuple[dict, str]:
    """The parsed TOML of a profile and its text."""
    try:
        text = Path(path).read_text()
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ProfileError(f"{path}: cannot read: {getattr(err, 'strerror', err)}") from None


def check_sections(path: Path, data: dict, allowed: Iterable[str]) -> None:
    """Refuse top-level sections that are not ``allowed``."""
    allowed = list(allowed)
    for sec in data:
        if sec not in allowed:
            raise ProfileError(
                f"{path}: unknown section [{sec}] (allowed: {', '.join(sorted(allowed))})"
            )


def check_keys(path: Path, where: str, raw: dict, allowed: Collection[str], context: str = ""):
    """Refuse keys of ``raw`` that are not ``allowed``."""
    for key in raw:
        if key not in allowed:
            raise ProfileError(
                f"{path}: {where} unknown key {key!r}{context} (allowed: {', '.join(allowed)})"
            )


def read_quantity(path: Path, where: str, raw, dimension: str, *, matrix: bool = False) -> Quantity:
    """Read ``{ value = ..., unit = "..." }`` of ``dimension`` as SI (finite)."""
    if not isinstance(raw, dict) or set(raw) - _QUANTITY_KEYS or "value" not in raw:
        raise ProfileError(
            f'{path}: {where}: expected {{ value = ..., unit = "..." }}, got {raw!r}'
        )
    if "unit" not in raw:
        raise ProfileError(f"{path}: {where}: value has no unit")
    value = raw["value"]
    try:
        if matrix:
            arr = np.asarray(value, dtype=float)
            if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] == 0:
                raise ProfileError(f"{path}: {where}: must be a non-empty square matrix")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"{path}: {where}: value must be a number, got {value!r}")
        si = to_si(value, raw["unit"], dimension)
    except UnitError as err:
        raise UnitError(f"{path}: {where}: {err}") from None
    except (TypeError, ValueError) as err:
        if isinstance(err, ProfileError):
            raise
        raise ProfileError(f"{path}: {where}: value is not numeric: {value!r}") from None
    if not np.all(np.isfinite(si)):
        raise ProfileError(f"{path}: {where}: value must be finite, got {value!r}")
    return Quantity(si=si, unit=raw["unit"], source=str(path))


def check_sign(path: Path | str, where: str, q: Quantity, *, positive: bool) -> None:
    """A quantity must not be negative, and must be positive when declared so."""
    v = np.asarray(q.si)
    if positive and np.any(v <= 0):
        raise ProfileError(f"{path}: {where}: must be positive, got {q.declared} {q.unit}")
    if np.any(v < 0):
        raise ProfileError(f"{path}: {where}: must not be negative, got {q.declared} {q.unit}")


def _in_unit(path: Path, where: str, raw, unit: str) -> float:
    """A number in ``unit``: a bare number (where customary) or any quantity of its
    dimension read by :func:`read_quantity` and converted."""
    if unit in _BARE_UNITS:  # a bare number, or a table without a unit, is in ``unit``
        if isinstance(raw, (int, float)) and not isinstance(raw, bool):
            raw = {"value": raw}
        if isinstance(raw, dict) and "unit" not in raw:
            raw = {**raw, "unit": unit}
    if unit == "dB":  # a level is no multiple of another unit
        if isinstance(raw, dict) and raw.get("unit") != "dB":
            raise ProfileError(f"{path}: {where}: unit {raw.get('unit')!r} does not fit (use dB)")
        raw = {**raw, "unit": "1"} if isinstance(raw, dict) else raw
    target = parse_unit("1" if unit == "dB" else unit)
    q = read_quantity(path, where, raw, dimension_name(target.dim))
    return float(q.si) / target.scale


def _plain(path: Path, where: str, raw, kind: str):
    typ = _PLAIN[kind]
    if typ is float and isinstance(raw, int) and not isinstance(raw, bool):
        raw = float(raw)
    if not isinstance(raw, typ) or (typ is not bool and isinstance(raw, bool)):
        raise ProfileError(f"{path}: {where}: must be a {typ.__name__}, got {raw!r}")
    if typ in (int, float):
        if not math.isfinite(raw):
            raise ProfileError(f"{path}: {where}: must be finite, got {raw!r}")
        if raw < 0:
            raise ProfileError(f"{path}: {where}: must not be negative, got {raw!r}")
    return raw


def read_value(
    path: Path,
    where: str,
    raw,
    kind,
    *,
    positive: bool = False,
    matrix: bool = False,
    quantity: bool = False,
):
    """Read one value of the given kind (module docstring).

    Returns
    -------
    float, Quantity or plain value
        SI float for a dimension (the :class:`Quantity` with ``quantity=True``), a float in
        the named unit for ``in:UNIT``, the TOML value otherwise.
    """
    if isinstance(kind, tuple):
        if raw not in kind:
            raise ProfileError(f"{path}: {where} must be one of {', '.join(kind)}, got {raw!r}")
        return raw
    if kind in _PLAIN:
        return _plain(path, where, raw, kind)
    if kind == "date":
        if not isinstance(raw, datetime.date) or isinstance(raw, datetime.datetime):
            raise ProfileError(
                f"{path}: {where}: must be a date written unquoted as YYYY-MM-DD, got {raw!r}"
            )
        return raw
    if kind.startswith("in:"):
        return _in_unit(path, where, raw, kind[3:])
    q = read_quantity(path, where, raw, kind, matrix=matrix)
    if not matrix:
        check_sign(path, where, q, positive=positive)
    return q if quantity else (q.si if matrix else float(q.si))


def read_section(
    path: Path,
    where: str,
    raw,
    keys: Section,
    *,
    positive: Collection[str] = (),
    matrices: Collection[str] = (),
    context: str = "",
    required: bool = True,
    quantities: bool = False,
    base: dict | None = None,
) -> dict:
    """Read one TOML table against its declaration.

    Parameters
    ----------
    path : Path
        The profile file (for the messages).
    where : str
        The table's name in the messages, e.g. ``"[parameters]"``.
    raw : dict
        The table as parsed.
    keys : Section
        The declaration.
    positive, matrices : collection of str
        Keys whose quantities must be positive; keys that are square matrices.
    context : str
        Added to the unknown- and missing-key messages (e.g. ``" for kind 'random'"``).
    required : bool
        Enforce the required keys (off for a table of overrides).
    quantities : bool
        Return :class:`Quantity` objects for dimensioned keys instead of SI floats.
    base : dict, optional
        Values inherited (``extends``): the result starts from them, required keys count
        as present.
    """
    if not isinstance(raw, dict):
        raise ProfileError(f"{path}: {where} must be a table")
    check_keys(path, where, raw, keys, context)
    values = dict(base or {})
    for key, value in raw.items():
        values[key] = read_value(
            path,
            f"{where} {key}",
            value,
            keys[key][0],
            positive=key in positive,
            matrix=key in matrices,
            quantity=quantities,
        )
    if required:
        for key, (_, req, _) in keys.items():
            if req and key not in values:
                raise ProfileError(f"{path}: {where} missing required key {key!r}{context}")
    return values
