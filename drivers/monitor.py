"""Plausibility monitor of the feedback stream, independent of the device's own checks and
of the protocol that carried the feedback (every backend feeds it :class:`Feedback`).

Every sensor channel is judged against physics, not against a tuned number:

========================  =============================================================
channel                   judged by
========================  =============================================================
``table_displacement``    *spike*: the sample against the prediction
                          x̂[k] = 2x[k−1] − x[k−2] + a[k−1]·T² (the measured
                          acceleration integrated twice); a sample off by more than the
                          noise of that prediction is **rejected** (the prediction is
                          handed on instead) and reported; ``persist_samples`` rejected
                          in a row make the channel out of use (persistent).
                          *stuck*: bit-identical for ``stuck_cycles`` with the valve
                          open, or while the accelerometer's velocity change over them
                          exceeds the noise and its bias.
``table_acceleration``    *spike*: the same disagreement, when the acceleration sample is
                          also an outlier against its two neighbours (the displacement is
                          then healthy). *stuck*: bit-identical for ``stuck_cycles``
                          while the displacement's velocity changed by more than the
                          frozen value explains (Δv ≠ a·n·T).
``load_pressure``         (with a :class:`SensorModel`) *spike*: a one-sample change the
                          oil column cannot make, |Δp| > T·(Q_max(spool) + A·|v| +
                          Cl·|p|)/Ka with twice the margin, Q_max from the orifice law
                          at the supply pressure.
                          *stuck*: bit-identical for ``stuck_cycles`` while the table's own
                          inertia and damping, (Mt·a + Ct·v)/A, spanned over 0.5 MPa.
``spool``                 (with a :class:`SensorModel` and the commands sent) *spike*: a
                          sample outside every motion the valve lag allows from the last
                          one, s[k−1] + α·(u − s[k−1]) for the commands the device
                          *applied* over the last eight samples, α = 1 − e^(−T/Td), or
                          the last step continued.
                          *stuck*: bit-identical for ``stuck_cycles`` while the applied
                          commands would have moved a valve of that lag over 0.5 % of its
                          opening away from the frozen value.
========================  =============================================================

**The applied command.** The device takes command k at tick k+1 and drives the valve with
it until tick k+2 (docs/protocol.md §5); feedback k+1 says with ``command_held`` whether
command k came in time. So the spool of feedback c followed D_c, known one feedback
ahead: D_{c+1} = the command sent for cycle c−1 when feedback c is not ``command_held``,
and 0 outside ARMED. A command the device did not get is not one of ours: it holds the
last one it took and then ramps it to zero (protocol §7, command loss), at a pace the
wire does not carry, so while feedback says ``command_held`` the applied command lies
between the last one taken and zero, and the spike check takes both ends (the held one
may be older than the last eight sent). Where the chain is broken (the first samples
after arming, a feedback gap, a command the monitor did not see) the check takes every
command sent in the last eight cycles and every applied one it still knows. The stuck
check drives its model valve only with known applied commands and restarts it after
an unknown one.

Reports are ``(code, message, detail)``: ``IMPLAUSIBLE_FEEDBACK`` (a spike, one report per
sample judged) or ``STUCK_SENSOR``; ``detail`` is the channel's index in :data:`CHANNELS`,
plus :data:`PERSISTENT` when the channel is out of use (stuck, or a displacement rejected
``persist_samples`` times in a row) rather than one bad sample.
"""

from __future__ import annotations

import collections
import dataclasses
import math

from drivers.reports import DeviceState, Feedback

__all__ = ["FeedbackMonitor", "SensorModel", "CHANNELS", "PERSISTENT"]

#: the judged sensor channels; a report's ``detail`` is the index here
CHANNELS = ("table_displacement", "table_acceleration", "load_pressure", "spool")
#: bit of a report's ``detail``: the channel is out of use, not one bad sample
PERSISTENT = 0x10
_X, _A, _P, _S = range(4)
_ARMED = DeviceState.ARMED
#: the identical-sample counts of four channels that all changed
_NONE_SAME = [0, 0, 0, 0]

