"""Trace before fit: a non-parametric look at where and how the calibrated model misses.

For every fitted line of every run the **ratio** ρ_k = H_measured,k / H_model,k of the
table-displacement FRF to the calibrated nominal model, with its standard deviation
σ_ρ,k = σ_k/|H_model,k| (the line's random error), and its distance from 1 in noise units,
z_k = |ρ_k − 1|/σ_ρ,k. A correct model leaves ρ ≈ 1 within noise everywhere; a missing
effect leaves its own signature, and the signature is read three ways:

* **phase slope**: the weighted least-squares fit arg ρ ≈ −2π·f·τ (through the origin) is
  a delay τ (s) the model lacks, with its standard error;
* **low-order rational fit** of ρ·e^{j2πfτ} (the slope removed) on the lines and their
  mirror images at −f (so the fit is close to real-coefficient), in the variable
  x = j·f = s/2π: weighted vector fitting (Gustavsen & Semlyen 1999, weights 1/σ_ρ),
  started from the poles of the AAA fit (:class:`scipy.interpolate.AAA`, Nakatsukasa,
  Sète & Trefethen 2018) and from log-spaced pairs, the better kept. AAA alone
  interpolates its support points and follows the noise where σ varies from line to
  line; the weighted relocation does not. The degree is the lowest whose mean whitened
  misfit is within 10 % of the best up to :data:`MAX_DEGREE`. Its poles and zeros (natural frequency
  f = |x|, damping ζ = −Re x/|x|) are where the residual resonates and where it has
  anti-resonances; pole–zero pairs closer than 1 % (Froissart doublets of the noise) are
  dropped;
* **band**: the lines where z (a running median over 5 lines) exceeds :data:`Z_LIMIT`.

The trace seeds the candidate fits (:mod:`stsi_hil.calibration.effects`): a mode's or a
reaction mass's frequency at a residual pole or zero, a delay at the phase slope, the
corner of a valve stage or filter where a lag of that slope would put it. It is the
picture of "what is missing" in ``--plot`` and ``--report``, and tells where an
unexplained residual lives.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import AAA
from scipy.ndimage import median_filter

__all__ = ["Trace", "trace", "MAX_DEGREE", "Z_LIMIT"]

#: Highest degree of the rational fit of the ratio.
MAX_DEGREE = 8
#: A line is off the model when its running-median z exceeds this.
Z_LIMIT = 3.0


@dataclass
class Trace:
    """The residual of a calibrated model, read without a parametric effect.

    Attributes
    ----------
    f : numpy.ndarray
        Lines (Hz) of every run, in run order.
    ratio, sigma : numpy.ndarray
        H_measured/H_model per line and its standard deviation.
    z : numpy.ndarray
        |ρ − 1|/σ_ρ per line.
    tau, tau_std : float
        Phase slope as a delay (s, positive: the data lag the model) and its std.
    degree : int
        Degree of the rational fit (0: the ratio is flat within noise).
    misfit : float
        Mean |ρ·e^{j2πfτ} − R|²/σ² of the rational fit R (≈ 1 when it explains the ratio).
    poles, zeros : list of dict
        ``hz``, ``zeta`` of the rational fit's poles and zeros within a factor 3 of the
        measured band, strongest first for poles (by |residue|/|Re pole|).
    band : tuple of float or None
        Lines (Hz) between which the residual is off the model; None: nowhere.
    lines_off : int
        How many lines are.
    """

    f: np.ndarray
    ratio: np.ndarray
    sigma: np.ndarray
    z: np.ndarray
    tau: float
    tau_std: float
    degree: int
    misfit: float
    poles: list[dict] = field(default_factory=list)
    zeros: list[dict] = field(default_factory=list)
    band: tuple[float, float] | None = None
    lines_off: int = 0
    rational: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def seed_frequencies(self) -> tuple[float, ...]:
        """Frequencies (Hz) the candidates start from: residual poles and zeros, and the
        corners a first- or second-order lag of the phase slope would have."""
        out = [p["hz"] for p in self.poles] + [z["hz"] for z in self.zeros]
        if abs(self.tau) > 2 * self.tau_std:
            w = 1.0 / abs(self.tau)
            out += [w / (2 * math.pi), math.sqrt(2) * w / (2 * math.pi), 2 * w / (2 * math.pi)]
        return tuple(float(v) for v in out if math.isfinite(v) and v > 0)

    def model(self, f_hz) -> np.ndarray:
        """The fitted ratio (rational fit times the phase slope) at ``f_hz``."""
        f = np.asarray(f_hz, dtype=float)
        r = self.rational(1j * f) if self.rational is not None else np.ones(f.size, complex)
        return r * np.exp(-2j * np.pi * f * self.tau)

    def as_dict(self) -> dict:
        return {
            "delay_s": self.tau,
            "delay_std_s": self.tau_std,
            "rational_degree": self.degree,
            "rational_misfit": self.misfit,
            "poles": self.poles,
            "zeros": self.zeros,
            "band_hz": list(self.band) if self.band else None,
            "lines_off": self.lines_off,
            "lines": int(self.f.size),
            "max_z": float(self.z.max()) if self.z.size else 0.0,
            "summary": self.summary(),
        }

    def summary(self) -> str:
        """One line: where the residual lives and what it looks like."""
        if self.band is None:
            return "the residual is within noise on every line"
        parts = [
            f"off the model at {self.band[0]:.3g}–{self.band[1]:.3g} Hz ({self.lines_off} lines)"
        ]
        if self.poles:
            parts.append(
                "residual poles at "
                + ", ".join(f"{p['hz']:.3g} Hz (ζ {p['zeta']:.2g})" for p in self.poles[:3])
            )
        if self.zeros:
            parts.append("zeros at " + ", ".join(f"{z['hz']:.3g} Hz" for z in self.zeros[:3]))
        if abs(self.tau) > 2 * self.tau_std:
            parts.append(f"phase slope {1e3 * self.tau:+.3g} ms")
        return "; ".join(parts)


def _phase_slope(f, rho, sig) -> tuple[float, float]:
    """Weighted LS of arg ρ = −2π·f·τ through the origin: (τ, std τ)."""
    ph = np.angle(rho)
    w = (np.abs(rho) / np.maximum(sig, 1e-300)) ** 2 * 2.0  # phase variance σ²/(2|ρ|²)
    a = -2 * np.pi * f
    den = float(np.sum(w * a * a))
    if den <= 0:
        return 0.0, math.inf
    tau = float(np.sum(w * a * ph) / den)
    dof = max(f.size - 1, 1)
    s2 = max(1.0, float(np.sum(w * (ph - a * tau) ** 2)) / dof)
    return tau, math.sqrt(s2 / den)


def _aaa_poles(x, y, degree: int) -> np.ndarray | None:
    """Poles of the AAA fit of degree ``degree`` (None when it fails)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p = np.asarray(AAA(x, y, rtol=0.0, max_terms=degree + 1, clean_up=False).poles())
    except (np.linalg.LinAlgError, ValueError, ZeroDivisionError):
        return None
    return p if p.size == degree and np.all(np.isfinite(p)) else None


