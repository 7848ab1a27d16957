"""Response spectra of table motions and the spectrum-match rules of seismic qualification.

* :func:`response_spectrum` — pseudo-acceleration PSA = ω²·max|u| of a linear SDOF oscillator
  ü + 2ζωu̇ + ω²u = −a_g under the base acceleration a_g, by the Nigam–Jennings recurrence
  (exact for an input that is linear between samples). Each oscillator is stepped with at
  least ``samples_per_period`` (default 10) steps per natural period: where the record's
  step is coarser, the step is subdivided and the input interpolated linearly — the same
  piecewise-linear input, so the recurrence stays exact. The peak between two steps is
  found on the cubic through u and u̇ at both ends (error O(h⁴); the sampled peak alone reads
  up to 1 − cos(π/10) ≈ 5 % low at 10 steps a period). Against eqsig on real records
  (tests/test_certification_spectra_records.py) the default agrees within 3e-4.
  0 ≤ ζ < 1 uses the closed-form coefficients of Nigam & Jennings (1969); ζ ≥ 1
  (over-damped) the same recurrence with its matrices from a matrix exponential.
* :func:`srp_371_match` — the lab's adaptation to a TRS of the NUREG-0800 SRP 3.7.1 (Rev. 4)
  §II Option 1 Approach 2 matching rules for design time histories, as NRC staff code
  paraphrases them: ≥ 100 log-spaced points per decade, 5 % damping, no point more than
  10 % below the target, no more than 9 adjacent points below it, none more than 30 % above.
* :func:`envelope_match` — a lab-defined enveloping check: TRS ≥ (1 − lower)·RRS and
  ≤ (1 + upper)·RRS over a band, with the tolerances the profile states (no standard's
  tolerance could be sourced; docs/certification.md).
* :func:`read_rrs_csv`, :func:`ac156_rrs`, :func:`ieee693_rrs` — required spectra.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit
from scipy.linalg import expm

from stsi_hil.errors import InputDataError
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.units import to_si

__all__ = [
    "ResponseSpectrum",
    "response_spectrum",
    "nigam_jennings_coefficients",
    "srp_frequencies",
    "srp_371_match",
    "envelope_match",
    "MatchResult",
    "RequiredSpectrum",
    "read_rrs_csv",
    "ac156_rrs",
    "ieee693_rrs",
    "G",
]

G = STANDARD_GRAVITY  # m/s²: the RRS tables are in g


@dataclass
class ResponseSpectrum:
    """A response spectrum: ``psa`` (m/s²) and ``sd`` (m) at ``frequency_hz``."""

    frequency_hz: np.ndarray
    psa: np.ndarray
    sd: np.ndarray
    damping: float


def nigam_jennings_coefficients(
    omega: float, zeta: float, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Matrices A, B of the exact step [u, u̇]_{k+1} = A·[u, u̇]_k + B·[a_k, a_{k+1}].

    Parameters
    ----------
    omega : float
        Natural circular frequency (rad/s), > 0.
    zeta : float
        Damping ratio (≥ 0).
    h : float
        Step (s).
    """
    if zeta < 1.0:
        w, z = omega, zeta
        sq = math.sqrt(1.0 - z * z)
        wd = w * sq
        E = math.exp(-z * w * h)
        S, C = math.sin(wd * h), math.cos(wd * h)
        A = np.array(
            [
                [E * (z / sq * S + C), E * S / wd],
                [-w / sq * E * S, E * (C - z / sq * S)],
            ]
        )
        k1 = (2 * z * z - 1) / (w * w * h)
        k2 = 2 * z / (w**3 * h)
        b11 = E * ((k1 + z / w) * S / wd + (k2 + 1 / w**2) * C) - k2
        b12 = -E * (k1 * S / wd + k2 * C) - 1 / w**2 + k2
        dS = C - z / sq * S
        dC = wd * S + z * w * C
        b21 = E * ((k1 + z / w) * dS - (k2 + 1 / w**2) * dC) + 1 / (w * w * h)
        b22 = -E * (k1 * dS - k2 * dC) - 1 / (w * w * h)
        return A, np.array([[b11, b12], [b21, b22]])
    return _expm_coefficients(omega, zeta, h)