#: Pa: the smallest one-sample pressure change taken as implausible (25 × the 10 kPa noise
#: of a typical transducer; the oil-column bound adds to it)
PRESSURE_FLOOR = 0.25e6
#: Pa: the pressure change the table's inertia must have caused for a frozen pressure
#: reading to be implausible
PRESSURE_STUCK = 0.5e6
#: m/s²: the zero offset a real accelerometer may carry (0.002 g); it integrates into the
#: velocity a frozen reading is compared with
ACCELEROMETER_BIAS = 0.02
#: fraction of full opening: the smallest spool sample error taken as a spike
SPOOL_TOLERANCE = 0.05
#: fraction of full opening: how far the commands must move a model valve (the declared
#: lag) from a frozen reading (a servovalve's threshold is below 0.5 %)
SPOOL_STUCK_TRAVEL = 0.005


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """The physics the pressure and spool checks need (SI, plain numbers: the driver layer
    does not know the application's parameter types).

    Attributes
    ----------
    table_mass : float
        Moving mass of the table (kg).
    table_damping : float
        Its viscous damping Ct (N·s/m).
    piston_area : float
        A (m²).
    compliance : float
        Oil-column compliance Ka = Vt/(4·βe) (m³/Pa).
    leakage : float
        Cl (m³/(s·Pa)).
    rated_flow : float
        Flow at full opening (m³/s).
    valve_lag : float
        First-order valve time constant Td (s); 0 = none.
    supply_pressure : float
        P_s (Pa).
    pressure_resolution, spool_resolution : float
        Quantization of the wire (Pa, fraction of full opening).
    """

    table_mass: float
    table_damping: float
    piston_area: float
    compliance: float
    leakage: float
    rated_flow: float
    valve_lag: float
    supply_pressure: float
    pressure_resolution: float = 0.0
    spool_resolution: float = 0.0


