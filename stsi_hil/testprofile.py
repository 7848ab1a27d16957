"""Test profiles (``profiles/tests/*.toml``): what the controller runs.

```toml
[test]
name = "nbut-random-frf"
kind = "random"                # sine_dwell | sine_sweep | random | multisine | earthquake
description = "…"

[signal]                       # every value with its unit; keys depend on kind (below)
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 40, unit = "Hz" }
rms = { value = 1, unit = "mm" }
duration = { value = 60, unit = "s" }
seed = 3
ramp_in = { value = 2, unit = "s" }     # cosine ramps at both ends (all kinds)
ramp_out = { value = 2, unit = "s" }

[controller]                   # optional; defaults from the table profile
loop_rate = { value = 1000, unit = "Hz" }
Gp = { value = 1.67, unit = "1" }
Ki = { value = 0, unit = "1/s" }
Kd = { value = 0, unit = "s" }
Tf = { value = 0, unit = "s" }
Kvf = { value = 0, unit = "s" }
Kaf = { value = 0, unit = "s^2" }

[frf]                          # optional
method = "welch"               # welch | multisine | none
resolution = { value = 0.25, unit = "Hz" }
overlap = 0.5
window = "hann"
f_min = { value = 0.5, unit = "Hz" }
f_max = { value = 40, unit = "Hz" }

[compensation]                 # optional: stsi compensate (docs/compensation.md)
quantity = "acceleration"      # displacement | acceleration | both: replicated and judged
weight = 0.5                   # both: the acceleration's share of the judged error
target_error = { value = 10, unit = "%" }   # stop at this in-band NRMS error
gain_limit = 100               # largest |L|
lambda = 1e-6                  # regularization of the inverse
alpha = 1.0                    # iteration gain
iterations = 5                 # most drive updates
f_min = { value = 0, unit = "Hz" }          # band of the inverse
f_max = { value = 30, unit = "Hz" }
crossover = { value = 8, unit = "Hz" }      # displacement below, acceleration above

[limits]                       # optional tightenings of the table's limits
following_error = { value = 10, unit = "mm" }
saturation_time = { value = 0.5, unit = "s" }
feedback_timeout_cycles = 5

[stop]                         # optional: how a stop tapers the amplitude to the test's mean
window = { value = 6, unit = "s" }        # program stop, abort (default: 3 periods of the
trip_window = { value = 1.5, unit = "s" } # lowest band frequency, 1 … 8 s; a trip: 1/4 of it)

[level]                        # optional: what the operator's level step may do
min = { value = 10, unit = "%" }
max = { value = 100, unit = "%" }
step = { value = 10, unit = "%" }
```

A stop tapers the dynamic part of the reference to the test's mean (:mod:`stsi_hil.run.program`)
over ``[stop] window``; without it the window is :data:`STOP_PERIODS` periods of the test's
lowest band frequency (:meth:`TestProfile.lowest_frequency`), bounded to
:data:`STOP_WINDOW_BOUNDS`, and a limit trip tapers over a quarter of it (at least
:data:`TRIP_WINDOW_MIN`). A window longer than the test, or a trip window longer than the
stop window, is refused.

Signal keys by kind (:data:`KINDS`, declared like every profile with
:mod:`stsi_physics.schema`): ``sine_dwell`` frequency, amplitude, duration; ``sine_sweep``
f_start, f_stop, amplitude, duration, law ("log"/"linear"); ``random`` f_low, f_high, rms,
duration, seed; ``multisine`` f_low, f_high, period, periods, rms, seed; ``earthquake``
record (a file path relative to the profile, a shipped record name, or a
``kanai-tajimi:…`` spec), scale (1), and optionally pga or peak_displacement. The signal
itself is made by :func:`stsi_hil.excitation.build`.

:func:`check_test` refuses what each key allows but the keys together do not, before any
device is opened: a frequency above :data:`~stsi_hil.signals.NYQUIST_FRACTION` of the
loop's Nyquist frequency (it would alias), ramps longer than the signal, more samples than
:data:`~stsi_hil.signals.MAX_SAMPLES`, a multisine period that is no whole number of
samples, ``[frf] f_min`` not below ``f_max``, a limit of 0, fewer than one feedback cycle.
The profile's ``name`` becomes part of run-log names: it is a
:func:`~stsi_physics.schema.name_problem`-free name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stsi_hil import excitation
from stsi_hil.errors import ERRORS, ProfileError
from stsi_hil.pid import PIDGains
from stsi_hil.signals import MAX_SAMPLES, NYQUIST_FRACTION, Excitation, frequency_limit
from stsi_physics.parameters import SystemParameters
from stsi_physics.schema import (
    Section,
    check_sections,
    declare,
    read_section,
    read_toml,
    resolve,
)

__all__ = [
    "TestProfile",
    "load_test_profile",
    "read_signal",
    "KINDS",
    "RAMP_KEYS",
    "SIGNAL_POSITIVE",
    "FRF_KEYS",
    "COMPENSATION_KEYS",
    "LIMIT_POSITIVE",
    "check_test",
    "STOP_PERIODS",
    "STOP_WINDOW_BOUNDS",
    "TRIP_WINDOW_MIN",
    "lowest_band_frequency",
]

#: a default stop window holds this many periods of the test's lowest band frequency …
STOP_PERIODS = 3.0
#: … bounded to this range (s): a lightly damped specimen needs about a second to follow an
#: amplitude change without ringing (docs/controller.md, "Stops")
STOP_WINDOW_BOUNDS = (1.0, 8.0)
#: shortest default trip window (s); the default is a quarter of the stop window
TRIP_WINDOW_MIN = 0.25
#: the level range and step when the profile declares none (%)
LEVEL_DEFAULTS = {"min": 10.0, "max": 100.0, "step": 10.0}
#: no level above this (%), whatever a profile declares
LEVEL_CEILING = 200.0

_HEAD = declare("""
    name         name                                              optional  profile name (default: the file stem)
    kind         sine_dwell|sine_sweep|random|multisine|earthquake  required  the signal
    description  text                                              optional  what the test is for
