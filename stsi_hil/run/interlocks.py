"""Interlocks as declarations: a list of checks, each on one monitored signal, with a bound
in SI, a tier and the action that tier takes.

Every cycle :meth:`InterlockBank.measure` computes the monitored signals (:data:`SIGNALS`,
plain floats) from the feedback, and :meth:`InterlockBank.evaluate` compares each declared
:class:`Check` with its bound. A check trips when its signal exceeds the bound. Tiers, as
the field's controllers grade their limit actions (indicate → program stop → interlock →
station power off):

``INDICATE``
    Reported once (an event, the console) each time the signal crosses the bound; the run
    goes on.
``TAPER``
    A limit: the program's amplitude tapers fast to the test's mean (the trip window of
    :meth:`stsi_hil.testprofile.TestProfile.stop_windows`), then the device disarms. The
    stroke check brakes instead (:class:`stsi_hil.run.program.Brake`,
    :func:`stroke_brake`): a taper lets the table finish its swing beyond the stroke.
``CLOSE_VALVE``
    The loop cannot be closed (no feedback, implausible feedback, the device left ARMED,
    the link failed): the valve is commanded closed and the device disarmed at once. No
    taper: a taper on a position that cannot be trusted would steer blind.
``ESTOP``
    The device is e-stopped.

Adding an interlock is adding a :class:`Check` to the list (:func:`default_checks` builds
the table's and test's); a check on a quantity not yet monitored also adds its signal to
:data:`SIGNALS` and one line to :meth:`InterlockBank.measure`.

Sensor plausibility is tiered by what the channel is for (the driver's monitor,
:mod:`drivers.monitor`, judges every channel against physics; its reports name the channel
in their ``detail``):

* the displacement, which the loop closes on: one implausible sample is rejected by the
  monitor (the loop gets the prediction instead) and *indicated* (``sensor_sample``); five
  rejected samples in a run *taper* the run (``sensor_intermittent``: the loop still closes
  on the good samples); a displacement out of use (stuck, or ``persist_samples`` rejected in
  a row) *closes the valve* (``sensor``): no taper can be steered on a position that cannot
  be trusted;
* the acceleration (a limit and the displacement's cross-check), the load pressure and the
  spool (recorded results; the loop does not close on them): any implausibility *tapers*
  the run to the test's mean (``sensor_acceleration``, ``sensor_pressure``,
  ``sensor_spool``): the loop is healthy, the data are not, so the test stops gently.

What the monitor could not judge (no table physics given, checks disabled) is listed as
``not judged`` in the run's summary (:meth:`InterlockBank.sensor_coverage`).

The per-cycle path is two small functions on plain floats and lists allocated once.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

from drivers.monitor import CHANNELS, PERSISTENT, SensorModel
from stsi_hil.run.program import Brake

#: Pa assumed when a table declares no ``[limits] supply_pressure`` (3000 psi, as the
#: simulated plant assumes)
DEFAULT_SUPPLY_PRESSURE = 21.0e6

__all__ = [
    "Tier",
    "Check",
    "SIGNALS",
    "SENSOR_CHANNELS",
    "InterlockBank",
    "default_checks",
    "BRAKE_ACCELERATION",
    "COMMANDS_NOT_TAKEN_S",
    "INTERMITTENT_SAMPLES",
    "sensor_model",
    "stroke_brake",
    "stroke_margin",
]

#: m/s² the stroke check assumes the table can brake with when no acceleration limit is
#: declared (about 1 g; an assumption, not a table property)
BRAKE_ACCELERATION = 10.0


class Tier(enum.IntEnum):
    """What a tripped check does (module docstring); higher tiers act first."""

    INDICATE = 0
    TAPER = 1
    CLOSE_VALVE = 2
    ESTOP = 3


#: the monitored signals, in the order :meth:`InterlockBank.measure` fills them
SIGNALS = (
    "stroke",  # |x| plus the braking distance v²/(2a) when moving outward (m)
    "velocity",  # |v|, backward difference of x (m/s)
    "acceleration",  # |a| measured (m/s²)
    "following_error",  # |r − x| (m)
    "saturation_time",  # continuous valve saturation so far (s)
    "feedback_missing",  # cycles in a row without fresh feedback
    "device_not_armed",  # 1 when the device's feedback says it is not ARMED
    "sensor:table_displacement",  # implausible-feedback reports per channel since arming
    "sensor:table_acceleration",
    "sensor:load_pressure",
    "sensor:spool",
    "link_bad_run",  # bad frames in a row on the link now
    "link_fault",  # 1 once the driver has latched a link fault
    "commands_held",  # cycles in a row the device held its previous command
    "supply_low",  # 1 while the device reports low supply pressure
    "rejected:table_displacement",  # displacement samples the monitor rejected since arming
)
_IX = {name: i for i, name in enumerate(SIGNALS)}

#: units of checks that count (cycles, frames): their bound sits half-way below the count
#: that trips
_COUNTS = ("cycles", "frames", "samples")

#: driver fault codes of the plausibility monitor; each report's ``detail`` names the
#: channel it indicts (:data:`drivers.monitor.CHANNELS`, plus the ``PERSISTENT`` bit)
SENSOR_CHANNELS = {
    "STUCK_SENSOR": "stuck",
    "IMPLAUSIBLE_FEEDBACK": "implausible",
}
#: rejected displacement samples since arming that taper the run (an intermittent
#: transducer: the loop still closes on the good samples, the test stops gently)
INTERMITTENT_SAMPLES = 5


def sensor_model(params) -> SensorModel | None:
    """The physics the monitor's pressure and spool checks need, from a table's
    :class:`~stsi_physics.parameters.SystemParameters` (None without ``rated_flow``)."""
    rated = params.limits.get("rated_flow")
    if not rated or not params.A > 0 or not params.Ka > 0:
        return None
    lag = float(params.Td)
    if params.valve_fn > 0:  # a second-order stage: its first step is at most this quick
        lag = min(lag, 1.0 / (2.0 * math.pi * params.valve_fn)) if lag > 0 else 0.0
    return SensorModel(
        table_mass=float(params.Mt),
        table_damping=float(params.Ct),
        piston_area=float(params.A),
        compliance=float(params.Ka),
        leakage=float(params.Cl),
        rated_flow=float(rated),
        valve_lag=lag,
        supply_pressure=float(params.limits.get("supply_pressure") or DEFAULT_SUPPLY_PRESSURE),
    )


#: fraction of the supply pressure the brake may ask across the piston: the valve's
#: maximum-power point (2/3 Ps), the usual sizing rule, which leaves a third for the flow
#: the valve must still pass while the table decelerates
BRAKE_PRESSURE_FRACTION = 2.0 / 3.0


#: the shortest brake, in loop lags b1 (the inverse's first coefficient, the time the loop
#: takes to turn an error into velocity: 63 ms NBUT, 113 ms EERC): a quicker brake asks
#: the valve for jerk the oil column turns into ringing; a longer one leaves the SDOF
#: specimen (2.9 Hz on EERC) time to drag the table on (measured over 40 seeded cases:
#: 0.5 b1 4 beyond the stroke, 1 b1 0, 2 b1 10, 3 b1 21)
BRAKE_SHORTEST_LAGS = 1.0
#: the loop's residual at the brake's end, in |v|·b1 (m per m/s·s): what the inverse leaves
#: out (the valve lag's fourth-derivative term, the specimen's own mode: the moving mass is
#: taken as one body) carries the table past the planned rest; the stroke check adds
#: 0.3·|v|·b1 to the brake's distance (0.15 left 4 of 40 seeded cases beyond the stroke,
#: 0.3 none; tests/test_stroke_stop.py)
BRAKE_RESIDUAL_LAGS = 0.3


def stroke_brake(
    params, gains=None, limits=None
) -> tuple[float, tuple[float, float, float], float]:
    """The stroke stop's peak deceleration (m/s²) and the loop's inverse (the coefficients
    b of :class:`stsi_hil.run.program.Brake`) from a table's
    :class:`~stsi_physics.parameters.SystemParameters`.

    Deceleration: the force the actuator can deliver over the moving mass,
    (2/3)·Ps·A / (Mt + specimen mass) (:data:`BRAKE_PRESSURE_FRACTION`; Ps the declared
    ``[limits] supply_pressure`` or :data:`DEFAULT_SUPPLY_PRESSURE`): 4.1 m/s² for NBUT
    with its 6.5 t SDOF specimen, 3.0 m/s² for EERC with its 31 t one — not the 1 g that
    was assumed (:data:`BRAKE_ACCELERATION`). A declared acceleration limit
    (``limits.acceleration``) lowers it.

    Inverse: with the P loop's flow Q = K0·(r − x) (K0 with the run's ``gains.Gp``), the
    oil column Ka·Ṗ = Q − A·ẋ − Cl·P (thesis Eq. 3.10) and the moving mass as one body,
    M·ẍ = A·P − Ct·ẋ, the reference that makes the table follow x is
    r = x + (A/K0)·[ẋ + (Cl·(Mẍ + Ctẋ) + Ka·(Mx⃛ + Ctẍ))/A²], and the valve's lag Td
    (or 2ζ/ω of a second-order valve) adds Td·ṙ to the command (its term in the fourth
    derivative is left out: the sin² deceleration steps there)."""
    mass = float(params.Mt) + float(params.specimen_mass)
    ps = float(params.limits.get("supply_pressure") or DEFAULT_SUPPLY_PRESSURE)
    acc = BRAKE_ACCELERATION
    A = float(params.A)
    if A > 0 and mass > 0:
        acc = BRAKE_PRESSURE_FRACTION * ps * A / mass
    if limits is not None and math.isfinite(limits.acceleration):
        acc = min(acc, float(limits.acceleration))
    gp = float(gains.Gp) if gains is not None else float(params.Gp)
    k0 = float(params.K0) * (gp / float(params.Gp) if params.Gp else 1.0)
    if not (k0 > 0 and A > 0):
        return acc, (0.0, 0.0, 0.0), 0.0
    ka, cl, ct = float(params.Ka), float(params.Cl), float(params.Ct)
    a2 = A * A
    c1 = (1.0 + cl * ct / a2) * A / k0
    c2 = (cl * mass + ka * ct) / a2 * A / k0
    c3 = ka * mass / a2 * A / k0
    td = float(params.Td)
    if params.valve_fn > 0:
        td = 2.0 * float(params.valve_zeta) / (2.0 * math.pi * float(params.valve_fn))
    b = (c1 + td, c2 + td * c1, c3 + td * c2)
    return acc, b, BRAKE_SHORTEST_LAGS * b[0]


def stroke_margin(inverse) -> float:
    """s: the stroke check's allowance for the loop's residual, per m/s of velocity
    (:data:`BRAKE_RESIDUAL_LAGS` loop lags b1)."""
    return BRAKE_RESIDUAL_LAGS * float(inverse[0])


@dataclass(frozen=True)
class Check:
    """One declared interlock.

    Attributes
    ----------
    name : str
        What the operator reads (``stroke``, ``following_error``, ``sensor``).
    signal : str
        The monitored signal (:data:`SIGNALS`) it compares.
    bound : float
        Trips when the signal exceeds it (SI).
    tier : Tier
    unit : str
        Engineering unit shown (``mm``).
    scale : float
        Display value = SI value × scale.
    what : str
        The signal in words, for the console and the messages.
    """

    name: str
    signal: str
    bound: float
    tier: Tier
    unit: str = ""
    scale: float = 1.0
    what: str = ""

    def __post_init__(self):
        if self.signal not in _IX:
            raise ValueError(f"check {self.name!r}: unknown signal {self.signal!r}")
        if not self.bound >= 0 or not math.isfinite(self.bound):
            raise ValueError(f"check {self.name!r}: bound must be finite and >= 0")

    def number(self, si: float) -> str:
        """An SI value of this check's signal as a number in its engineering unit."""
        if self.unit in _COUNTS:
            return f"{int(round(si))}"
        v = si * self.scale
        return f"{v:.1f}" if abs(v) >= 100 else f"{v:.3f}"

    def shown(self, si: float) -> str:
        """An SI value of this check's signal in its engineering unit."""
        return f"{self.number(si)} {self.unit}".strip()

    @property
    def threshold(self) -> str:
        """The bound as the operator reads it (a count trips at the next whole number)."""
        if self.unit in _COUNTS:
            return f"{int(math.floor(self.bound)) + 1} {self.unit}"
        return self.shown(self.bound)


