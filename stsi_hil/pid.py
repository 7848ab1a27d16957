"""Discrete PID displacement controller with anti-windup and feedforward.

At sample k (period T) with reference r, measured table displacement y::

    e[k]  = r[k] − y[k]
    P[k]  = Gp·e[k]
    I[k]  = I[k−1] + Ki·T·e[k]                     (held while the valve saturates in e's direction)
    D[k]  = a·D[k−1] − Kd·(1 − a)/T·(y[k] − y[k−1]),  a = Tf/(Tf + T)   (on the measurement,
                                                   first-order filter Tf, backward Euler)
    FF[k] = Kvf·ṙ[k] + Kaf·r̈[k]                    (reference velocity/acceleration feedforward)
    v[k]  = CF·(P + I + D + FF)                    (volts)
    u[k]  = clip(v[k]/V_full, ±u_max)              (valve command, fraction of full opening)

Gains are in the thesis' sense: Gp dimensionless, Ki in 1/s, Kd in s, Kvf in s, Kaf in s²,
all scaled by the conversion factor CF (V/m). With Ki = Kd = Kvf = Kaf = 0 this is the
thesis' P loop, v = CF·Gp·e.

Anti-windup is by conditional integration (clamping): the integrator does not accumulate
while the unclipped command is beyond the limit and the error would drive it further.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PIDGains", "PID"]


@dataclass(frozen=True)
class PIDGains:
    """Controller gains (see module docstring for units)."""

    Gp: float
    CF: float
    Ki: float = 0.0
    Kd: float = 0.0
    Tf: float = 0.0
    Kvf: float = 0.0
    Kaf: float = 0.0


class PID:
    """One displacement loop; call :meth:`update` once per control period.

    Parameters
    ----------
    gains : PIDGains
    period : float
        Control period T (s).
    volts_per_full_opening : float
        Controller output (V) that opens the valve fully.
    u_max : float
        Valve command limit (fraction of full opening).
    """

    __slots__ = (
        "_g",
        "_T",
        "v_full",
        "u_max",
        "_i",
        "_d",
        "_y_prev",
        "_a",
        "_kd_coef",
        "saturated",
        "_cf",
        "_gp",
        "_ki_t",
        "_kvf",
        "_kaf",
    )

    def __init__(
        self, gains: PIDGains, *, period: float, volts_per_full_opening: float, u_max: float = 1.0
    ):
        if period <= 0 or volts_per_full_opening <= 0 or u_max <= 0:
            raise ValueError("period, volts_per_full_opening and u_max must be positive")
        self._g = gains
        self._T = float(period)
        self.v_full = float(volts_per_full_opening)
        self.u_max = float(u_max)
        tf = max(gains.Tf, 0.0)
        self._a = tf / (tf + self.T)
        self._kd_coef = gains.Kd / (tf + self.T)
        # the gains as the step uses them (Ki·T as its product Ki·T·e groups them)
        self._cf, self._gp, self._kvf, self._kaf = gains.CF, gains.Gp, gains.Kvf, gains.Kaf
        self._ki_t = gains.Ki * self.T
        self.reset()

    # read-only: the step uses them through the values derived from them above
    @property
    def g(self) -> PIDGains:
        """The gains."""
        return self._g

    @property
    def T(self) -> float:
        """Control period (s)."""
        return self._T

    def reset(self, y: float | None = None) -> None:
        """Clear the integrator and the derivative filter (``y``: current measurement)."""
        self._i = 0.0
        self._d = 0.0
        self._y_prev = y
        self.saturated = False

    @property
    def integral(self) -> float:
        """Integrator state (in units of displacement error × gain, before CF)."""
        return self._i

    def update(self, r: float, y: float, r_dot: float = 0.0, r_ddot: float = 0.0) -> float:
        """One control step; returns the valve command u (fraction of full opening)."""
        e = r - y
        y_prev = self._y_prev
        if y_prev is None:
            y_prev = y
        d = self._d = self._a * self._d - self._kd_coef * (y - y_prev)
        self._y_prev = y
        i = self._i
        i_next = i + self._ki_t * e
        cf, gp, ff = self._cf, self._gp, self._kvf * r_dot
        kaf_r = self._kaf * r_ddot
        v = cf * (gp * e + i_next + d + ff + kaf_r)
        u = v / self.v_full
        u_max = self.u_max
        if u > u_max or u < -u_max:
            self.saturated = True
            if (u > 0) == (e > 0):
                # clamp: keep the integrator where it was, recompute with it
                v = cf * (gp * e + i + d + ff + kaf_r)
                u = v / self.v_full
            else:
                self._i = i_next
            return max(-u_max, min(u_max, u))
        self.saturated = False
        self._i = i_next
        return u