""")
RAMP_KEYS = declare("""
    ramp_in   time  optional  cosine ramp at the start
    ramp_out  time  optional  cosine ramp at the end
""")
#: [signal] keys by kind
KINDS: dict[str, Section] = {
    "sine_dwell": declare("""
        frequency  frequency  required  dwell frequency
        amplitude  length     required  displacement amplitude
        duration   time       required  length of the dwell
    """),
    "sine_sweep": declare("""
        f_start    frequency   required  start frequency
        f_stop     frequency   required  stop frequency
        amplitude  length      required  displacement amplitude
        duration   time        required  length of the sweep
        law        log|linear  optional  the same time per octave, or per hertz
    """),
    "random": declare("""
        f_low     frequency  required  lower band edge
        f_high    frequency  required  upper band edge
        rms       length     required  rms displacement
        duration  time       required  record length
        seed      integer    optional  random seed
    """),
    "multisine": declare("""
        f_low    frequency  required  lowest excited line
        f_high   frequency  required  highest excited line
        period   time       required  period (a whole number of samples)
        rms      length     required  rms displacement
        periods  integer    optional  number of periods (default 10)
        seed     integer    optional  random seed of the phases
    """),
    "earthquake": declare("""
        record             path          required  record file, shipped record name or kanai-tajimi spec
        scale              number        optional  factor on the displacement
        pga                acceleration  optional  scale the record to this peak ground acceleration
        peak_displacement  length        optional  scale the displacement to this peak
    """),
}
#: signal values that must be positive (every other must not be negative)
SIGNAL_POSITIVE = ("frequency", "f_start", "f_stop", "f_low", "f_high")
SIGNAL_POSITIVE += ("duration", "period", "amplitude", "rms")
_CONTROLLER = declare("""
    loop_rate  frequency     optional  controller sample rate (50 Hz … 10 kHz)
    Gp         dimensionless  optional  proportional gain
    Ki         frequency     optional  integral gain
    Kd         time          optional  derivative gain
    Tf         time          optional  derivative filter time constant
    Kvf        time          optional  velocity feed-forward
    Kaf        time_squared  optional  acceleration feed-forward