class FeedbackMonitor:
    """Plausibility checks of the feedback stream, independent of the device's own checks
    (module docstring: the checks per channel).

    Parameters
    ----------
    spike_threshold : float
        Smallest displacement–acceleration residual taken as a spike (m/s²). 0 disables
        the displacement and acceleration spike checks.
    spike_sigma : float
        Residual rms multiple taken as a spike.
    stuck_cycles : int
        0 disables the stuck checks.
    moving_spool : float
        Fraction of full opening above which the table must move.
    resolution : float, optional
        Displacement quantization of the wire (m): the floor of the spike threshold. The
        device sets it from its own scaling when None.
    persist_samples : int
        Displacement samples rejected in a row that put the channel out of use.
    model : SensorModel, optional
        Without one the pressure and spool channels are not judged (:meth:`coverage`).

    Attributes
    ----------
    accepted : Feedback or None
        The last feedback with a rejected displacement sample replaced by its prediction:
        what the loop may close on.
    """

    def __init__(
        self,
        *,
        spike_threshold: float = 50.0,
        spike_sigma: float = 10.0,
        stuck_cycles: int = 50,
        moving_spool: float = 5e-3,
        resolution: float | None = None,
        persist_samples: int = 3,
        model: SensorModel | None = None,
    ):
        self.spike_threshold = float(spike_threshold)
        self.spike_sigma = float(spike_sigma)
        self.stuck_cycles = int(stuck_cycles)
        self.moving_spool = float(moving_spool)
        self.resolution = resolution
        self.persist_samples = max(1, int(persist_samples))
        self.model = model
        self.accepted: Feedback | None = None
        self._noise_power = -1.0  # running mean square of the residual; < 0: not started
        #: the last commands sent (fraction of full opening), newest last: the spool
        #: check's candidates when the applied one is not known
        self._u: collections.deque[float] = collections.deque(maxlen=8)
        #: cycle -> command sent for it (the device takes command k at tick k+1)
        self._sent: dict[int, float] = {}
        self.reset()

    def reset(self) -> None:
        """Forget the sample history (after a gap or on arming); keeps the noise estimate."""
        self._cycle: int | None = None
        self._x: collections.deque[float] = collections.deque(maxlen=2)  # accepted x
        self._a: collections.deque[float] = collections.deque(maxlen=2)  # accepted a
        self._p: float | None = None  # accepted pressure
        self._s: collections.deque[float] = collections.deque(maxlen=2)  # accepted spool
        self._raw: tuple[float, ...] | None = None  # the previous raw sample of each channel
        self._same = [0, 0, 0, 0]  # bit-identical samples in a row, per channel
        self._stuck_reported = [False] * 4
        self._episode = [False] * 4  # inside a run of implausible samples
        self._rejected = [0] * 4  # rejected in a row
        self._first = ""  # the first rejection's words (a persistent report repeats them)
        self._out = False  # the displacement was put out of use
        self._open = 0  # cycles the displacement stayed frozen with the valve open
        #: accelerations of the last ``stuck_cycles`` cycles
        self._acc: collections.deque[float] = collections.deque(maxlen=max(self.stuck_cycles, 1))
        #: accepted velocities of the last ``stuck_cycles`` + 1 cycles
        self._v: collections.deque[float] = collections.deque(maxlen=max(self.stuck_cycles, 1) + 1)
        self._a_span = [math.inf, -math.inf]  # acceleration while the pressure is frozen
        self._u_sum = 0.0  # the model valve's spool while the reading is frozen
        self._u_gap = 0.0  # how far the model valve got from the frozen reading
        self._u_model = False  # the model valve runs (the applied commands were known)
        self._u.clear()
        self._sent.clear()
        #: the command the device applies up to the next sample (D_{c+1}), None: unknown
        self._drive: float | None = None
        #: while the device holds (and ramps to zero): the last command it took, if known
        self._held_from: float | None = None
        self._sample_held_from: float | None = None
        #: the applied commands that drove the last samples, newest last (known ones)
        self._applied: collections.deque[float] = collections.deque(maxlen=8)

    def command(self, u: float, cycle: int | None = None) -> None:
        """Note a command sent (fraction of full opening), for the spool checks.

        Parameters
        ----------
        u : float
        cycle : int, optional
            The feedback cycle it answers (the device takes it at the next tick). Without
            it the monitor cannot tell which command the device applied, and the spool
            checks take every recent one.
        """
        self._u.append(u)
        if cycle is not None:
            sent = self._sent
            sent[int(cycle)] = u
            if len(sent) > 64:  # the oldest out, one a call (a dict keeps insertion order;
                # pruning 48 at once every 48th call made that call 5 µs longer)
                del sent[next(iter(sent))]

    @property
    def residual_rms(self) -> float:
        """Running rms of the displacement–acceleration residual (m/s²)."""
        return math.sqrt(max(self._noise_power, 0.0))

    def coverage(self) -> dict[str, str]:
        """Per channel: what judges it, or ``not judged`` and why (for a run's summary)."""
        da = (
            "spike (sample rejected, prediction used; persistent → out of use)"
            if self.spike_threshold > 0
            else ""
        )
        stuck = "stuck" if self.stuck_cycles > 0 else ""

        def said(*parts, why=""):
            got = ", ".join(p for p in parts if p)
            return f"judged: {got}" if got else f"not judged ({why or 'checks disabled'})"

        out = {
            "table_displacement": said(da, stuck),
            "table_acceleration": said(
                "spike" if self.spike_threshold > 0 else "",
                "stuck (vs displacement)" if self.stuck_cycles > 0 and da else "",
            ),
        }
        no_model = "no sensor model: the table's physics was not given to the monitor"
        if self.model is None:
            out["load_pressure"] = said(why=no_model)
            out["spool"] = said(why=no_model)
        else:
            out["load_pressure"] = said("spike (oil-column rate, supply)", stuck)
            out["spool"] = said("spike (valve lag vs command)", stuck)
        return out

    # ------------------------------------------------------------------ per feedback
    def check(self, fb: Feedback, period: float) -> list[tuple[str, str, int]]:
        """Feed the next feedback; returns new reports as ``(code, message, detail)`` and
        sets :attr:`accepted`.

        Every check runs on every sample; the common outcome of each (a sample accepted,
        a channel that changed) is worked out here, and the judgement proper of a
        suspect sample in the methods below, which take it from the start."""
        cycle = fb.cycle
        if self._cycle is not None and cycle != self._cycle + 1:
            self.reset()
        self._cycle = cycle
        events: list[tuple[str, str, int]] = []
        x = fb.table_displacement
        a = fb.table_acceleration
        # the displacement against the accelerometer (_displacement), an accepted sample
        # inline: the residual and the limit are _displacement's, term by term
        xs = self._x
        if self._out or not (self.spike_threshold > 0 and len(xs) == 2 and period > 0):
            xs.append(x)
            self._a.append(a)
            self.accepted = fb if x == x else _with_x(fb, x)
        else:
            t2 = period * period
            x0, x1 = xs
            residual = (x - 2.0 * x1 + x0) / t2 - self._a[-1]
            q = self.resolution or 0.0
            if self._noise_power < 0:
                # start from the wire's own quantization of the second difference
                self._noise_power = (q / t2) ** 2
            limit = self.spike_threshold + 2.0 * q / t2
            sigma = self.spike_sigma * math.sqrt(self._noise_power)
            if sigma > limit:  # max(), in its order
                limit = sigma
            if abs(residual) <= limit:
                self._rejected[_X] = 0
                self._noise_power += 0.01 * (residual * residual - self._noise_power)
                xs.append(x)
                self._a.append(a)
                self.accepted = fb  # (a NaN sample is not within the limit)
            else:
                xh = self._displacement(fb, period, events)
                self.accepted = fb if xh == x else _with_x(fb, xh)
        p = fb.load_pressure
        s = fb.spool
        raw = self._raw
        if self.stuck_cycles > 0 and raw is not None:
            # bit-identical channels that physics says must have changed (_stuck)
            same = self._same
            rx, ra, rp, rs = raw
            if x != rx and a != ra and p != rp and s != rs and same == _NONE_SAME:
                # every channel changed and none had stayed: the counts stay 0 (and no
                # channel is reported: a report takes a run of identical samples)
                self._open = 0
                self._acc.append(a)
            else:
                reported = self._stuck_reported
                if x != rx:
                    same[_X] = 0
                    reported[_X] = False
                else:
                    same[_X] += 1
                if a != ra:
                    same[_A] = 0
                    reported[_A] = False
                else:
                    same[_A] += 1
                if p != rp:
                    same[_P] = 0
                    reported[_P] = False
                else:
                    same[_P] += 1
                if s != rs:
                    same[_S] = 0
                    reported[_S] = False
                else:
                    same[_S] += 1
                if same[_X]:
                    self._stuck_displacement(fb, period, events)
                else:  # a displacement that changed is neither stuck nor open-valve still
                    self._open = 0
                    self._acc.append(a)
            # the accelerometer against the displacement's velocity (_stuck_acceleration)
            if not (len(xs) < 2 or period <= 0 or self.spike_threshold <= 0):
                vs = self._v
                vs.append((xs[-1] - xs[-2]) / period)
                w = self.stuck_cycles
                if same[_A] >= w and not self._stuck_reported[_A] and len(vs) > w:
                    self._stuck_acceleration(fb, period, events)
            if self.model is not None:
                self._stuck_pressure(fb, period, events)
        # the command that drove this sample's spool (None: not known), and the one the
        # device applies up to the next (module docstring, "The applied command")
        applied = self._drive
        self._sample_held_from = self._held_from  # what bounds this sample's command
        if fb.state != _ARMED:
            self._drive = 0.0  # outside ARMED the device holds the valve closed
            self._held_from = None
        elif fb.command_held:
            # command c−1 did not come in time: the device holds the last one it took,
            # then ramps it to zero
            self._drive = None
            if applied is not None:
                self._held_from = applied
        else:
            self._drive = self._sent.get(cycle - 1)  # taken at this tick
            self._held_from = None
        if applied is not None:
            self._applied.append(applied)
        if self.model is not None and period > 0:
            self._pressure(fb, period, events)
            self._spool(fb, period, events, applied)
        self._raw = (x, a, p, s)
        return events

    def _displacement(self, fb: Feedback, period: float, events: list) -> float:
        """Judge the displacement and the accelerometer against each other; returns the
        displacement to hand on (the prediction when the sample is rejected)."""
        xs, acc = self._x, self._a
        x, a = fb.table_displacement, fb.table_acceleration
        if self._out or not (self.spike_threshold > 0 and len(xs) == 2 and period > 0):
            xs.append(x)
            acc.append(a)
            return x
        t2 = period * period
        x0, x1 = xs
        a0, a1 = acc
        d2 = (x - 2.0 * x1 + x0) / t2
        residual = d2 - a1
        q = self.resolution or 0.0
        if self._noise_power < 0:
            # start from the wire's own quantization of the second difference
            self._noise_power = (q / t2) ** 2
        limit = max(
            self.spike_threshold + 2.0 * q / t2,
            self.spike_sigma * math.sqrt(self._noise_power),
        )
        if abs(residual) <= limit:
            self._rejected[_X] = 0
            self._noise_power += 0.01 * (residual * residual - self._noise_power)
            xs.append(x)
            acc.append(a)
            return x
        c = fb.cycle
        outlier = a1 - 0.5 * (a0 + a)  # the accelerometer sample against its neighbours
        if abs(outlier) > 0.5 * limit and outlier * residual < 0:
            # the accelerometer's sample k−1 is the odd one: the displacement is healthy
            events.append(
                (
                    "IMPLAUSIBLE_FEEDBACK",
                    f"cycle {c - 1}: accelerometer says {a1:.4g} m/s², its neighbours "
                    f"{a0:.4g} and {a:.4g} m/s² and the displacement {d2:.4g} m/s² "
                    "(one sample off)",
                    _A,
                )
            )
            self._rejected[_X] = 0
            acc[-1] = d2  # the displacement's own estimate stands in for the bad sample
            xs.append(x)
            acc.append(a)
            return x
        said = (
            f"cycle {c - 1}: displacement implies {d2:.4g} m/s², accelerometer says {a1:.4g} m/s²"
        )
        self._rejected[_X] += 1
        n = self._rejected[_X]
        if n == 1:
            self._first = said
        if n < self.persist_samples:
            x_hat = 2.0 * x1 - x0 + a1 * t2
            events.append(
                (
                    "IMPLAUSIBLE_FEEDBACK",
                    f"{said}; the sample of cycle {c} ({x * 1e3:.4f} mm) was rejected and "
                    f"its prediction {x_hat * 1e3:.4f} mm used",
                    _X,
                )
            )
            xs.append(x_hat)
            acc.append(a)
            return x_hat
        events.append(
            (
                "IMPLAUSIBLE_FEEDBACK",
                f"{self._first}; {n} samples in a row rejected (to cycle {c}): the "
                "displacement transducer is out of use",
                _X | PERSISTENT,
            )
        )
        # out of use until the next arming: the raw stream is handed on unjudged (the loop
        # closes the valve on this report; predicting on would invent a motion)
        self._out = True
        self._rejected[_X] = 0
        xs.clear()
        acc.clear()
        xs.append(x)
        acc.append(a)
        return x

    def _stuck_displacement(self, fb: Feedback, period: float, events: list) -> None:
        """A displacement bit-identical to the last sample (:meth:`check` counted the
        channels): stuck if the valve is open, or the accelerometer's velocity changed."""
        n = self.stuck_cycles
        # displacement: an open valve must move the table; a closed one explains a still one
        if self._same[_X] and fb.state == DeviceState.ARMED and abs(fb.spool) >= self.moving_spool:
            self._open += 1
        else:
            self._open = 0
        self._acc.append(fb.table_acceleration)
        said = ""
        if self._open >= n:
            said = f"for {self._open} open-valve cycles (spool {fb.spool:.4g})"
        elif self._same[_X] >= n and len(self._acc) >= n and period > 0:
            # the accelerometer's velocity change over the frozen cycles, which a frozen
            # displacement says is nil
            dv = sum(self._acc) * period
            if abs(dv) > self._dv_tolerance(period):
                said = (
                    f"for {self._same[_X]} cycles while the accelerometer's velocity "
                    f"changed {dv * 1e3:.4g} mm/s in the last {n}"
                )
        if said and not self._stuck_reported[_X]:
            self._stuck_reported[_X] = True
            events.append(
                (
                    "STUCK_SENSOR",
                    f"cycle {fb.cycle}: displacement frozen at {fb.table_displacement:.7g} m "
                    + said,
                    _X | PERSISTENT,
                )
            )

    def _dv_tolerance(self, period: float) -> float:
        """m/s: what a velocity change over ``stuck_cycles`` may differ between the
        displacement and the accelerometer: 5 σ of the displacement's noise at both ends
        (σ ≈ 0.8·rms·T of the residual) plus the accelerometer's bias over the window."""
        return (
            4.0 * self.residual_rms * period
            + 0.5 * (self.resolution or 0.0) / period
            + ACCELEROMETER_BIAS * self.stuck_cycles * period
        )

    def _stuck_acceleration(self, fb: Feedback, period: float, events: list) -> None:
        """An accelerometer bit-identical for ``stuck_cycles`` (and not yet reported;
        :meth:`check` appended this cycle's velocity): stuck if the displacement's
        velocity changed by more than the frozen value explains."""
        vs = self._v
        v = vs[-1]
        m = self._same[_A]
        w = self.stuck_cycles
        # the velocity change over the last w cycles (all frozen) the displacement shows,
        # against the one the frozen value implies; both ends carry the displacement
        # noise (≈ 0.8·rms·T) and quantization (q/T), and a real accelerometer's bias
        # (ACCELEROMETER_BIAS) integrates over the window
        seen = v - vs[0]
        dv = seen - fb.table_acceleration * w * period
        if abs(dv) > self._dv_tolerance(period):
            self._stuck_reported[_A] = True
            events.append(
                (
                    "STUCK_SENSOR",
                    f"cycle {fb.cycle}: accelerometer frozen at {fb.table_acceleration:.4g} "
                    f"m/s² for {m} cycles while the displacement's velocity changed "
                    f"{seen * 1e3:.4g} mm/s in the last {w} (the frozen value explains "
                    f"{fb.table_acceleration * w * period * 1e3:.4g} mm/s)",
                    _A | PERSISTENT,
                )
            )

    def _stuck_pressure(self, fb: Feedback, period: float, events: list) -> None:
        span = self._a_span
        mod = self.model
        xs = self._x
        v = (xs[-1] - xs[-2]) / period if len(xs) == 2 and period > 0 else 0.0
        # the force the table's own inertia and damping take: A·p must follow it
        a = (mod.table_mass * fb.table_acceleration + mod.table_damping * v) / mod.piston_area
        if self._same[_P] == 0:
            span[0] = span[1] = a
            return
        lo, hi = span  # min() and max() of each with a, in their order
        span[0] = a if a < lo else lo
        span[1] = a if a > hi else hi
        if self._same[_P] < self.stuck_cycles or self._stuck_reported[_P]:
            return
        if abs(fb.load_pressure) > 2.0 * mod.supply_pressure:
            return  # held at the transducer's full scale: clipped, not frozen
        dp = span[1] - span[0]
        if dp > max(PRESSURE_STUCK, 20.0 * mod.pressure_resolution):
            self._stuck_reported[_P] = True
            events.append(
                (
                    "STUCK_SENSOR",
                    f"cycle {fb.cycle}: load pressure frozen at {fb.load_pressure / 1e6:.4g} "
                    f"MPa for {self._same[_P]} cycles while the table's own inertia and "
                    f"damping alone, (Mt·a + Ct·v)/A, spanned {dp / 1e6:.3g} MPa",
                    _P | PERSISTENT,
                )
            )

    def _pressure(self, fb: Feedback, period: float, events: list) -> None:
        mod = self.model
        p = fb.load_pressure
        p1 = self._p
        if p1 is None:
            self._p = p
            return
        xs = self._x
        v = (xs[-1] - xs[-2]) / period if len(xs) == 2 else 0.0
        s = abs(fb.spool)  # max() of it and the last accepted one's, in its order
        s_last = abs(self._s[-1]) if self._s else 0.0
        if s_last > s:
            s = s_last
        # the oil column: Ka·dp/dt = Q − A·v − Cl·p, with the orifice law's most flow at
        # that load, Q ≤ rated·|s|·√((P_s + |p|)/P_s)
        law = math.sqrt(1.0 + abs(p1) / mod.supply_pressure)
        rate = (
            mod.rated_flow * (1.5 if 1.5 < s else s) * law  # min(s, 1.5)
            + mod.piston_area * abs(v)
            + mod.leakage * abs(p1)
        ) / mod.compliance
        floor = 20.0 * mod.pressure_resolution
        if not floor > PRESSURE_FLOOR:  # max(PRESSURE_FLOOR, floor)
            floor = PRESSURE_FLOOR
        bound = 2.0 * rate * period + floor
        if abs(p - p1) <= bound:
            self._episode[_P] = False
            self._rejected[_P] = 0
            self._p = p
            return
        if not self._episode[_P]:
            self._episode[_P] = True
            why = f"a step the oil column cannot make in one period (at most {bound / 1e6:.3g} MPa)"
            events.append(
                (
                    "IMPLAUSIBLE_FEEDBACK",
                    f"cycle {fb.cycle}: load pressure {p / 1e6:.4g} MPa after "
                    f"{p1 / 1e6:.4g} MPa: {why}",
                    _P,
                )
            )
        self._rejected[_P] += 1
        if self._rejected[_P] >= self.persist_samples:  # a new level: judge from it on
            self._rejected[_P] = 0
            self._p = p

    def _spool(self, fb: Feedback, period: float, events: list, applied: float | None) -> None:
        ss, us = self._s, self._u
        s = fb.spool
        if fb.state != _ARMED or not us or fb.command_refused:
            # not armed: the valve is held closed, whatever was sent; judge from the next
            # sample on
            ss.clear()
            ss.append(s)
            self._u_model = False
            return
        if not ss:
            ss.append(s)
            return
        mod = self.model
        s1 = ss[-1]
        alpha = 1.0 - math.exp(-period / mod.valve_lag) if mod.valve_lag > 0 else 1.0
        # the commands the valve followed over the last samples; when this sample's is
        # not known, every command sent lately and every applied one still known (a held
        # command may be older than the last eight sent)
        if applied is not None:
            drove = self._applied
        elif self._sample_held_from is not None:  # held, or ramping from it to zero
            drove = [*self._applied, self._sample_held_from, 0.0]
        else:
            drove = [*us, *self._applied, 0.0]
        cand = [s1 + alpha * (u - s1) for u in drove]
        cand.append(s1)
        if len(ss) == 2:
            cand.append(2.0 * s1 - ss[0])  # a valve's own momentum carries the last step on
        lo, hi = min(cand), max(cand)
        off = lo - s  # max(lo - s, s - hi, 0.0), in its order
        above = s - hi
        if above > off:
            off = above
        if 0.0 > off:
            off = 0.0
        tol = 20.0 * mod.spool_resolution
        if not tol > SPOOL_TOLERANCE:  # max(SPOOL_TOLERANCE, tol)
            tol = SPOOL_TOLERANCE
        if self.stuck_cycles > 0:
            self._stuck_spool(fb, applied, alpha, events)
        if off <= tol:
            self._episode[_S] = False
            self._rejected[_S] = 0
            ss.append(s)
            return
        if not self._episode[_S]:
            self._episode[_S] = True
            events.append(
                (
                    "IMPLAUSIBLE_FEEDBACK",
                    f"cycle {fb.cycle}: spool {s:.4g} after {s1:.4g} with command "
                    f"{_applied_words(applied, us[-1])}: the valve's lag allows {lo:.4g} "
                    f"to {hi:.4g}",
                    _S,
                )
            )
        self._rejected[_S] += 1
        if self._rejected[_S] >= self.persist_samples:
            self._rejected[_S] = 0
            ss.clear()
            ss.append(s)

    def _stuck_spool(self, fb: Feedback, u: float | None, alpha: float, events) -> None:
        if u is None or self._same[_S] == 0 or not self._u_model:
            # the model valve, started where the reading froze (or, where the applied
            # command was not known, where it stands now: the travel counts from there)
            self._u_sum = fb.spool
            self._u_gap = 0.0
            self._u_model = u is not None
            return
        # a valve of the declared lag driven by the commands applied, from the frozen value
        self._u_sum += alpha * (u - self._u_sum)
        gap = abs(self._u_sum - fb.spool)
        if gap > self._u_gap:  # max(), in its order
            self._u_gap = gap
        if self._same[_S] < self.stuck_cycles or self._stuck_reported[_S]:
            return
        travel = self._u_gap
        tol = max(SPOOL_STUCK_TRAVEL, 20.0 * self.model.spool_resolution)
        if travel > tol:
            self._stuck_reported[_S] = True
            events.append(
                (
                    "STUCK_SENSOR",
                    f"cycle {fb.cycle}: spool frozen at {fb.spool:.4g} for "
                    f"{self._same[_S]} cycles while the commands would have moved a valve "
                    f"of its lag {travel:.3g} away",
                    _S | PERSISTENT,
                )
            )


def _applied_words(applied: float | None, sent: float) -> str:
    if applied is None:
        return f"{sent:.4g} sent (the one the device applied is not known)"
    return f"{applied:.4g} applied"


def _with_x(fb: Feedback, x: float) -> Feedback:
    return dataclasses.replace(fb, table_displacement=x)
