"""What the loop is asked to follow: the test's program with its amplitude under control, a
held position, and a move at bounded velocity and acceleration.

:class:`Program` plays the test's reference p[k] about the position the table stood at
(x0) with an amplitude gain g and a centre m::

    r = x0 + m·(1 − g) + g·p[k]

At full level g = level and m is the test's mean, so r = x0 + p[k] at 100 %. Every change
of g and m — a stop (g → 0, m → the test's mean), a hold (g → 0, m → the running mean),
a resume (g → level, m → the test's mean), a level step (g → the new level) — is a fade
over a window D with the raised cosine w(τ) = (1 + cos(πτ/D))/2, from the values of the
moment it starts::

    g(τ) = g1 + w(τ)·(g0 − g1),   m(τ) = m1 + w(τ)·(m0 − m1)

so the reference is continuous in position and velocity (no step of the valve command),
and the program goes on through its own time history while it fades: a random or
earthquake test fades *through its own motion*, never along a line extrapolated from the
moment of the stop. During a fade |r − x0 − m| ≤ max|p − m| at every instant: a stop
stays inside the test's own envelope. A hold freezes the program index once the fade has
ended; a resume continues from there.

Past the end of the test the program is extended — periodically for a periodic test
(``period_samples``), otherwise by point reflection about the last sample, which keeps
position and velocity continuous — so that a stop near the end, or a test that ends
moving (a multisine stops mid-period), still fades through motion of its own kind.

:meth:`Program.brake` is the stroke stop (:class:`Brake`): when the table's position plus
its distance to stop would pass the stroke, a taper of the amplitude would let the table
finish the swing it is in (the program's own deceleration, and the loop's gain near the
oil column, carry it beyond); the brake instead replaces the program by a trajectory that
stops the table within the distance the stroke check predicted.

:class:`Move` is the return to zero or to a named position: the speed rises and falls with
a sin² acceleration within the table's return velocity and acceleration (and over at least
:data:`MOVE_RAMP`, so as not to ring the table), and it can be halted the same way at any
time. :class:`Hold` is a constant reference.

Each generator's :meth:`step` advances one loop period and returns r (m); it leaves the
reference's velocity and acceleration (the PID's feed-forward) in ``rd`` and ``rdd``. The
state is plain floats; the arrays are built once.
"""

from __future__ import annotations

import array
import math

import numpy as np

__all__ = ["Program", "Move", "Hold", "Brake", "MOVE_RAMP"]

_PI = math.pi


class Hold:
    """A constant reference (m)."""

    __slots__ = ("r", "rd", "rdd")

    def __init__(self, r: float):
        self.r = float(r)
        self.rd = 0.0
        self.rdd = 0.0

    def step(self) -> float:
        return self.r


