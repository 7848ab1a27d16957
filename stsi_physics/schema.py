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
* ``"name"``: text that becomes part of a file name (a test's run logs, a step's):
  letters, digits, spaces and ``. , + = @ ( ) - _``, not starting with a dot or a space
  (:func:`name_problem`);
* ``"path"``: text naming a profile, record or data file (a shipped name or a path): no
  NUL, at most 4,096 characters, no part longer than 255 bytes (:func:`path_problem`);
* ``"date"``: a TOML local date, unquoted (``calibration_due = 2026-03-31``);
* a tuple of words: one of them.

Every number, in whatever unit, must lie within :data:`SI_RANGE` in SI (or be 0): no
quantity of a shake table, its specimen or a test comes near either end, and inside it the
models' products of several values stay finite in double precision.

Profiles are files a user hands over, so :func:`read_toml` reads them within bounds before
the TOML parser sees them: a regular file of at most :data:`MAX_PROFILE_BYTES`, UTF-8 text,
arrays and tables nested at most :data:`MAX_NESTING` deep, numbers of at most
:data:`MAX_DIGITS` digits, integers within TOML's 64 bits.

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
import re
import stat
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
    "read_tables",
    "name_problem",
    "path_problem",
    "MAX_PROFILE_BYTES",
    "MAX_NESTING",
    "MAX_DIGITS",
    "SI_RANGE",
    "check_range",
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


#: The largest profile file read (bytes). Profiles are a few kilobytes; a larger file is no
#: profile and is not read into memory.
MAX_PROFILE_BYTES = 1 << 20
#: The deepest nesting of arrays and tables (a profile needs three: a section, a quantity,
#: a matrix row); beyond it the TOML parser would recurse without bound.
MAX_NESTING = 16
#: The most digits of one number (17 carry a double; an integer of 4,300 digits and more
#: cannot even be converted).
MAX_DIGITS = 100
#: TOML integers are 64-bit signed ("an error must be thrown" beyond, TOML 1.0).
_INT_RANGE = (-(2**63), 2**63 - 1)
#: The magnitudes a profile value may have in SI, 0 aside (module docstring).
SI_RANGE = (1e-30, 1e30)
#: The longest name (:func:`name_problem`).
MAX_NAME_LENGTH = 100
_NAME_CHAR = re.compile(r"[\w .,+=@()-]")


def _show(value, n: int = 60) -> str:
    """``repr(value)`` cut to ``n`` characters: a message stays one readable line."""
    r = repr(value)
    return r if len(r) <= n else r[: n - 1] + "…"


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


_KEY_AT_START = re.compile(r"\s*([A-Za-z0-9_.-]{1,40})\s*=")


def _at(text: str, pos: int) -> str:
    """``line N`` of ``pos``, and ``key K`` when that line starts with one."""
    start = text.rfind("\n", 0, pos) + 1
    m = _KEY_AT_START.match(text, start, min(pos, start + 80))
    key = f", key {m.group(1)}" if m else ""
    return f"line {_line(text, pos)}{key}"


