"""Safety: the run state machine, per-cycle limit checks, the ramp to rest, pre-flight.

States::

    DISARMED ──arm──► ARMED ──start──► RUNNING ──end of profile──► COMPLETE
        ▲                │                │
        │                └─────abort──────┤──abort/trip──► ABORTING / TRIPPED ──at rest──► (disarm)
        └────────────────────────────────────────────────────────────────────────┘

Nothing moves unless ARMED or RUNNING. An abort (operator) or a trip (a limit) switches the
reference to :class:`RestRamp`: the reference keeps its position and velocity at that
instant and decelerates with a raised-cosine velocity profile to a stop — never a step —
then holds; the controller then disarms the device. Limits are declarations
(:class:`Limits`) checked once per cycle by :class:`LimitMonitor`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from stsi_hil.errors import StsiError

__all__ = ["State", "Limits", "Trip", "LimitMonitor", "RestRamp", "PreflightError", "preflight"]


#: m/s² the stroke check assumes the table can brake with when no acceleration limit is
#: declared (about 1 g; an assumption, not a table property)
BRAKE_ACCELERATION = 10.0


class State(enum.IntEnum):
    """Run states (the integer goes into the run log's ``state`` channel)."""

    DISARMED = 0
    ARMED = 1
    RUNNING = 2
    COMPLETE = 3
    ABORTING = 4
    TRIPPED = 5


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
class Trip:
    """Why a run tripped: which limit, when, what value."""

    limit: str
    time: float
    value: float
    bound: float
    detail: str = ""

    def __str__(self) -> str:
        if self.detail:
            return f"{self.limit} tripped at t = {self.time:.3f} s: {self.detail}"
        return f"{self.limit} limit tripped at t = {self.time:.3f} s: {self.value:.4g} beyond {self.bound:.4g}"


class LimitMonitor:
    """Checks one cycle of feedback against :class:`Limits`.

    Velocity is the measured one when the device reports it, otherwise a backward
    difference of displacement (one period).
    """

    __slots__ = ("lim", "T", "_x_prev", "_sat_since", "_missing", "margins", "brake_acceleration")

    def __init__(self, limits: Limits, period: float):
        self.lim = limits
        self.T = period
        # deceleration the stroke check assumes for braking: the acceleration limit, or
        # BRAKE_ACCELERATION where the table declares none
        self.brake_acceleration = (
            limits.acceleration if math.isfinite(limits.acceleration) else BRAKE_ACCELERATION
        )
        self._x_prev = None
        self._sat_since = None
        self._missing = 0
        # fraction of each limit used so far (the console shows these)
        self.margins = {"stroke": 0.0, "velocity": 0.0, "acceleration": 0.0, "following_error": 0.0}

    def feedback_missing(self, t: float) -> Trip | None:
        """Count one cycle without fresh feedback; a trip after the configured run."""
        self._missing += 1
        if self._missing >= self.lim.feedback_timeout_cycles:
            return Trip("feedback_timeout", t, self._missing, self.lim.feedback_timeout_cycles)
        return None

    def feedback_ok(self) -> None:
        """Fresh feedback arrived: the run of missing cycles ends."""
        self._missing = 0

    def check(
        self, t: float, r: float, x: float, a: float, saturated: bool, v: float | None = None
    ) -> Trip | None:
        """Check one cycle; returns the first limit exceeded, or None."""
        lim = self.lim
        if v is None:
            v = 0.0 if self._x_prev is None else (x - self._x_prev) / self.T
        self._x_prev = x
        m = self.margins
        # moving outward, the table needs v²/(2a) to stop: trip before the end, not at it
        brake = v * v / (2 * self.brake_acceleration) if x * v > 0 else 0.0
        for name, val, bound in (
            ("stroke", abs(x) + brake, lim.stroke),
            ("velocity", abs(v), lim.velocity),
            ("acceleration", abs(a), lim.acceleration),
            ("following_error", abs(r - x), lim.following_error),
        ):
            frac = val / bound
            if frac > m[name]:
                m[name] = frac
            if val > bound:
                return Trip(name, t, val, bound)
        if saturated:
            if self._sat_since is None:
                self._sat_since = t
            elif t - self._sat_since > lim.saturation_time:
                return Trip("valve_saturation", t, t - self._sat_since, lim.saturation_time)
        else:
            self._sat_since = None
        return None


class RestRamp:
    """Reference from (x0, v0) to rest: raised-cosine velocity decay over ``duration``.

    r(τ) = x0 + v0/2·(τ + D/π·sin(πτ/D)) for 0 ≤ τ ≤ D, then x0 + v0·D/2. Continuous in
    position and velocity at τ = 0 and τ = D; peak deceleration π·|v0|/(2D), kept within half
    the acceleration limit. Moving outward, D is shortened so the stop (x0 + v0·D/2) stays
    within 90 % of the stroke: staying inside the stroke wins over a gentle deceleration.
    """

    def __init__(
        self,
        x0: float,
        v0: float,
        *,
        max_acceleration: float = math.inf,
        min_duration: float = 0.2,
        stroke: float = math.inf,
    ):
        self.x0, self.v0 = float(x0), float(v0)
        need = (
            math.pi * abs(v0) / (2 * max_acceleration) if math.isfinite(max_acceleration) else 0.0
        )
        D = max(min_duration, 2 * need)  # half the limit, for margin
        if math.isfinite(stroke) and self.v0 * self.x0 >= 0 and abs(self.v0) > 0:
            room = max(0.9 * stroke - abs(self.x0), 0.0)
            D = min(D, max(2 * room / abs(self.v0), 0.02))
        self.duration = D

    def __call__(self, tau: float) -> float:
        D = self.duration
        if tau >= D:
            return self.x0 + self.v0 * D / 2
        return self.x0 + 0.5 * self.v0 * (tau + D / math.pi * math.sin(math.pi * tau / D))

    def velocity(self, tau: float) -> float:
        """dr/dτ (m/s): v0·(1 + cos(πτ/D))/2, zero after D."""
        D = self.duration
        return 0.0 if tau >= D else 0.5 * self.v0 * (1 + math.cos(math.pi * tau / D))

    def acceleration(self, tau: float) -> float:
        """d²r/dτ² (m/s²): −v0·π/(2D)·sin(πτ/D), zero after D."""
        D = self.duration
        return 0.0 if tau >= D else -0.5 * self.v0 * math.pi / D * math.sin(math.pi * tau / D)

    def at_rest(self, tau: float) -> bool:
        return tau >= self.duration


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