class Program:
    """The test's reference under amplitude control (module docstring).

    Parameters
    ----------
    reference : array
        The test's reference p (m) at ``fs``, starting at rest.
    fs : float
        Loop rate (Hz).
    x0 : float
        Where the table stands when the program starts (m).
    level : float
        Initial level (1 = 100 %).
    extension : int
        Samples of extension past the end (at least the longest fade).
    period_samples : int, optional
        Period of a periodic reference (extended periodically).
    running_mean_samples : int
        Length of the running mean a hold settles to.

    Attributes
    ----------
    k : int
        Program index of the next sample.
    n : int
        Length of the test (samples).
    g, m : float
        Amplitude gain and centre (m, program frame).
    advancing : bool
        False while held (the index is frozen).
    """

    __slots__ = (
        "p",
        "pd",
        "pdd",
        "n",
        "k",
        "x0",
        "mean",
        "level",
        "g",
        "m",
        "gd",
        "md",
        "gdd",
        "mdd",
        "advancing",
        "rd",
        "rdd",
        "fs",
        "T",
        "_cs",
        "_run_len",
        "_g0",
        "_g1",
        "_m0",
        "_m1",
        "_i",
        "_len",
        "_inv_d",
        "_fading",
        "_freeze",
        "stopping",
        "_brake",
        "_last",
    )

    def __init__(
        self,
        reference,
        fs: float,
        *,
        x0: float = 0.0,
        level: float = 1.0,
        extension: int = 0,
        period_samples: int | None = None,
        running_mean_samples: int = 1,
    ):
        p = np.asarray(reference, dtype=float)
        n = p.size
        self.n = n
        self.fs = float(fs)
        self.T = 1.0 / self.fs
        ext = max(int(extension), 2)
        if period_samples and n % int(period_samples) == 0 and n >= int(period_samples):
            idx = n + np.arange(ext)
            tail = p[idx % int(period_samples)]
        else:  # point reflection about the last sample: position and velocity continue
            j = np.arange(1, ext + 1)
            tail = 2.0 * p[-1] - p[np.clip(n - 1 - j, 0, n - 1)]
        full = np.concatenate([p, tail])
        pd = np.gradient(full, self.T)
        # array.array: indexing gives plain floats (numpy scalars would make every
        # operation of the cycle several times slower), and a C loop can take the buffer
        self.p = array.array("d", full)
        self.pd = array.array("d", pd)
        self.pdd = array.array("d", np.gradient(pd, self.T))
        self._last = len(self.p) - 1  # the last index step() reads
        self.mean = float(p.mean())
        self._cs = np.concatenate([[0.0], np.cumsum(full)])
        self._run_len = max(1, int(running_mean_samples))
        self.x0 = float(x0)
        self.level = float(level)
        self.k = 0
        self.g = self.level
        self.m = self.mean
        self.gd = self.md = self.gdd = self.mdd = 0.0
        self.advancing = True
        self.stopping = False
        self._brake: Brake | None = None
        self.rd = 0.0
        self.rdd = 0.0
        self._fading = False
        self._freeze = False
        self._g0 = self._g1 = self.g
        self._m0 = self._m1 = self.m
        self._i = self._len = 0
        self._inv_d = 0.0

    # ------------------------------------------------------------------ per cycle
    def step(self) -> float:
        """The next reference sample (m); ``rd``, ``rdd`` its derivatives."""
        if self._brake is not None:
            b = self._brake
            r = b.step()
            self.rd, self.rdd = b.rd, b.rdd
            return r
        n = self.k
        k = n if n <= self._last else self._last
        if self.advancing:
            p, pd, pdd = self.p[k], self.pd[k], self.pdd[k]
            self.k = n + 1
        else:
            p, pd, pdd = self.p[k], 0.0, 0.0
        if self._fading:
            self._fade_step()
        g, m, gd, md = self.g, self.m, self.gd, self.md
        dev = p - m
        one_g = 1.0 - g
        self.rd = md * one_g + gd * dev + g * pd
        self.rdd = self.mdd * one_g - 2.0 * md * gd + self.gdd * dev + 2.0 * gd * pd + g * pdd
        if g == 1.0:  # the test as written: x0 + p exactly (no rounding through m)
            return self.x0 + p
        return self.x0 + m + g * dev

    def _fade_step(self) -> None:
        """Advance a fade one sample: g, m and their derivatives."""
        self._i += 1
        if self._i >= self._len:
            self._fading = False
            self.g, self.m = self._g1, self._m1
            self.gd = self.md = self.gdd = self.mdd = 0.0
            if self._freeze:
                self.advancing = False
        else:
            ph = _PI * self._i / self._len
            c = math.cos(ph)
            w = 0.5 * (1.0 + c)
            wd = -0.5 * _PI * math.sin(ph) * self._inv_d
            wdd = -0.5 * _PI * _PI * c * self._inv_d * self._inv_d
            dg, dm = self._g0 - self._g1, self._m0 - self._m1
            self.g = self._g1 + w * dg
            self.m = self._m1 + w * dm
            self.gd, self.gdd = wd * dg, wdd * dg
            self.md, self.mdd = wd * dm, wdd * dm

    # ------------------------------------------------------------------ requests
    def fade(self, gain: float, centre: float, window: float, *, freeze: bool = False) -> None:
        """Fade g to ``gain`` and m to ``centre`` (m, program frame) over ``window`` s from
        where they stand now; with ``freeze`` the program index stops at the end."""
        self._g0, self._g1 = self.g, float(gain)
        self._m0, self._m1 = self.m, float(centre)
        self._len = max(2, int(round(window * self.fs)))
        self._inv_d = 1.0 / (self._len * self.T)
        self._i = 0
        self._fading = True
        self._freeze = freeze

    def stop(self, window: float) -> None:
        """Taper to the test's mean over ``window`` s (a stop, an abort, a trip). A stop
        already under way is not slowed down; a brake is not undone."""
        if self._brake is not None:
            return
        if self.stopping and self._fading and (self._len - self._i) * self.T <= window:
            return
        self.stopping = True
        self.fade(0.0, self.mean, window, freeze=not self.advancing)

    def brake(self, brake: Brake) -> None:
        """Stop by ``brake`` instead of the program (the stroke stop): from now on the
        reference is the brake's; :attr:`stopped` once it has come to rest."""
        if self._brake is None:
            self.stopping = True
            self._fading = False
            self._brake = brake

    @property
    def braking(self) -> bool:
        """A brake has replaced the program."""
        return self._brake is not None

    def hold(self, window: float) -> None:
        """Settle to the running mean over ``window`` s, then freeze."""
        if self._brake is not None:
            return
        self.fade(0.0, self.running_mean(), window, freeze=True)

    def resume(self, window: float) -> None:
        """Continue from where the program froze, fading back in over ``window`` s."""
        if self._brake is not None:
            return
        self.advancing = True
        self.fade(self.level, self.mean, window)

    def set_level(self, level: float, window: float) -> None:
        """A new level (1 = 100 %), reached over ``window`` s (kept for the resume when
        held)."""
        self.level = float(level)
        if self.advancing and not self.stopping and self._brake is None:
            self.fade(self.level, self.m if not self._fading else self._m1, window)

    def running_mean(self) -> float:
        """Mean of the played reference over the last running-mean length (program
        frame)."""
        k = min(self.k, len(self.p))
        j = max(0, k - self._run_len)
        pm = (self._cs[k] - self._cs[j]) / (k - j) if k > j else float(self.p[0])
        return self.m * (1.0 - self.g) + self.g * pm

    # ------------------------------------------------------------------ status
    @property
    def fading(self) -> bool:
        return self._fading

    @property
    def held(self) -> bool:
        """True once a hold has settled (the program index is frozen)."""
        return not self.advancing

    @property
    def ended(self) -> bool:
        """The test has played to its end."""
        return self.k >= self.n

    @property
    def stopped(self) -> bool:
        """A stop has tapered to the test's mean (or a brake has come to rest)."""
        if self._brake is not None:
            return self._brake.done
        return self.stopping and not self._fading

    @property
    def centre(self) -> float:
        """Where the test's mean lies on the table (m)."""
        return self.x0 + self.mean

    def ends_moving(self, tolerance: float = 0.01) -> bool:
        """True if the test's last sample is not at rest: its velocity there is more than
        ``tolerance`` of its peak velocity (a stop must then follow its end)."""
        n = self.n
        peak = float(np.max(np.abs(np.asarray(self.pd)[:n]))) if n else 0.0
        return peak > 0 and abs(float(self.pd[n - 1])) > tolerance * peak