def _read_bounded(path: Path) -> str:
    """The UTF-8 text of a regular file of at most :data:`MAX_PROFILE_BYTES`."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise ProfileError(f"{path}: not a regular file")
        size = st.st_size
        if size <= MAX_PROFILE_BYTES:
            # O_NONBLOCK: a file swapped for a pipe meanwhile must not block the open
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
            with os.fdopen(fd, "rb") as fh:
                raw = fh.read(MAX_PROFILE_BYTES + 1)
            size = len(raw)
    except OSError as err:
        raise ProfileError(f"{path}: cannot read: {err.strerror or err}") from None
    if size > MAX_PROFILE_BYTES:
        raise ProfileError(
            f"{path}: {size / 2**20:.1f} MB is larger than a profile may be "
            f"({MAX_PROFILE_BYTES / 2**20:g} MB)"
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise ProfileError(
            f"{path}: line {line}: not UTF-8 text "
            f"(byte 0x{raw[err.start]:02x}); a profile is a UTF-8 TOML file"
        ) from None


# what the bounds scan skips (strings, comments) and what it counts (brackets, digits)
_LEX = re.compile(
    r'"""(?:\\.|[^\\])*?"""'  # multi-line basic string
    r"|'''.*?'''"  # multi-line literal string
    r'|"(?:\\.|[^"\\\n])*"'  # basic string
    r"|'[^'\n]*'"  # literal string
    r"|#[^\n]*"  # comment
    r"|(?P<open>[\[{])|(?P<close>[\]}])"
    rf"|(?P<digits>[0-9][0-9_]{{{MAX_DIGITS},}})",
    re.S,
)


def _scan(path: Path, text: str) -> None:
    """Refuse nesting deeper than :data:`MAX_NESTING` and numbers longer than
    :data:`MAX_DIGITS` digits, with the line, before the parser sees them."""
    depth = 0
    for m in _LEX.finditer(text):
        kind = m.lastgroup
        if kind == "open":
            depth += 1
            if depth > MAX_NESTING:
                raise ProfileError(
                    f"{path}: {_at(text, m.start())}: arrays or tables nested deeper "
                    f"than {MAX_NESTING}"
                )
        elif kind == "close":
            depth = max(depth - 1, 0)
        elif kind == "digits":
            raise ProfileError(
                f"{path}: {_at(text, m.start())}: a number of {len(m.group())} digits "
                f"(at most {MAX_DIGITS})"
            )


def _where(keys: tuple) -> str:
    """``[section] key sub-key`` of a path of keys (list positions as ``#n``)."""
    words = [f"#{k + 1}" if isinstance(k, int) else str(k) for k in keys]
    head = f"[{words[0]}]" if len(keys) > 1 else words[0]
    text = " ".join([head, *words[1:]])
    return text if len(text) <= 80 else text[:79] + "…"


def _check_tree(path: Path, text: str, data: dict) -> None:
    """Refuse nesting deeper than :data:`MAX_NESTING` (dotted keys nest without brackets)
    and integers beyond 64 bits, naming the key."""
    stack: list[tuple[object, tuple, int]] = [(data, (), 0)]
    while stack:
        obj, keys, depth = stack.pop()
        if depth > MAX_NESTING:
            raise ProfileError(f"{path}: {_where(keys)}: keys nested deeper than {MAX_NESTING}")
        items = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            if isinstance(v, dict | list):
                stack.append((v, (*keys, k), depth + 1))
            elif isinstance(v, int) and not isinstance(v, bool):
                if not _INT_RANGE[0] <= v <= _INT_RANGE[1]:
                    pos = text.find(str(abs(v)))
                    line = f"line {_line(text, pos)}: " if pos >= 0 else ""
                    raise ProfileError(
                        f"{path}: {line}{_where((*keys, k))}: integer beyond the 64-bit "
                        "range of TOML"
                    )


def read_toml(path: Path) -> tuple[dict, str]:
    """The parsed TOML of a profile and its text, read within the bounds of the module
    docstring.

    Raises
    ------
    ProfileError
        One line naming the file and the line or key: not a regular file, too large, not
        UTF-8, not TOML, nested too deep, a number too long or an integer beyond 64 bits.
    """
    path = Path(path)
    text = _read_bounded(path)
    _scan(path, text)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(f"{path}: not valid TOML: {err}") from None
    except (RecursionError, ValueError) as err:  # the scan bounds both; kept as a last guard
        raise ProfileError(f"{path}: cannot read: {type(err).__name__}") from None
    _check_tree(path, text, data)
    return data, text


def read_tables(path: Path, where: str, raw) -> list[dict]:
    """An array of tables (``[[step]]``): the list, each entry a table (read later against
    its declaration); none when absent (``raw`` None)."""
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise ProfileError(f"{path}: {where} must be an array of tables, got {_show(raw)}")
    return raw


def name_problem(text: str) -> str | None:
    """What keeps ``text`` from being a name (module docstring), or None if it is one."""
    if not isinstance(text, str) or not text:
        return "must not be empty"
    if len(text) > MAX_NAME_LENGTH:
        return f"is longer than {MAX_NAME_LENGTH} characters"
    if "/" in text or "\\" in text:
        return "is a path, not a name (no / or \\)"
    if text[0] in ". " or text[-1] == " ":
        return "must not start with a dot or a space, nor end with a space"
    for ch in text:
        if not _NAME_CHAR.match(ch):
            return (
                f"holds {ch!r}: a name (part of file names) is letters, digits, spaces and "
                ". , + = @ ( ) - _"
            )
    return None


def path_problem(text: str) -> str | None:
    """What keeps ``text`` from naming a file (module docstring), or None."""
    if not isinstance(text, str) or not text:
        return "must not be empty"
    if "\x00" in text:
        return "holds a NUL character"
    if len(text) > 4096 or any(len(part.encode()) > 255 for part in re.split(r"[/\\]", text)):
        return "is too long to name a file (at most 4,096 characters, 255 bytes a part)"
    return None


def check_range(path, where: str, si, shown: str) -> None:
    """SI values must lie within :data:`SI_RANGE` or be 0."""
    mag = np.abs(np.asarray(si, dtype=float))
    if np.any((mag > SI_RANGE[1]) | ((mag < SI_RANGE[0]) & (mag > 0))):
        raise ProfileError(
            f"{path}: {where}: {shown} is out of range (in SI, 0 or between "
            f"{SI_RANGE[0]:g} and {SI_RANGE[1]:g} in magnitude)"
        )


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
                f"{path}: {where} unknown key {_show(key)}{context} (allowed: {', '.join(allowed)})"
            )


