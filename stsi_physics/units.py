"""Units: parse a unit string, check its dimension, convert a value to SI.

Profiles carry every value with its unit (``{ value = 0.0372, unit = "kip*s^2/in" }``);
the thesis' kip–inch–second numbers are entered as printed and converted here on load.

Grammar: factors joined by ``*`` or ``/`` (left to right, so ``in^3/s/%`` is
in³·s⁻¹·%⁻¹), each factor a unit symbol with an optional integer exponent ``^n``;
parentheses group, e.g. ``in^3/(ksi*s)``. ``1`` is dimensionless.

A unit is text from a file or a flag, so the parser is bounded: at most
:data:`MAX_UNIT_LENGTH` characters, exponents within ±:data:`MAX_EXPONENT`, parentheses
at most :data:`MAX_PARENTHESES` deep, and every partial product's scale a normal float
(``mm^200/mm^200`` would under- then overflow): anything else is a :class:`UnitError`.

Dimensions are vectors over (m, kg, s, V). The volt stands as its own base because the
controller's conversion factor (V per unit of displacement) and the valve gain (% per V)
carry it; only their product enters the physics. ``%`` is the dimensionless 0.01 (the valve
opening is a fraction of full opening inside the code).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from stsi_physics.constants import INCH, POUND, POUND_FORCE, STANDARD_GRAVITY
from stsi_physics.errors import UnitError

__all__ = [
    "Unit",
    "parse_unit",
    "to_si",
    "DIMENSIONS",
    "SI_UNITS",
    "dimension_name",
    "NUMBER",
    "split_quantity",
    "MAX_UNIT_LENGTH",
    "MAX_EXPONENT",
    "MAX_PARENTHESES",
]


@dataclass(frozen=True)
class Unit:
    """A parsed unit: SI scale factor and dimension exponents (m, kg, s, V)."""

    scale: float
    dim: tuple[int, int, int, int]

    def __mul__(self, other: Unit) -> Unit:
        return Unit(self.scale * other.scale, tuple(a + b for a, b in zip(self.dim, other.dim)))

    def __truediv__(self, other: Unit) -> Unit:
        return Unit(self.scale / other.scale, tuple(a - b for a, b in zip(self.dim, other.dim)))

    def __pow__(self, n: int) -> Unit:
        return Unit(self.scale**n, tuple(a * n for a in self.dim))


_LBF = POUND_FORCE
_IN = INCH
_ONE = Unit(1.0, (0, 0, 0, 0))
_M = Unit(1.0, (1, 0, 0, 0))
_KG = Unit(1.0, (0, 1, 0, 0))
_S = Unit(1.0, (0, 0, 1, 0))
_V = Unit(1.0, (0, 0, 0, 1))
_N = _KG * _M / _S**2
_PA = _N / _M**2

_SYMBOLS: dict[str, Unit] = {
    "1": _ONE,
    "%": Unit(0.01, (0, 0, 0, 0)),
    "rad": _ONE,
    "deg": Unit(math.pi / 180.0, (0, 0, 0, 0)),
    # length
    "m": _M,
    "mm": Unit(1e-3, _M.dim),
    "cm": Unit(1e-2, _M.dim),
    "um": Unit(1e-6, _M.dim),
    "in": Unit(_IN, _M.dim),
    "ft": Unit(12 * _IN, _M.dim),
    # mass
    "kg": _KG,
    "t": Unit(1000.0, _KG.dim),
    "lb": Unit(POUND, _KG.dim),
    # time
    "s": _S,
    "ms": Unit(1e-3, _S.dim),
    "us": Unit(1e-6, _S.dim),
    "min": Unit(60.0, _S.dim),
    "Hz": _ONE / _S,
    "kHz": Unit(1e3, (0, 0, -1, 0)),
    # force
    "N": _N,
    "kN": Unit(1e3, _N.dim),
    "lbf": Unit(_LBF, _N.dim),
    "kip": Unit(1e3 * _LBF, _N.dim),
    # pressure
    "Pa": _PA,
    "kPa": Unit(1e3, _PA.dim),
    "MPa": Unit(1e6, _PA.dim),
    "bar": Unit(1e5, _PA.dim),
    "psi": Unit(_LBF / _IN**2, _PA.dim),
    "ksi": Unit(1e3 * _LBF / _IN**2, _PA.dim),
    # volume and flow
    "L": Unit(1e-3, (3, 0, 0, 0)),
    "gal": Unit(231 * _IN**3, (3, 0, 0, 0)),  # US gallon, exactly 231 in³
    "gpm": Unit(231 * _IN**3 / 60.0, (3, 0, -1, 0)),
    # acceleration of gravity as a unit (for PGA in g)
    "g": Unit(STANDARD_GRAVITY, (1, 0, -2, 0)),
    # electrical
    "V": _V,
    "mV": Unit(1e-3, _V.dim),
}

# name -> (exponents over (m, kg, s, V), the SI unit values of it are written in)
_DIMENSION_TABLE: dict[str, tuple[tuple[int, int, int, int], str]] = {
    "dimensionless": ((0, 0, 0, 0), "1"),
    "length": ((1, 0, 0, 0), "m"),
    "area": ((2, 0, 0, 0), "m^2"),
    "volume": ((3, 0, 0, 0), "m^3"),
    "mass": ((0, 1, 0, 0), "kg"),
    "time": ((0, 0, 1, 0), "s"),
    "time_squared": ((0, 0, 2, 0), "s^2"),
    "frequency": ((0, 0, -1, 0), "Hz"),
    "velocity": ((1, 0, -1, 0), "m/s"),
    "acceleration": ((1, 0, -2, 0), "m/s^2"),
    "force": ((1, 1, -2, 0), "N"),
    "pressure": ((-1, 1, -2, 0), "Pa"),
    "stiffness": ((0, 1, -2, 0), "N/m"),
    "damping": ((0, 1, -1, 0), "N*s/m"),
    "flow": ((3, 0, -1, 0), "m^3/s"),
    # V/(4β): volume per pressure
    "compressibility": ((4, -1, 2, 0), "m^3/Pa"),
    # leakage flow per pressure
    "leakage": ((4, -1, 1, 0), "m^3/(s*Pa)"),
    # flow per unit of valve opening (opening is dimensionless)
    "flow_gain": ((3, 0, -1, 0), "m^3/s"),
    "voltage": ((0, 0, 0, 1), "V"),
    # controller conversion factor: volt per metre of error
    "conversion": ((-1, 0, 0, 1), "V/m"),
    # valve opening per volt
    "valve_gain": ((0, 0, 0, -1), "1/V"),
}

#: Named dimensions that profile keys declare; exponents over (m, kg, s, V).
DIMENSIONS: dict[str, tuple[int, int, int, int]] = {
    name: dim for name, (dim, _) in _DIMENSION_TABLE.items()
}
#: The SI unit of each named dimension (what a value is read in when no unit is declared).
SI_UNITS: dict[str, str] = {name: unit for name, (_, unit) in _DIMENSION_TABLE.items()}

#: A decimal number, as written in quantities like ``7Hz`` or ``1.5e-3 m``.
NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_QUANTITY_TEXT = re.compile(rf"^\s*({NUMBER})\s*(.*?)\s*$")

_TOKEN = re.compile(r"\s*(\(|\)|\*|/|\^[-+]?\d+|[A-Za-z%]+|1)")

#: The longest unit text read (the longest a profile needs is about 15 characters).
MAX_UNIT_LENGTH = 80
#: The largest exponent of one factor (``m^4`` is the largest a table needs).
MAX_EXPONENT = 12
#: The deepest parentheses.
MAX_PARENTHESES = 4
# the scale of a unit (and of every partial product) must lie inside this: far from the
# float range, so a value times its unit's scale stays finite
_SCALE_RANGE = (1e-60, 1e60)


def _tokens(text: str) -> list[str]:
    pos, out = 0, []
    text = text.replace("·", "*").replace("**", "^")
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m:
            if text[pos:].strip() == "":
                break
            raise UnitError(f"cannot read unit {text!r} at {text[pos:]!r}")
        out.append(m.group(1))
        pos = m.end()
    return out


def parse_unit(text: str) -> Unit:
    """Parse a unit string.

    Parameters
    ----------
    text : str
        For example ``"kip*s^2/in"``, ``"in^3/(ksi*s)"``, ``"L/min"``, ``"1"``.

    Returns
    -------
    Unit
        Scale to SI and dimension exponents.

    Raises
    ------
    UnitError
        If a symbol is unknown or the expression is malformed.
    """
    if not isinstance(text, str) or not text.strip():
        raise UnitError(f"unit must be a non-empty string, got {_short(text)}")
    if len(text) > MAX_UNIT_LENGTH:
        raise UnitError(
            f"unit {_short(text)} is {len(text)} characters long (at most {MAX_UNIT_LENGTH})"
        )
    toks = _tokens(text)
    pos = 0
    depth = 0

    def checked(u: Unit) -> Unit:
        if not _SCALE_RANGE[0] <= u.scale <= _SCALE_RANGE[1]:
            raise UnitError(f"unit {text!r} is out of range (scale beyond 1e±60)")
        return u

    def factor() -> Unit:
        nonlocal pos, depth
        if pos >= len(toks):
            raise UnitError(f"unit {text!r} ends early")
        tok = toks[pos]
        pos += 1
        if tok == "(":
            depth += 1
            if depth > MAX_PARENTHESES:
                raise UnitError(f"unit {text!r} nests parentheses deeper than {MAX_PARENTHESES}")
            u = expr()
            if pos >= len(toks) or toks[pos] != ")":
                raise UnitError(f"unit {text!r} has an unclosed parenthesis")
            pos += 1
            depth -= 1
        elif tok in _SYMBOLS:
            u = _SYMBOLS[tok]
        else:
            raise UnitError(f"unknown unit symbol {tok!r} in {text!r}")
        if pos < len(toks) and toks[pos].startswith("^"):
            digits = toks[pos][1:]
            if len(digits.lstrip("+-")) > 2 or abs(int(digits)) > MAX_EXPONENT:
                raise UnitError(
                    f"unit {text!r}: exponent ^{digits} is out of range (at most ±{MAX_EXPONENT})"
                )
            u = checked(u ** int(digits))
            pos += 1
        return u

    def expr() -> Unit:
        nonlocal pos
        u = factor()
        while pos < len(toks) and toks[pos] in "*/":
            op = toks[pos]
            pos += 1
            u = checked(u * factor() if op == "*" else u / factor())
        return u

    u = expr()
    if pos != len(toks):
        raise UnitError(f"unit {text!r} has trailing {''.join(toks[pos:])!r}")
    return u


def _short(value, n: int = 40) -> str:
    """``repr(value)`` cut to ``n`` characters (a message stays one readable line)."""
    r = repr(value)
    return r if len(r) <= n else r[: n - 1] + "…"


def dimension_name(dim: tuple) -> str:
    """Name a dimension vector, or spell it out if it has no name."""
    for name, d in DIMENSIONS.items():
        if tuple(d) == tuple(dim):
            return name
    parts = [f"{b}^{e}" for b, e in zip(("m", "kg", "s", "V"), dim) if e]
    return "*".join(parts) or "dimensionless"


def to_si(value, unit: str, dimension: str):
    """Convert ``value`` given in ``unit`` to SI, checking it is a ``dimension``.

    Parameters
    ----------
    value : float or array_like
        The number(s) as written.
    unit : str
        Their unit.
    dimension : str
        A key of :data:`DIMENSIONS` the quantity must have.

    Returns
    -------
    float or numpy.ndarray
        The value in SI units.

    Raises
    ------
    UnitError
        If the unit cannot be parsed or does not fit ``dimension``.
    """
    u = parse_unit(unit)
    want = DIMENSIONS[dimension]
    if tuple(u.dim) != tuple(want):
        raise UnitError(f"unit {unit!r} is a {dimension_name(u.dim)}, expected a {dimension}")
    try:
        if isinstance(value, (int, float)):
            return float(value) * u.scale
        return np.asarray(value, dtype=float) * u.scale
    except OverflowError:
        raise UnitError(f"value {_short(value)} is beyond the range of a float") from None


def split_quantity(text: str) -> tuple[float, str] | None:
    """Split a quantity written as text (``"7Hz"``, ``"1 V/in"``, ``"0.3 g"``, ``"5"``) into
    its number and its unit text (``""`` when none); None if it does not start with a number.
    """
    m = _QUANTITY_TEXT.match(text)
    if not m:
        return None
    return float(m.group(1)), m.group(2)