#: s a device may hold its previous command (ours not taken) before the run trips
COMMANDS_NOT_TAKEN_S = 0.1


def _limit_checks(limits) -> list[Check]:
    """The taper checks of the table's and test's finite limits (stroke, velocity,
    acceleration, following error, valve saturation time)."""
    out = []
    for name, signal, bound, unit, scale, what in (
        ("stroke", "stroke", limits.stroke, "mm", 1e3, "displacement + braking distance"),
        ("velocity", "velocity", limits.velocity, "mm/s", 1e3, "table velocity"),
        ("acceleration", "acceleration", limits.acceleration, "m/s²", 1.0, "acceleration"),
        ("following_error", "following_error", limits.following_error, "mm", 1e3, "|r − x|"),
        (
            "valve_saturation",
            "saturation_time",
            limits.saturation_time,
            "s",
            1.0,
            "time fully open",
        ),
    ):
        if math.isfinite(bound):
            out.append(Check(name, signal, float(bound), Tier.TAPER, unit, scale, what))
    return out


def _loop_checks(limits, period: float) -> list[Check]:
    """The checks of the loop's own conditions: feedback, device state, sensors, link,
    commands taken, supply pressure (``period``: loop period, s)."""
    n = int(limits.feedback_timeout_cycles)
    return [
        # trips on the n-th missing cycle in a row
        Check(
            "feedback_timeout",
            "feedback_missing",
            n - 0.5,
            Tier.CLOSE_VALVE,
            "cycles",
            1.0,
            "cycles without feedback",
        ),
        Check("device_state", "device_not_armed", 0.5, Tier.CLOSE_VALVE, "", 1.0, "not ARMED"),
        Check(
            "sensor",
            "sensor:table_displacement",
            0.5,
            Tier.CLOSE_VALVE,
            "",
            1.0,
            "implausible displacement",
        ),
        Check(
            "sensor_sample",
            "rejected:table_displacement",
            0.5,
            Tier.INDICATE,
            "samples",
            1.0,
            "displacement samples rejected",
        ),
        Check(
            "sensor_intermittent",
            "rejected:table_displacement",
            INTERMITTENT_SAMPLES - 0.5,
            Tier.TAPER,
            "samples",
            1.0,
            "displacement samples rejected",
        ),
        Check(
            "sensor_acceleration",
            "sensor:table_acceleration",
            0.5,
            Tier.TAPER,
            "",
            1.0,
            "implausible acceleration",
        ),
        Check(
            "sensor_pressure",
            "sensor:load_pressure",
            0.5,
            Tier.TAPER,
            "",
            1.0,
            "implausible load pressure",
        ),
        Check("sensor_spool", "sensor:spool", 0.5, Tier.TAPER, "", 1.0, "implausible spool"),
        Check("link", "link_fault", 0.5, Tier.CLOSE_VALVE, "", 1.0, "link fault latched"),
        Check(
            "link_quality",
            "link_bad_run",
            1.5,
            Tier.INDICATE,
            "frames",
            1.0,
            "bad frames in a row",
        ),
        Check(
            "commands_held",
            "commands_held",
            9.5,
            Tier.INDICATE,
            "cycles",
            1.0,
            "commands held by the device",
        ),
        # a device that has held its previous command for a tenth of a second is not
        # taking ours: the loop is open, a taper would not reach the valve
        Check(
            "commands_not_taken",
            "commands_held",
            max(10.0, math.ceil(COMMANDS_NOT_TAKEN_S / period)) - 0.5,
            Tier.CLOSE_VALVE,
            "cycles",
            1.0,
            "commands held by the device in a row",
        ),
        Check("supply_low", "supply_low", 0.5, Tier.INDICATE, "", 1.0, "supply pressure low"),
    ]


