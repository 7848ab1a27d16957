"""Plots a test engineer reads: Bode diagrams in dB over log frequency, measured against
model with the residual and the coherence, indicator curves (matplotlib, no display).

Conventions: magnitude in dB (20·log10|H|) over a log frequency axis, phase unwrapped in
degrees, the quantity in the title (``x_t/r (m/m)``), indicators (bandwidth, −180°
crossover, notch…) as vertical lines named with their value in the legend, so no two
labels can overlap. Every writer goes through :func:`stsi_hil.io.atomic_path`, so a
failed plot never leaves a half-written file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stsi_hil.frf import OUTPUTS, unwrapped_phase_deg
from stsi_hil.io import OutputError, atomic_path

__all__ = ["pyplot", "bode", "bode_compare", "xy_plot", "save", "quantity_label"]

# line styles of the indicator marks, in order (colour, dash)
_MARK_STYLES = [
    ("tab:red", (0, (4, 2))),
    ("tab:purple", (0, (1, 1.5))),
    ("tab:green", (0, (6, 2, 1, 2))),
    ("tab:brown", (0, (2, 2))),
    ("tab:olive", (0, (8, 3))),
]


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend, imported on first use: it costs
    about 0.5 s to import, and most commands draw nothing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: str | Path, *, dpi: int = 110) -> Path:
    """Save a figure atomically (format from the suffix) and close it."""
    path = Path(path)
    plt = pyplot()
    fmt = path.suffix.lstrip(".").lower() or "png"
    if fmt not in fig.canvas.get_supported_filetypes():
        plt.close(fig)
        raise OutputError(f"{path}: cannot draw a plot as {fmt!r} (use .png, .svg or .pdf)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def quantity_label(output: str) -> str:
    """The quantity an output's FRF is, as a title reads it (``x_t/r (m/m)``)."""
    return OUTPUTS[output][2] if output in OUTPUTS else output


#: the indicator frequencies a Bode plot can mark: label -> the indicators' field (Hz)
MARK_FIELDS = {
    "−3 dB bandwidth": "bandwidth_3db_hz",
    "−180° crossover": "phase_crossover_hz",
    "oil column": "oil_column_hz",
    "peak": "peak_hz",
    "notch": "notch_hz",
}


def indicator_marks(indicators, labels: Sequence[str]) -> dict[str, float]:
    """The ``marks`` of :func:`bode`: of ``labels`` (keys of :data:`MARK_FIELDS`), those
    the indicators found, label -> frequency (Hz)."""
    return {k: v for k in labels if (v := getattr(indicators, MARK_FIELDS[k]))}


def _db(H) -> np.ndarray:
    return 20 * np.log10(np.maximum(np.abs(np.asarray(H)), 1e-300))


def _marks(axes, marks: dict[str, float] | None, handles: list) -> None:
    """Indicator lines on every panel; one legend entry each, ``name: value Hz``."""
    for k, (label, fm) in enumerate(sorted((marks or {}).items(), key=lambda kv: kv[1])):
        if fm is None or not np.isfinite(fm):
            continue
        color, dash = _MARK_STYLES[k % len(_MARK_STYLES)]
        for i, ax in enumerate(axes):
            line = ax.axvline(fm, color=color, lw=1.0, ls=dash, alpha=0.9)
            if i == 0:
                line.set_label(f"{label}: {fm:.3g} Hz")
                handles.append(line)


def _finish(fig, axes, f, title: str, handles: list) -> None:
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xscale("log")
    f = np.asarray(f, dtype=float)
    f = f[f > 0]
    if f.size:
        axes[0].set_xlim(f.min(), f.max())
    axes[-1].set_xlabel("frequency (Hz)")
    if title:
        fig.suptitle(title, fontsize=10)
    if handles:
        axes[0].legend(handles=handles, fontsize=7, loc="lower left", framealpha=0.9)
    fig.tight_layout()


