"""Excitation signals for the table: sine dwell, sine sweep (linear/log), band-limited
random, random-phase multisine, smooth ramps, and the tapers that start and end them at rest.

Every signal is a reference table displacement (m) sampled at ``fs`` (Hz) from t = 0; the
random ones take a ``seed`` and are reproducible. A signal holds at most
:data:`MAX_SAMPLES` samples and no frequency above :data:`NYQUIST_FRACTION` of the
Nyquist frequency ``fs/2`` (:func:`check_frequency`). :mod:`stsi_hil.excitation` builds them by
kind from a test profile or from the compact text form the CLI's ``--input`` accepts.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from stsi_hil.errors import InputDataError, UnitError
from stsi_physics.units import DIMENSIONS, NUMBER, parse_unit, split_quantity

__all__ = [
    "NYQUIST_FRACTION",
    "MAX_SAMPLES",
    "frequency_limit",
    "check_frequency",
    "Excitation",
    "Multisine",
    "time_vector",
    "cosine_taper",
    "sine",
    "sweep",
    "sweep_frequency",
    "band_limited_random",
    "multisine",
    "smooth_ramp",
    "parse_quantity",
    "parse_range",
]


#: The highest frequency a signal may hold, as a fraction of the Nyquist frequency fs/2:
#: 1/1.28, i.e. fs = 2.56·f_max, the convention of dynamic signal analysers (their
#: anti-alias filters pass up to 0.39·fs). Nearer fs/2 a sine has fewer than 2.56 samples a
#: period; at and above fs/2 it aliases: 500 Hz sampled at 1 kHz is all zeros, 999 Hz is a
#: 1 Hz sine.
NYQUIST_FRACTION = 1 / 1.28
#: The most samples a signal may hold (800 MB of float64).
MAX_SAMPLES = 100_000_000


def frequency_limit(fs: float) -> float:
    """The highest frequency (Hz) a signal sampled at ``fs`` may hold."""
    return NYQUIST_FRACTION * fs / 2


def check_frequency(name: str, f: float, fs: float) -> None:
    """Refuse a frequency ``f`` (Hz) a signal at ``fs`` cannot carry without aliasing.

    Raises
    ------
    InputDataError
        Naming ``name``, the limit and why.
    """
    lim = frequency_limit(fs)
    if f > lim:
        raise InputDataError(
            f"{name} {f:g} Hz is above {lim:g} Hz, {NYQUIST_FRACTION:g} of the Nyquist "
            f"frequency ({fs / 2:g} Hz) of a {fs:g} Hz loop: the reference would alias "
            "(fs = 2.56 f_max)"
        )


def time_vector(duration: float, fs: float) -> np.ndarray:
    """Sample instants 0, 1/fs, ... for ``round(duration·fs)`` samples (s)."""
    n = _n_samples(duration, fs)
    return np.arange(n) / fs


def _n_samples(duration: float, fs: float) -> int:
    if not (fs > 0 and math.isfinite(fs)):
        raise InputDataError(f"sample rate must be positive, got {fs!r}")
    if not (duration > 0 and math.isfinite(duration)):
        raise InputDataError(f"duration must be positive, got {duration!r}")
    n = int(round(duration * fs))
    if n < 2:
        raise InputDataError(f"duration {duration:g} s gives fewer than 2 samples at {fs:g} Hz")
    if n > MAX_SAMPLES:
        raise InputDataError(
            f"duration {duration:g} s at {fs:g} Hz is too many samples ({n}; at most {MAX_SAMPLES})"
        )
    return n


def cosine_taper(n: int, fs: float, ramp: float) -> np.ndarray:
    """Window of ``n`` samples rising and falling as half cosines over ``ramp`` s each.

    Multiplying a signal by it makes displacement, velocity and acceleration start and end
    continuously at zero amplitude (a Tukey window).
    """
    w = np.ones(n)
    m = int(round(ramp * fs))
    if m <= 0:
        return w
    m = min(m, n // 2)
    r = 0.5 * (1 - np.cos(np.pi * np.arange(m) / m))
    w[:m] = r
    w[n - m :] = r[::-1]
    return w


def _default_ramp(duration: float, period: float) -> float:
    # two periods of the lowest frequency, at most a tenth of the run
    return min(2.0 * period, 0.1 * duration)


def sine(
    frequency: float,
    duration: float,
    amplitude: float,
    *,
    fs: float,
    ramp: float | None = None,
    phase: float = 0.0,
) -> np.ndarray:
    """Sine dwell: ``amplitude·sin(2πft + phase)`` with cosine ramps in and out.

    Parameters
    ----------
    frequency : float
        Hz.
    duration : float
        s.
    amplitude : float
        Displacement amplitude (m).
    fs : float
        Sample rate (Hz).
    ramp : float, optional
        Ramp length (s) at each end; default two periods, at most 10 % of the duration.
    phase : float
        rad.
    """
    _positive("frequency", frequency)
    check_frequency("frequency", frequency, fs)
    t = time_vector(duration, fs)
    if ramp is None:
        ramp = _default_ramp(duration, 1.0 / frequency)
    return amplitude * np.sin(2 * np.pi * frequency * t + phase) * cosine_taper(t.size, fs, ramp)


def sweep_frequency(
    t: np.ndarray, f_start: float, f_stop: float, duration: float, law: str
) -> np.ndarray:
    """Instantaneous frequency (Hz) of :func:`sweep` at times ``t``."""
    if law == "linear":
        return f_start + (f_stop - f_start) * t / duration
    return f_start * (f_stop / f_start) ** (t / duration)


def sweep(
    f_start: float,
    f_stop: float,
    duration: float,
    amplitude: float,
    *,
    fs: float,
    law: str = "log",
    ramp: float | None = None,
    constant: str = "displacement",
) -> np.ndarray:
    """Sine sweep from ``f_start`` to ``f_stop`` (Hz), linear or logarithmic in frequency.

    Parameters
    ----------
    amplitude : float
        Displacement amplitude (m) when ``constant="displacement"``; acceleration amplitude
        (m/s²) when ``constant="acceleration"`` (displacement amplitude a/(2πf(t))²).
    law : {"log", "linear"}
        Log: the same time per octave; linear: the same time per hertz.
    ramp : float, optional
        Cosine ramp (s) at each end; default two periods of the lower frequency, at most 10 %.
    """
    _positive("f_start", f_start)
    _positive("f_stop", f_stop)
    check_frequency("f_start", f_start, fs)
    check_frequency("f_stop", f_stop, fs)
    if law not in ("log", "linear"):
        raise InputDataError(f"sweep law must be 'log' or 'linear', got {law!r}")
    if constant not in ("displacement", "acceleration"):
        raise InputDataError(
            f"sweep constant must be displacement or acceleration, got {constant!r}"
        )
    t = time_vector(duration, fs)
    if law == "linear":
        ph = 2 * np.pi * (f_start * t + 0.5 * (f_stop - f_start) * t**2 / duration)
    elif f_start == f_stop:
        ph = 2 * np.pi * f_start * t
    else:
        k = math.log(f_stop / f_start) / duration
        ph = 2 * np.pi * f_start * np.expm1(k * t) / k
    amp = amplitude
    if constant == "acceleration":
        amp = amplitude / (2 * np.pi * sweep_frequency(t, f_start, f_stop, duration, law)) ** 2
    if ramp is None:
        ramp = _default_ramp(duration, 1.0 / min(f_start, f_stop))
    return amp * np.sin(ph) * cosine_taper(t.size, fs, ramp)


def band_limited_random(
    f_low: float,
    f_high: float,
    duration: float,
    rms: float,
    *,
    fs: float,
    seed: int | None = 0,
    ramp: float | None = None,
) -> np.ndarray:
    """Gaussian random displacement with a flat spectrum between ``f_low`` and ``f_high``.

    White noise is shaped by zeroing its FFT outside the band, scaled to ``rms`` (m) and
    tapered (default ramp: two periods of ``f_low``, at most 10 %).
    """
    _band(f_low, f_high, fs)
    n = _n_samples(duration, fs)
    rng = np.random.default_rng(seed)
    X = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / fs)
    X[(f < f_low) | (f > f_high)] = 0
    x = np.fft.irfft(X, n)
    if ramp is None:
        ramp = _default_ramp(duration, 1.0 / f_low)
    x *= cosine_taper(n, fs, ramp)
    s = np.sqrt(np.mean(x**2))
    if s == 0:
        raise InputDataError(f"band {f_low:g}-{f_high:g} Hz holds no FFT line at {duration:g} s")
    return x * (rms / s)


@dataclass
class Multisine:
    """A periodic random-phase multisine.

    Attributes
    ----------
    signal : numpy.ndarray
        Displacement (m), ``periods`` whole periods.
    frequencies : numpy.ndarray
        Excited lines (Hz), multiples of 1/period.
    lines : numpy.ndarray
        Their indices in the FFT of one period.
    period_samples : int
        Samples per period.
    fs : float
    """

    signal: np.ndarray
    frequencies: np.ndarray
    lines: np.ndarray
    period_samples: int
    fs: float

    def line_spectrum(self, x: np.ndarray, *, skip_periods: int = 1) -> np.ndarray:
        """Complex amplitude of ``x`` (same sampling) at the excited lines, averaged over
        the whole periods after ``skip_periods`` (no window: no leakage)."""
        n = self.period_samples
        x = np.asarray(x, dtype=float)
        k = x.size // n
        if k <= skip_periods:
            raise InputDataError(f"need more than {skip_periods} whole periods, got {k}")
        blocks = x[skip_periods * n : k * n].reshape(k - skip_periods, n)
        return np.fft.rfft(blocks, axis=1)[:, self.lines].mean(axis=0)


def multisine(
    f_low: float,
    f_high: float,
    period: float,
    rms: float,
    *,
    fs: float,
    periods: int = 1,
    seed: int | None = 0,
) -> Multisine:
    """Random-phase multisine: equal amplitudes on every line k/period in [f_low, f_high].

    Phases are uniform on [0, 2π) from ``seed``. ``period·fs`` must be a whole number so
    every line falls on an FFT bin of one period: no leakage, no window.
    """
    _band(f_low, f_high, fs)
    _positive("period", period)
    n = int(round(period * fs))
    if abs(n - period * fs) > 1e-6 * n or n < 4:
        raise InputDataError(
            f"multisine period {period:g} s must be a whole number of samples at {fs:g} Hz"
        )
    if not isinstance(periods, int | np.integer) or periods < 1:
        raise InputDataError(f"multisine periods must be a positive integer, got {periods!r}")
    if n * periods > MAX_SAMPLES:
        raise InputDataError(
            f"multisine {periods} periods of {n} samples are too many samples (at most {MAX_SAMPLES})"
        )
    df = fs / n
    lines = np.arange(int(math.ceil(f_low / df - 1e-9)), int(math.floor(f_high / df + 1e-9)) + 1)
    lines = lines[(lines > 0) & (lines < n / 2)]
    if lines.size == 0:
        raise InputDataError(
            f"no multisine line between {f_low:g} and {f_high:g} Hz at {df:g} Hz spacing"
        )
    rng = np.random.default_rng(seed)
    X = np.zeros(n // 2 + 1, dtype=complex)
    X[lines] = np.exp(2j * np.pi * rng.random(lines.size))
    one = np.fft.irfft(X, n)
    one *= rms / np.sqrt(np.mean(one**2))
    return Multisine(np.tile(one, periods), lines * df, lines, n, fs)


def smooth_ramp(
    duration: float, displacement: float, *, fs: float, hold: float = 0.0
) -> np.ndarray:
    """Raised-cosine move from 0 to ``displacement`` (m) over ``duration`` s, then ``hold`` s
    at it: zero velocity at both ends."""
    t = time_vector(duration, fs)
    if not (math.isfinite(hold) and t.size + hold * fs <= MAX_SAMPLES):
        raise InputDataError(f"hold {hold:g} s at {fs:g} Hz is too many samples")
    x = displacement * 0.5 * (1 - np.cos(np.pi * t / duration))
    if hold > 0:
        x = np.concatenate([x, np.full(int(round(hold * fs)), float(displacement))])
    return x


def _positive(name: str, v: float) -> None:
    if not (v > 0 and math.isfinite(v)):
        raise InputDataError(f"{name} must be positive, got {v!r}")


def _band(f_low: float, f_high: float, fs: float) -> None:
    _positive("f_low", f_low)
    _positive("f_high", f_high)
    if f_high <= f_low:
        raise InputDataError(
            f"band {f_low:g}-{f_high:g} Hz: the upper frequency must exceed the lower"
        )
    check_frequency("band upper frequency", f_high, fs)


# ---------------------------------------------------------------------------- spec strings

_UNIT = r"[A-Za-z%][A-Za-z0-9%^*/()]*"
_RANGE = re.compile(rf"^\s*({NUMBER})\s*({_UNIT})?\s*(?:-|\.\.)\s*({NUMBER})\s*({_UNIT})?\s*$")


def parse_quantity(
    text: str, dimensions: str | tuple[str, ...], *, where: str = ""
) -> tuple[float, str]:
    """Read ``"7Hz"``, ``"1 mm"``, ``"0.3g"``: the SI value and the dimension it has.

    Parameters
    ----------
    dimensions : str or tuple of str
        Allowed dimension names (:data:`stsi_physics.units.DIMENSIONS`); a bare number is taken
        in SI of the first.

    Raises
    ------
    InputDataError
        With ``where`` and the text, if unreadable or of another dimension.
    """
    dims = (dimensions,) if isinstance(dimensions, str) else tuple(dimensions)
    q = split_quantity(text)
    if q is None:
        raise InputDataError(f"{where}{text!r} is not a number with a unit")
    return _to_si(q[0], q[1], dims, where, text)


def _to_si(
    value: float, unit: str | None, dims: tuple[str, ...], where: str, text: str
) -> tuple[float, str]:
    if not unit:
        return value, dims[0]
    try:
        u = parse_unit(unit)
    except UnitError as err:
        raise InputDataError(f"{where}{text!r}: {err}") from None
    for d in dims:
        if tuple(DIMENSIONS[d]) == tuple(u.dim):
            return value * u.scale, d
    raise InputDataError(f"{where}{text!r}: expected a {' or '.join(dims)}")


def parse_range(text: str, dim: str, where: str = "") -> tuple[float, float]:
    """Read a range ``"0.5-40Hz"`` (or ``0.5..40 Hz``) of one dimension as SI values."""
    m = _RANGE.match(text)
    if not m:
        raise InputDataError(f"{where}{text!r} is not a range like 0.5-40Hz")
    u1, u2 = m.group(2), m.group(4)
    if u1 and u2 and u1 != u2:
        raise InputDataError(f"{where}{text!r}: both ends need the same unit")
    unit = u2 or u1
    a, _ = _to_si(float(m.group(1)), unit, (dim,), where, text)
    b, _ = _to_si(float(m.group(3)), unit, (dim,), where, text)
    return a, b


@dataclass
class Excitation:
    """A reference table displacement and where it came from.

    Attributes
    ----------
    displacement : numpy.ndarray
        Reference table displacement (m) at ``fs``.
    fs : float
        Sample rate (Hz).
    description : str
        The spec or record it was made from.
    meta : dict
        Kind-specific facts (e.g. multisine lines, record PGA).
    """

    displacement: np.ndarray
    fs: float
    description: str
    meta: dict = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.displacement.size) / self.fs

    @property
    def duration(self) -> float:
        return self.displacement.size / self.fs
