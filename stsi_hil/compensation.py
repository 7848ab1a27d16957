"""Command pre-amplification and drive iteration (time waveform replication).

A position-controlled table reproduces its reference only inside its bandwidth; with a
flexible specimen the closed-loop FRF H = X_t/R has a deep dip at the specimen's
fixed-base frequency (the table cancels its own motion there), so the specimen is not
excited as the earthquake asks. The remedy the field uses is to run a *drive* d that is
not the target displacement t but one that makes the table reproduce t:

* **pre-amplification** (one shot): d = L·t with the regularized inverse
  L = conj(H)/(|H|² + λ), gain-limited to ``gain_limit`` and rolled off smoothly outside
  the band where H is known (coherence good);
* **iteration**: d_{k+1} = d_k + α·L·(t − y_k), which converges per line when
  |1 − α·H·L| < 1, i.e. also with a model phase error below 90°.

Every drive is checked before it runs (:func:`check_drive`): predicted with the nonlinear
plant (:mod:`sim_backend.plant`) against the valve (opening / flow), stroke, velocity and
acceleration limits. An over-limit
drive is refused with the limit, the time and the value (:class:`DriveRefused`), or run
clipped when asked, with a warning.

The iteration sees the table only through a *runner*: ``runner(drive) -> response``, a
callable that runs a drive (m, at the loop rate) and returns a dict with ``time``,
``table_displacement`` (m, about the starting position), ``table_acceleration`` (m/s²),
``command`` (fraction of full opening) and ``saturated`` (bool per sample).
:func:`plant_runner` runs the offline closed loop; :func:`device_runner` runs the drive on
a device through :class:`stsi_hil.controller.Controller`. The same :func:`iterate` drives
both.

Example
-------
>>> p = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0)      # doctest: +SKIP
>>> L = CompensationFilter.from_model(p)                               # doctest: +SKIP
>>> result = iterate(target, L, plant_runner(p), params=p, fs=1000.0)  # doctest: +SKIP
"""

from __future__ import annotations

import math
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import signal

from sim_backend.plant import PlantEffects, simulate_closed_loop
from stsi_hil import model
from stsi_hil.controller import Controller, abort_on_signals
from stsi_hil.errors import StsiError
from stsi_hil.measure import delay, nrms
from stsi_hil.runlog import free_run_path, read_run
from stsi_hil.safety import Limits
from stsi_physics.parameters import SystemParameters, same_configuration

__all__ = [
    "CompensationError",
    "DriveRefused",
    "DriveWarning",
    "CompensationFilter",
    "regularized_inverse",
    "check_drive",
    "DriveCheck",
    "metrics",
    "iterate",
    "IterationResult",
    "plant_runner",
    "PlantRunner",
    "device_runner",
    "Runner",
    "QUANTITIES",
    "band_limited",
    "target_acceleration",
    "noise_floor",
]

#: what the iteration can replicate and judge (:func:`iterate`'s ``quantity``)
QUANTITIES = ("displacement", "acceleration", "both")

#: runner(drive) -> response dict (see the module docstring)
Runner = Callable[[np.ndarray], dict]


class CompensationError(StsiError, ValueError):
    """Bad compensation input (FRF, band, options)."""


class DriveRefused(StsiError, ValueError):
    """A drive would exceed a table limit; the message names limit, time and value."""

    def __init__(self, message: str, *, limit: str, time: float, value: float, bound: float):
        super().__init__(message)
        self.limit, self.time, self.value, self.bound = limit, time, value, bound


class DriveWarning(UserWarning):
    """A drive was clipped to the limits on request."""


# ------------------------------------------------------------------ the inverse filter
def regularized_inverse(H, lam: float, gain_limit: float = math.inf) -> np.ndarray:
    """L = conj(H)/(|H|² + λ), its magnitude limited to ``gain_limit`` (phase kept).

    Parameters
    ----------
    H : array_like of complex
        FRF (drive → table displacement, m/m).
    lam : float
        Regularization λ ≥ 0 (same unit as |H|², here dimensionless).
    gain_limit : float
        Largest |L| (dimensionless); ``inf`` = none.
    """
    H = np.asarray(H, dtype=complex)
    if lam < 0 or not gain_limit > 0:
        raise CompensationError(f"need lambda >= 0 and gain limit > 0 (got {lam}, {gain_limit})")
    den = np.abs(H) ** 2 + lam
    with np.errstate(divide="ignore", invalid="ignore"):
        L = np.where(den > 0, np.conj(H) / np.where(den > 0, den, 1.0), 0.0)
    mag = np.abs(L)
    over = mag > gain_limit
    L[over] *= gain_limit / mag[over]
    return L