def bode(
    curves: Sequence[tuple[str, np.ndarray, np.ndarray]],
    path: str | Path,
    *,
    title: str = "",
    db: bool = True,
    styles: Sequence | None = None,
    marks: dict[str, float] | None = None,
    coherence: tuple[np.ndarray, np.ndarray] | None = None,
    quantity: str = "",
) -> Path:
    """Write a Bode diagram of several FRFs.

    Parameters
    ----------
    curves : sequence of (label, frequency_hz, complex response)
        Drawn (and listed in the legend) in this order.
    path : output file (PNG, SVG, PDF by suffix)
    title : figure title (say the quantity: ``x_t/r (m/m)``)
    db : magnitude in dB (default) or the thesis' linear amplitude ratio
    styles : matplotlib line styles per curve
    marks : indicator lines {label: frequency_hz}, named with their value in the legend
    coherence : optional (frequency_hz, coherence) shown in a third panel
    quantity : the ratio the magnitude axis shows, e.g. ``x_t/r``
    """
    plt = pyplot()
    n = 3 if coherence is not None else 2
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 2.5 * n + 0.7), sharex=True)
    ax_m, ax_p = axes[0], axes[1]
    styles = list(styles or ["-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1))])
    handles = []
    for i, (label, f, H) in enumerate(curves):
        ls = styles[i % len(styles)]
        (line,) = ax_m.plot(f, _db(H) if db else np.abs(H), linestyle=ls, label=label, lw=1.4)
        ax_p.plot(f, unwrapped_phase_deg(H), linestyle=ls, lw=1.4, color=line.get_color())
        handles.append(line)
    if len(curves) == 1 and not marks:
        handles = []
    _marks(axes, marks, handles)
    q = f"|{quantity}|" if quantity else "magnitude"
    ax_m.set_ylabel(f"{q} (dB)" if db else f"{q} (ratio)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.axhline(-180, color="0.55", lw=0.8)
    if coherence is not None:
        axes[2].plot(coherence[0], coherence[1], color="k", lw=1)
        axes[2].set_ylim(0, 1.05)
        axes[2].set_ylabel("coherence γ²")
    _finish(fig, axes, np.concatenate([np.asarray(c[1], float) for c in curves]), title, handles)
    return save(fig, path)


def bode_compare(
    measured,
    model_response,
    path: str | Path,
    *,
    title: str = "",
    marks: dict[str, float] | None = None,
    measured_label: str = "",
    model_label: str = "model",
) -> Path:
    """Measured FRF against the model: magnitude (dB) and phase, the residual in dB and
    degrees with the measurement's ±1σ band, and the coherence.

    Parameters
    ----------
    measured : stsi_hil.frf.FRF
        Frequencies, response, coherence and random error (the band) of the measurement.
    model_response : array_like
        The model's complex response on the measured lines.
    marks : indicator lines {label: frequency_hz}
    """
    plt = pyplot()
    f = np.asarray(measured.frequency_hz, dtype=float)
    Hm = np.asarray(measured.response)
    Hk = np.asarray(model_response)
    fig, axes = plt.subplots(
        4, 1, figsize=(7.5, 9.6), sharex=True, gridspec_kw={"height_ratios": [3, 2.2, 2, 1.3]}
    )
    ax_m, ax_p, ax_r, ax_c = axes
    mlabel = measured_label or f"measured ({measured.estimator}, {measured.n_averages} averages)"
    (a,) = ax_m.plot(f, _db(Hm), lw=1.4, label=mlabel)
    (b,) = ax_m.plot(f, _db(Hk), lw=1.3, ls="--", color="k", label=model_label)
    ax_p.plot(f, unwrapped_phase_deg(Hm), lw=1.4, color=a.get_color())
    ax_p.plot(f, unwrapped_phase_deg(Hk), lw=1.3, ls="--", color="k")
    ax_p.axhline(-180, color="0.55", lw=0.8)
    ratio = Hm / Hk
    r_db = _db(ratio)
    r_deg = np.degrees(np.angle(ratio))
    handles = [a, b]
    if measured.random_error is not None:
        eps = np.asarray(measured.random_error, dtype=float)
        sigma_db = 20 / np.log(10) * eps  # 20·log10(1 + ε) ≈ 8.69·ε dB
        band = ax_r.fill_between(f, -sigma_db, sigma_db, color="0.85", lw=0)
        band.set_label("±1σ of the measurement (dB)")
        handles.append(band)
    (rd,) = ax_r.plot(f, r_db, color="tab:blue", lw=1.2, label="residual |H_meas/H_model| (dB)")
    ax_r.axhline(0, color="0.4", lw=0.8)
    ax_r.set_ylabel("residual (dB)", color="tab:blue")
    ax_r.tick_params(axis="y", colors="tab:blue")
    # the axes span the residual where the measurement means something (γ² ≥ 0.5)
    coh = measured.coherence
    seen = np.asarray(coh) >= 0.5 if coh is not None and np.any(np.asarray(coh) >= 0.5) else None
    lim_db = max(1.0, 1.15 * float(np.nanmax(np.abs(r_db[seen] if seen is not None else r_db))))
    ax_r.set_ylim(-lim_db, lim_db)
    ax_d = ax_r.twinx()
    (rp,) = ax_d.plot(
        f, r_deg, color="tab:orange", lw=1.0, ls="-.", label="residual ∠(H_meas/H_model) (deg)"
    )
    lim_deg = max(5.0, 1.15 * float(np.nanmax(np.abs(r_deg[seen] if seen is not None else r_deg))))
    ax_d.set_ylim(-lim_deg, lim_deg)
    ax_d.set_ylabel("residual (deg)", color="tab:orange")
    ax_d.tick_params(axis="y", colors="tab:orange")
    ax_r.legend(handles=[rd, rp], fontsize=7, loc="upper left", framealpha=0.9)
    if measured.coherence is not None:
        ax_c.plot(f, measured.coherence, color="k", lw=1)
    ax_c.set_ylim(0, 1.05)
    ax_c.set_ylabel("coherence γ²")
    q = quantity_label(measured.output).split(" (")[0]
    ax_m.set_ylabel(f"|{q}| (dB)")
    ax_p.set_ylabel("phase (deg)")
    _marks([ax_m, ax_p, ax_r, ax_c], marks, handles)
    _finish(fig, axes, f, title, handles)
    return save(fig, path)


def xy_plot(
    series: Sequence[tuple[str, np.ndarray, np.ndarray]],
    path: str | Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    styles: Sequence[str] | None = None,
    logx: bool = False,
    points: Sequence[tuple[str, np.ndarray, np.ndarray]] = (),
) -> Path:
    """Write a plot of y-versus-x series (indicator ratios, time histories, spectra)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    styles = list(styles or ["-", "--", ":", "-."])
    for i, (label, x, y) in enumerate(series):
        ax.plot(
            x,
            y,
            linestyle=styles[i % len(styles)],
            label=label,
            lw=1.4,
            color="k" if i < 2 else None,
        )
    for label, x, y in points:
        ax.plot(x, y, "o", label=label, ms=5)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    if len(series) + len(points) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, path)