def _log_poles(lo: float, hi: float, degree: int) -> np.ndarray:
    """Vector fitting's customary start: lightly damped pairs log-spaced over the band."""
    out = []
    for q in np.geomspace(max(lo, 1e-3), hi, max(degree // 2, 1))[: degree // 2]:
        out += [-q / 50 + 1j * q, -q / 50 - 1j * q]
    if degree % 2:
        out.append(-math.sqrt(lo * hi))
    return np.array(out, dtype=complex)


class _Rational:
    """Σ c_n/(x − a_n) + d."""

    def __init__(self, a, c, d):
        self.a, self.c, self.d = a, c, d

    def __call__(self, x):
        x = np.atleast_1d(x)
        return (1.0 / (x[:, None] - self.a[None, :])) @ self.c + self.d

    def poles(self):
        return self.a

    def residues(self):
        return self.c

    def roots(self):
        # zeros of the pole-residue form: eigenvalues of diag(a) − c·1ᵀ/d
        if abs(self.d) < 1e-300:
            return np.zeros(0, complex)
        n = self.a.size
        return np.linalg.eigvals(np.diag(self.a) - np.outer(self.c, np.ones(n)) / self.d)


def _vector_fit(x, y, w, a, iters: int = 10) -> _Rational:
    """Weighted vector fitting (Gustavsen & Semlyen 1999) from poles ``a``: pole relocation
    by the zeros of the weighting function σ(x), unstable poles flipped, then the residues
    by weighted least squares."""
    for _ in range(iters):
        with np.errstate(divide="ignore", invalid="ignore"):
            Phi = 1.0 / (x[:, None] - a[None, :])
        A = np.hstack([Phi, np.ones((x.size, 1)), -y[:, None] * Phi]) * w[:, None]
        if not np.all(np.isfinite(A)):
            raise ValueError("a pole landed on a line")
        sol, *_ = np.linalg.lstsq(A, y * w, rcond=None)
        ct = sol[a.size + 1 :]
        a = np.linalg.eigvals(np.diag(a) - np.outer(np.ones(a.size), ct))
        a = np.where(a.real > 0, -a.real + 1j * a.imag, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        Phi = 1.0 / (x[:, None] - a[None, :])
    A = np.hstack([Phi, np.ones((x.size, 1))]) * w[:, None]
    if not np.all(np.isfinite(A)):
        raise ValueError("a pole landed on a line")
    sol, *_ = np.linalg.lstsq(A, y * w, rcond=None)
    return _Rational(a, sol[:-1], sol[-1])


def _roots(vals: np.ndarray, lo: float, hi: float) -> list[dict]:
    out = []
    for x in vals:
        hz = abs(x)
        if not (lo / 3 <= hz <= 3 * hi) or x.imag < -1e-9 * hz:
            continue  # out of reach of the data, or the mirror image of a kept one
        out.append({"hz": float(hz), "zeta": float(-x.real / hz) if hz > 0 else 1.0, "x": x})
    return out


def _doublets(poles: list[dict], zeros: list[dict]) -> tuple[list[dict], list[dict]]:
    """Drop pole–zero pairs closer than 1 % of their frequency (noise doublets)."""
    keep_p, used = [], set()
    for p in poles:
        j = next(
            (
                j
                for j, z in enumerate(zeros)
                if j not in used and abs(p["x"] - z["x"]) < 0.01 * p["hz"]
            ),
            None,
        )
        if j is None:
            keep_p.append(p)
        else:
            used.add(j)
    return keep_p, [z for j, z in enumerate(zeros) if j not in used]


def _rational(f, y, sig):
    """Lowest-degree rational fit of y(f) within 10 % of the best misfit up to
    :data:`MAX_DEGREE`: (degree, misfit, fit). Each degree is vector-fitted (weighted by
    1/σ) from two starts, the AAA fit's poles and log-spaced pairs; the better is kept."""
    x = np.concatenate([1j * f, -1j * f])
    yy = np.concatenate([y, np.conj(y)])
    w = 1.0 / np.concatenate([sig, sig])
    lo, hi = float(f.min()), float(f.max())
    fits = [(0, float(np.mean(np.abs(y - 1.0) ** 2 / sig**2)), None)]
    for d in range(1, MAX_DEGREE + 1):
        if 2 * (d + 1) >= x.size:
            break
        best = None
        for a0 in (_aaa_poles(x, yy, d), _log_poles(lo, hi, d)):
            if a0 is None:
                continue
            try:
                r = _vector_fit(x, yy, w, a0.astype(complex))
                m = float(np.mean(np.abs(y - r(1j * f)) ** 2 / sig**2))
            except (np.linalg.LinAlgError, ValueError):
                continue
            if math.isfinite(m) and (best is None or m < best[1]):
                best = (d, m, r)
        if best is not None:
            fits.append(best)
    top = min(m for _d, m, _r in fits)
    return next(t for t in fits if t[1] <= 1.1 * top + 0.05)


def trace(problem, theta: np.ndarray) -> Trace:
    """The residual trace of ``problem`` (the calibrated nominal model) at ``theta``.

    Parameters
    ----------
    problem : stsi_hil.calibration.fit.Problem
    theta : numpy.ndarray
        The fitted parameters.
    """
    fs, rhos, sigs = [], [], []
    Hs = problem.responses(np.asarray(theta)[None, :], problem.report_blocks)
    for blk, H in zip(problem.report_blocks, Hs):
        b = blk.block
        Hm = H[0]
        ok = np.abs(Hm) > 0
        fs.append(b.frequency_hz[ok])
        rhos.append(b.response[ok] / Hm[ok])
        sigs.append(b.sigma[ok] / np.abs(Hm[ok]))
    f, rho, sig = (np.concatenate(a) for a in (fs, rhos, sigs))
    sig = np.maximum(sig, 1e-12)
    z = np.abs(rho - 1.0) / sig
    order = np.argsort(f, kind="stable")
    zs = np.empty_like(z)
    zs[order] = median_filter(z[order], size=5, mode="nearest") if z.size >= 5 else z[order]
    off = zs > Z_LIMIT
    band = (float(f[off].min()), float(f[off].max())) if off.sum() >= 3 else None
    tau, tau_std = _phase_slope(f, rho, sig)
    if not abs(tau) > 3 * tau_std:
        tau = 0.0
    y = rho * np.exp(2j * np.pi * f * tau)
    degree, misfit, r = _rational(f, y, sig)
    poles: list[dict] = []
    zeros: list[dict] = []
    if r is not None:
        lo, hi = float(f.min()), float(f.max())
        poles = _roots(np.asarray(r.poles()), lo, hi)
        zeros = _roots(np.asarray(r.roots()), lo, hi)
        poles, zeros = _doublets(poles, zeros)
        res = dict(zip(np.asarray(r.poles()).tolist(), np.abs(np.asarray(r.residues())).tolist()))
        for p in poles:
            p["strength"] = float(res.get(p["x"], 0.0) / max(abs(p["x"].real), 1e-9 * p["hz"]))
        poles.sort(key=lambda p: -p["strength"])
    for item in poles + zeros:
        item.pop("x", None)
    return Trace(
        f=f,
        ratio=rho,
        sigma=sig,
        z=z,
        tau=tau,
        tau_std=tau_std,
        degree=degree,
        misfit=misfit,
        poles=poles,
        zeros=zeros,
        band=band,
        lines_off=int(off.sum()),
        rational=r,
    )
