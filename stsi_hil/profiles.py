"""Table and specimen profiles: TOML files, every value with its unit, checked and
converted to SI on load.

A profile is found by name in the shipped ``profiles/`` folder (``nbut``,
``nbut-sdof``) or given as a path to a file of the same schema (a lab's own table).
``docs/profiles.md`` documents the schema; :data:`TABLE_KEYS` and
:data:`SPECIMEN_KEYS` are its machine-readable form.

Values are stored as :class:`Quantity` (SI value plus the unit the profile declared), so a
``--set NAME=VALUE`` override is read in the unit the profile declares for that symbol.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from stsi_hil.errors import ProfileError, UnitError
from stsi_hil.units import parse_unit, to_si

__all__ = [
    "Quantity",
    "Profile",
    "SystemParameters",
    "load_table",
    "load_specimen",
    "load_system",
    "profile_dir",
    "TABLE_KEYS",
    "SPECIMEN_KEYS",
    "G_STANDARD",
]

G_STANDARD = 9.80665  # m/s², converts a weight to a mass

# section -> key -> (dimension, required, meaning)
TABLE_KEYS: dict[str, dict[str, tuple[str, bool, str]]] = {
    "parameters": {
        "Mt": ("mass", True, "table mass (moving platen, plus any foundation mass on it)"),
        "Ct": ("damping", True, "table horizontal damping coefficient"),
        "Td": ("time", True, "servovalve first-order time constant (thesis 'time delay')"),
        "Kv": ("flow_gain", True, "main-stage valve null flow gain, per unit of opening"),
        "Ka": ("compressibility", True, "oil compressibility coefficient V/(4*beta_e)"),
        "Cl": ("leakage", True, "total leakage coefficient of servovalve and actuator"),
        "A": ("area", True, "piston area"),
        "valve_gain": ("valve_gain", True, "valve opening per volt (0.1 %/V, Eq. 3.9)"),
    },
    "controller": {
        "Gp": ("dimensionless", True, "proportional gain of the displacement controller"),
        "CF": ("conversion", True, "conversion factor, volt per displacement error"),
        "loop_rate": ("frequency", False, "controller sample rate; 0 = continuous"),
        "computation_delay": ("time", False, "controller computation delay (digital loop)"),
    },
    "limits": {
        "stroke": ("length", False, "half stroke: the table may move +/- this"),
        "rated_flow": ("flow", False, "rated flow of the servovalve"),
        "max_velocity": ("velocity", False, "table velocity limit"),
        "max_acceleration": ("acceleration", False, "table acceleration limit"),
        "supply_pressure": ("pressure", False, "hydraulic supply pressure"),
        "max_opening": ("dimensionless", False, "spool saturation, fraction of full opening"),
    },
    "options": {
        "Kt": ("stiffness", False, "table-to-ground horizontal stiffness (0 = none)"),
        "Kt_reference": ("stiffness", False, "table stiffness quoted by the source, not modelled"),
        "delay": ("time", False, "pure transport delay in the forward path"),
        "valve_fn": (
            "frequency",
            False,
            "second-order servovalve natural frequency (0 = first order)",
        ),
        "valve_zeta": ("dimensionless", False, "second-order servovalve damping ratio"),
        "Mf": ("mass", False, "reaction (foundation) mass under the actuator (0 = rigid)"),
        "Kf": ("stiffness", False, "foundation-to-ground stiffness"),
        "Cf": ("damping", False, "foundation-to-ground damping"),
    },
}

SPECIMEN_KEYS: dict[str, dict[str, tuple[str, bool, str]]] = {
    "rigid": {
        "mass": ("mass", False, "rigid payload mass"),
        "weight": ("force", False, "rigid payload weight (converted with standard g)"),
    },
    "sdof": {
        "Mst": ("mass", True, "structural mass"),
        "Kst": ("stiffness", True, "structural stiffness"),
        "Cst": ("damping", True, "structural damping coefficient"),
        "base_mass": ("mass", False, "mass rigidly fixed to the table under the structure"),
    },
    "mdof": {
        "M": ("mass", True, "mass matrix (n x n)"),
        "K": ("stiffness", True, "fixed-base stiffness matrix (n x n)"),
        "C": ("damping", True, "fixed-base damping matrix (n x n)"),
        "base_mass": ("mass", False, "mass rigidly fixed to the table under the structure"),
    },
}

_DEFAULTS = {
    "loop_rate": 0.0,
    "computation_delay": 0.0,
    "Kt": 0.0,
    "delay": 0.0,
    "valve_fn": 0.0,
    "valve_zeta": 0.7,
    "Mf": 0.0,
    "Kf": 0.0,
    "Cf": 0.0,
    "max_opening": 1.0,
}

_POSITIVE = {"Mt", "Td", "Kv", "Ka", "A", "valve_gain", "CF", "Mst", "Kst", "mass", "weight"}
_NONNEGATIVE_ALL = True  # no physical parameter of a profile may be negative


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


@dataclass
class Profile:
    """A loaded table or specimen profile."""

    name: str
    path: Path
    kind: str  # "table" or "rigid" / "sdof" / "mdof" / "bare"
    values: dict[str, Quantity]
    meta: dict = field(default_factory=dict)

    def get(self, key: str, default: float | None = None):
        q = self.values.get(key)
        if q is None:
            if default is None and key in _DEFAULTS:
                return _DEFAULTS[key]
            return default
        return q.si


@dataclass(frozen=True)
class SystemParameters:
    """Table + specimen + controller, everything in SI.

    Attributes
    ----------
    Mt, Ct, Kt : float
        Table mass (kg), damping (N·s/m), table-to-ground stiffness (N/m).
    A : float
        Piston area (m²).
    Ka : float
        Oil compressibility coefficient V/(4β) (m³/Pa).
    Cl : float
        Leakage coefficient (m³/(s·Pa)).
    Kv : float
        Valve flow gain (m³/s per unit opening).
    Td : float
        Servovalve time constant (s).
    valve_gain : float
        Valve opening per volt (1/V).
    CF : float
        Conversion factor (V/m). Gp : float, proportional gain.
    Ms, Cs, Ks : numpy.ndarray
        Specimen fixed-base matrices (n x n, n = 0 for none), relative coordinates.
    added_mass : float
        Rigid mass on the table (kg): a rigid payload plus any specimen base mass.
    delay, loop_rate, computation_delay : float
        Pure forward delay (s), controller rate (Hz, 0 = continuous), computation delay (s).
    valve_fn, valve_zeta : float
        Second-order valve natural frequency (Hz, 0 = first-order lag) and damping.
    Mf, Kf, Cf : float
        Reaction mass under the actuator (kg, 0 = rigid ground), its stiffness and damping.
    limits : dict
        SI limits (stroke m, rated_flow m³/s, ...), absent ones missing.
    """

    Mt: float
    Ct: float
    A: float
    Ka: float
    Cl: float
    Kv: float
    Td: float
    valve_gain: float
    CF: float
    Gp: float
    Ms: np.ndarray
    Cs: np.ndarray
    Ks: np.ndarray
    added_mass: float = 0.0
    Kt: float = 0.0
    delay: float = 0.0
    loop_rate: float = 0.0
    computation_delay: float = 0.0
    valve_fn: float = 0.0
    valve_zeta: float = 0.7
    Mf: float = 0.0
    Kf: float = 0.0
    Cf: float = 0.0
    limits: dict = field(default_factory=dict)
    table_name: str = ""
    specimen_name: str = ""

    @property
    def K0(self) -> float:
        """Forward flow gain per metre of error, 0.1·CF·Gp·Kv in SI (m²/s)."""
        return self.valve_gain * self.CF * self.Gp * self.Kv

    @property
    def n_dof(self) -> int:
        """Number of specimen degrees of freedom."""
        return int(self.Ms.shape[0])

    @property
    def specimen_mass(self) -> float:
        """Total specimen mass moving with the table at low frequency (kg)."""
        return float(self.added_mass + self.Ms.sum())

    @property
    def rated_flow(self) -> float:
        """No-load flow at full valve opening (m³/s): the profile's ``[limits] rated_flow``.

        Raises
        ------
        ProfileError
            If the table profile declares no rated flow.
        """
        q = self.limits.get("rated_flow")
        if not q:
            raise ProfileError(f"table {self.table_name!r}: [limits] rated_flow is needed here")
        return float(q)

    @property
    def volts_per_full_opening(self) -> float:
        """Controller output (V) that opens the valve fully: rated_flow/(valve_gain·Kv).

        The wire protocol and the plant take the valve command as a fraction u of full
        opening (±1); u = v / volts_per_full_opening keeps Q = Kv·valve_gain·v = rated_flow·u.
        """
        return self.rated_flow / (self.valve_gain * self.Kv)

    def with_(self, **changes) -> SystemParameters:
        """A copy with some fields changed (SI)."""
        return replace(self, **changes)


def profile_dir() -> Path:
    """The shipped ``profiles/`` folder (next to the package in a checkout)."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "profiles", here / "profiles"):
        if cand.is_dir():
            return cand
    return here.parent / "profiles"