def default_checks(limits, *, period: float) -> list[Check]:
    """The interlocks of a run: the table's and test's limits (finite ones only: a limit
    that is not declared has no check) and the loop's own conditions.

    Parameters
    ----------
    limits : stsi_hil.safety.Limits
    period : float
        Loop period (s).
    """
    return _limit_checks(limits) + _loop_checks(limits, period)


def _evaluator(trips, indicators):
    """The checks of one bank as one straight-line function ``(value, peak, latched,
    indicated, floor) -> index of the first tripped check or -1``, in the bank's order
    (highest tier first): per check, its signal's peak kept and its bound compared (a
    float written by ``repr``: the same double); the ``INDICATE`` checks latch and queue
    their crossing. The same tests as a loop over ``(check, signal, bound)`` rows.

    ``floor[i]`` is min(peak, bound) of check i (NaN while an indication is latched): a
    value at or below it changes neither the peak nor trips nor unlatches, so the usual
    cycle costs one comparison per check; above it (or not comparable: NaN, and every
    value while latched), the peak and the bound are compared as before."""

    def head(test: str, i: int, j: int, b: str) -> list[str]:
        # past the floor: the value, the peak kept (and the floor with it), then the bound
        return [
            f"    if {test}:",
            f"        v = s[{j}]",
            f"        if v > pk[{i}]:",
            f"            pk[{i}] = v",
            f"            fl[{i}] = v if v < {b} else {b}",
            f"        if v > {b}:",
        ]

    lines = ["def evaluate(s, pk, latched, indicated, fl):"]
    for i, j, bound in trips:
        b = repr(float(bound))
        lines += head(f"s[{j}] > fl[{i}]", i, j, b) + [f"            return {i}"]
    for i, j, bound in indicators:
        b = repr(float(bound))
        # "not <=": while latched the floor is NaN, so every value (a NaN or -inf one
        # too) reaches the unlatch below, as in the loop: not above the bound unlatches
        lines += head(f"not s[{j}] <= fl[{i}]", i, j, b) + [
            f"            if not latched[{i}]:",
            f"                latched[{i}] = True",
            f"                indicated.append({i})",
            f"            fl[{i}] = nan",
            f"        elif latched[{i}]:",
            f"            latched[{i}] = False",
            f"            fl[{i}] = pk[{i}] if pk[{i}] < {b} else {b}",
        ]
    lines.append("    return -1")
    scope: dict = {"nan": math.nan}
    exec("\n".join(lines), scope)  # noqa: S102 - the bank's own checks, no input text
    return scope["evaluate"]