#: s a move takes at least to reach its speed (and to stop): a slower change of speed than
#: the limits alone would allow keeps a move from ringing the table–specimen resonance of a
#: few hertz (the table's own velocity then stays within about 1 % of the reference's)
MOVE_RAMP = 1.0


class Move:
    """A point-to-point move within velocity and acceleration limits.

    The speed rises and falls with a sin² acceleration (no jerk step) over at least
    :data:`MOVE_RAMP`, and cruises at the velocity limit in between; a short move only
    reaches the speed that covers it. :meth:`halt` stops it the same way from where it is.

    Parameters
    ----------
    start, target : float
        m.
    velocity, acceleration : float
        Limits (m/s, m/s²), positive.
    period : float
        Loop period (s).
    """

    __slots__ = ("r", "rd", "rdd", "target", "vmax", "amax", "T", "_t", "_plan", "done")

    def __init__(
        self, start: float, target: float, *, velocity: float, acceleration: float, period: float
    ):
        if not (velocity > 0 and acceleration > 0):
            raise ValueError("a move needs positive velocity and acceleration limits")
        self.r = float(start)
        self.rd = 0.0
        self.rdd = 0.0
        self.target = float(target)
        self.vmax = float(velocity)
        self.amax = float(acceleration)
        self.T = float(period)
        self._t = 0.0
        self.done = False
        d = self.target - self.r
        sgn = 1.0 if d >= 0 else -1.0
        ta = max(2.0 * self.vmax / self.amax, MOVE_RAMP)
        if abs(d) >= self.vmax * ta:
            vp, tc = self.vmax, (abs(d) - self.vmax * ta) / self.vmax
        else:
            vp, tc = abs(d) / ta, 0.0
        A = sgn * 2.0 * vp / ta  # peak acceleration: 2·vp/ta <= amax
        x0 = self.r
        x1 = x0 + sgn * vp * ta / 2
        x2 = x1 + sgn * vp * tc
        self._plan = (
            (0.0, ta, x0, 0.0, A),
            (ta, ta + tc, x1, sgn * vp, 0.0),
            (ta + tc, 2 * ta + tc, x2, sgn * vp, -A),
        )

    @staticmethod
    def _at(t: float, phase: tuple) -> tuple[float, float, float]:
        """Position, velocity, acceleration at ``t`` in a phase whose acceleration is
        A·sin²(π t'/τ)."""
        t0, t1, x0, v0, A = phase
        tp = t - t0
        if A == 0.0:
            return x0 + v0 * tp, v0, 0.0
        tau = t1 - t0
        w = 2.0 * math.pi / tau
        c = math.cos(w * tp)
        a = 0.5 * A * (1.0 - c)
        v = v0 + 0.5 * A * (tp - math.sin(w * tp) / w)
        x = x0 + v0 * tp + 0.5 * A * (0.5 * tp * tp + (c - 1.0) / (w * w))
        return x, v, a

    def step(self) -> float:
        """The next reference sample (m)."""
        self._t += self.T
        t = self._t
        for ph in self._plan:
            if t < ph[1]:
                self.r, self.rd, self.rdd = self._at(t, ph)
                return self.r
        self.r = self._at(self._plan[-1][1], self._plan[-1])[0]
        self.rd = self.rdd = 0.0
        self.done = True
        return self.r

    def halt(self) -> None:
        """Stop from where the move is now, the same smooth way, within the limits."""
        if self.done:
            return
        v = self.rd
        tb = max(2.0 * abs(v) / self.amax, MOVE_RAMP * abs(v) / self.vmax, 2 * self.T)
        A = -2.0 * v / tb
        self._plan = ((self._t, self._t + tb, self.r, v, A),)
        self.target = self.r + v * tb / 2

    @property
    def duration(self) -> float:
        """s the whole move takes (as planned)."""
        return self._plan[-1][1]