def _resolve(name_or_path: str | Path, sub: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file() or "/" in str(name_or_path):
        if not p.is_file():
            raise ProfileError(f"{p}: no such profile file")
        return p
    cand = profile_dir() / sub / f"{name_or_path}.toml"
    if not cand.is_file():
        known = sorted(q.stem for q in (profile_dir() / sub).glob("*.toml"))
        raise ProfileError(
            f"unknown {sub[:-1]} profile {str(name_or_path)!r} (known: {', '.join(known)};"
            " or give a path to a .toml file)"
        )
    return cand


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(f"{path}: not valid TOML: {err}") from err
    except OSError as err:
        raise ProfileError(f"{path}: cannot read: {err.strerror}") from err


def _quantity(path: Path, where: str, raw, dimension: str, matrix: bool = False) -> Quantity:
    if not isinstance(raw, dict) or set(raw) - {"value", "unit", "note"} or "value" not in raw:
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
        raise UnitError(f"{path}: {where}: {err}") from err
    except (TypeError, ValueError) as err:
        if isinstance(err, ProfileError):
            raise
        raise ProfileError(f"{path}: {where}: value is not numeric: {value!r}") from err
    if not np.all(np.isfinite(si)):
        raise ProfileError(f"{path}: {where}: value must be finite, got {value!r}")
    return Quantity(si=si, unit=raw["unit"], source=str(path))


def _check_sign(path: Path, where: str, key: str, q: Quantity) -> None:
    v = np.asarray(q.si)
    if key in ("M", "K", "C"):
        return  # matrices are checked as matrices
    if key in _POSITIVE and np.any(v <= 0):
        raise ProfileError(f"{path}: {where}: must be positive, got {q.declared} {q.unit}")
    if np.any(v < 0):
        raise ProfileError(f"{path}: {where}: must not be negative, got {q.declared} {q.unit}")


def _load_sections(
    path: Path, data: dict, schema: dict[str, dict], base: dict[str, Quantity] | None
) -> dict[str, Quantity]:
    values = dict(base or {})
    for section, keys in schema.items():
        raw_sec = data.get(section, {})
        if not isinstance(raw_sec, dict):
            raise ProfileError(f"{path}: [{section}] must be a table")
        for key, raw in raw_sec.items():
            if key not in keys:
                raise ProfileError(
                    f"{path}: [{section}] unknown key {key!r} (allowed: {', '.join(keys)})"
                )
            dim = keys[key][0]
            q = _quantity(path, f"[{section}] {key}", raw, dim, matrix=key in ("M", "K", "C"))
            _check_sign(path, f"[{section}] {key}", key, q)
            values[key] = q
        for key, (_, required, _) in keys.items():
            if required and key not in values:
                raise ProfileError(f"{path}: [{section}] missing required key {key!r}")
    return values


_META = {"name", "description", "source", "extends", "kind", "notes"}


def _check_top(path: Path, data: dict, allowed_sections: set[str], head: str) -> dict:
    for sec in data:
        if sec not in allowed_sections | {head}:
            raise ProfileError(
                f"{path}: unknown section [{sec}] (allowed: {', '.join(sorted(allowed_sections | {head}))})"
            )
    meta = data.get(head, {})
    if not isinstance(meta, dict):
        raise ProfileError(f"{path}: [{head}] must be a table")
    for k in meta:
        if k not in _META:
            raise ProfileError(f"{path}: [{head}] unknown key {k!r}")
    return meta


def load_table(name_or_path: str | Path, _seen: tuple = ()) -> Profile:
    """Load a table profile by shipped name or path.

    Raises
    ------
    ProfileError
        With the file and key that is wrong.
    """
    path = _resolve(name_or_path, "tables")
    if path.resolve() in _seen:
        raise ProfileError(f"{path}: 'extends' forms a cycle")
    data = _read_toml(path)
    meta = _check_top(path, data, set(TABLE_KEYS), "table")
    base_values = None
    if "extends" in meta:
        parent = meta["extends"]
        if not isinstance(parent, str):
            raise ProfileError(f"{path}: [table] extends must be a profile name")
        ppath = path.parent / f"{parent}.toml" if "/" not in parent else Path(parent)
        base_values = load_table(
            ppath if ppath.is_file() else parent, _seen + (path.resolve(),)
        ).values
    values = _load_sections(path, data, TABLE_KEYS, base_values)
    return Profile(
        name=meta.get("name", path.stem), path=path, kind="table", values=values, meta=meta
    )


def load_specimen(name_or_path: str | Path | None) -> Profile:
    """Load a specimen profile; ``None`` or ``"bare"`` gives the bare table."""
    if name_or_path in (None, "", "bare", "none"):
        return Profile(name="bare", path=Path("-"), kind="bare", values={})
    path = _resolve(name_or_path, "specimens")
    data = _read_toml(path)
    meta = _check_top(path, data, {"parameters"}, "specimen")
    kind = meta.get("kind")
    if kind not in SPECIMEN_KEYS:
        raise ProfileError(
            f"{path}: [specimen] kind must be one of {', '.join(SPECIMEN_KEYS)}, got {kind!r}"
        )
    values = _load_sections(path, data, {"parameters": SPECIMEN_KEYS[kind]}, None)
    if kind == "rigid" and ("mass" in values) == ("weight" in values):
        raise ProfileError(
            f"{path}: [parameters] a rigid specimen needs exactly one of mass, weight"
        )
    if kind == "mdof":
        shapes = {k: np.shape(values[k].si) for k in ("M", "K", "C")}
        if len(set(shapes.values())) != 1:
            raise ProfileError(
                f"{path}: [parameters] M, K, C must have the same shape, got {shapes}"
            )
        for k in ("M", "K", "C"):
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
    return Profile(name=meta.get("name", path.stem), path=path, kind=kind, values=values, meta=meta)


def _symbol_owner(table: Profile, specimen: Profile, symbol: str) -> tuple[Profile, str]:
    for prof, schema in (
        (table, TABLE_KEYS),
        (specimen, {"parameters": SPECIMEN_KEYS.get(specimen.kind, {})}),
    ):
        for keys in schema.values():
            if symbol in keys:
                return prof, keys[symbol][0]
    raise ProfileError(
        f"--set: unknown parameter {symbol!r} for table {table.name!r} and specimen {specimen.name!r}"
    )


def apply_overrides(
    table: Profile, specimen: Profile, overrides: dict[str, str] | list[str]
) -> None:
    """Apply ``NAME=VALUE`` overrides in place; VALUE is read in the declared unit.

    A symbol the profile does not declare yet takes the SI unit of its dimension.
    """
    items = overrides.items() if isinstance(overrides, dict) else (_split(o) for o in overrides)
    for symbol, text in items:
        prof, dim = _symbol_owner(table, specimen, symbol)
        if symbol in ("M", "K", "C"):
            raise ProfileError(f"--set {symbol}: matrices cannot be overridden on the command line")
        try:
            value = float(text)
        except ValueError:
            raise ProfileError(f"--set {symbol}={text}: value is not a number") from None
        if not math.isfinite(value):
            raise ProfileError(f"--set {symbol}={text}: value must be finite")
        old = prof.values.get(symbol)
        unit = old.unit if old else _si_unit(dim)
        q = Quantity(si=to_si(value, unit, dim), unit=unit, source="--set")
        _check_sign(Path("--set"), f"{symbol}", symbol, q)
        prof.values[symbol] = q


_SI_UNITS = {
    "dimensionless": "1",
    "length": "m",
    "area": "m^2",
    "mass": "kg",
    "time": "s",
    "frequency": "Hz",
    "velocity": "m/s",
    "acceleration": "m/s^2",
    "force": "N",
    "pressure": "Pa",
    "stiffness": "N/m",
    "damping": "N*s/m",
    "flow": "m^3/s",
    "compressibility": "m^3/Pa",
    "leakage": "m^3/(Pa*s)",
    "flow_gain": "m^3/s",
    "conversion": "V/m",
    "valve_gain": "1/V",
}


def _si_unit(dim: str) -> str:
    return _SI_UNITS[dim]


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ProfileError(f"--set {item!r}: expected NAME=VALUE")
    k, v = item.split("=", 1)
    return k.strip(), v.strip()


def system_from_profiles(table: Profile, specimen: Profile) -> SystemParameters:
    """Combine a table and a specimen profile into SI :class:`SystemParameters`."""
    g = table.get
    added = 0.0
    Ms = Cs = Ks = np.zeros((0, 0))
    if specimen.kind == "rigid":
        added = specimen.get("mass", 0.0) or specimen.get("weight", 0.0) / G_STANDARD
    elif specimen.kind == "sdof":
        Ms = np.array([[specimen.get("Mst")]])
        Ks = np.array([[specimen.get("Kst")]])
        Cs = np.array([[specimen.get("Cst")]])
        added = specimen.get("base_mass", 0.0)
    elif specimen.kind == "mdof":
        Ms, Ks, Cs = (np.asarray(specimen.get(k), dtype=float) for k in ("M", "K", "C"))
        added = specimen.get("base_mass", 0.0)
    limits = {k: table.values[k].si for k in TABLE_KEYS["limits"] if k in table.values}
    limits.setdefault("max_opening", 1.0)
    return SystemParameters(
        Mt=g("Mt"),
        Ct=g("Ct"),
        A=g("A"),
        Ka=g("Ka"),
        Cl=g("Cl"),
        Kv=g("Kv"),
        Td=g("Td"),
        valve_gain=g("valve_gain"),
        CF=g("CF"),
        Gp=g("Gp"),
        Ms=Ms,
        Cs=Cs,
        Ks=Ks,
        added_mass=float(added),
        Kt=g("Kt"),
        delay=g("delay"),
        loop_rate=g("loop_rate"),
        computation_delay=g("computation_delay"),
        valve_fn=g("valve_fn"),
        valve_zeta=g("valve_zeta"),
        Mf=g("Mf"),
        Kf=g("Kf"),
        Cf=g("Cf"),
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
    sysp = system_from_profiles(t, s)
    if sysp.Mf > 0 and sysp.Kf <= 0:
        raise ProfileError(f"{t.path}: [options] Mf > 0 needs a positive Kf (foundation stiffness)")
    return sysp