class InterlockBank:
    """The declared checks evaluated once per cycle.

    Parameters
    ----------
    checks : sequence of Check
    period : float
        Loop period (s).
    brake_acceleration : float
        m/s² the stroke check assumes for braking: a constant deceleration, distance
        v²/(2a), or with ``brake_shortest`` the peak of the stroke stop's brake
        (:meth:`stsi_hil.run.program.Brake.distance`).
    brake_shortest : float, optional
        s: the brake's shortest duration (:func:`stroke_brake`).
    brake_margin : float
        s: the allowance for the loop's residual added per m/s (:func:`stroke_margin`).
    device : drivers.device.Device, optional
        Source of the link and sensor-plausibility signals (its ``stats``, ``faults`` and
        ``link_fault``); without one those signals stay 0.
    model : drivers.monitor.SensorModel, optional
        The table's physics, handed to the device's plausibility monitor (the pressure and
        spool checks need it: :func:`sensor_model`).

    Attributes
    ----------
    value : list of float
        The monitored signals of the last cycle (:data:`SIGNALS` order).
    peak : list of float
        Largest value of each check's signal so far.
    missing : int
        Cycles in a row without fresh feedback (the engine counts them).
    velocity : float
        The table's velocity of the last cycle (m/s, signed).
    indicated : list of int
        Indices of ``INDICATE`` checks that crossed their bound and were not yet reported
        (the engine empties it).
    evaluate : callable
        ``evaluate()``: index of the first tripped check (highest tier first) or -1, the
        peaks and indications updated (set up per bank; ``value``, ``peak`` and
        ``indicated`` are its lists, changed in place, never replaced).
    """

    __slots__ = (
        "checks",
        "value",
        "peak",
        "missing",
        "indicated",
        "detail",
        "_trips",
        "_indicators",
        "_latched",
        "_fs",
        "_T",
        "_inv_2a",
        "_x_prev",
        "_primed",
        "_sat",
        "_held",
        "_stats",
        "_device",
        "_sensor_seen",
        "velocity",
        "_brake",
        "_margin",
        "evaluate",
    )

    def __init__(
        self,
        checks,
        period: float,
        *,
        brake_acceleration: float,
        brake_shortest: float | None = None,
        brake_margin: float = 0.0,
        device=None,
        model=None,
    ):
        self.checks = tuple(checks)
        self._T = float(period)
        self._fs = 1.0 / self._T
        self._inv_2a = 1.0 / (2.0 * brake_acceleration)
        #: (peak deceleration, shortest duration) of the stroke stop's brake, or None
        self._brake = (
            None if brake_shortest is None else (float(brake_acceleration), float(brake_shortest))
        )
        self._margin = float(brake_margin)
        self.value = [0.0] * len(SIGNALS)
        self.peak = [0.0] * len(self.checks)
        self.indicated: list[int] = []
        #: per signal: the last driver message that raised it (sensor signals)
        self.detail: dict[str, str] = {}
        order = sorted(range(len(self.checks)), key=lambda i: -self.checks[i].tier)
        self._trips = tuple(
            (i, _IX[self.checks[i].signal], self.checks[i].bound)
            for i in order
            if self.checks[i].tier > Tier.INDICATE
        )
        self._indicators = tuple(
            (i, _IX[self.checks[i].signal], self.checks[i].bound)
            for i in order
            if self.checks[i].tier == Tier.INDICATE
        )
        self._latched = [False] * len(self.checks)
        #: () -> index (into :attr:`checks`) of the first tripped check, highest tier
        #: first, or -1; ``INDICATE`` checks that crossed their bound go to
        #: :attr:`indicated`. Every check, every call: the bank's checks written out once
        #: as straight-line code (:func:`_evaluator`) on this bank's lists
        self.evaluate = functools.partial(
            _evaluator(self._trips, self._indicators),
            self.value,
            self.peak,
            self._latched,
            self.indicated,
            [min(0.0, c.bound) for c in self.checks],  # min(peak, bound)
        )
        self._device = device
        self._stats = getattr(device, "stats", None)
        mon = getattr(device, "monitor", None)
        if mon is not None and model is not None:
            mon.model = model
        self.reset()

    def reset(self) -> None:
        """Forget the motion history and the sensor reports so far (on arming)."""
        self._primed = False
        self._x_prev = 0.0
        self._sat = 0
        self._held = 0
        self.missing = 0
        self.velocity = 0.0
        st = self._stats
        self._sensor_seen = (st.stuck + st.implausible) if st is not None else 0
        self.detail.clear()
        v = self.value
        for j in range(len(v)):
            v[j] = 0.0

    # ------------------------------------------------------------------ per cycle
    def measure(
        self,
        r: float,
        x: float,
        a: float,
        saturated: bool,
        armed: bool,
        held: bool = False,
        supply_low: bool = False,
        v: float | None = None,
        skipped: int = 0,
    ) -> None:
        """Fill :attr:`value` from one cycle's reference and feedback (``skipped``: device
        cycles since the previous feedback that the loop never saw — a stall)."""
        s = self.value
        if v is None:
            v = (x - self._x_prev) * self._fs / (1 + skipped) if self._primed else 0.0
        self._x_prev = x
        self._primed = True
        self.velocity = v
        av = abs(v)
        brake = self._brake
        if brake is not None:
            # where the stroke stop's brake from here would bring the table to rest (on
            # the other side, when moving inward fast enough)
            # (the table's own deceleration of the moment is not counted on: the check
            # must not jump with the accelerometer; the brake then stops the shorter)
            d = Brake.distance(v, a if a * v > 0.0 else 0.0, *brake)
            d += self._margin * av
            s[0] = max(abs(x), abs(x + d if v > 0.0 else x - d))
        elif x * v <= 0.0:
            s[0] = abs(x)
        else:
            s[0] = abs(x) + v * v * self._inv_2a
        s[1] = av
        s[2] = abs(a)
        s[3] = abs(r - x)
        self._sat = self._sat + 1 if saturated else 0
        s[4] = self._sat * self._T
        s[5] = self.missing
        s[6] = 0.0 if armed else 1.0
        # cycles the loop skipped had no command of ours: the device held through them
        self._held = self._held + 1 + skipped if held else 0
        s[13] = self._held
        s[14] = 1.0 if supply_low else 0.0
        st = self._stats
        if st is not None:
            s[11] = st.bad_run
            if st.stuck + st.implausible != self._sensor_seen:
                self._sensor_reports()
            if self._device.link_fault is not None:
                s[12] = 1.0

    # ------------------------------------------------------------------ slow paths
    def _sensor_reports(self) -> None:
        """New plausibility reports from the driver: count them against their channel (the
        newest reports; the driver keeps only its last few hundred)."""
        st = self._stats
        count = st.stuck + st.implausible
        todo, self._sensor_seen = count - self._sensor_seen, count
        for f in reversed(self._device.faults):
            if todo <= 0:
                break
            if f.code in SENSOR_CHANNELS and f.source == "driver":
                todo -= 1
                ch = f.detail & (PERSISTENT - 1)
                channel = CHANNELS[ch] if 0 <= ch < len(CHANNELS) else CHANNELS[0]
                if ch == 0 and not f.detail & PERSISTENT:
                    sig = "rejected:" + channel  # one sample, rejected: the loop goes on
                else:
                    sig = "sensor:" + channel
                self.value[_IX[sig]] += 1.0
                self.detail.setdefault(sig, f.message)

    def sensor_coverage(self) -> dict[str, str]:
        """Per sensor channel: what judges it, or ``not judged`` and why."""
        mon = getattr(self._device, "monitor", None)
        if mon is None:
            why = "not judged (the device's plausibility monitor is off)"
            return dict.fromkeys(CHANNELS, why)
        return mon.coverage()

    def signal(self, name: str) -> float:
        """The last value of a monitored signal, by name."""
        return self.value[_IX[name]]

    def margins(self) -> dict[str, float]:
        """Peak fraction of each limit used so far (checks of tier ``TAPER``)."""
        return {
            c.name: (self.peak[i] / c.bound if c.bound > 0 else 0.0)
            for i, c in enumerate(self.checks)
            if c.tier == Tier.TAPER
        }
