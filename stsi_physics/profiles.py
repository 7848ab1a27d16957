"""Table and specimen profiles: TOML files, every value with its unit, checked and
converted to SI on load.

A profile is found by name in the shipped ``profiles/`` folder (``nbut``,
``nbut-sdof``) or given as a path to a file of the same schema (a lab's own table).
``docs/profiles.md`` documents the schema; :data:`TABLE_KEYS` and
:data:`SPECIMEN_KEYS` are its machine-readable form (:mod:`stsi_physics.schema`).

Values are stored as :class:`~stsi_physics.schema.Quantity` (SI value plus the unit the
profile declared), so a ``--set NAME=VALUE`` override is read in the unit the profile
declares for that symbol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.errors import ProfileError, UnitError
from stsi_physics.parameters import SCALARS, SystemParameters
from stsi_physics.schema import (
    Quantity,
    Section,
    check_range,
    check_sections,
    check_sign,
    declare,
    read_section,
    read_toml,
    resolve,
)
from stsi_physics.units import SI_UNITS, split_quantity, to_si

__all__ = [
    "Profile",
    "TABLE_KEYS",
    "TRANSDUCER_KEYS",
    "TRANSDUCER_CHANNELS",
    "SPECIMEN_KEYS",
    "load_table",
    "load_specimen",
    "load_system",
    "apply_overrides",
    "system_from_profiles",
]

# section -> key -> (dimension, required, meaning)
TABLE_KEYS: dict[str, Section] = {
    "parameters": declare("""
        Mt          mass             required  table mass (moving platen, plus any foundation mass on it)
        Ct          damping          required  table horizontal damping coefficient
        Td          time             required  servovalve first-order time constant (thesis 'time delay')
        Kv          flow_gain        required  main-stage valve null flow gain, per unit of opening
        Ka          compressibility  required  oil compressibility coefficient V/(4*beta_e)
        Cl          leakage          required  total leakage coefficient of servovalve and actuator
        A           area             required  piston area
        valve_gain  valve_gain       required  valve opening per volt (0.1 %/V, Eq. 3.9)
    """),
    "controller": declare("""
        Gp                 dimensionless  required  proportional gain of the displacement controller
        CF                 conversion     required  conversion factor, volt per displacement error
        loop_rate          frequency      optional  controller sample rate; 0 = continuous
        computation_delay  time           optional  controller computation delay (digital loop)
    """),
    "limits": declare("""
        stroke            length         optional  half stroke: the table may move +/- this
        rated_flow        flow           optional  rated flow of the servovalve
        max_velocity      velocity       optional  table velocity limit
        max_acceleration  acceleration   optional  table acceleration limit
        supply_pressure   pressure       optional  hydraulic supply pressure
        max_opening       dimensionless  optional  spool saturation, fraction of full opening
        return_velocity      velocity      optional  speed of a return to zero or to a named position
        return_acceleration  acceleration  optional  acceleration of a return to zero or to a named position
    """),
    "options": declare("""
        Kt            stiffness      optional  table-to-ground horizontal stiffness (0 = none)
        Kt_reference  stiffness      optional  table stiffness quoted by the source, not modelled
        delay         time           optional  pure transport delay in the forward path
        valve_fn      frequency      optional  second-order servovalve natural frequency (0 = first order)
        valve_zeta    dimensionless  optional  second-order servovalve damping ratio
        Mf            mass           optional  reaction (foundation) mass under the actuator (0 = rigid)
        Kf            stiffness      optional  foundation-to-ground stiffness
        Cf            damping        optional  foundation-to-ground damping
    """),
}

#: the channels a transducer of a table profile can measure
TRANSDUCER_CHANNELS = (
    "table_displacement",
    "table_acceleration",
    "load_pressure",
    "supply_pressure",
    "oil_temperature",
    "spool",
)
#: one ``[[transducer]]`` of a table profile: the instruments behind the measured channels,
#: for a certification report's traceability (docs/profiles.md, docs/certification.md)
TRANSDUCER_KEYS: Section = declare(f"""
    id                       text  required  the lab's asset identifier
    channel                  {"|".join(TRANSDUCER_CHANNELS)}  required  what it measures
    description              text  optional  type and range, in words
    manufacturer             text  optional  maker
    model                    text  optional  model
    serial                   text  optional  serial number
    calibrated               date  optional  date of the last calibration
    calibration_due          date  required  the calibration is valid up to and including this date
    certificate              text  optional  calibration certificate reference
    calibration_uncertainty  in:%  optional  expanded (k = 2) relative uncertainty of the sensitivity, from the certificate
    waiver                   text  optional  why a lapsed calibration is accepted, and by whom