def _cosine_step(x: np.ndarray) -> np.ndarray:
    """0 for x ≤ 0, 1 for x ≥ 1, raised cosine between."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


@dataclass
class CompensationFilter:
    """Regularized, gain-limited inverse of a drive → table displacement FRF.

    Attributes
    ----------
    frequency_hz : numpy.ndarray
        Lines where H is known (Hz, increasing).
    response : numpy.ndarray
        H on those lines (m/m).
    coherence : numpy.ndarray or None
        γ² per line (measured FRFs); lines below ``min_coherence`` are outside the band.
    band : (float, float)
        Band (Hz) in which L is the regularized inverse; below it L blends to 1 (a position
        loop passes the lowest frequencies), above it L rolls off to 0 over ``rolloff``
        octaves, so nothing the FRF does not describe is amplified.
    gain_limit : float
        Largest |L| (default 4×).
    lam : float
        Regularization λ.
    """

    frequency_hz: np.ndarray
    response: np.ndarray
    coherence: np.ndarray | None = None
    band: tuple[float, float] = (0.0, 30.0)
    gain_limit: float = 4.0
    lam: float = 1e-3
    min_coherence: float = 0.8
    rolloff: float = 0.5
    source: str = ""

    def __post_init__(self):
        f = np.asarray(self.frequency_hz, dtype=float)
        H = np.asarray(self.response, dtype=complex)
        if f.ndim != 1 or f.size < 2 or f.size != H.size or np.any(np.diff(f) <= 0):
            raise CompensationError("FRF needs ≥ 2 increasing frequency lines, one H per line")
        if not np.all(np.isfinite(H)):
            raise CompensationError("FRF has non-finite values")
        lo, hi = map(float, self.band)
        if not 0 <= lo < hi:
            raise CompensationError(f"band {lo:g}–{hi:g} Hz: need 0 ≤ f_min < f_max")
        if not self.gain_limit >= 1.0:
            raise CompensationError(f"gain limit {self.gain_limit:g}: must be ≥ 1")
        if self.lam < 0:
            raise CompensationError(f"lambda {self.lam:g}: must be ≥ 0")
        self.frequency_hz, self.response = f, H
        if self.coherence is not None:
            c = np.asarray(self.coherence, dtype=float)
            good = f[(c >= self.min_coherence) & (f >= lo) & (f <= hi)]
            if good.size < 2:
                raise CompensationError(
                    f"no band with coherence ≥ {self.min_coherence:g} in {lo:g}–{hi:g} Hz"
                )
            # the band is the contiguous good stretch around the lines of best coherence
            lo, hi = self._good_stretch(f, c, lo, hi)
            self.coherence = c
        self.band = (lo, min(hi, float(f[-1])))

    def _good_stretch(self, f, c, lo, hi) -> tuple[float, float]:
        inside = (f >= lo) & (f <= hi)
        ok = (c >= self.min_coherence) & inside
        idx = np.flatnonzero(ok)
        # the longest run of consecutive good lines
        breaks = np.flatnonzero(np.diff(idx) > 1)
        starts = np.r_[0, breaks + 1]
        ends = np.r_[breaks, idx.size - 1]
        j = int(np.argmax(ends - starts))
        a, b = idx[starts[j]], idx[ends[j]]
        return (float(f[a]) if a > 0 and f[a] > lo else lo), float(f[b])

    # ------------------------------------------------------------- constructors
    @classmethod
    def from_model(
        cls, p: SystemParameters, *, fs: float | None = None, n_lines: int = 4000, **options
    ) -> CompensationFilter:
        """The inverse of the modelled closed loop (:func:`stsi_hil.model.frf`) with the
        digital loop at ``fs`` (default ``p.loop_rate``, else 1 kHz)."""
        fs = float(fs or p.loop_rate or 1000.0)
        pd = p.with_(loop_rate=fs)
        f = np.linspace(0.0, fs / 2, n_lines)
        f[0] = 1e-3  # the state-space FRF at exactly 0 Hz is fine too; avoid the edge case
        H = model.frf(pd, f, "table_displacement").response
        return cls(f, H, source=f"model {p.table_name}/{p.specimen_name}", **options)

    @classmethod
    def from_measured(cls, frf, **options) -> CompensationFilter:
        """The inverse of a measured :class:`~stsi_hil.frf.FRF`; its coherence narrows the
        band."""
        f = np.asarray(frf.frequency_hz, dtype=float)
        H = np.asarray(frf.response, dtype=complex)
        keep = f > 0
        coh = None if frf.coherence is None else np.asarray(frf.coherence)[keep]
        return cls(f[keep], H[keep], coherence=coh, source="measured", **options)

    def with_(self, **changes) -> CompensationFilter:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(changes)
        return CompensationFilter(**d)

    # ------------------------------------------------------------- evaluation
    def frf_at(self, f_hz) -> np.ndarray:
        """H interpolated onto ``f_hz`` (log magnitude and unwrapped phase, so a delay's
        phase slope is kept); H(0) = H at the first line's magnitude, zero phase."""
        f = np.asarray(f_hz, dtype=float)
        mag = np.log(np.maximum(np.abs(self.response), 1e-300))
        ph = np.unwrap(np.angle(self.response))
        fl = np.r_[0.0, self.frequency_hz] if self.frequency_hz[0] > 0 else self.frequency_hz
        ml = np.r_[mag[0], mag] if self.frequency_hz[0] > 0 else mag
        pl = np.r_[0.0, ph] if self.frequency_hz[0] > 0 else ph
        return np.exp(np.interp(f, fl, ml)) * np.exp(1j * np.interp(f, fl, pl))

    def window(self, f_hz) -> tuple[np.ndarray, np.ndarray]:
        """(w_in, w_low): weight of the inverse and of the unit pass-through per line."""
        f = np.asarray(f_hz, dtype=float)
        lo, hi = self.band
        w_hi = 1.0 - _cosine_step(np.log2(np.maximum(f, 1e-12) / hi) / self.rolloff)
        if lo > 0:
            w_lo = _cosine_step(
                np.log2(np.maximum(f, 1e-12) / (lo / 2**self.rolloff)) / self.rolloff
            )
        else:
            w_lo = np.ones_like(f)
        return w_hi * w_lo, 1.0 - w_lo

    def gain(self, f_hz) -> np.ndarray:
        """L on ``f_hz``: the regularized, gain-limited inverse inside the band, smoothly
        blended to 1 below it and to 0 above it."""
        f = np.asarray(f_hz, dtype=float)
        w_in, w_low = self.window(f)
        L = regularized_inverse(self.frf_at(f), self.lam, self.gain_limit)
        return w_in * L + w_low

    def reproducible_band(self) -> tuple[float, float]:
        """The band the table can reproduce with this filter: the band, up to its highest
        line where the inverse is not capped — |H| ≥ 1/``gain_limit`` and |H|² ≥ λ (where
        |H·L| ≥ 1/2). Above it L cannot make up for the table and replication is not
        judged."""
        lo, hi = self.band
        f = self.frequency_hz
        inside = (f >= lo) & (f <= hi)
        mag = np.abs(self.response[inside])
        ok = (mag * self.gain_limit >= 1.0) & (mag**2 >= self.lam)
        if not ok.any():
            raise CompensationError(
                f"{self.source or 'FRF'}: |H| is below 1/gain limit ({1 / self.gain_limit:.3g}) "
                f"everywhere in {lo:g}–{hi:g} Hz: nothing can be reproduced; raise the gain limit"
            )
        return lo, float(f[inside][ok].max())

    def apply(self, signal, fs: float, *, pad: float = 2.0, taper: float = 0.1) -> np.ndarray:
        """Filter a time history by L (FFT domain) and return the drive, same length.

        Zero padding of ``pad`` s on both sides keeps the inverse's lead (non-causal part)
        and its ringing out of the wrapped-around ends; a ``taper`` s cosine at both ends
        of the result makes the drive start and end at rest.
        """
        return _filter(signal, fs, self.gain, pad=pad, taper=taper)