def read_quantity(path: Path, where: str, raw, dimension: str, *, matrix: bool = False) -> Quantity:
    """Read ``{ value = ..., unit = "..." }`` of ``dimension`` as SI (finite)."""
    if not isinstance(raw, dict) or set(raw) - _QUANTITY_KEYS or "value" not in raw:
        raise ProfileError(
            f'{path}: {where}: expected {{ value = ..., unit = "..." }}, got {_show(raw)}'
        )
    if "unit" not in raw:
        raise ProfileError(f"{path}: {where}: value has no unit")
    if not isinstance(raw.get("note", ""), str):
        raise ProfileError(f"{path}: {where}: note must be text, got {_show(raw['note'])}")
    value = raw["value"]
    try:
        if matrix:
            arr = np.asarray(value, dtype=float)
            if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] == 0:
                raise ProfileError(f"{path}: {where}: must be a non-empty square matrix")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"{path}: {where}: value must be a number, got {_show(value)}")
        si = to_si(value, raw["unit"], dimension)
    except UnitError as err:
        raise UnitError(f"{path}: {where}: {err}") from None
    except (TypeError, ValueError) as err:
        if isinstance(err, ProfileError):
            raise
        raise ProfileError(f"{path}: {where}: value is not numeric: {_show(value)}") from None
    if not np.all(np.isfinite(si)):
        raise ProfileError(f"{path}: {where}: value must be finite, got {_show(value)}")
    check_range(path, where, si, f"{_show(value)} {raw['unit']}")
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
            raise ProfileError(
                f"{path}: {where}: unit {_show(raw.get('unit'))} does not fit (use dB)"
            )
        raw = {**raw, "unit": "1"} if isinstance(raw, dict) else raw
    target = parse_unit("1" if unit == "dB" else unit)
    q = read_quantity(path, where, raw, dimension_name(target.dim))
    return float(q.si) / target.scale


def _plain(path: Path, where: str, raw, kind: str):
    if kind in ("name", "path"):
        if not isinstance(raw, str):
            raise ProfileError(f"{path}: {where}: must be a str, got {_show(raw)}")
        problem = name_problem(raw) if kind == "name" else path_problem(raw)
        if problem:
            raise ProfileError(f"{path}: {where}: {_show(raw)} {problem}")
        return raw
    typ = _PLAIN[kind]
    if typ is float and isinstance(raw, int) and not isinstance(raw, bool):
        raw = float(raw)
    if not isinstance(raw, typ) or (typ is not bool and isinstance(raw, bool)):
        raise ProfileError(f"{path}: {where}: must be a {typ.__name__}, got {_show(raw)}")
    if typ in (int, float):
        if not math.isfinite(raw):
            raise ProfileError(f"{path}: {where}: must be finite, got {raw!r}")
        if raw < 0:
            raise ProfileError(f"{path}: {where}: must not be negative, got {_show(raw)}")
        if typ is float:
            check_range(path, where, raw, _show(raw))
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
        if not isinstance(raw, str) or raw not in kind:
            raise ProfileError(
                f"{path}: {where} must be one of {', '.join(kind)}, got {_show(raw)}"
            )
        return raw
    if kind in _PLAIN or kind in ("name", "path"):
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