""")

SPECIMEN_KEYS: dict[str, Section] = {
    "rigid": declare("""
        mass    mass   optional  rigid payload mass
        weight  force  optional  rigid payload weight (converted with standard g)
    """),
    "sdof": declare("""
        Mst        mass       required  structural mass
        Kst        stiffness  required  structural stiffness
        Cst        damping    required  structural damping coefficient
        base_mass  mass       optional  mass rigidly fixed to the table under the structure
    """),
    "mdof": declare("""
        M          mass       required  mass matrix (n x n)
        K          stiffness  required  fixed-base stiffness matrix (n x n)
        C          damping    required  fixed-base damping matrix (n x n)
        base_mass  mass       optional  mass rigidly fixed to the table under the structure
    """),
}

#: the profile head ([table], [specimen]): text about the profile
_HEAD = declare("""
    name         name  optional  profile name (default: the file stem)
    description  text  optional  what it is
    source       text  optional  where the values come from
    notes        text  optional  anything else
""")
_TABLE_HEAD = {**_HEAD, **declare("extends path optional table profile to start from")}
_SPECIMEN_HEAD = {**_HEAD, **declare(f"kind {'|'.join(SPECIMEN_KEYS)} required specimen model")}

#: keys that must be positive (every other value must not be negative)
_POSITIVE = {"Mt", "Td", "Kv", "Ka", "A", "valve_gain", "CF", "Mst", "Kst", "mass", "weight"}
_MATRICES = ("M", "K", "C")
#: SystemParameters fields a table profile declares
_TABLE_FIELDS = tuple(
    k for sec in ("parameters", "controller", "options") for k in TABLE_KEYS[sec] if k in SCALARS
)


@dataclass
class Profile:
    """A loaded table or specimen profile."""

    name: str
    path: Path
    kind: str  # "table" or "rigid" / "sdof" / "mdof" / "bare"
    values: dict[str, Quantity]
    meta: dict = field(default_factory=dict)
    #: ``[[transducer]]`` entries of a table profile (:data:`TRANSDUCER_KEYS`), as read
    transducers: list[dict] = field(default_factory=list)

    def get(self, key: str, default: float = 0.0):
        """SI value of ``key``, or ``default`` when the profile does not declare it."""
        q = self.values.get(key)
        return default if q is None else q.si


def load_table(name_or_path: str | Path, _seen: tuple = ()) -> Profile:
    """Load a table profile by shipped name or path.

    Raises
    ------
    ProfileError
        With the file and key that is wrong.
    """
    path = resolve(name_or_path, "tables", "table")
    if path.resolve() in _seen:
        raise ProfileError(f"{path}: 'extends' forms a cycle")
    data, _ = read_toml(path)
    check_sections(path, data, [*TABLE_KEYS, "table", "transducer"])
    meta = read_section(path, "[table]", data.get("table", {}), _TABLE_HEAD)
    values = None
    transducers: list[dict] = []
    if "extends" in meta:
        base = _parent(path, meta["extends"], _seen + (path.resolve(),))
        values, transducers = base.values, base.transducers
    for section, keys in TABLE_KEYS.items():
        values = read_section(
            path,
            f"[{section}]",
            data.get(section, {}),
            keys,
            positive=_POSITIVE,
            quantities=True,
            base=values,
        )
    if "transducer" in data:
        transducers = _transducers(path, data["transducer"])
    return Profile(
        name=meta.get("name", path.stem),
        path=path,
        kind="table",
        values=values,
        meta=meta,
        transducers=transducers,
    )


def _parent(path: Path, parent: str, seen: tuple) -> Profile:
    """The table a profile ``extends``: a file next to it (``NAME.toml`` or a relative
    path), else a path or a shipped name; any error names the profile and the key."""
    if parent.endswith(".toml") or "/" in parent:
        near = path.parent / parent
        cand = near if near.is_file() else Path(parent)
    else:
        near = path.parent / f"{parent}.toml"
        cand = near if near.is_file() else parent
    try:
        return load_table(cand, seen)
    except ProfileError as err:
        raise ProfileError(f"{path}: [table] extends {parent!r}: {err}") from None


def _transducers(path: Path, raw) -> list[dict]:
    """The ``[[transducer]]`` entries (:data:`TRANSDUCER_KEYS`); identifiers unique."""
    if not isinstance(raw, list):
        raise ProfileError(f"{path}: transducer must be an array of tables ([[transducer]])")
    out = [
        read_section(path, f"[[transducer]] #{i + 1}", t, TRANSDUCER_KEYS)
        for i, t in enumerate(raw)
    ]
    ids = [t["id"] for t in out]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ProfileError(f"{path}: [[transducer]] id {dup[0]!r} is given more than once")
    return out


def _check_matrices(path: Path, values: dict[str, Quantity]) -> None:
    shapes = {k: np.shape(values[k].si) for k in _MATRICES}
    if len(set(shapes.values())) != 1:
        raise ProfileError(f"{path}: [parameters] M, K, C must have the same shape, got {shapes}")
    for k in _MATRICES:
        m = np.asarray(values[k].si)
        if not np.allclose(m, m.T, rtol=1e-9, atol=0):
            raise ProfileError(f"{path}: [parameters] {k} must be symmetric")
        eig = np.linalg.eigvalsh(m)
        if (k in ("M", "K") and eig.min() <= 0) or (
            k == "C" and eig.min() < -1e-12 * abs(eig).max()
        ):
            raise ProfileError(
                f"{path}: [parameters] {k} must be positive {'semi-' if k == 'C' else ''}definite"
            )


def load_specimen(name_or_path: str | Path | None) -> Profile:
    """Load a specimen profile; ``None`` or ``"bare"`` gives the bare table."""
    if name_or_path in (None, "", "bare", "none"):
        return Profile(name="bare", path=Path("-"), kind="bare", values={})
    path = resolve(name_or_path, "specimens", "specimen")
    data, _ = read_toml(path)
    check_sections(path, data, ["parameters", "specimen"])
    meta = read_section(path, "[specimen]", data.get("specimen", {}), _SPECIMEN_HEAD)
    kind = meta["kind"]
    values = read_section(
        path,
        "[parameters]",
        data.get("parameters", {}),
        SPECIMEN_KEYS[kind],
        positive=_POSITIVE,
        matrices=_MATRICES,
        quantities=True,
    )
    if kind == "rigid" and ("mass" in values) == ("weight" in values):
        raise ProfileError(
            f"{path}: [parameters] a rigid specimen needs exactly one of mass, weight"
        )
    if kind == "mdof":
        _check_matrices(path, values)
    return Profile(name=meta.get("name", path.stem), path=path, kind=kind, values=values, meta=meta)


def _symbol_owner(
    table: Profile, specimen: Profile, symbol: str, where: str = "--set"
) -> tuple[Profile, str]:
    for prof, sections in (
        (table, TABLE_KEYS.values()),
        (specimen, [SPECIMEN_KEYS.get(specimen.kind, {})]),
    ):
        for keys in sections:
            if symbol in keys:
                return prof, keys[symbol][0]
    raise ProfileError(
        f"{where}: unknown parameter {symbol!r} for table {table.name!r} and specimen "
        f"{specimen.name!r}"
    )


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ProfileError(f"--set {item!r}: expected NAME=VALUE")
    k, v = item.split("=", 1)
    return k.strip(), v.strip()


def apply_overrides(
    table: Profile,
    specimen: Profile,
    overrides: dict[str, str] | list[str],
    *,
    where: str = "--set",
) -> None:
    """Apply ``NAME=VALUE`` overrides in place; VALUE is read in the declared unit.

    A symbol the profile does not declare yet takes the SI unit of its dimension. Values
    are checked as a profile's are (finite, sign, :data:`~stsi_physics.schema.SI_RANGE`);
    messages start with ``where`` (the flag, or the data file's line that gave them).
    """
    items = overrides.items() if isinstance(overrides, dict) else (_split(o) for o in overrides)
    for symbol, value_text in items:
        text = str(value_text)
        shown = f"{symbol}={text}" if len(text) <= 40 else f"{symbol}={text[:39]}…"
        prof, dim = _symbol_owner(table, specimen, symbol, where)
        if symbol in _MATRICES:
            raise ProfileError(
                f"{where} {symbol}: matrices cannot be overridden on the command line"
            )
        # a value with its unit (Ka=1.2e-12m^5/N, as stsi calibrate prints it), or a bare
        # number in the unit the profile declares
        try:
            value, given = float(text), ""
        except ValueError:
            q = split_quantity(text)
            if q is None:
                raise ProfileError(f"{where} {shown}: value is not a number") from None
            value, given = q
        if not math.isfinite(value):
            raise ProfileError(f"{where} {shown}: value must be finite")
        old = prof.values.get(symbol)
        unit = given or (old.unit if old else SI_UNITS[dim])
        try:
            si = to_si(value, unit, dim)
        except UnitError as err:
            raise ProfileError(f"{where} {shown}: {err}") from None
        q = Quantity(si=si, unit=unit, source=where)
        check_sign(where, symbol, q, positive=symbol in _POSITIVE)
        check_range(where, symbol, q.si, f"{value:g} {unit}")
        prof.values[symbol] = q


def _specimen(specimen: Profile) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Ms, Cs, Ks and the rigid mass on the table of a specimen profile."""
    g = specimen.get
    empty = np.zeros((0, 0))
    if specimen.kind == "rigid":
        return empty, empty, empty, g("mass") or g("weight") / STANDARD_GRAVITY
    if specimen.kind == "sdof":
        return (
            np.array([[g("Mst")]]),
            np.array([[g("Cst")]]),
            np.array([[g("Kst")]]),
            g("base_mass"),
        )
    if specimen.kind == "mdof":
        Ms, Cs, Ks = (np.asarray(g(k), dtype=float) for k in ("M", "C", "K"))
        return Ms, Cs, Ks, g("base_mass")
    return empty, empty, empty, 0.0


def system_from_profiles(table: Profile, specimen: Profile) -> SystemParameters:
    """Combine a table and a specimen profile into SI :class:`SystemParameters`.

    Every field the table declares comes from it by name; the others keep their defaults.

    Raises
    ------
    ProfileError
        A reaction mass without a foundation stiffness.
    """
    if table.get("Mf") > 0 and table.get("Kf") <= 0:
        raise ProfileError(
            f"{table.path}: [options] Mf > 0 needs a positive Kf (foundation stiffness)"
        )
    Ms, Cs, Ks, added = _specimen(specimen)
    limits = {k: table.values[k].si for k in TABLE_KEYS["limits"] if k in table.values}
    limits.setdefault("max_opening", 1.0)
    declared = {k: float(table.values[k].si) for k in _TABLE_FIELDS if k in table.values}
    return SystemParameters(
        **declared,
        Ms=Ms,
        Cs=Cs,
        Ks=Ks,
        added_mass=float(added),
        limits=limits,
        table_name=table.name,
        specimen_name=specimen.name,
    )


def load_system(
    table: str | Path, specimen: str | Path | None = None, overrides: list[str] | dict | None = None
) -> SystemParameters:
    """Load table and specimen profiles, apply ``--set`` overrides, return SI parameters.

    Examples
    --------
    >>> p = load_system("nbut", "nbut-sdof")
    >>> round(float(p.Ms[0, 0]))
    6515
    """
    t = load_table(table)
    s = load_specimen(specimen)
    if overrides:
        apply_overrides(t, s, overrides)
    return system_from_profiles(t, s)