def _expm_coefficients(omega: float, zeta: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The same exact step from the augmented matrix exponential (any damping)."""
    # state [u, u̇, a, ȧ] with ȧ constant over the step (a linear in time)
    M = np.zeros((4, 4))
    M[0, 1] = 1.0
    M[1, 0], M[1, 1], M[1, 2] = -omega * omega, -2 * zeta * omega, -1.0
    M[2, 3] = 1.0
    P = expm(M * h)
    A = P[:2, :2]
    Pa, Pad = P[:2, 2], P[:2, 3]
    # a(t) = a_k + (a_{k+1} − a_k)·t/h  →  a = a_k, ȧ = (a_{k+1} − a_k)/h
    B = np.column_stack([Pa - Pad / h, Pad / h])
    return A, B


def _hermite_peak_py(u0, v0, u1, v1, h):
    """max|u| on a step from the cubic through (u0, v0) and (u1, v1): the extremum where
    u̇ changes sign inside the step (error O(h⁴), against O(h²) for the sampled peak)."""
    # du/ds of the cubic Hermite interpolant on s in [0, 1] is a·s² + b·s + c
    a = 6.0 * (u0 - u1) + 3.0 * h * (v0 + v1)
    b = 6.0 * (u1 - u0) - h * (4.0 * v0 + 2.0 * v1)
    c = h * v0
    best = max(abs(u0), abs(u1))
    if abs(a) < 1e-300:
        roots = (-c / b if b != 0.0 else -1.0, -1.0)
    else:
        disc = b * b - 4.0 * a * c
        if disc < 0.0:
            return best
        r = math.sqrt(disc)
        roots = ((-b - r) / (2.0 * a), (-b + r) / (2.0 * a))
    for s in roots:
        if 0.0 < s < 1.0:
            s2 = s * s
            s3 = s2 * s
            u = (
                (2 * s3 - 3 * s2 + 1) * u0
                + (s3 - 2 * s2 + s) * h * v0
                + (3 * s2 - 2 * s3) * u1
                + (s3 - s2) * h * v1
            )
            best = max(best, abs(u))
    return best


_hermite_peak = njit(cache=True)(_hermite_peak_py)


def _peak_py(acc, m, A, B, h):
    """max|u| over the record with m sub-steps per input step (input linear in between);
    where u̇ changes sign within a step, the peak is refined by :func:`_hermite_peak`."""
    u = 0.0
    v = 0.0
    peak = 0.0
    a11, a12, a21, a22 = A[0, 0], A[0, 1], A[1, 0], A[1, 1]
    b11, b12, b21, b22 = B[0, 0], B[0, 1], B[1, 0], B[1, 1]
    for k in range(acc.size - 1):
        a0 = acc[k]
        da = (acc[k + 1] - a0) / m
        for s in range(m):
            p = a0 + da * s
            q = p + da
            un = a11 * u + a12 * v + b11 * p + b12 * q
            vn = a21 * u + a22 * v + b21 * p + b22 * q
            if v * vn <= 0.0:
                pk = _hermite_peak(u, v, un, vn, h)
                if pk > peak:
                    peak = pk
            u = un
            v = vn
            if abs(u) > peak:
                peak = abs(u)
    return peak


_PEAK = njit(cache=True)(_peak_py)  # compiled on first use, cached per machine


def response_spectrum(
    acceleration,
    dt: float,
    frequencies_hz,
    *,
    damping: float = 0.05,
    samples_per_period: int = 10,
) -> ResponseSpectrum:
    """Pseudo-acceleration response spectrum of a base acceleration.

    Parameters
    ----------
    acceleration : array_like
        Base acceleration (m/s²) sampled every ``dt``; the oscillators start at rest.
    dt : float
        Sample interval (s).
    frequencies_hz : array_like
        Oscillator natural frequencies (Hz), > 0.
    damping : float
        Damping ratio ζ (≥ 0; 0.05 = 5 %).
    samples_per_period : int
        Minimum steps per oscillator period; coarser records are sub-stepped.

    Returns
    -------
    ResponseSpectrum
        ``psa`` = ω²·max|u| (m/s²) and ``sd`` = max|u| (m) per frequency.
    """
    a = np.ascontiguousarray(acceleration, dtype=float)
    f = np.asarray(frequencies_hz, dtype=float)
    if a.ndim != 1 or a.size < 2:
        raise InputDataError("response_spectrum: need a 1-D acceleration of at least 2 samples")
    if not np.all(np.isfinite(a)):
        raise InputDataError("response_spectrum: acceleration contains NaN or infinity")
    if not (dt > 0 and np.isfinite(dt)):
        raise InputDataError(f"response_spectrum: dt must be positive, got {dt}")
    if f.size == 0 or np.any(f <= 0) or not np.all(np.isfinite(f)):
        raise InputDataError("response_spectrum: frequencies must be positive and finite")
    if not (damping >= 0 and np.isfinite(damping)):
        raise InputDataError(f"response_spectrum: damping must be ≥ 0, got {damping}")
    if samples_per_period < 1:
        raise InputDataError("response_spectrum: samples_per_period must be ≥ 1")
    sd = np.empty(f.size)
    for i, fi in enumerate(f):
        m = max(1, math.ceil(samples_per_period * dt * fi - 1e-9))
        A, B = nigam_jennings_coefficients(2 * math.pi * fi, damping, dt / m)
        sd[i] = _PEAK(a, m, A, B, dt / m)
    return ResponseSpectrum(f, (2 * np.pi * f) ** 2 * sd, sd, float(damping))


# ------------------------------------------------------------------ matching rules
@dataclass
class MatchResult:
    """Outcome of a spectrum match: ``passed`` with the numbers that decided it."""

    passed: bool
    rule: str
    frequency_hz: np.ndarray
    trs: np.ndarray
    rrs: np.ndarray
    worst_below: float  # largest shortfall, fraction of the RRS (0.12 = 12 % below)
    worst_above: float  # largest excess, fraction of the RRS
    max_adjacent_below: int
    reasons: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "passed": bool(self.passed),
            "rule": self.rule,
            "worst_below_fraction": float(self.worst_below),
            "worst_above_fraction": float(self.worst_above),
            "max_adjacent_below": int(self.max_adjacent_below),
            "points": int(self.frequency_hz.size),
            "reasons": list(self.reasons),
        }


def srp_frequencies(f_min: float = 0.1, f_max: float = 50.0, per_decade: int = 100) -> np.ndarray:
    """Log-spaced frequencies (Hz), ``per_decade`` points per decade, both ends included."""
    n = int(math.ceil(per_decade * math.log10(f_max / f_min))) + 1
    return np.geomspace(f_min, f_max, n)


def _longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for b in mask:
        cur = cur + 1 if b else 0
        best = max(best, cur)
    return best


def _compare(f, trs, rrs):
    ratio = trs / rrs
    below = ratio < 1.0
    return ratio, below, float(max(0.0, 1 - ratio.min())), float(max(0.0, ratio.max() - 1))


def srp_371_match(
    frequency_hz,
    trs,
    rrs,
    *,
    max_below: float = 0.10,
    max_adjacent_below: int = 9,
    max_above: float = 0.30,
) -> MatchResult:
    """SRP 3.7.1 spectrum match of a TRS against its RRS on the same frequencies.

    The caller computes both on ≥ 100 log points per decade, 0.1–50 Hz, at 5 % damping
    (:func:`srp_frequencies`); the rule: no point more than ``max_below`` below the RRS, at
    most ``max_adjacent_below`` adjacent points below it, no point more than ``max_above``
    above it.
    """
    f = np.asarray(frequency_hz, float)
    trs, rrs = np.asarray(trs, float), np.asarray(rrs, float)
    ratio, below, wb, wa = _compare(f, trs, rrs)
    run = _longest_run(below)
    reasons = []
    if wb > max_below + 1e-12:
        i = int(np.argmin(ratio))
        reasons.append(f"{wb:.1%} below the target at {f[i]:.3g} Hz (limit {max_below:.0%})")
    if run > max_adjacent_below:
        reasons.append(f"{run} adjacent points below the target (limit {max_adjacent_below})")
    if wa > max_above + 1e-12:
        i = int(np.argmax(ratio))
        reasons.append(f"{wa:.1%} above the target at {f[i]:.3g} Hz (limit {max_above:.0%})")
    decades = math.log10(f[-1] / f[0]) if f.size > 1 else 0.0
    if decades > 0 and (f.size - 1) / decades < 100 - 1e-6:
        reasons.append(f"only {(f.size - 1) / decades:.0f} points per decade (rule: ≥ 100)")
    return MatchResult(not reasons, "SRP 3.7.1", f, trs, rrs, wb, wa, run, reasons)


def envelope_match(
    frequency_hz, trs, rrs, *, lower: float = 0.0, upper: float | None = None
) -> MatchResult:
    """TRS must envelope the RRS: ≥ (1 − lower)·RRS everywhere, ≤ (1 + upper)·RRS if given."""
    f = np.asarray(frequency_hz, float)
    trs, rrs = np.asarray(trs, float), np.asarray(rrs, float)
    ratio, below, wb, wa = _compare(f, trs, rrs)
    reasons = []
    if wb > lower + 1e-12:
        i = int(np.argmin(ratio))
        reasons.append(f"{wb:.1%} below the RRS at {f[i]:.3g} Hz (tolerance {lower:.0%})")
    if upper is not None and wa > upper + 1e-12:
        i = int(np.argmax(ratio))
        reasons.append(f"{wa:.1%} above the RRS at {f[i]:.3g} Hz (tolerance {upper:.0%})")
    return MatchResult(
        not reasons, "envelope", f, trs, rrs, wb, wa, _longest_run(ratio < 1 - lower), reasons
    )


# ------------------------------------------------------------------ required spectra
@dataclass
class RequiredSpectrum:
    """A required response spectrum: PSA (m/s²) at frequencies (Hz), log-log interpolated."""

    name: str
    frequency_hz: np.ndarray
    psa: np.ndarray
    damping: float
    band_hz: tuple[float, float]
    source: str = ""

    def __call__(self, f_hz) -> np.ndarray:
        f = np.asarray(f_hz, float)
        lf, lp = np.log(self.frequency_hz), np.log(np.maximum(self.psa, 1e-300))
        return np.exp(np.interp(np.log(f), lf, lp))


def read_rrs_csv(path: str | Path, *, damping: float = 0.05) -> RequiredSpectrum:
    """Read a user RRS table: CSV with a header ``frequency [Hz], psa [g]`` (units in
    brackets; frequency in Hz, acceleration in g or m/s^2), then one row per point.

    Raises
    ------
    InputDataError
        One line naming the file, line and problem.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise InputDataError(f"{path}: cannot read RRS table: {err.strerror}") from None
    rows = [r for r in csv.reader(lines) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise InputDataError(f"{path}: RRS table needs a header and at least 2 rows")
    head = [h.strip() for h in rows[0]]
    if len(head) != 2:
        raise InputDataError(f"{path}: header must have 2 columns (frequency, psa), got {head}")
    units = []
    for h, dim in zip(head, ("frequency", "acceleration")):
        if "[" not in h or not h.endswith("]"):
            raise InputDataError(f"{path}: header column {h!r} needs a unit in brackets")
        unit = h[h.index("[") + 1 : -1]
        try:
            units.append(to_si(1.0, unit, dim))
        except Exception as err:
            raise InputDataError(f"{path}: header column {h!r}: {err}") from None
    f, a = [], []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != 2:
            raise InputDataError(f"{path}: row {n}: expected 2 values, got {len(r)}")
        try:
            fv, av = float(r[0]), float(r[1])
        except ValueError:
            raise InputDataError(f"{path}: row {n}: not a number: {r}") from None
        if not (fv > 0 and av > 0 and math.isfinite(fv) and math.isfinite(av)):
            raise InputDataError(f"{path}: row {n}: frequency and psa must be positive")
        f.append(fv * units[0])
        a.append(av * units[1])
    f, a = np.asarray(f), np.asarray(a)
    if np.any(np.diff(f) <= 0):
        raise InputDataError(f"{path}: frequencies must increase strictly")
    return RequiredSpectrum(path.stem, f, a, damping, (float(f[0]), float(f[-1])), str(path))


def ac156_rrs(*, sds: float, z_over_h: float = 0.0) -> RequiredSpectrum:
    """AC156-style horizontal RRS (5 % damping) from S_DS (in g) and z/h.

    A_FLX-H = S_DS·(1 + 2·z/h) ≤ 1.6·S_DS and A_RIG-H = 0.4·S_DS·(1 + 2·z/h) (≤ 1.2·S_DS
    since z/h ≤ 1); flat at A_FLX-H from 1.3 to 8.3 Hz, a straight line in log-log from
    (8.3 Hz, A_FLX-H) to (33.3 Hz, A_RIG-H), flat at A_RIG-H above; below 1.3 Hz the
    log-log line through (0.1 Hz, 0.1·A_FLX-H). Source: two public secondary sources (a
    test-lab summary of ICC-ES AC156 §6 and an independent open-source implementation), **not
    the standard's text**: a lab must check it against the AC156 edition it holds
    (docs/certification.md, "What is sourced"). The test band is 1.3–33.3 Hz.
    """
    if not (sds > 0 and z_over_h >= 0):
        raise InputDataError("ac156_rrs: sds must be positive and z/h ≥ 0")
    amp = 1 + 2 * min(z_over_h, 1.0)
    flx = min(sds * amp, 1.6 * sds) * G
    rig = min(0.4 * sds * amp, 1.2 * sds) * G
    f = np.array([0.1, 1.3, 8.3, 33.3, 100.0])
    a = np.array([0.1 * flx, flx, flx, rig, rig])
    return RequiredSpectrum(
        f"AC156-style S_DS={sds:g} g z/h={z_over_h:g}",
        f,
        a,
        0.05,
        (1.3, 33.3),
        "AC156-style horizontal RRS (secondary sources, not verified against the standard)",
    )


def ieee693_rrs(*, level: str = "high", damping: float = 0.02) -> RequiredSpectrum:
    """IEEE Std 693-2005 required response spectrum (in g, then m/s²), horizontal,
    qualification level, for a seismic level and damping.

    With β = (3.21 − 0.68·ln(100·ζ))/2.1156 (high level; the moderate level is half):
    Sa = 1.144·β·f (0.3 ≤ f ≤ 1.1 Hz; below 0.3 Hz the same line), 1.25·β (1.1–8 Hz),
    (13.2β − 5.28)/f − 0.4β + 0.66 (8–33 Hz), 0.5 g (above 33 Hz, any damping). The plateau is
    1.25 g at 5 % and 1.618 g at 2 % (high). As implemented alike in two independent public
    codes that cite IEEE 693-2005 (T. Irvine's Vibrationdata ``IEEE_RSS.m``; A. H. Nielsen's
    Qtools ``ieee693_2005``); to be confirmed against a licensed copy of the edition the lab
    certifies to (docs/certification.md).
    """
    scale = {"high": 1.0, "moderate": 0.5}.get(level)
    if scale is None:
        raise InputDataError(f"ieee693_rrs: level must be high or moderate, got {level!r}")
    if not 0 < damping < 1:
        raise InputDataError("ieee693_rrs: damping must be in (0, 1)")
    beta = (3.21 - 0.68 * math.log(100 * damping)) / 2.1156
    f = np.geomspace(0.1, 100.0, 400)
    sa = np.where(
        f <= 1.1,
        1.144 * beta * f,
        np.where(
            f <= 8.0,
            1.25 * beta,
            np.where(f <= 33.0, (13.2 * beta - 5.28) / f - 0.4 * beta + 0.66, 0.5),
        ),
    )
    return RequiredSpectrum(
        f"IEEE 693-2005 {level} ζ={damping:g}",
        f,
        sa * scale * G,
        damping,
        (0.3, 33.0),
        f"IEEE Std 693-2005 RRS, {level} level (two public implementations agree; confirm against "
        "the licensed standard)",
    )