def _filter(x, fs: float, gain: Callable, *, pad: float, taper: float) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.size < 4 or not np.all(np.isfinite(x)):
        raise CompensationError("signal must be a finite 1-D sequence of ≥ 4 samples")
    n = x.size
    npad = int(round(pad * fs))
    nfft = 1 << int(math.ceil(math.log2(n + 2 * npad)))
    buf = np.zeros(nfft)
    buf[npad : npad + n] = x
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    y = np.fft.irfft(np.fft.rfft(buf) * gain(f), nfft)[npad : npad + n]
    m = min(int(round(taper * fs)), n // 4)
    if m > 1:
        w = 0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m)
        y[:m] *= w
        y[n - m :] *= w[::-1]
    return y


# ------------------------------------------------------------------ drive check
@dataclass
class DriveCheck:
    """Predicted peaks of a drive and the fraction of each limit they use.

    ``peaks`` maps limit → (value, time s, bound); ``used`` maps limit → value/bound;
    ``predicted_with`` names the prediction (``"nonlinear plant"``); ``warnings`` lists
    what was clipped.
    """

    peaks: dict
    used: dict
    predicted_with: str
    saturation_s: float = 0.0
    warnings: list = field(default_factory=list)
    #: the predicted response (the runner's dict) and the (parameters, effects, seed) it
    #: was simulated with: an offline run of the same plant is this very simulation
    prediction: dict | None = field(default=None, repr=False)
    predicted_by: tuple | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        return {
            "predicted_with": self.predicted_with,
            "saturation_s": self.saturation_s,
            "used": dict(self.used),
            "peaks": {
                k: {"value": v, "time_s": t, "bound": b} for k, (v, t, b) in self.peaks.items()
            },
            "warnings": list(self.warnings),
        }


_UNITS = {"opening": "of full opening", "stroke": "m", "velocity": "m/s", "acceleration": "m/s^2"}


#: base sensor-noise seed of the drive check's prediction
_PREDICTION_SEED = 0


def _noise_seed(drive: np.ndarray, base: int | None) -> int | None:
    """Sensor-noise seed of an offline run of ``drive``: new noise for every drive (a
    table's noise does not repeat from run to run, and noise an iteration met twice it
    would learn to cancel), the same noise for the same drive (so the drive check's
    prediction is the run)."""
    if base is None:
        return None
    return zlib.crc32(np.ascontiguousarray(drive, dtype=float).tobytes(), base)


def _predict(p: SystemParameters, drive: np.ndarray, fs: float, effects):
    """Predicted table displacement, acceleration and valve command of a drive, and the
    (parameters, effects, base seed) of the simulation.

    The check must see the unclipped demand on the valve: it predicts with saturation on
    (the real valve clips) and reports the command the controller asked for.
    """
    eff = effects if effects is not None else PlantEffects.typical(p)
    pd = p.with_(loop_rate=fs)
    res = simulate_closed_loop(pd, drive, effects=eff, seed=_noise_seed(drive, _PREDICTION_SEED))
    return res, "nonlinear plant", (pd, eff, _PREDICTION_SEED)


def _clip_to_stroke(d: np.ndarray, bound: float, fs: float, where: str) -> tuple[np.ndarray, str]:
    """The drive ``d`` (m) clipped to ±``bound`` (m), and the note saying where it peaked."""
    i = int(np.argmax(np.abs(d)))
    note = (
        f"{where}: drive clipped to the stroke ±{bound:.4g} m "
        f"(peak {abs(d[i]):.4g} m at t = {i / fs:.3f} s)"
    )
    return np.clip(d, -bound, bound), note