class Brake:
    """The stroke stop: the table brought to rest from where it is, at a deceleration the
    actuator can deliver, within a distance known in advance.

    The table's planned motion xd starts from its state at the trip (x0, v0 and its own
    acceleration a0, faded out by a raised cosine) and adds a sin² deceleration (no step
    of the valve command) whose peak is at most ``acceleration``; together they take v0
    away over tb = 2|v0|/(a + d0) (d0 the table's own deceleration, positive when it
    brakes already), never shorter than ``shortest`` (the loop's lag: a quicker brake
    rings the oil column). It rests at x0 + v0·tb/2 + a0·tb²/π² (:meth:`distance`); from
    rest of acceleration, |v0|²/a: twice the distance of a constant deceleration a, the
    price of a smooth start. A reference equal to xd would be followed late — the
    displacement loop on a valve is a velocity servo ẋ ≈ ωc·(r − x) behind an oil column
    and the valve's lag, 63 ms on NBUT, 113 ms on EERC — and the lag is what lets a taper
    carry the table on. The reference is therefore xd through the loop's inverse
    (``inverse``: the coefficients b of r = xd + b1·ẋd + b2·ẍd + b3·x⃛d, from
    :func:`stsi_hil.run.interlocks.stroke_brake`); the difference between the reference
    of the moment and that inverse at the start fades out over tb (raised cosine), so r
    is continuous. At rest the reference holds the end position.

    Parameters
    ----------
    x0, v0 : float
        The table's position (m) and velocity (m/s) at the trip.
    r0 : float
        The reference of the moment (m).
    acceleration : float
        Peak deceleration (m/s²), positive.
    a0 : float
        The table's acceleration at the trip (m/s²).
    inverse : tuple of 3 float
        b1 (s), b2 (s²), b3 (s³); zeros for a loop that follows its reference.
    shortest : float
        Shortest brake (s).
    period : float
        Loop period (s).
    """

    __slots__ = (
        "r",
        "rd",
        "rdd",
        "x0",
        "v0",
        "a0",
        "peak",
        "amax",
        "b",
        "T",
        "tb",
        "end",
        "done",
        "_t",
        "_d0",
    )

    def __init__(
        self,
        x0: float,
        v0: float,
        r0: float,
        *,
        acceleration: float,
        a0: float = 0.0,
        inverse: tuple[float, float, float] = (0.0, 0.0, 0.0),
        shortest: float = 0.0,
        period: float,
    ):
        if not acceleration > 0:
            raise ValueError("a brake needs a positive deceleration")
        self.x0, self.v0 = float(x0), float(v0)
        self.amax = float(acceleration)
        sgn = 1.0 if self.v0 >= 0 else -1.0
        d, self.tb = self.duration(self.v0, float(a0), self.amax, float(shortest))
        self.tb = max(self.tb, 2.0 * float(period))
        self.a0 = -d * sgn
        self.peak = -2.0 * self.v0 / self.tb - self.a0  # signed peak of the sin² part
        self.b = tuple(float(c) for c in inverse)
        self.T = float(period)
        self._t = 0.0
        self.end = self.x0 + 0.5 * self.v0 * self.tb + self.a0 * self.tb * self.tb / (_PI * _PI)
        self._d0 = float(r0) - self._reference(0.0)[0]
        self.done = False
        self.r, self.rd, self.rdd = float(r0), 0.0, 0.0

    @staticmethod
    def duration(v: float, a0: float, acceleration: float, shortest: float) -> tuple[float, float]:
        """The table's own deceleration at the trip the plan starts from (m/s², positive
        when it is braking already; at most ``acceleration``, at least −half of it) and the
        brake's duration tb (s): what takes |v| away with the sin² part's peak at
        ``acceleration``, never shorter than ``shortest``."""
        # min(max(-a0·sgn, -acceleration/2), acceleration) and max(tb, shortest), as
        # comparisons in the builtins' order (the same results, NaN included; the stroke
        # check calls distance() every cycle)
        d = -a0 * (1.0 if v >= 0 else -1.0)
        lo = -0.5 * acceleration
        if lo > d:
            d = lo
        if acceleration < d:
            d = acceleration
        tb = 2.0 * abs(v) / (acceleration + d)
        return d, (shortest if shortest > tb else tb)

    @staticmethod
    def distance(v: float, a0: float, acceleration: float, shortest: float) -> float:
        """m the table travels in a brake from velocity ``v`` (m/s) and acceleration
        ``a0`` (m/s²): |v|·tb/2 − d·tb²/π² (the plan's double integral)."""
        d, tb = Brake.duration(v, a0, acceleration, shortest)
        return 0.5 * abs(v) * tb - d * tb * tb / (_PI * _PI)

    def _plan(self, t: float) -> tuple[float, float, float, float, float]:
        """Planned position, velocity, acceleration, jerk and snap at ``t`` (s)."""
        tb, v0, a0, P = self.tb, self.v0, self.a0, self.peak
        w = 2.0 * _PI / tb
        h = _PI / tb
        c, sn = math.cos(w * t), math.sin(w * t)
        ch, sh = math.cos(h * t), math.sin(h * t)
        # a0·(1 + cos(h t))/2 + P·(1 − cos(w t))/2
        a = 0.5 * a0 * (1.0 + ch) + 0.5 * P * (1.0 - c)
        v = v0 + 0.5 * a0 * (t + sh / h) + 0.5 * P * (t - sn / w)
        x = (
            self.x0
            + v0 * t
            + 0.5 * a0 * (0.5 * t * t + (1.0 - ch) / (h * h))
            + 0.5 * P * (0.5 * t * t + (c - 1.0) / (w * w))
        )
        j = -0.5 * a0 * h * sh + 0.5 * P * w * sn
        s = -0.5 * a0 * h * h * ch + 0.5 * P * w * w * c
        return x, v, a, j, s

    def _reference(self, t: float) -> tuple[float, float, float]:
        """The planned motion through the loop's inverse at ``t`` (s from the trip):
        reference, its velocity and acceleration."""
        if t >= self.tb:
            return self.end, 0.0, 0.0
        x, v, a, j, s = self._plan(t)
        b1, b2, b3 = self.b
        return x + b1 * v + b2 * a + b3 * j, v + b1 * a + b2 * j + b3 * s, a + b1 * j + b2 * s

    def step(self) -> float:
        """The next reference sample (m)."""
        self._t += self.T
        t = self._t
        r, rd, rdd = self._reference(t)
        if t < self.tb:  # the offset of the start, faded out (raised cosine)
            ph = _PI * t / self.tb
            w = 0.5 * (1.0 + math.cos(ph))
            wd = -0.5 * _PI * math.sin(ph) / self.tb
            wdd = -0.5 * _PI * _PI * math.cos(ph) / (self.tb * self.tb)
            r, rd, rdd = r + w * self._d0, rd + wd * self._d0, rdd + wdd * self._d0
        else:
            self.done = True
        self.r, self.rd, self.rdd = r, rd, rdd
        return r
