"""Safety: the run states, the limits, pre-flight, and the limit monitor.

States (the run log's ``state`` channel)::

    DISARMED ─arm─► ARMED ─start─► RUNNING ─end─► COMPLETE ─┐
                     ▲  │            │  ▲                     │
          RETURNING ◄┘  │     hold ──┤  └── resume            ├─ at rest ─► (disarm)
                        │          HOLDING                    │
                        └─ abort ────┴─ abort ─► ABORTING ────┤
                                     └─ limit ─► TRIPPED ─────┤
                                     └─ e-stop ► ESTOPPED ────┘

Nothing moves unless armed. A stop never extrapolates the motion of the moment: a program
stop, an abort and a limit trip taper the program's amplitude to the test's mean through
its own time history (:mod:`stsi_hil.run.program`), except the stroke trip, which brakes
the table to rest inside the stroke (:class:`stsi_hil.run.program.Brake`); a lost or implausible feedback closes
the valve; an e-stop e-stops the device. The interlocks are declarations
(:mod:`stsi_hil.run.interlocks`) built from :class:`Limits`; :class:`LimitMonitor` checks
one cycle against them. :func:`preflight` refuses a demand beyond the limits before
anything is armed; :func:`level_ceiling` is the highest level a test may be stepped to.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from stsi_hil.errors import ProfileError, StsiError
from stsi_hil.run.interlocks import BRAKE_ACCELERATION, InterlockBank, Tier, default_checks

__all__ = [
    "State",
    "Limits",
    "ReturnLimits",
    "Trip",
    "LimitMonitor",
    "PreflightError",
    "preflight",
    "level_ceiling",
    "BRAKE_ACCELERATION",
]

#: a return to zero when the table profile declares no speed (m/s) or acceleration (m/s²)
RETURN_VELOCITY = 0.010
RETURN_ACCELERATION = 0.100


class State(enum.IntEnum):
    """Run states (the integer goes into the run log's ``state`` channel)."""

    DISARMED = 0
    ARMED = 1  #: holding position before the start or after the run
    RUNNING = 2  #: the program runs (its index advances at its level)
    COMPLETE = 3  #: the program has played to its end
    ABORTING = 4  #: an operator abort: tapering to the test's mean
    TRIPPED = 5  #: a limit or an interlock acted
    HOLDING = 6  #: held: settling to, or resting at, the program's running mean
    RETURNING = 7  #: moving to zero or to a named position
    ESTOPPED = 8  #: emergency stop: valve closed, device e-stopped


class PreflightError(StsiError, ValueError):
    """A profile's demand exceeds a table limit; the message names limit, time and value."""


@dataclass(frozen=True)
class Limits:
    """Per-cycle limits (SI). ``inf`` disables one.

    Attributes
    ----------
    stroke : float
        |table displacement| limit (m).
    velocity : float
        |table velocity| limit (m/s); default rated flow / piston area.
    acceleration : float
        |table acceleration| limit (m/s²).
    following_error : float
        |reference − displacement| limit (m).
    saturation_time : float
        Longest continuous valve saturation (s).
    feedback_timeout_cycles : int
        Missing feedback frames in a row before a trip.
    """

    stroke: float = math.inf
    velocity: float = math.inf
    acceleration: float = math.inf
    following_error: float = math.inf
    saturation_time: float = 0.5
    feedback_timeout_cycles: int = 5

    @classmethod
    def for_table(cls, p, **tighter) -> Limits:
        """Limits of a table's profile: stroke, rated flow / A, acceleration; following error
        default 20 % of the stroke. ``tighter`` values (a test profile's ``[limits]``) can
        only tighten them: the smaller of the two wins."""
        lim = p.limits
        stroke = lim.get("stroke", math.inf)
        vel = lim.get("max_velocity") or (
            lim["rated_flow"] / p.A if lim.get("rated_flow") else math.inf
        )
        acc = lim.get("max_acceleration", math.inf)
        fe = 0.2 * stroke if math.isfinite(stroke) else math.inf
        d = dict(
            stroke=stroke,
            velocity=vel,
            acceleration=acc,
            following_error=fe,
            saturation_time=0.5,
            feedback_timeout_cycles=5,
        )
        for k, v in tighter.items():
            d[k] = min(d[k], v)
        return cls(**d)


@dataclass(frozen=True)
class ReturnLimits:
    """Speed and acceleration of a return to zero or to a named position: the table
    profile's ``[limits] return_velocity`` and ``return_acceleration``, else 10 mm/s and
    100 mm/s² (never above the table's own limits)."""

    velocity: float = RETURN_VELOCITY
    acceleration: float = RETURN_ACCELERATION

    @classmethod
    def for_table(cls, p, limits: Limits) -> ReturnLimits:
        """Raises ProfileError when a declared value exceeds the table's limit."""
        lim = p.limits
        v = float(lim.get("return_velocity", min(RETURN_VELOCITY, limits.velocity)))
        a = float(lim.get("return_acceleration", min(RETURN_ACCELERATION, limits.acceleration)))
        for key, val, bound, unit in (
            ("return_velocity", v, limits.velocity, "m/s"),
            ("return_acceleration", a, limits.acceleration, "m/s^2"),
        ):
            if not val > 0:
                raise ProfileError(f"table {p.table_name!r}: [limits] {key} must be positive")
            if val > bound:
                raise ProfileError(
                    f"table {p.table_name!r}: [limits] {key} {val:.4g} {unit} exceeds the "
                    f"table's limit of {bound:.4g} {unit}"
                )
        return cls(velocity=v, acceleration=a)


@dataclass(frozen=True)
class Trip:
    """Why a run tripped: which check, when, what value; ``detail`` is the message for
    people (:mod:`stsi_hil.run.messages`) when the engine wrote one."""

    limit: str
    time: float
    value: float
    bound: float
    detail: str = ""

    def __str__(self) -> str:
        if self.detail:
            return self.detail
        return f"{self.limit} limit tripped at t = {self.time:.3f} s: {self.value:.4g} beyond {self.bound:.4g}"


class LimitMonitor:
    """Checks one cycle against :class:`Limits`: the declared checks of
    :func:`~stsi_hil.run.interlocks.default_checks` on an
    :class:`~stsi_hil.run.interlocks.InterlockBank` without a device.

    Velocity is the measured one when given, otherwise a backward difference of
    displacement (one period).
    """

    __slots__ = ("lim", "T", "bank", "brake_acceleration")

    def __init__(self, limits: Limits, period: float):
        self.lim = limits
        self.T = period
        # deceleration the stroke check assumes for braking: the acceleration limit, or
        # BRAKE_ACCELERATION where the table declares none
        self.brake_acceleration = (
            limits.acceleration if math.isfinite(limits.acceleration) else BRAKE_ACCELERATION
        )
        self.bank = InterlockBank(
            default_checks(limits, period=period),
            period,
            brake_acceleration=self.brake_acceleration,
        )

    @property
    def margins(self) -> dict[str, float]:
        """Peak fraction of each limit used so far."""
        return self.bank.margins()

    def feedback_missing(self, t: float) -> Trip | None:
        """Count one cycle without fresh feedback; a trip after the configured run."""
        self.bank.missing += 1
        n = self.bank.missing
        if n >= self.lim.feedback_timeout_cycles:
            return Trip("feedback_timeout", t, n, self.lim.feedback_timeout_cycles)
        return None

    def feedback_ok(self) -> None:
        """Fresh feedback arrived: the run of missing cycles ends."""
        self.bank.missing = 0

    def check(
        self, t: float, r: float, x: float, a: float, saturated: bool, v: float | None = None
    ) -> Trip | None:
        """Check one cycle; returns the first limit exceeded, or None."""
        bank = self.bank
        missing = bank.missing
        bank.missing = 0  # counted by feedback_missing, not judged here
        bank.measure(r, x, a, saturated, True, v=v)
        bank.missing = missing
        i = bank.evaluate()
        if i < 0:
            return None
        c = bank.checks[i]
        return Trip(c.name, t, bank.signal(c.signal), c.bound) if c.tier >= Tier.TAPER else None


def preflight(reference: np.ndarray, fs: float, limits: Limits, *, where: str = "profile") -> dict:
    """Refuse a reference whose demand exceeds stroke, velocity (flow) or acceleration.

    Parameters
    ----------
    reference : array
        Demanded table displacement (m) at ``fs``.
    limits : Limits

    Returns
    -------
    dict
        Peak demands (m, m/s, m/s²) and the fraction of each limit they use.

    Raises
    ------
    PreflightError
        Naming the limit, the time and the value.
    """
    r = np.asarray(reference, dtype=float)
    if r.size < 3 or not np.all(np.isfinite(r)):
        raise PreflightError(f"{where}: reference is empty or not finite")
    start_tol = max(1e-4, 0.01 * limits.stroke) if math.isfinite(limits.stroke) else 1e-4
    if abs(r[0]) > start_tol:
        raise PreflightError(
            f"{where}: reference starts at {r[0]:.4g} m, not at rest (0): a jump of that size at the "
            f"first cycle; ramp it in"
        )
    v = np.gradient(r, 1.0 / fs)
    a = np.gradient(v, 1.0 / fs)
    out = {}
    for name, sig, bound, unit in (
        ("stroke", r, limits.stroke, "m"),
        ("velocity", v, limits.velocity, "m/s"),
        ("acceleration", a, limits.acceleration, "m/s^2"),
    ):
        i = int(np.argmax(np.abs(sig)))
        peak = float(abs(sig[i]))
        out[f"peak_{name}"] = peak
        out[f"{name}_used"] = peak / bound if math.isfinite(bound) else 0.0
        if peak > bound:
            raise PreflightError(
                f"{where}: demand exceeds the {name} limit at t = {i / fs:.3f} s: "
                f"{peak:.4g} {unit} > {bound:.4g} {unit}"
            )
    return out


def level_ceiling(reference, fs: float, limits: Limits, *, x0: float = 0.0) -> float:
    """The highest level (1 = 100 %) at which ``reference``, scaled about its mean and run
    about ``x0``, stays within stroke, velocity and acceleration (inf when none binds)."""
    r = np.asarray(reference, dtype=float)
    m = float(r.mean())
    v = np.gradient(r, 1.0 / fs)
    a = np.gradient(v, 1.0 / fs)
    out = math.inf
    for peak, bound in (
        (float(np.max(np.abs(v))), limits.velocity),
        (float(np.max(np.abs(a))), limits.acceleration),
    ):
        if peak > 0 and math.isfinite(bound):
            out = min(out, bound / peak)
    spread = float(np.max(np.abs(r - m)))
    if spread > 0 and math.isfinite(limits.stroke):
        out = min(out, max(limits.stroke - abs(x0 + m), 0.0) / spread)
    return out