def check_drive(
    drive,
    p: SystemParameters,
    fs: float,
    *,
    limits=None,
    effects=None,
    clip: bool = False,
    margin: float = 1.0,
    where: str = "drive",
) -> tuple[np.ndarray, DriveCheck]:
    """Check a drive before it runs; refuse it or (``clip=True``) clip it, with a warning.

    Checked: the drive itself against stroke, velocity and acceleration
    (:func:`stsi_hil.safety.preflight`), and the table's predicted response (the nonlinear
    plant): valve opening
    (|command| ≥ max opening = flow demand at or beyond rated flow), stroke, velocity and
    acceleration.

    Parameters
    ----------
    drive : array_like
        Drive (m) at ``fs``.
    p : SystemParameters
    fs : float
        Loop rate (Hz).
    limits : stsi_hil.safety.Limits, optional
        Default: the table's.
    effects : sim_backend.plant.PlantEffects, optional
        Plant effects of the prediction; default ``PlantEffects.typical(p)``.
    clip : bool
        Clip instead of refusing: the drive is limited to the stroke, and valve, velocity
        and acceleration exceedances become warnings (the valve saturates physically; the
        run's saturation-time and limit trips still guard it).
    margin : float
        Refuse above ``margin`` × each limit (≤ 1 keeps a reserve).

    Returns
    -------
    (numpy.ndarray, DriveCheck)
        The drive (clipped if asked) and what the check predicted.

    Raises
    ------
    DriveRefused
        Naming the limit, the time and the value.
    """
    d = np.asarray(drive, dtype=float).copy()
    if d.ndim != 1 or d.size < 4 or not np.all(np.isfinite(d)):
        raise CompensationError(f"{where}: drive must be a finite 1-D sequence")
    lim = limits or Limits.for_table(p)
    msgs: list[str] = []
    if clip and math.isfinite(lim.stroke) and np.max(np.abs(d)) > margin * lim.stroke:
        d, note = _clip_to_stroke(d, margin * lim.stroke, fs, where)
        msgs.append(note)
    res, how, setup = _predict(p, d, fs, effects)
    sig, bounds = _demands(res, d, fs, lim, p.max_opening)
    peaks, used = {}, {}
    for name, y in sig.items():
        i = int(np.argmax(y))
        peaks[name] = (float(y[i]), i / fs, bounds[name])
        used[name] = peaks[name][0] / bounds[name] if math.isfinite(bounds[name]) else 0.0
    # the opening limit this check guards (the plant's "saturated" also counts
    # pressure- and flow-limited samples)
    sat = res.get("opening_saturated", res.get("saturated"))
    sat = sig["opening"] >= p.max_opening if sat is None else np.asarray(sat, dtype=bool)
    chk = DriveCheck(
        peaks, used, how, float(np.count_nonzero(sat) / fs), prediction=res, predicted_by=setup
    )
    for msg, name, t1, val, bound in _exceedances(sig, peaks, margin, fs, where, how):
        if not clip:
            raise DriveRefused(msg, limit=name, time=t1, value=val, bound=bound)
        msgs.append(msg + "; running it clipped as asked")
    for m in msgs:
        warnings.warn(m, DriveWarning, stacklevel=2)
    chk.warnings = msgs
    return d, chk


def _demands(res: dict, d: np.ndarray, fs: float, lim, max_open: float):
    """|valve command| and the larger of drive and predicted |stroke|, |velocity|,
    |acceleration| per sample; and their limits."""
    x = np.asarray(res["table_displacement"])
    dv = np.gradient(d, 1.0 / fs)
    sig = {
        "opening": np.abs(np.asarray(res["command"])),
        "stroke": np.maximum(np.abs(x), np.abs(d)),
        "velocity": np.maximum(np.abs(np.gradient(x, 1.0 / fs)), np.abs(dv)),
        "acceleration": np.maximum(
            np.abs(np.asarray(res["table_acceleration"])), np.abs(np.gradient(dv, 1.0 / fs))
        ),
    }
    bounds = {
        "opening": float(max_open),
        "stroke": float(lim.stroke),
        "velocity": float(lim.velocity),
        "acceleration": float(lim.acceleration),
    }
    return sig, bounds


def _exceedances(sig: dict, peaks: dict, margin: float, fs: float, where: str, how: str):
    """One message per limit exceeded, earliest first: (message, limit, first time, peak,
    bound)."""
    over = []  # (time of first exceedance, limit, peak value, peak time, bound)
    for name, y in sig.items():
        val, t_pk, bound = peaks[name]
        if math.isfinite(bound) and val > margin * bound:
            first = int(np.argmax(y > margin * bound))
            over.append((first / fs, name, val, t_pk, margin * bound))
    over.sort()
    out = []
    for j, (t1, name, val, t_pk, bound) in enumerate(over):
        what = "valve opening (flow demand vs rated flow)" if name == "opening" else name
        also = [o[1] for o in over if o[1] != name]
        msg = (
            f"{where}: predicted {what} exceeds the limit at t = {t1:.3f} s "
            f"({val:.4g} {_UNITS[name]} > {bound:.4g} {_UNITS[name]} at its peak, "
            f"t = {t_pk:.3f} s; {how})"
            + (f"; also over: {', '.join(also)}" if also and j == 0 else "")
        )
        out.append((msg, name, t1, val, bound))
    return out


# ------------------------------------------------------------------ metrics
def _spectrum(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray, int]:
    """rfft of x zero-padded to twice its length (no wrap-around), its lines, the length."""
    nf = 1 << int(math.ceil(math.log2(2 * x.size)))
    return np.fft.rfft(x, nf), np.fft.rfftfreq(nf, 1.0 / fs), nf


def band_limited(x, fs: float, band: tuple[float, float]) -> np.ndarray:
    """``x`` with everything outside ``band`` (Hz, inclusive) removed, zero phase (FFT)."""
    x = np.asarray(x, dtype=float)
    X, f, nf = _spectrum(x, fs)
    X[(f < band[0]) | (f > band[1])] = 0.0
    return np.fft.irfft(X, nf)[: x.size]


def target_acceleration(target, fs: float) -> np.ndarray:
    """The acceleration (m/s²) of a target displacement: its second derivative, exact per
    line (FFT; the target starts and ends at rest)."""
    t = np.asarray(target, dtype=float)
    X, f, nf = _spectrum(t, fs)
    return np.fft.irfft(X * (2j * np.pi * f) ** 2, nf)[: t.size]


