"""FRF measurement from time histories: H1, H2, coherence, random error; periodic multisine.

Methods (Bendat & Piersol; Pintelon & Schoukens):

* :func:`welch_frf` — Welch averaging with a Hann window and 50 % overlap by default,
  cross and auto spectra averaged by the **mean** (the median is biased for complex
  spectra). H1 = G_xy/G_xx (noise on the output), H2 = G_yy/G_yx (noise on the input),
  γ² = |G_xy|²/(G_xx·G_yy). Normalized random error of |H1| per line
  ε = √((1 − γ²)/(2·γ²·n_d)) with n_d the *independent* averages: overlapped Hann segments
  are not independent, so n_d counts the non-overlapping length (record/nperseg).
* :func:`multisine_frf` — for a periodic excitation (random-phase multisine, whole periods):
  discard transient periods, FFT each period with no window (no leakage), average the
  spectra over periods, H = Ȳ/X̄ on the excited lines, and the noise variance of H from the
  period-to-period scatter (σ²_H = σ²_Y/(P·|X̄|²) for a noise-free reference).

Both return an :class:`~stsi_hil.frf.FRF` with its coherence and random error.

The figures of merit of a time history against its reference are here too, each defined
once: :func:`nrms` (rms error over rms reference), :func:`delay` (the lag at the
cross-correlation peak, refined between samples) and the FRF statistics
:func:`random_error` and :func:`line_correlation`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from stsi_hil.errors import InputDataError
from stsi_hil.frf import FRF

__all__ = [
    "welch_frf",
    "multisine_frf",
    "run_frf",
    "random_error",
    "line_correlation",
    "nrms",
    "delay",
]


def random_error(coherence, n_averages: float) -> np.ndarray:
    """Normalized random error of |H1| per line, √((1 − γ²)/(2·γ²·n_d)) (Bendat & Piersol),
    n_d the independent averages (∞ where γ² = 0, 0 where γ² = 1)."""
    c = np.asarray(coherence, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt((1 - c) / (2 * c * n_averages))


def line_correlation(window: str = "hann", *, nperseg: int = 1024) -> float:
    """Variance factor κ = Σ_l |ρ_l|² of neighbouring FFT lines of a windowed estimate.

    ρ_l is the correlation of lines l bins apart for a white input: Σ w²·e^{−2πi·l·n/N}
    / Σ w². A sum of whitened residuals over K lines then carries about K/κ independent
    lines' worth of information. ``"none"`` (rectangular, whole periods) gives 1.
    """
    if window in ("none", "rect", "boxcar", "rectangular", "multisine"):
        return 1.0
    try:
        w = signal.get_window(window, nperseg, fftbins=True) ** 2
    except ValueError as err:
        raise InputDataError(f"unknown window {window!r}: {err}") from None
    n = np.arange(nperseg)
    rho = [
        abs(np.sum(w * np.exp(-2j * np.pi * lag * n / nperseg))) / w.sum() for lag in range(1, 9)
    ]
    return float(1.0 + 2.0 * np.sum(np.square(rho)))


def nrms(error, reference) -> float:
    """rms(error)/rms(reference): the normalized rms error (∞ for a zero reference)."""
    r = float(np.sqrt(np.mean(np.square(reference))))
    return float(np.sqrt(np.mean(np.square(error))) / r) if r > 0 else math.inf


def delay(reference, response, fs: float, *, max_lag: float = 1.0) -> float:
    """Lag (s) of ``response`` behind ``reference`` at their cross-correlation peak.

    The peak is searched within ±``max_lag`` s and refined between samples by the parabola
    through it and its two neighbours; > 0 when the response lags.
    """
    r = np.asarray(reference, dtype=float)
    y = np.asarray(response, dtype=float)
    xc = signal.correlate(y, r, mode="full")
    lags = signal.correlation_lags(y.size, r.size, mode="full")
    m = min(int(max_lag * fs), r.size - 1)
    sel = np.abs(lags) <= m
    xc, lags = xc[sel], lags[sel]
    i = int(np.argmax(xc))
    off = 0.0
    if 0 < i < xc.size - 1:
        a, b, c = xc[i - 1], xc[i], xc[i + 1]
        den = a - 2 * b + c
        off = 0.5 * (a - c) / den if den != 0 else 0.0
    return float((lags[i] + off) / fs)


def _check(x: np.ndarray, y: np.ndarray, fs: float, what: str) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape:
        raise InputDataError(
            f"{what}: reference and response must be 1-D of equal length, got {x.shape}, {y.shape}"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise InputDataError(f"{what}: reference or response contains NaN or infinity")
    if not (np.isfinite(fs) and fs > 0):
        raise InputDataError(f"{what}: sample rate must be positive, got {fs}")
    return x, y


def _segment_length(n: int, fs: float, nperseg: int | None, overlap: float) -> int:
    if nperseg is None:
        nperseg = int(min(n // 8, 8 * fs))
    if nperseg < 16 or nperseg > n:
        raise InputDataError(
            f"welch_frf: record of {n} samples is too short for segments of {nperseg} "
            f"(resolution {fs / max(nperseg, 1):.3g} Hz)"
        )
    if not 0 <= overlap < 1:
        raise InputDataError(f"welch_frf: overlap must be in [0, 1), got {overlap}")
    return nperseg


def welch_frf(
    reference,
    response,
    fs: float,
    *,
    nperseg: int | None = None,
    overlap: float = 0.5,
    window: str = "hann",
    estimator: str = "H1",
    detrend: str | bool = "constant",
    fmin: float | None = None,
    fmax: float | None = None,
) -> FRF:
    """Estimate the FRF response/reference by Welch averaging.

    Parameters
    ----------
    reference, response : array_like
        Input and output time histories, same length, sampled at ``fs``.
    fs : float
        Sample rate (Hz).
    nperseg : int, optional
        Segment length; default ``min(n // 8, 8·fs)`` (at least 8 averages, at most
        0.125 Hz resolution).
    overlap : float
        Fraction of segment overlap (0 ≤ overlap < 1).
    window : str
        Window name for :func:`scipy.signal.get_window`.
    estimator : {"H1", "H2"}
        Which estimate goes in ``response``; the other is kept in ``h2``/coherence.
    fmin, fmax : float, optional
        Keep only lines in this band (Hz); the DC line is always dropped.

    Raises
    ------
    InputDataError
        Mismatched or non-finite data, or a record too short for the segment length.
    """
    x, y = _check(reference, response, fs, "welch_frf")
    n = x.size
    nperseg = _segment_length(n, fs, nperseg, overlap)
    kw = dict(
        fs=fs,
        window=window,
        nperseg=nperseg,
        noverlap=int(round(overlap * nperseg)),
        detrend=detrend,
        average="mean",
    )
    f, Gxx = signal.welch(x, **kw)
    _, Gyy = signal.welch(y, **kw)
    _, Gxy = signal.csd(x, y, **kw)  # conj(X)·Y
    keep = f > 0
    if fmin is not None:
        keep &= f >= fmin
    if fmax is not None:
        keep &= f <= fmax
    f, Gxx, Gyy, Gxy = f[keep], Gxx[keep], Gyy[keep], Gxy[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        H1 = Gxy / Gxx
        H2 = Gyy / np.conj(Gxy)
        coh = np.clip(np.abs(Gxy) ** 2 / (Gxx * Gyy), 0.0, 1.0)
    n_d = max(1, n // nperseg)
    eps = random_error(coh, n_d)
    if estimator not in ("H1", "H2"):
        raise InputDataError(f"welch_frf: estimator must be H1 or H2, got {estimator!r}")
    H = H1 if estimator == "H1" else H2
    return FRF(
        f,
        H,
        "table_displacement",
        coh,
        eps,
        n_d,
        estimator,
        H2 if estimator == "H1" else H1,
        kappa=line_correlation(window, nperseg=nperseg),
    )


def multisine_frf(
    reference,
    response,
    fs: float,
    *,
    period_samples: int,
    discard_periods: int = 1,
    fmin: float | None = None,
    fmax: float | None = None,
    lines: np.ndarray | None = None,
) -> FRF:
    """Estimate the FRF from a periodic excitation by period averaging.

    Parameters
    ----------
    reference, response : array_like
        Time histories holding whole periods of a periodic reference.
    fs : float
        Sample rate (Hz).
    period_samples : int
        Samples per period.
    discard_periods : int
        Leading periods dropped as transient.
    fmin, fmax : float, optional
        Band to keep (Hz).
    lines : array_like of int, optional
        FFT bins that are excited; default: every bin where the reference spectrum is
        above 1e-6 of its maximum.

    Notes
    -----
    The coherence column is derived from the period scatter as 1/(1 + P·(σ_H/|H|)²), the
    coherence Welch with P averages would show for the same noise; ``random_error`` is
    σ_H/|H| of the averaged estimate.
    """
    x, y = _check(reference, response, fs, "multisine_frf")
    N = int(period_samples)
    if N < 8:
        raise InputDataError(f"multisine_frf: period of {N} samples is too short")
    P = x.size // N - discard_periods
    if P < 2:
        raise InputDataError(
            f"multisine_frf: need at least 2 periods after discarding {discard_periods}, "
            f"record holds {x.size / N:.2f} periods of {N} samples"
        )
    start = discard_periods * N
    X = np.fft.rfft(x[start : start + P * N].reshape(P, N), axis=1)
    Y = np.fft.rfft(y[start : start + P * N].reshape(P, N), axis=1)
    f = np.fft.rfftfreq(N, 1.0 / fs)
    Xm, Ym = X.mean(axis=0), Y.mean(axis=0)
    if lines is None:
        amp = np.abs(Xm)
        lines = np.nonzero(amp > 1e-6 * amp.max())[0]
    lines = np.asarray(lines, dtype=int)
    lines = lines[lines > 0]
    if fmin is not None:
        lines = lines[f[lines] >= fmin]
    if fmax is not None:
        lines = lines[f[lines] <= fmax]
    if lines.size == 0:
        raise InputDataError("multisine_frf: no excited lines in the band")
    H = Ym[lines] / Xm[lines]
    # period-to-period scatter of the per-period FRF estimates Y_p/X_p
    Hp = Y[:, lines] / X[:, lines]
    var_H = np.var(Hp, axis=0, ddof=1) / P  # variance of the mean
    rel = np.sqrt(var_H) / np.maximum(np.abs(H), 1e-300)
    coh = 1.0 / (1.0 + rel**2 * P)
    return FRF(f[lines], H, "table_displacement", coh, rel, P, "multisine", None)


def run_frf(
    record,
    *,
    method: str | None = None,
    resolution: float | None = None,
    fmin: float | None = None,
    fmax: float | None = None,
    output: str = "table_displacement",
) -> FRF:
    """The FRF reference → ``output`` of a run log (:class:`~stsi_hil.runlog.RunRecord`).

    Only cycles the controller ran the profile in (state RUNNING) enter. The method and its
    settings come from the run's ``frf`` attribute (the test profile's ``[frf]``) unless
    given: ``welch`` with ``resolution`` (Hz, default 0.25) and 50 % Hann overlap, or
    ``multisine`` with the period recorded for the reference.
    """
    settings = record.frf_settings
    method = method or settings.get("method", "welch")
    if method == "none":
        method = "welch"
    fmin = settings.get("f_min") if fmin is None else fmin
    fmax = settings.get("f_max") if fmax is None else fmax
    ch = record.channels
    sl = record.running(min_cycles=16, purpose="for an FRF")
    x, y = ch["reference"][sl], ch[output][sl]
    fs = record.fs
    where = str(record.path)
    try:
        if method == "multisine":
            meta = record.reference_meta
            if "period_samples" not in meta:
                raise InputDataError(
                    f"{where}: multisine FRF needs the reference period (reference_meta)"
                )
            return multisine_frf(
                x,
                y,
                fs,
                period_samples=int(meta["period_samples"]),
                discard_periods=1,
                lines=np.asarray(meta.get("lines")) if meta.get("lines") else None,
                fmin=fmin,
                fmax=fmax,
            )
        res = resolution or settings.get("resolution", 0.25)
        return welch_frf(x, y, fs, nperseg=int(round(fs / res)), fmin=fmin, fmax=fmax)
    except InputDataError as err:
        if str(err).startswith(where):
            raise
        raise InputDataError(f"{where}: {err}") from None