""")
FRF_KEYS = declare("""
    method      welch|multisine|none  optional  FRF estimator
    resolution  frequency             optional  Welch line spacing
    overlap     number                optional  Welch segment overlap, 0 … <1
    window      text                  optional  Welch window
    f_min       frequency             optional  lowest line kept
    f_max       frequency             optional  highest line kept
""")
_LIMITS = declare("""
    following_error          length        optional  largest |reference − table displacement|
    saturation_time          time          optional  longest continuous valve saturation
    stroke                   length        optional  half stroke (tighter than the table's)
    velocity                 velocity      optional  table velocity limit
    acceleration             acceleration  optional  table acceleration limit
    feedback_timeout_cycles  integer       optional  cycles without feedback before a trip
""")
#: [compensation]: what ``stsi compensate`` replicates and how (its flags override them)
COMPENSATION_KEYS = declare("""
    quantity      displacement|acceleration|both  optional  what the drive iteration replicates and stops on
    weight        number         optional  both: the acceleration's share of the judged error (0 … 1)
    target_error  dimensionless  optional  stop at this in-band NRMS error
    gain_limit    number         optional  largest |L| of the inverse (≥ 1)
    lambda        number         optional  regularization λ of the inverse
    alpha         number         optional  iteration gain
    iterations    integer        optional  most drive updates
    f_min         frequency      optional  band start of the inverse
    f_max         frequency      optional  band end of the inverse
    crossover     frequency      optional  displacement error below, acceleration error above
""")
_STOP = declare("""
    window       time  optional  taper of a program stop or abort to the test's mean
    trip_window  time  optional  taper after a limit trip (at most the window)
""")
_LEVEL = declare("""
    min   in:%  optional  lowest level an operator may step to
    max   in:%  optional  highest level an operator may step to
    step  in:%  optional  one level step
""")
_SECTIONS = ("test", "signal", "controller", "frf", "compensation", "limits", "stop", "level")
#: limits that must be positive (0 would trip at once or refuse every reference)
LIMIT_POSITIVE = ("following_error", "stroke", "velocity", "acceleration")
#: the [signal] keys holding the highest frequency of each kind
_TOP_FREQUENCY = {
    "sine_dwell": ("frequency",),
    "sine_sweep": ("f_start", "f_stop"),
    "random": ("f_high",),
    "multisine": ("f_high",),
}


@dataclass
class TestProfile:
    """A loaded test profile; :meth:`reference` builds the demanded displacement."""

    __test__ = False  # not a pytest class

    name: str
    path: Path
    kind: str
    signal: dict
    controller: dict = field(default_factory=dict)
    frf: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)
    compensation: dict = field(default_factory=dict)
    text: str = ""
    description: str = ""
    stop: dict = field(default_factory=dict)
    level: dict = field(default_factory=lambda: dict(LEVEL_DEFAULTS))

    def loop_rate(self, default: float = 1000.0) -> float:
        return float(self.controller.get("loop_rate", default))

    def gains(self, p: SystemParameters) -> PIDGains:
        c = self.controller
        return PIDGains(
            Gp=c.get("Gp", p.Gp),
            CF=p.CF,
            Ki=c.get("Ki", 0.0),
            Kd=c.get("Kd", 0.0),
            Tf=c.get("Tf", 0.0),
            Kvf=c.get("Kvf", 0.0),
            Kaf=c.get("Kaf", 0.0),
        )

    def duration(self) -> float | None:
        """The test's length (s) as declared, or None where only the signal tells
        (earthquake records)."""
        sig = self.signal
        if "duration" in sig:
            return float(sig["duration"])
        if self.kind == "multisine":
            return float(sig["period"]) * int(sig.get("periods", 10))
        return None

    def lowest_frequency(self, reference=None, fs: float | None = None) -> float:
        """The test's lowest band frequency (Hz): the dwell frequency, the lower end of a
        sweep or band, or for a record the frequency below which a tenth of its
        displacement power lies (``reference`` at ``fs`` is needed then)."""
        sig = self.signal
        if self.kind == "sine_dwell":
            return float(sig["frequency"])
        if self.kind == "sine_sweep":
            return float(min(sig["f_start"], sig["f_stop"]))
        if "f_low" in sig:
            return float(sig["f_low"])
        if reference is None or fs is None:
            raise ValueError(f"{self.path}: a {self.kind} test's band needs its reference")
        return lowest_band_frequency(reference, fs)

    def stop_windows(self, reference, fs: float) -> tuple[float, float]:
        """(stop window, trip window) in s for the test's reference at ``fs``.

        Raises
        ------
        ProfileError
            A declared window longer than the test, or a trip window longer than the stop
            window (one line naming the file and key).
        """
        n = len(reference)
        length = n / fs
        declared = self.stop.get("window")
        if declared is None:
            f_low = self.lowest_frequency(reference, fs)
            lo, hi = STOP_WINDOW_BOUNDS
            window = min(max(STOP_PERIODS / f_low, lo), hi, length)
        else:
            window = float(declared)
        if window > length + 0.5 / fs:
            raise ProfileError(
                f"{self.path}: [stop] window {window:g} s is longer than the test ({length:g} s)"
            )
        trip = self.stop.get("trip_window")
        if trip is None:
            trip = min(max(window / 4, TRIP_WINDOW_MIN), window)
        elif trip > window:
            raise ProfileError(
                f"{self.path}: [stop] trip_window {trip:g} s is longer than the stop window "
                f"({window:g} s): a trip must taper faster than a stop"
            )
        if min(window, trip) * fs < 2:
            raise ProfileError(
                f"{self.path}: [stop] a window of {min(window, trip):g} s is shorter than two "
                f"loop periods"
            )
        return float(window), float(trip)

    def reference(self, fs: float) -> Excitation:
        """The demanded table displacement (m) at ``fs`` as an Excitation."""
        values = {"periods": 10, **self.signal, "ramp": self.signal.get("ramp_in")}
        if self.kind == "multisine":
            values["fade_in"] = True
        if "record" in values:  # a file next to the profile, else a shipped name or a spec
            cand = self.path.parent / values["record"]
            values["record"] = str(cand) if cand.is_file() else values["record"]
        try:
            x, meta = excitation.build(self.kind, values, fs)
        except ERRORS as err:
            raise ProfileError(f"{self.path}: [signal] {err}") from None
        return Excitation(x, fs, f"{self.name} ({self.kind})", meta)


def lowest_band_frequency(x, fs: float, fraction: float = 0.1) -> float:
    """The frequency (Hz) below which ``fraction`` of the displacement power of ``x`` lies
    (its mean removed), at least one line of its spectrum."""
    x = np.asarray(x, dtype=float)
    X = np.abs(np.fft.rfft(x - x.mean())) ** 2
    f = np.fft.rfftfreq(x.size, 1.0 / fs)
    cum = np.cumsum(X[1:])
    if cum.size == 0 or cum[-1] <= 0:
        return float(fs / max(x.size, 1))
    i = int(np.searchsorted(cum, fraction * cum[-1]))
    return float(max(f[1 + min(i, cum.size - 1)], f[1]))


def _read_level(path: Path, data) -> dict:
    level = {
        **LEVEL_DEFAULTS,
        **read_section(path, "[level]", data.get("level", {}), _LEVEL),
    }
    lo, hi, step = level["min"], level["max"], level["step"]
    if not 0 < lo <= 100 <= hi <= LEVEL_CEILING:
        raise ProfileError(
            f"{path}: [level] needs 0 % < min <= 100 % <= max <= {LEVEL_CEILING:g} %, "
            f"got min {lo:g} %, max {hi:g} %"
        )
    if not step > 0 or (hi > lo and step > hi - lo):
        raise ProfileError(
            f"{path}: [level] step must be positive and at most max - min ({hi - lo:g} %), "
            f"got {step:g} %"
        )
    return level


def _read_stop(path: Path, data, duration: float | None) -> dict:
    stop = read_section(
        path, "[stop]", data.get("stop", {}), _STOP, positive=("window", "trip_window")
    )
    w, tw = stop.get("window"), stop.get("trip_window")
    if duration is not None and w is not None and w > duration:
        raise ProfileError(
            f"{path}: [stop] window {w:g} s is longer than the test ({duration:g} s)"
        )
    if tw is not None and tw > (w if w is not None else STOP_WINDOW_BOUNDS[1]):
        raise ProfileError(
            f"{path}: [stop] trip_window {tw:g} s is longer than the stop window: a trip must "
            "taper faster than a stop"
        )
    return stop


def read_signal(path: Path, where: str, raw, kind: str, *, required: bool = True) -> dict:
    """A ``[signal]`` table of ``kind`` (SI values), e.g. a profile's or a step's overrides."""
    return read_section(
        path,
        where,
        raw,
        {**KINDS[kind], **RAMP_KEYS},
        positive=SIGNAL_POSITIVE,
        context=f" for kind {kind!r}",
        required=required,
    )


def load_test_profile(name_or_path: str | Path) -> TestProfile:
    """Load and check a test profile.

    Raises
    ------
    ProfileError
        One line naming the file, section and key.
    """
    path = resolve(name_or_path, "tests", "test")
    data, text = read_toml(path)
    check_sections(path, data, _SECTIONS)
    head = read_section(path, "[test]", data.get("test", {}), _HEAD)
    kind = head["kind"]
    signal = read_signal(path, "[signal]", data.get("signal", {}), kind)
    ctl = read_section(
        path, "[controller]", data.get("controller", {}), _CONTROLLER, positive=("Gp",)
    )
    if "loop_rate" in ctl and not 50 <= ctl["loop_rate"] <= 10_000:
        raise ProfileError(
            f"{path}: [controller] loop_rate must be 50 Hz … 10 kHz, got {ctl['loop_rate']:g} Hz"
        )
    frf = read_section(path, "[frf]", data.get("frf", {}), FRF_KEYS, positive=("resolution",))
    if not 0 <= frf.get("overlap", 0.0) < 1:
        raise ProfileError(
            f"{path}: [frf] overlap must be a number in [0, 1), got {frf['overlap']!r}"
        )
    limits = read_section(
        path, "[limits]", data.get("limits", {}), _LIMITS, positive=LIMIT_POSITIVE
    )
    comp = read_section(path, "[compensation]", data.get("compensation", {}), COMPENSATION_KEYS)
    if not 0 <= comp.get("weight", 0.0) <= 1:
        raise ProfileError(f"{path}: [compensation] weight must be 0 … 1, got {comp['weight']!r}")
    if comp.get("gain_limit", 1.0) < 1:
        raise ProfileError(
            f"{path}: [compensation] gain_limit must be ≥ 1, got {comp['gain_limit']!r}"
        )
    if comp.get("alpha", 1.0) <= 0:
        raise ProfileError(f"{path}: [compensation] alpha must be > 0, got {comp['alpha']!r}")
    tp = TestProfile(
        name=head.get("name", path.stem),
        path=path,
        kind=kind,
        signal=signal,
        controller=ctl,
        frf=frf,
        limits=limits,
        compensation=comp,
        text=text,
        description=head.get("description", ""),
        level=_read_level(path, data),
    )
    tp.stop = _read_stop(path, data, tp.duration())
    check_test(tp)
    return tp


def _signal_length(kind: str, sig: dict) -> tuple[float, str] | None:
    """The signal's length (s) and the key that sets it, where the profile fixes it."""
    if kind in ("sine_dwell", "sine_sweep", "random"):
        return sig["duration"], "duration"
    if kind == "multisine":
        return sig["period"] * sig.get("periods", 10), "periods"
    return None  # an earthquake's length is its record's


def check_test(tp: TestProfile, path: Path | str | None = None, where: str = "") -> None:
    """Refuse a test profile whose keys do not fit together (module docstring).

    Parameters
    ----------
    tp : TestProfile
        The profile (a certification step's, with its overrides merged).
    path, where : optional
        The file and the prefix the messages name (default: the profile's own file).

    Raises
    ------
    ProfileError
        ``path: [section] key: what is wrong`` on one line.
    """
    path = tp.path if path is None else path
    fs = tp.loop_rate()
    sig = tp.signal

    def fail(section: str, key: str, message: str):
        raise ProfileError(f"{path}: {where}[{section}] {key}: {message}")

    lim = frequency_limit(fs)
    for key in _TOP_FREQUENCY.get(tp.kind, ()):
        if sig[key] > lim:
            fail(
                "signal",
                key,
                f"{sig[key]:g} Hz is above {lim:g} Hz, {NYQUIST_FRACTION:g} of the Nyquist "
                f"frequency ({fs / 2:g} Hz) of the {fs:g} Hz loop: the reference would alias "
                "(fs = 2.56 f_max)",
            )
    if tp.kind in ("random", "multisine") and sig["f_low"] >= sig["f_high"]:
        fail("signal", "f_low", f"{sig['f_low']:g} Hz is not below f_high ({sig['f_high']:g} Hz)")
    if tp.kind == "multisine":
        n = sig["period"] * fs
        if n < 4 or abs(n - round(n)) > 1e-6 * n:
            fail(
                "signal",
                "period",
                f"{sig['period']:g} s is no whole number of samples at {fs:g} Hz",
            )
        if sig.get("periods", 10) < 1:
            fail("signal", "periods", "must be at least 1")
    if tp.kind == "earthquake" and "pga" in sig and "peak_displacement" in sig:
        fail("signal", "pga", "give at most one of pga and peak_displacement")
    length = _signal_length(tp.kind, sig)
    if length is not None:
        seconds, key = length
        if seconds * fs > MAX_SAMPLES:
            fail(
                "signal",
                key,
                f"{seconds:g} s at {fs:g} Hz is {seconds * fs:.3g} samples (at most {MAX_SAMPLES:.3g})",
            )
        if seconds * fs < 2:
            fail("signal", key, f"{seconds:g} s at {fs:g} Hz is fewer than 2 samples")
        ramp_in = sig.get("ramp_in", 0.0)
        ramp_out = sig.get("ramp_out", ramp_in)  # the reference ramps out over ramp_in too
        if ramp_in + ramp_out > seconds:
            which = "ramp_in" if "ramp_in" in sig else "ramp_out"
            fail(
                "signal",
                which,
                f"ramps of {ramp_in:g} s in and {ramp_out:g} s out are longer than the "
                f"{seconds:g} s signal",
            )
    f_min, f_max = tp.frf.get("f_min"), tp.frf.get("f_max")
    if f_min is not None and f_max is not None and f_min >= f_max:
        fail("frf", "f_min", f"{f_min:g} Hz is not below f_max ({f_max:g} Hz)")
    for key in ("f_min", "f_max", "resolution"):
        if tp.frf.get(key, 0.0) > fs / 2:
            fail("frf", key, f"{tp.frf[key]:g} Hz is above the Nyquist frequency ({fs / 2:g} Hz)")
    if tp.limits.get("feedback_timeout_cycles", 1) < 1:
        fail("limits", "feedback_timeout_cycles", "must be at least 1 (a cycle without feedback)")