def metrics(
    target,
    response: dict,
    fs: float,
    *,
    band: tuple[float, float] = (0.0, 30.0),
    quantity: str = "displacement",
    weight: float = 0.5,
) -> dict:
    """Per-iteration figures of merit.

    The NRMS errors are :func:`stsi_hil.measure.nrms` — rms(error)/rms(target), the
    certification criteria's definition — of the error and the target both limited to
    ``band``, the band the table can reproduce (:meth:`CompensationFilter.reproducible_band`).

    Returns
    -------
    dict
        ``error`` (the figure of ``quantity`` the stop rule uses: displacement or
        acceleration NRMS, or ``weight``·acceleration + (1 − ``weight``)·displacement for
        ``both``), ``nrms_displacement``, ``nrms_acceleration`` (in ``band``; the target
        acceleration is the target's second derivative :func:`target_acceleration`, the
        response's the accelerometer's), ``nrms_displacement_full``,
        ``nrms_acceleration_full`` (the whole record, every frequency), ``peak_error`` (m),
        ``delay_s`` (:func:`stsi_hil.measure.delay` within ±0.5 s, > 0 = response late),
        ``spectrum_ratio`` (rms spectrum of the response over the target's, within
        ``band``), ``saturation_s`` (s of valve saturation).
    """
    if quantity not in QUANTITIES:
        raise CompensationError(f"quantity {quantity!r}: one of {', '.join(QUANTITIES)}")
    t = np.asarray(target, dtype=float)
    y = np.asarray(response["table_displacement"], dtype=float)[: t.size]
    a = np.asarray(response["table_acceleration"], dtype=float)[: t.size]
    at = target_acceleration(t, fs)
    tb, atb = band_limited(t, fs, band), band_limited(at, fs, band)
    ex, ea = band_limited(t - y, fs, band), band_limited(at - a, fs, band)
    f = np.fft.rfftfreq(t.size, 1 / fs)
    m = (f >= band[0]) & (f <= band[1])
    T, Y = np.fft.rfft(t)[m], np.fft.rfft(y)[m]
    sat = response.get("saturated")
    if sat is None:
        sat = np.zeros(t.size, bool)
    out = {
        "nrms_displacement": nrms(ex, tb),
        "nrms_acceleration": nrms(ea, atb),
        "nrms_displacement_full": nrms(t - y, t),
        "nrms_acceleration_full": nrms(at - a, at),
        "peak_error": float(np.max(np.abs(t - y))),
        "delay_s": delay(t, y, fs, max_lag=0.5),
        "spectrum_ratio": float(np.sqrt(np.sum(np.abs(Y) ** 2) / np.sum(np.abs(T) ** 2))),
        "saturation_s": float(np.count_nonzero(np.asarray(sat)[: t.size]) / fs),
    }
    out["error"] = {
        "displacement": out["nrms_displacement"],
        "acceleration": out["nrms_acceleration"],
        "both": weight * out["nrms_acceleration"] + (1 - weight) * out["nrms_displacement"],
    }[quantity]
    return out


def noise_floor(target, response: dict, fs: float, band: tuple[float, float]) -> dict:
    """What the sensor noise allows: each channel's noise estimated from its spectrum above
    the table's reach, as the in-band NRMS it alone would leave.

    Above max(2·``band[1]``, 0.1·fs) the table barely moves, so what the displacement
    transducer and the accelerometer show there is their noise (and quantization); taken
    as white, its density times the band's width is the variance it adds in ``band``.

    Returns
    -------
    dict
        ``displacement``, ``acceleration`` (noise-only in-band NRMS, fractions),
        ``crossover_hz`` (where the displacement noise, seen as acceleration, equals the
        accelerometer's; None when a channel shows no noise) and ``from_hz`` (where the
        noise was read).
    """
    t = np.asarray(target, dtype=float)
    lo = max(2.0 * band[1], 0.1 * fs)
    nper = int(min(t.size, 4 * fs))
    dens = {}
    for name, ch in (
        ("displacement", "table_displacement"),
        ("acceleration", "table_acceleration"),
    ):
        f, P = signal.welch(np.asarray(response[ch], dtype=float)[: t.size], fs, nperseg=nper)
        sel = (f >= lo) & (f <= 0.45 * fs)
        dens[name] = float(np.median(P[sel])) if sel.any() else 0.0
    width = band[1] - band[0]
    ref = {
        "displacement": float(np.sqrt(np.mean(band_limited(t, fs, band) ** 2))),
        "acceleration": float(
            np.sqrt(np.mean(band_limited(target_acceleration(t, fs), fs, band) ** 2))
        ),
    }
    out = {k: math.sqrt(dens[k] * width) / ref[k] if ref[k] > 0 else math.inf for k in dens}
    tiny = 1e-30
    out["crossover_hz"] = (
        (dens["acceleration"] / dens["displacement"]) ** 0.25 / (2 * math.pi)
        if dens["displacement"] > tiny and dens["acceleration"] > tiny
        else None
    )
    out["from_hz"] = lo
    return out


def _error_for_update(
    target: np.ndarray, response: dict, fs: float, quantity: str, crossover_hz: float
) -> np.ndarray:
    """The displacement error the drive update filters (m).

    ``displacement``: target − measured displacement. ``acceleration``/``both``: the
    displacement transducer's error below ``crossover_hz``, the accelerometer's (divided by
    −ω²) above it, blended by the complementary weights 1 − W and W = f⁴/(f⁴ + f_c⁴) (no
    division at 0 Hz: W/ω² → 0) — each sensor where its noise is the smaller.
    """
    y = np.asarray(response["table_displacement"], dtype=float)[: target.size]
    ex = target - y
    if quantity == "displacement":
        return ex
    a = np.asarray(response["table_acceleration"], dtype=float)[: target.size]
    ea = target_acceleration(target, fs) - a
    Ex, f, nf = _spectrum(ex, fs)
    Ea, _, _ = _spectrum(ea, fs)
    f4 = f**4
    W = f4 / (f4 + crossover_hz**4)
    with np.errstate(divide="ignore", invalid="ignore"):
        Ea_x = np.where(f > 0, Ea / -((2 * np.pi * f) ** 2), 0.0)
    return np.fft.irfft((1 - W) * Ex + W * Ea_x, nf)[: target.size]


