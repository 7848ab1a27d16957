"""Measured runs, ready to fit: FRF lines with their noise, and what the time history says.

A :class:`Run` is one test (one data file, or the FRF tables of one test) in one nominal
configuration. From a time history it holds:

* the measured FRFs reference → table displacement (and → spool when the spool position
  was logged), by :func:`stsi_hil.measure.welch_frf` (Hann, 50 % overlap) or, for a
  periodic reference (``# period:``), :func:`stsi_hil.measure.multisine_frf`, on the lines
  where the reference has power and the coherence is at least :data:`MIN_COHERENCE`;
* the zero-padded DFTs of reference and response, for the time-domain simulation error
  (``nrmse_time``) and the time-domain fit;
* operating samples — table velocity, valve command, predicted spool and load pressure —
  on which the nonlinear candidates are linearized (:mod:`stsi_hil.calibration.effects`);
* the distortion index: measured noise in band over the sensor noise seen above the band
  (≈ 1 or less for a linear table with sensor noise; ≫ 1 for nonlinear distortion).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import fft as sfft
from scipy import signal

from stsi_hil import model
from stsi_hil.datafiles.timehistory import TimeHistory
from stsi_hil.errors import InputDataError
from stsi_hil.frf import FRF
from stsi_hil.measure import line_correlation, multisine_frf, welch_frf
from stsi_hil.signals import parse_quantity
from stsi_physics import mechanics
from stsi_physics.parameters import SystemParameters

__all__ = ["MIN_COHERENCE", "TimeData", "Run", "prepare_runs"]

#: Lines below this coherence are not fitted (their random-error estimate is unreliable).
MIN_COHERENCE = 0.5
#: A line is excited when the reference PSD there is at least this fraction of its peak.
BAND_THRESHOLD = 1e-3
#: Over-subtraction of the sensor noise in the operating samples (:func:`_wiener`).
OVERSUBTRACTION = 1.5
#: Segments (non-overlapping) a record must hold at the requested resolution.
MIN_SEGMENTS = 4


@dataclass
class TimeData:
    """Zero-padded DFTs of a time history and its noise, for simulation errors."""

    fs: float
    n: int
    n_fft: int
    f: np.ndarray  # all rfft lines (Hz)
    R: np.ndarray
    X: np.ndarray
    excited: np.ndarray  # bool mask of lines where the reference has content
    noise_var: float  # variance of the measurement noise in x (m²)
    x_var: float  # variance of the measured x (m²)
    noise_f: np.ndarray  # frequencies of the noise PSD (Hz)
    noise_psd: np.ndarray  # one-sided PSD of the measurement noise in x (m²/Hz)


@dataclass
class Run:
    """One measured test in one nominal configuration.

    Attributes
    ----------
    name : str
        Source file (and record).
    base : SystemParameters
        Nominal parameters of the configuration.
    blocks : list of FRF
        The measured FRFs fitted, with their noise; the first is always the table
        displacement.
    level : float or None
        rms reference displacement (m).
    band : tuple of float
        Excited band (Hz).
    samples : dict or None
        Operating samples (SI arrays ``v``, ``u``, ``s``, ``P``) for linearization.
    time : TimeData or None
    distortion : float or None
        Distortion index (see module docstring).
    resolution : float or None
        Line spacing of the FRF estimate (Hz).
    """

    name: str
    base: SystemParameters
    blocks: list[FRF]
    level: float | None = None
    band: tuple[float, float] = (0.0, np.inf)
    samples: dict | None = None
    time: TimeData | None = None
    distortion: float | None = None
    resolution: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def frf(self) -> FRF:
        """The table-displacement FRF."""
        return self.blocks[0]


def _excited_band(r: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    f, G = signal.welch(r, fs=fs, nperseg=nperseg, noverlap=nperseg // 2, average="mean")
    return f, G >= BAND_THRESHOLD * G[1:].max()


def _fitted_lines(m: FRF, output: str, keep: np.ndarray, kappa: float) -> FRF | None:
    """The lines of a measured FRF that are fitted, with a noise floor on σ."""
    if keep.sum() < 3:
        return None
    b = m.select(keep)
    sigma = np.maximum(b.sigma, 1e-12 * np.abs(b.response).max())
    return FRF.from_sigma(output, b.frequency_hz, b.response, sigma, kappa, m.dof)


def _valve_response(p: SystemParameters, f: np.ndarray) -> np.ndarray:
    """Spool per valve command of the nominal valve, with the forward and loop delays."""
    s = 2j * np.pi * f
    Vn, Vd = mechanics.valve_polynomials(p.Td, p.valve_fn, p.valve_zeta)
    gv = np.polyval(Vn[0, ::-1], s) / np.polyval(Vd[0, ::-1], s)
    lag = p.delay
    if p.loop_rate > 0:
        lag += p.effective_computation_delay + 0.5 / p.loop_rate
    return gv * np.exp(-s * lag)


def _padded(th: TimeHistory):
    """Sample rate, reference, displacement, samples, zero-padded FFT length and its lines."""
    r, x = th.channels["reference"], th.channels["table_displacement"]
    nf = sfft.next_fast_len(2 * r.size, real=True)
    return th.fs, r, x, r.size, nf, np.fft.rfftfreq(nf, 1 / th.fs)


def _wiener(y: np.ndarray, r: np.ndarray, fs: float, fmax: float, f: np.ndarray) -> np.ndarray:
    """Gain on the lines ``f`` that takes the sensor noise out of channel ``y``:
    1 − β·N/G_yy (≥ 0, β = :data:`OVERSUBTRACTION`), with G_yy its Welch PSD and N the
    white noise level read above the excited band (as for the time-domain floor). Ones
    when no such lines exist. β > 1 because G_yy fluctuates about N on lines the signal
    does not reach, and the velocity weights those lines by (2πf)²: with β = 1 the
    velocity spread at 8 dB came out 1.8 × the truth, with 1.5 within 0.9–1.04 × from
    8 to 30 dB (referee friction cases).

    The operating samples are statistics of the signal (E|v|, E[v²], the spread of s and
    P_L), and white sensor noise, differentiated for the velocity, inflates them: at the
    lowest of three levels recorded at 20 dB, the table velocity's spread came out 2.4 ×
    the true one, and the Coulomb force fitted through c_eq = F_c·E|v|/E[v²] 2.4 × too
    large (referee case ref300).
    """
    nper = int(min(max(256, fs * 4), y.size // 4)) if y.size >= 1024 else y.size
    fw, Gyy = signal.welch(y, fs=fs, nperseg=nper, noverlap=nper // 2, average="mean")
    _, Grr = signal.welch(r, fs=fs, nperseg=nper, noverlap=nper // 2, average="mean")
    above = (fw > 1.3 * fmax) & (fw < 0.45 * fs) & (Grr < BAND_THRESHOLD * Grr[1:].max())
    if above.sum() < 8:
        return np.ones(f.size)
    noise = float(np.median(Gyy[above]))
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(Gyy > 0, np.clip(1.0 - OVERSUBTRACTION * noise / Gyy, 0.0, 1.0), 0.0)
    return np.interp(f, fw, g)


def _samples(th: TimeHistory, p: SystemParameters, fmax: float) -> dict:
    """Operating samples for equivalent linearization (decimated to ≤ 8000); the measured
    channels with their sensor noise taken out (:func:`_wiener`)."""
    fs, r, x, n, nf, f = _padded(th)
    band = f <= min(1.5 * fmax, 0.45 * fs)
    X = np.fft.rfft(x - x.mean(), nf) * band * _wiener(x, r, fs, fmax, f)
    s = 2j * np.pi * f
    v = np.fft.irfft(X * s, nf)[:n]
    if "load_pressure" in th.channels:
        P = th.channels["load_pressure"] - th.channels["load_pressure"].mean()
        W = _wiener(P, r, fs, fmax, f)
        if not np.all(W == 1.0):
            P = np.fft.irfft(np.fft.rfft(P, nf) * W, nf)[:n]
    else:
        Z = np.zeros(f.size, complex)
        Z[band] = model.dynamic_stiffness(p, f[band]) if band.sum() else 0
        P = np.fft.irfft(X * Z / p.A, nf)[:n]
    vpfo = p.volts_per_full_opening
    if "command" in th.channels:
        u = th.channels["command"]
    elif "valve_command" in th.channels:
        u = th.channels["valve_command"] / vpfo
    else:
        u = p.CF * p.Gp * (r - x) / vpfo
    U = np.fft.rfft(u, nf)
    sp = np.fft.irfft(U * _valve_response(p, f), nf)[:n]
    step = max(1, n // 8000)
    sl = slice(n // 20, n - n // 20, step)  # leave the taper ends out
    return {"v": v[sl], "u": u[sl], "s": sp[sl], "P": P[sl]}


def _time_data(th: TimeHistory, block: FRF, fmax: float) -> TimeData:
    fs, r, x, n, nf, f = _padded(th)
    R = np.fft.rfft(r, nf)
    X = np.fft.rfft(x, nf)
    excited = np.abs(R) > 1e-6 * np.abs(R).max()
    excited &= (f < 0.48 * fs) & (f > 0)
    # measurement noise: white sensor noise, its level read above the excited band (the
    # in-band incoherent power of a Welch estimate also holds its leakage and is no
    # measure of the noise in a simulation error); without such lines, the in-band
    # incoherent power is used as an upper bound
    lines = block.frequency_hz
    nper = max(16, int(round(fs / max(lines[1] - lines[0], 1e-9)))) if lines.size > 1 else 256
    nper = min(nper, n)
    fw, Gxx = signal.welch(x, fs=fs, nperseg=nper, noverlap=nper // 2, average="mean")
    _, Grr = signal.welch(r, fs=fs, nperseg=nper, noverlap=nper // 2, average="mean")
    above = (fw > 1.3 * fmax) & (fw < 0.45 * fs) & (Grr < BAND_THRESHOLD * Grr[1:].max())
    if above.sum() >= 8:
        Gn = np.full(fw.size, float(np.median(Gxx[above])))
    else:
        _, Grx = signal.csd(r, x, fs=fs, nperseg=nper, noverlap=nper // 2, average="mean")
        with np.errstate(divide="ignore", invalid="ignore"):
            coh = np.where(Grr * Gxx > 0, np.abs(Grx) ** 2 / (Grr * Gxx), 0.0)
        inband = Grr >= BAND_THRESHOLD * Grr[1:].max()
        Gn = np.where(inband, (1 - np.clip(coh, 0, 1)) * Gxx, Gxx)
    df = fw[1] - fw[0]
    return TimeData(
        fs=fs,
        n=n,
        n_fft=nf,
        f=f,
        R=R,
        X=X,
        excited=excited,
        noise_var=float(np.sum(Gn[1:]) * df),
        x_var=float(np.var(x)),
        noise_f=fw,
        noise_psd=Gn,
    )


def _distortion(th: TimeHistory, nperseg: int, band: tuple[float, float]) -> float | None:
    fs = th.fs
    r, x = th.channels["reference"], th.channels["table_displacement"]
    f, Gxx = signal.welch(x, fs=fs, nperseg=nperseg, noverlap=nperseg // 2, average="mean")
    _, Grr = signal.welch(r, fs=fs, nperseg=nperseg, noverlap=nperseg // 2, average="mean")
    _, Grx = signal.csd(r, x, fs=fs, nperseg=nperseg, noverlap=nperseg // 2, average="mean")
    coh = np.abs(Grx) ** 2 / np.maximum(Grr * Gxx, 1e-300)
    above = (f > 1.3 * band[1]) & (f < 0.45 * fs) & (Grr < BAND_THRESHOLD * Grr[1:].max())
    inb = (f >= band[0]) & (f <= band[1])
    if above.sum() < 8 or inb.sum() < 3:
        return None
    floor = np.median(Gxx[above])
    if floor <= 0:
        return None
    return float(np.median((1 - coh[inb]) * Gxx[inb]) / floor)


def _period_samples(th: TimeHistory, period: str) -> int:
    """Samples per period of a periodic reference (``# period:``); at least 3 periods."""
    fs, n = th.fs, th.n_samples
    per, _ = parse_quantity(
        period if any(c.isalpha() for c in period) else f"{period} s",
        "time",
        where=f"{th.source}: # period: ",
    )
    N = int(round(per * fs))
    if n < 3 * N:
        raise InputDataError(
            f"{th.source}: record of {n / fs:.3g} s holds fewer than 3 periods of {per:g} s"
        )
    return N


def _segment(th: TimeHistory, resolution: float | None) -> int:
    """Welch segment length for ``resolution`` (default min(record/8, 8 s))."""
    fs, n = th.fs, th.n_samples
    if resolution is not None:
        if not resolution > 0:
            raise InputDataError(f"resolution must be positive, got {resolution}")
        nper = int(round(fs / resolution))
    else:
        nper = int(min(n // 8, 8 * fs))
    if nper < 16 or n < MIN_SEGMENTS * nper:
        need = MIN_SEGMENTS * max(nper, 16) / fs
        raise InputDataError(
            f"{th.source}: record of {n / fs:.3g} s is too short for "
            f"{fs / max(nper, 1):.3g} Hz resolution (needs at least {need:.3g} s: "
            f"{MIN_SEGMENTS} segments)"
        )
    return nper


def _run_from_time_history(
    th: TimeHistory,
    p: SystemParameters,
    *,
    resolution: float | None,
    fmin: float | None,
    fmax: float | None,
    spool: bool,
) -> Run:
    fs = th.fs
    r = th.channels["reference"]
    x = th.channels["table_displacement"]
    if np.std(r) == 0:
        raise InputDataError(f"{th.source}: the reference is constant; nothing to fit")
    period = th.meta.get("period")
    notes: list[str] = []
    if period:
        N = _period_samples(th, period)
        res, nper, kappa = fs / N, N, 1.0

        def est(y):
            return multisine_frf(
                r, y, fs, period_samples=N, discard_periods=1, fmin=fmin, fmax=fmax
            )

        mx = est(x)
        exc = np.ones(mx.frequency_hz.size, bool)
    else:
        nper = _segment(th, resolution)
        res, kappa = fs / nper, line_correlation("hann", nperseg=nper)

        def est(y):
            return welch_frf(r, y, fs, nperseg=nper, fmin=fmin, fmax=fmax)

        mx = est(x)
        fb, exc_all = _excited_band(r, fs, nper)
        exc = np.interp(mx.frequency_hz, fb, exc_all.astype(float)) > 0.5
    nyq_ok = mx.frequency_hz < 0.45 * fs
    keep = exc & nyq_ok & (mx.coherence >= MIN_COHERENCE)
    bx = _fitted_lines(mx, "table_displacement", keep, kappa)
    if bx is None:
        raise InputDataError(
            f"{th.source}: fewer than 3 lines with coherence ≥ {MIN_COHERENCE} in the excited band"
        )
    band = (float(mx.frequency_hz[exc].min()), float(mx.frequency_hz[exc].max()))
    blocks = [bx]
    if spool and "spool" in th.channels:
        if p.limits.get("rated_flow"):
            ms = est(th.channels["spool"])
            ks = exc & nyq_ok & (ms.coherence >= MIN_COHERENCE)
            bs = _fitted_lines(ms, "spool", ks, kappa)
            if bs is not None:
                blocks.append(bs)
        else:
            notes.append("spool channel not fitted: the table profile has no rated_flow")
    return Run(
        name=th.source,
        base=p,
        blocks=blocks,
        level=float(np.std(r)),
        band=band,
        samples=_samples(th, p, band[1]) if p.limits.get("rated_flow") else None,
        time=_time_data(th, bx, band[1]),
        distortion=None if period else _distortion(th, nper, band),
        resolution=res,
        notes=notes,
    )


def _run_from_frf(items: Sequence[FRF], p: SystemParameters, fmin, fmax) -> Run:
    blocks = []
    for m in items:
        keep = np.ones(m.frequency_hz.size, bool)
        if fmin is not None:
            keep &= m.frequency_hz >= fmin
        if fmax is not None:
            keep &= m.frequency_hz <= fmax
        if p.loop_rate > 0:
            keep &= m.frequency_hz < 0.5 * p.loop_rate
        if m.output == "spool" and not p.limits.get("rated_flow"):
            continue
        b = m.select(keep)
        b = FRF.from_sigma(
            m.output, b.frequency_hz, b.response, np.maximum(b.sigma, 1e-300), m.kappa, m.dof
        )
        if b.frequency_hz.size >= 3:
            blocks.append(b)
    if not blocks:
        raise InputDataError(f"{items[0].source}: fewer than 3 FRF lines in the requested band")
    blocks.sort(key=lambda b: b.output != "table_displacement")
    if blocks[0].output != "table_displacement":
        raise InputDataError(f"{items[0].source}: no table_displacement FRF to fit")
    return Run(
        name=items[0].source,
        base=p,
        blocks=blocks,
        level=items[0].reference_rms,
        band=(float(blocks[0].frequency_hz.min()), float(blocks[0].frequency_hz.max())),
    )


def prepare_runs(
    items: Sequence[TimeHistory | FRF],
    *,
    table: str | None = None,
    specimen: str | None = None,
    overrides: Sequence[str] = (),
    resolution: float | None = None,
    fmin: float | None = None,
    fmax: float | None = None,
    spool: bool = True,
) -> list[Run]:
    """Turn read data into :class:`Run` objects.

    Parameters
    ----------
    items : sequence of TimeHistory or FRF
        From :func:`stsi_hil.datafiles.read_data`. FRF tables from the same file form one
        run (e.g. displacement and spool records of one UFF file).
    table, specimen, overrides
        Nominal configuration; they win over the files' metadata.
    resolution : float, optional
        Line spacing of the Welch estimate (Hz); default min(record/8, 8 s)⁻¹.
    fmin, fmax : float, optional
        Band to fit (Hz).
    spool : bool
        Fit the reference → spool FRF too when the spool position was logged.

    Raises
    ------
    InputDataError
        Too short for the resolution, nothing excited, no table named.
    """
    runs: list[Run] = []
    frf_groups: dict[str, list[FRF]] = {}
    for it in items:
        if isinstance(it, FRF):
            frf_groups.setdefault(it.source, []).append(it)
    for it in items:
        if isinstance(it, TimeHistory):
            p = _system(it, table, specimen, overrides)
            runs.append(
                _run_from_time_history(
                    it, p, resolution=resolution, fmin=fmin, fmax=fmax, spool=spool
                )
            )
    for _src, group in frf_groups.items():
        p = _system(group[0], table, specimen, overrides)
        runs.append(_run_from_frf(group, p, fmin, fmax))
    if not runs:
        raise InputDataError("no measured data given")
    return runs


def _system(it, table, specimen, overrides) -> SystemParameters:
    try:
        return it.config.system(table=table, specimen=specimen, overrides=overrides)
    except InputDataError as err:
        raise InputDataError(f"{it.source}: {err}") from None
