"""Flag value types the commands share: a bad value is refused while the command line is
parsed, in one line naming the flag, with exit status 2, before any profile is loaded, any
device opened or any file written.

Each function here is an argparse ``type=``: it takes the text given and returns the value
or raises :class:`argparse.ArgumentTypeError` (argparse then prints ``stsi CMD: error:
argument --flag: <message>``). Numbers must be finite: ``nan`` and ``inf`` are refused by
every numeric type.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

from stsi_physics.errors import UnitError
from stsi_physics.schema import path_problem
from stsi_physics.units import split_quantity, to_si

__all__ = [
    "number",
    "positive_number",
    "nonnegative_number",
    "integer",
    "positive_integer",
    "nonnegative_integer",
    "output_file",
    "output_folder",
    "reference",
    "input_file",
    "quantity",
    "frequency",
    "duration",
    "alias",
    "is_alias",
    "NOTICES",
]

#: the largest integer a flag takes (a seed, a count): numpy and the wire protocol hold
#: 64-bit integers
_INT_MAX = 2**63 - 1
#: digits read from an integer flag at most (Python refuses past 4,300 and slows before)
_INT_DIGITS = 25


def _named(fn: Callable, name: str) -> Callable:
    fn.__name__ = name  # argparse names the type in its fallback message
    return fn


def _float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def number(
    minimum: float | None = None,
    maximum: float | None = None,
    *,
    above: float | None = None,
    below: float | None = None,
) -> Callable[[str], float]:
    """A finite float in a range: ``minimum <= x <= maximum``, ``above < x < below``."""

    def parse(text: str) -> float:
        v = _float(text)
        if (
            (minimum is not None and v < minimum)
            or (maximum is not None and v > maximum)
            or (above is not None and v <= above)
            or (below is not None and v >= below)
        ):
            lo = (
                f">= {minimum:g}"
                if minimum is not None
                else (f"> {above:g}" if above is not None else "")
            )
            hi = (
                f"<= {maximum:g}"
                if maximum is not None
                else (f"< {below:g}" if below is not None else "")
            )
            raise argparse.ArgumentTypeError(
                f"must be a number {' and '.join(s for s in (lo, hi) if s)}, got {text!r}"
            )
        return v

    return _named(parse, "number")


def positive_number(maximum: float | None = None) -> Callable[[str], float]:
    """A finite float above 0 (and at most ``maximum``)."""
    return number(above=0.0, maximum=maximum)


def nonnegative_number(maximum: float | None = None) -> Callable[[str], float]:
    """A finite float of 0 or more (and at most ``maximum``)."""
    return number(minimum=0.0, maximum=maximum)


def integer(minimum: int | None = None, maximum: int | None = None) -> Callable[[str], int]:
    """A whole number in ``[minimum, maximum]`` (at most 64-bit)."""

    def parse(text: str) -> int:
        t = text.strip()
        if len(t.lstrip("+-")) > _INT_DIGITS:
            raise argparse.ArgumentTypeError(f"{text[:30]!r}…: too many digits for a count")
        try:
            v = int(t)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        lo = -_INT_MAX - 1 if minimum is None else minimum
        hi = _INT_MAX if maximum is None else maximum
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be a whole number {lo}..{hi}, got {text!r}")
        return v

    return _named(parse, "integer")


def positive_integer(maximum: int | None = None) -> Callable[[str], int]:
    """A whole number of 1 or more."""
    return integer(1, maximum)


def nonnegative_integer(maximum: int | None = None) -> Callable[[str], int]:
    """A whole number of 0 or more (a seed)."""
    return integer(0, maximum)


def reference(text: str) -> str:
    """A profile, record or file named by the user: a shipped name, a path or a spec (no
    NUL, no part longer than a file name can be)."""
    problem = path_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(f"{text[:40]!r}: {problem}")
    return text


def input_file(text: str) -> Path:
    """A file to read (checked as :func:`reference`; whether it exists is the reader's
    to say, in its own words)."""
    return Path(reference(text))


def _writable_place(p: Path) -> None:
    """The nearest existing ancestor of ``p`` must be a folder (a file there can never hold
    ``p``: the write would fail after the run)."""
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{p}: {parent} is a file, not a folder")
            return


def output_file(*suffixes: str) -> Callable[[str], Path]:
    """A path to write a file to: not a folder, under a folder (or a path that can become
    one), ending in one of ``suffixes`` when given (case-insensitive)."""

    def parse(text: str) -> Path:
        if not text or "\x00" in text:
            raise argparse.ArgumentTypeError(f"{text!r} is not a file name")
        p = Path(text)
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{p}: is a folder, expected a file name")
        if suffixes and p.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"{p}: unknown extension (use {', '.join(suffixes)})")
        _writable_place(p)
        return p

    return _named(parse, "file name")


def output_folder(text: str) -> Path:
    """A folder to write into: an existing folder or a path that can become one."""
    if not text or "\x00" in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not a folder name")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"{p}: exists and is not a folder")
    _writable_place(p)
    return p


# -- quantities with units ---------------------------------------------------------------


def quantity(
    dimension: str,
    unit: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    above: float | None = None,
    below: float | None = None,
) -> Callable[[str], float]:
    """A physical quantity read through the one quantity parser (:mod:`stsi_physics.units`):
    ``0.5Hz``, ``30 s``, ``1kHz``, ``2mm``; a bare number is in ``unit``, the flag's
    documented unit. The value is returned in ``unit`` (what the command computes with)
    and checked against the bounds, which are in ``unit`` too.

    The parser carries ``dimension`` and ``unit`` as attributes: the CLI's own tests walk
    every option and check that each flag whose help names a unit takes it.
    """
    scale = to_si(1.0, unit, dimension)
    check = number(minimum, maximum, above=above, below=below)

    def parse(text: str) -> float:
        q = split_quantity(text)
        if q is None:
            raise argparse.ArgumentTypeError(
                f"{text[:40]!r} is not a number (in {unit}) or a number with a unit"
            )
        value, given = q
        if given:
            try:
                # 12 digits: 1ms read in us is 1000, not 1000.0000000000001
                value = float(f"{to_si(value, given, dimension) / scale:.12g}")
            except UnitError as err:
                raise argparse.ArgumentTypeError(f"{text[:40]!r}: {err}") from None
        try:
            return check(repr(value))
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"{text[:40]!r} is {value:g} {unit}: must be a number "
                + " and ".join(_bounds(minimum, maximum, above, below))
                + f" {unit}"
            ) from None

    parse.dimension = dimension  # type: ignore[attr-defined]
    parse.unit = unit  # type: ignore[attr-defined]
    return _named(parse, f"quantity in {unit}")


def _bounds(minimum, maximum, above, below) -> list[str]:
    out = []
    if minimum is not None:
        out.append(f">= {minimum:g}")
    if above is not None:
        out.append(f"> {above:g}")
    if maximum is not None:
        out.append(f"<= {maximum:g}")
    if below is not None:
        out.append(f"< {below:g}")
    return out


def frequency(**bounds) -> Callable[[str], float]:
    """A frequency in Hz (``0.5Hz``, ``1kHz`` or a bare number of Hz)."""
    return quantity("frequency", "Hz", **bounds)


def duration(unit: str = "s", **bounds) -> Callable[[str], float]:
    """A time span, returned in ``unit`` (``30s``, ``500ms``, ``2min`` or a bare number)."""
    return quantity("time", unit, **bounds)


# -- deprecated spellings ----------------------------------------------------------------

#: deprecation notices of the command line being run: collected while it is parsed (one
#: per old spelling used) and printed by :func:`stsi_hil.cli.main` once the command ends
#: (folded into the error line if it fails, so that an error stays one line)
NOTICES: list[str] = []


class _Alias(argparse.Action):
    """An old spelling of an option: hidden from ``--help``; does what the new spelling
    does and leaves one notice in :data:`NOTICES`."""

    def __init__(self, option_strings, dest, *, target: argparse.Action, **kwargs):
        self.target = target
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        new = self.target.option_strings[-1]
        note = f"{option_string} is an old spelling of {new}: use {new}"
        if note not in NOTICES:
            NOTICES.append(note)
        self.target(parser, namespace, values, new)


def alias(parser, action: argparse.Action, *old: str) -> argparse.Action:
    """Keep ``old`` spellings of ``action``'s option working (hidden, with a notice).

    A required option stays required, either spelling given: argparse would ask for the
    new spelling even when the old one was given, so :func:`missing_required` checks it
    once the command line is parsed.
    """
    if action.required:
        action.required = False
        needed = parser.get_default("required_options") or []
        parser.set_defaults(required_options=[*needed, (action.dest, action.option_strings[-1])])
    parser.add_argument(
        *old,
        action=_Alias,
        target=action,
        dest=action.dest,
        nargs=action.nargs,
        const=action.const,
        type=action.type,
        choices=action.choices,
        metavar=action.metavar,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )
    return action


def is_alias(action: argparse.Action) -> bool:
    """Whether ``action`` is an old spelling kept by :func:`alias`."""
    return isinstance(action, _Alias)


def missing_required(args: argparse.Namespace) -> str | None:
    """The first required option (one with old spellings, :func:`alias`) not given."""
    for dest, flag in getattr(args, "required_options", None) or ():
        if getattr(args, dest, None) is None:
            return flag
    return None