# ------------------------------------------------------------------ iteration
@dataclass
class IterationResult:
    """What :func:`iterate` did.

    Attributes
    ----------
    drive : numpy.ndarray
        The best drive found (lowest ``error`` — the judged quantity's in-band NRMS —
        among those run), m.
    history : list of dict
        One entry per run: ``iteration`` (0 = initial drive), the :func:`metrics`, the
        drive's ``peak_drive`` (m) and its ``check``.
    responses : list of dict
        The response of each run (for plots).
    drives : list of numpy.ndarray
    stop_reason : str
        ``target_error``, ``diverging``, ``limits`` or ``iterations``.
    filter : CompensationFilter
        The filter in use at the end (re-identified if asked).
    quantity : str
        What was replicated and judged (:data:`QUANTITIES`).
    band : (float, float)
        The band (Hz) the NRMS errors were measured in.
    noise_floor : dict
        :func:`noise_floor` of the first run.
    crossover_hz : float or None
        Displacement/acceleration crossover of the update (None for ``displacement``).
    simulations : int
        Plant simulations made (drive checks, and offline runs that were not the check's
        own prediction).
    """

    drive: np.ndarray
    history: list
    responses: list
    drives: list
    stop_reason: str
    stop_detail: str
    filter: CompensationFilter
    best_iteration: int
    quantity: str = "displacement"
    band: tuple = (0.0, 0.0)
    noise_floor: dict = field(default_factory=dict)
    crossover_hz: float | None = None
    simulations: int = 0


#: crossover of the acceleration update when the sensors show no noise to place it by
DEFAULT_CROSSOVER_HZ = 8.0


def _crossover(estimate: float | None, band: tuple[float, float]) -> float:
    """The update's crossover: where the noise floors cross, kept within a tenth to a half
    of the band's top — the accelerometer must take over inside the band, and below a
    tenth of it dividing by ω² magnifies the finite record's leakage more than any sensor
    noise (a noise-free simulation puts the "noise" crossing anywhere)."""
    top = band[1]
    if estimate is None:
        estimate = DEFAULT_CROSSOVER_HZ
    return float(min(max(estimate, 0.1 * top), 0.5 * top))


def iterate(
    target,
    filt: CompensationFilter,
    runner: Runner,
    *,
    params: SystemParameters,
    fs: float,
    iterations: int = 5,
    alpha: float = 0.5,
    initial: str = "inverse",
    target_error: float = 0.02,
    divergence_factor: float = 1.2,
    limit_use: float = 0.95,
    limits=None,
    effects=None,
    clip: bool = False,
    reidentify: bool | None = None,
    min_coherence: float = 0.9,
    keep_responses: bool = True,
    quantity: str = "displacement",
    weight: float = 0.5,
    band: tuple[float, float] | None = None,
    crossover_hz: float | None = None,
) -> IterationResult:
    """Drive iteration d_{k+1} = d_k + α·L·e_k with a stop rule on the judged quantity.

    Parameters
    ----------
    target : array_like
        Target table displacement (m) at ``fs``.
    filt : CompensationFilter
        L.
    runner : callable
        ``runner(drive) -> response`` (:func:`plant_runner`, :func:`device_runner`). An
        offline :class:`PlantRunner` of the very plant the drive check predicts with is not
        run again: the check's prediction is its response.
    params : SystemParameters
        The table (limits, valve) for the drive checks.
    iterations : int
        Most updates after the initial run (runs = iterations + 1).
    alpha : float
        Iteration gain α (0 < α ≤ 1 usually; > 2/max(H·L) diverges).
    initial : {"inverse", "reference"}
        First drive: L·t (one-shot pre-amplification) or t itself.
    target_error : float
        Stop when the judged error (:func:`metrics` ``error``) is at or below this.
    divergence_factor : float
        Stop as diverging when the judged error exceeds this × the best so far (or is not
        finite); the best drive is kept.
    limit_use : float
        Stop when the next drive would use more than this fraction of a limit (it is not
        run); the check refuses above 1.
    clip : bool
        Clip over-limit drives instead of stopping (warning).
    reidentify : bool or None
        After each run, re-estimate H by Welch's H1 from the (drive, response) spectra
        summed over all runs so far, and use it on the lines whose coherence is
        ≥ ``min_coherence``. None (default): on when ``quantity`` is ``acceleration`` or
        ``both`` — their judged error lies mostly in the upper band, where |H| is small
        and a model's error there (a K_a 30 % off: |H·L| ≈ 0.7) is what the iteration
        otherwise spends its updates on — off for ``displacement``.
    quantity : {"displacement", "acceleration", "both"}
        What is replicated: the error e_k the update filters (displacement: the
        displacement transducer's; acceleration and both: displacement below
        ``crossover_hz``, the accelerometer's above) and the figure the stop rule judges.
    weight : float
        ``both``: the acceleration's share of the judged error.
    band : (float, float), optional
        Band (Hz) of the NRMS errors; default the filter's
        :meth:`~CompensationFilter.reproducible_band`.
    crossover_hz : float, optional
        Default: where the sensors' noise floors cross (:func:`noise_floor` of the first
        run; :data:`DEFAULT_CROSSOVER_HZ` when they show none), kept within a tenth to a
        half of the band's top.

    Returns
    -------
    IterationResult
    """
    if quantity not in QUANTITIES:
        raise CompensationError(f"quantity {quantity!r}: one of {', '.join(QUANTITIES)}")
    if not 0 <= weight <= 1:
        raise CompensationError(f"weight {weight:g}: must be 0 … 1")
    if crossover_hz is not None and not crossover_hz > 0:
        raise CompensationError(f"crossover {crossover_hz:g} Hz: must be > 0")
    return _Iteration(
        np.asarray(target, dtype=float),
        filt,
        runner,
        params,
        fs,
        iterations,
        alpha,
        initial,
        target_error,
        divergence_factor,
        limit_use,
        dict(limits=limits, effects=effects, clip=clip),
        (quantity != "displacement") if reidentify is None else bool(reidentify),
        min_coherence,
        keep_responses,
        quantity,
        weight,
        tuple(band) if band is not None else filt.reproducible_band(),
        crossover_hz,
    ).run()


@dataclass
class _Iteration:
    """The settings of one :func:`iterate` (its parameters) and the loop."""

    target: np.ndarray
    filt: CompensationFilter
    runner: Runner
    params: SystemParameters
    fs: float
    iterations: int
    alpha: float
    initial: str
    target_error: float
    divergence_factor: float
    limit_use: float
    check: dict  # check_drive's limits, effects, clip
    reidentify: bool
    min_coherence: float
    keep_responses: bool
    quantity: str
    weight: float
    band: tuple
    crossover_hz: float | None
    simulations: int = 0

    def __post_init__(self):
        if not 0 < self.alpha:
            raise CompensationError(f"alpha {self.alpha:g}: must be > 0")
        if self.iterations < 0:
            raise CompensationError(f"iterations {self.iterations}: must be ≥ 0")
        if self.initial not in ("inverse", "reference"):
            raise CompensationError(f"initial {self.initial!r}: 'inverse' or 'reference'")

    def _checked(self, d, **options):
        self.simulations += 1
        return check_drive(d, self.params, self.fs, **options, **self.check)

    def _initial_drive(self):
        t = self.target
        d = self.filt.apply(t, self.fs) if self.initial == "inverse" else t.copy()
        try:
            return self._checked(d, where="initial drive")
        except DriveRefused as err:
            raise DriveRefused(
                f"{err} — lower the target or the gain limit",
                limit=err.limit,
                time=err.time,
                value=err.value,
                bound=err.bound,
            ) from None

    def _run(self, d: np.ndarray, chk: DriveCheck) -> dict:
        """The drive's response: the check's own prediction when the runner is that very
        simulation (simulated once, not twice), else the runner's."""
        if isinstance(self.runner, PlantRunner) and self.runner.is_prediction(chk):
            return chk.prediction
        if isinstance(self.runner, PlantRunner):
            self.simulations += 1
        return self.runner(d)

    def _stop(self, e: float, k: int, best: tuple):
        """Why the iteration stops after run ``k`` with judged error ``e`` (None: go on)."""
        what = f"{self.quantity} NRMS error" if self.quantity != "both" else "weighted NRMS error"
        if not math.isfinite(e) or e > self.divergence_factor * best[0]:
            return (
                "diverging",
                f"{what} {e:.3g} at iteration {k} > {self.divergence_factor:g} × best "
                f"{best[0]:.3g} (iteration {best[1]}); reduce alpha",
            )
        if e <= self.target_error:
            return "target_error", f"{what} {e:.3g} ≤ {self.target_error:g}"
        if k >= self.iterations:
            return "iterations", f"{self.iterations} iterations done"
        return None

    def run(self) -> IterationResult:
        t, fs, filt = self.target, self.fs, self.filt
        d, chk = self._initial_drive()
        history, responses, drives = [], [], []
        best = (math.inf, 0, d)  # judged error, iteration, drive
        floor, fc = {}, self.crossover_hz
        frf_update = _FrfUpdate(fs, self.min_coherence) if self.reidentify else None
        k = 0
        while True:
            resp = self._run(d, chk)
            met = metrics(t, resp, fs, band=self.band, quantity=self.quantity, weight=self.weight)
            if k == 0:
                floor = noise_floor(t, resp, fs, self.band)
                if fc is None and self.quantity != "displacement":
                    fc = _crossover(floor["crossover_hz"], self.band)
            peak = float(np.max(np.abs(d)))
            history.append({"iteration": k, **met, "peak_drive": peak, "check": chk.as_dict()})
            drives.append(d)
            if self.keep_responses:
                responses.append(resp)
            e = met["error"]
            if e < best[0]:
                best = (e, k, d)
            stop = self._stop(e, k, best)
            if stop is not None:
                break
            if frf_update is not None and frf_update.add(d, resp):
                filt = frf_update.update(filt)
            err = _error_for_update(t, resp, fs, self.quantity, fc)
            try:
                d, chk = self._checked(
                    d + self.alpha * filt.apply(err, fs, taper=0.0),
                    margin=self.limit_use if not self.check["clip"] else 1.0,
                    where=f"drive {k + 1}",
                )
            except DriveRefused as exc:
                stop = ("limits", str(exc))
                break
            k += 1
        return IterationResult(
            best[2],
            history,
            responses,
            drives,
            *stop,
            filt,
            best[1],
            quantity=self.quantity,
            band=self.band,
            noise_floor=floor,
            crossover_hz=fc if self.quantity != "displacement" else None,
            simulations=self.simulations,
        )


class _FrfUpdate:
    """Re-identification of H from the runs so far: Welch's H1 on the cross- and
    auto-spectra of (drive, table displacement) summed over every run, so each run adds
    averages instead of replacing the last estimate (the drives of successive iterations
    differ little: one run's estimate alone carries its noise and distortion into the next
    update).

    Parameters
    ----------
    fs : float
        Sample rate, Hz.
    min_coherence : float
        Lines whose coherence over the runs so far is below it keep the filter's H.
    """

    def __init__(self, fs: float, min_coherence: float):
        self.fs = float(fs)
        self.min_coherence = float(min_coherence)
        self._sums: list | None = None  # [f, Sxx, Syy, Sxy]
        self.runs = 0

    def add(self, d, resp) -> bool:
        """Add one run's spectra; False when the record is too short to estimate from."""
        d = np.asarray(d, dtype=float)
        y = np.asarray(resp["table_displacement"], dtype=float)[: d.size]
        nper = int(min(d.size // 2, 8 * self.fs))  # long segments: H varies fast near resonances
        if nper < 64:
            return False
        kw = dict(fs=self.fs, nperseg=nper, detrend="constant")
        f, sxy = signal.csd(d, y, **kw)
        sxx, syy = signal.welch(d, **kw)[1], signal.welch(y, **kw)[1]
        if self._sums is None or self._sums[0].size != f.size:
            self._sums = [f, sxx, syy, sxy]
        else:
            for i, v in ((1, sxx), (2, syy), (3, sxy)):
                self._sums[i] = self._sums[i] + v
        self.runs += 1
        return True

    def update(self, filt: CompensationFilter) -> CompensationFilter:
        """``filt`` with H replaced by the runs' estimate where its coherence is good
        (between the first and the last good line, from 0.05 Hz to the filter's band top)."""
        if self._sums is None:
            return filt
        f, sxx, syy, sxy = self._sums
        with np.errstate(divide="ignore", invalid="ignore"):
            H = sxy / sxx  # H1 = S_dy / S_dd
            coh = np.abs(sxy) ** 2 / (sxx * syy)
        sel = (f >= 0.05) & (f <= filt.band[1]) & np.isfinite(H) & np.isfinite(coh)
        good = sel & (coh >= self.min_coherence)
        if np.count_nonzero(good) < 4:
            return filt
        fg, Hg = f[good], H[good]
        fl = filt.frequency_hz
        Hn = np.interp(fl, fg, Hg.real) + 1j * np.interp(fl, fg, Hg.imag)
        inside = (fl >= fg[0]) & (fl <= fg[-1])
        Hf = np.where(inside, Hn, filt.frf_at(fl))
        src = (
            filt.source
            if filt.source.endswith("re-identified")
            else filt.source + ", re-identified"
        )
        return filt.with_(response=Hf, source=src)


# ------------------------------------------------------------------ runners
class PlantRunner:
    """Runner on the offline closed loop (:func:`sim_backend.plant.simulate_closed_loop`).

    Attributes
    ----------
    params : SystemParameters
        The plant, with the loop rate it runs at.
    effects : PlantEffects or None
        Its effects (None: the linear model).
    seed : int or None
        Base sensor-noise seed: each drive gets its own noise, drawn from this seed and
        the drive (the same drive, the same noise); None = unseeded.
    """

    def __init__(self, params: SystemParameters, effects=None, seed: int | None = 0):
        self.params, self.effects, self.seed = params, effects, seed

    def __call__(self, drive: np.ndarray) -> dict:
        d = np.ascontiguousarray(drive, dtype=float)
        return simulate_closed_loop(
            self.params, d, effects=self.effects, seed=_noise_seed(d, self.seed)
        )

    def is_prediction(self, check: DriveCheck) -> bool:
        """True when ``check`` predicted its drive with this very simulation (the same
        parameters, effects and seed): that prediction is then this runner's response."""
        if check.prediction is None or check.predicted_by is None:
            return False
        pd, eff, seed = check.predicted_by
        mine = self.effects if self.effects is not None else PlantEffects()
        return seed == self.seed and eff == mine and same_configuration(pd, self.params)


def plant_runner(
    p: SystemParameters, *, fs: float | None = None, effects=None, seed: int | None = 0
) -> PlantRunner:
    """Runner on the offline closed loop at ``fs`` (default ``p.loop_rate``, else 1 kHz)."""
    fs = float(fs or p.loop_rate or 1000.0)
    return PlantRunner(p.with_(loop_rate=fs), effects, seed)


def device_runner(
    device, p: SystemParameters, profile, *, run_dir: str | Path, stem: str = "compensate"
) -> Runner:
    """Runner on a device through :class:`stsi_hil.controller.Controller`.

    Each call runs the drive (``reference=drive``) to a new run log in ``run_dir`` and
    returns the running part of it, displacement about where the table stood.

    Raises
    ------
    CompensationError
        If the run does not complete (trip or abort), naming the trips and the run log.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    count = [0]

    def run(drive: np.ndarray) -> dict:
        path = free_run_path(run_dir, f"{stem}-{count[0]:02d}")
        count[0] += 1
        c = Controller(
            device,
            p,
            profile,
            run_path=path,
            reference=drive,
            reference_meta={"kind": "compensation drive"},
        )
        with abort_on_signals(c):
            res = c.run()
        if res.state != "COMPLETE":
            raise CompensationError(
                f"{path}: drive run {res.state}: {'; '.join(res.trips) or 'no trip'}"
            )
        part = read_run(path).running_part(len(drive))
        return {
            "time": part.time,
            "table_displacement": part.table_displacement,
            "table_acceleration": part.table_acceleration,
            "command": part.command,
            "saturated": np.abs(part.command) >= p.max_opening * (1 - 1e-9),
            "run_file": str(path),
        }

    return run
