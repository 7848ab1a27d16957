"""The certification report's figures: plots that show what each criterion judged.

* :func:`frf_figure` — magnitude (dB), phase and coherence of a step's measured FRF over the
  band its excitation covers; lines below the coherence floor grey (they are masked from
  the criteria); every FRF criterion of the step drawn (−3 dB line and bandwidth, flatness
  band, phase-lag limit, out-of-phase range, coherence minimum, notch-depth range) with the
  measured value and its 95 % interval;
* :func:`replay_figure` — demanded and achieved motion in the channel the criteria judge;
* :func:`spectrum_figure` — TRS with its 95 % band against the RRS and its tolerance band.

Each writes a PNG through :func:`stsi_hil.plots.save` (atomic).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from scipy import signal

from stsi_hil.frf import unwrapped_phase_deg
from stsi_hil.plots import pyplot, save
from stsi_physics.constants import STANDARD_GRAVITY

__all__ = ["excitation_band", "frf_figure", "replay_figure", "spectrum_figure"]

_LIMIT = dict(color="#c0392b", lw=1.0, ls="--")
_MEAS = dict(color="#1f5fa8", lw=1.0)


def excitation_band(reference: np.ndarray, fs: float, resolution: float) -> tuple[float, float]:
    """The band (Hz) where the demand's PSD is within 40 dB of its peak: the lines its
    excitation covers (outside it an FRF is the ratio of two noises)."""
    nper = int(min(reference.size // 4, max(16, round(fs / resolution))))
    f, P = signal.welch(reference, fs=fs, nperseg=nper)
    f, P = f[1:], P[1:]
    on = np.nonzero(P >= 1e-4 * P.max())[0]
    return float(f[on[0]]), float(f[on[-1]])


def _interval(ax, m, *, vertical: bool = True):
    """The measured value and its 95 % interval."""
    if m.value is None:
        return
    u = m.uncertainty
    span = ax.axvspan if vertical else ax.axhspan
    line = ax.axvline if vertical else ax.axhline
    if u is not None:
        span(u.low, u.high, color=_MEAS["color"], alpha=0.15, lw=0)
    line(m.value, **_MEAS)


def _draw_frf_criteria(outcomes, axes, f, db, inb, ok) -> list[str]:
    """Draw each FRF criterion's limits and measured value on the magnitude, phase and
    coherence axes; one note per criterion for the figure's foot.

    ``f`` frequencies (Hz), ``db`` magnitude (dB), ``inb`` the lines in the excited band,
    ``ok`` those of them above the coherence floor."""
    am, ap, ac = axes
    notes = []
    for o in outcomes:
        m = o.measurands[0]
        k = o.kind
        if k == "bandwidth_3db":
            ref = db[ok][0] if ok.any() else db[0]
            am.axhline(ref - 3.01, color="0.4", lw=0.8, ls="-.")
            am.annotate("−3 dB", (f[inb][0], ref - 3.01), fontsize=7, va="top", color="0.3")
            _interval(am, m)
            if m.minimum is not None:
                am.axvline(m.minimum, **_LIMIT)
            notes.append(f"bandwidth {_v(m)} (limit ≥ {m.minimum:g} Hz)")
        elif k == "flatness":
            hi = o.data.get("f_max") or f[inb][-1]
            lo = f[ok][0] if ok.any() else f[0]
            lim = m.maximum
            if lim is not None:
                am.fill_between([lo, hi], -lim, lim, color="#c0392b", alpha=0.08, lw=0)
                am.hlines([-lim, lim], lo, hi, **_LIMIT)
            notes.append(f"flatness {_v(m)} (limit ≤ {lim:g} dB)")
        elif k == "phase_lag":
            fr = o.data.get("frequency")
            if fr is not None and m.maximum is not None:
                ap.plot([fr], [-m.maximum], "v", color=_LIMIT["color"], ms=7)
                ap.plot([fr], [-m.value], "o", color=_MEAS["color"], ms=5)
            notes.append(f"phase lag {_v(m)} (limit ≤ {m.maximum:g}°)")
        elif k == "out_of_phase":
            lo, hi = m.minimum, m.maximum
            if lo is not None and hi is not None:
                ap.axvspan(lo, hi, color="#2e8b57", alpha=0.10, lw=0)
            for x in (lo, hi):
                if x is not None:
                    ap.axvline(x, **_LIMIT)
            _interval(ap, m)
            notes.append(f"−180° at {_v(m)}")
        elif k == "coherence":
            lo = o.data.get("f_min", f[inb][0])
            hi = o.data.get("f_max", f[inb][-1])
            if m.minimum is not None:
                ac.hlines(m.minimum, lo, hi, **_LIMIT)
            notes.append(f"coherence {_v(m)} (limit ≥ {m.minimum:g})")
        elif k == "notch_depth":
            lo = o.data.get("f_min", f[inb][0])
            hi = o.data.get("f_max", f[inb][-1])
            ys = [-x for x in (m.minimum, m.maximum) if x is not None]
            if ys:
                am.hlines(ys, lo, hi, **_LIMIT)
            notes.append(f"notch {_v(m)}")
    return notes


def frf_figure(step, outcomes, floor: float, band: tuple[float, float], path: Path) -> Path:
    """Bode + coherence of ``step``'s FRF with the step's FRF criteria drawn."""
    plt = pyplot()
    F = step.data.frf
    f = np.asarray(F.frequency_hz, float)
    H = np.asarray(F.response)
    coh = np.asarray(F.coherence) if F.coherence is not None else np.ones(f.size)
    band = (max(band[0], f[0]), min(band[1], f[-1]))
    inb = (f >= band[0]) & (f <= band[1])
    ok = inb & (coh >= floor)
    low = inb & (coh < floor)
    db = 20 * np.log10(np.maximum(np.abs(H), 1e-300))
    ph = unwrapped_phase_deg(H)
    fig, (am, ap, ac) = plt.subplots(3, 1, figsize=(7.5, 8.2), sharex=True)
    for ax, y in ((am, db), (ap, ph)):
        ax.plot(f[inb], np.where(ok, y, np.nan)[inb], color="k", lw=1.3, label="measured")
        ax.plot(f[low], y[low], "o", color="0.65", ms=3.5, label=f"γ² < {floor:g}: masked")
    ac.plot(f[inb], coh[inb], color="k", lw=1.1)
    ac.axhline(floor, color="0.5", lw=0.8, ls=":")
    ac.annotate(f"floor {floor:g}", (f[inb][0], floor), fontsize=7, va="bottom", color="0.4")
    ap.axhline(-180, color="0.6", lw=0.8)
    notes = _draw_frf_criteria(outcomes, (am, ap, ac), f, db, inb, ok)
    if ok.any():
        y = db[ok]
        am.set_ylim(min(y.min(), -5) - 3, max(y.max(), 3) + 3)
    am.set_xscale("log")
    am.set_xlim(band[0], band[1])
    am.set_ylabel("|x_t / r| (dB)")
    ap.set_ylabel("∠ x_t / r (deg)")
    ac.set_ylabel("coherence γ²")
    ac.set_ylim(0, 1.05)
    ac.set_xlabel("frequency (Hz)")
    for ax in (am, ap, ac):
        ax.grid(True, which="both", alpha=0.3)
    # matplotlib (~0.5 s) loads on the first figure (stsi_hil.plots.pyplot), not on import
    from matplotlib.lines import Line2D

    handles, _ = am.get_legend_handles_labels()
    handles += [
        Line2D([], [], label="limit", **_LIMIT),
        Line2D([], [], label="measured, 95 % interval shaded", **_MEAS),
    ]
    am.legend(handles=handles, fontsize=7, loc="lower left")
    fig.suptitle(
        f"{step.name}: reference → table displacement ({step.specimen or 'bare table'}), "
        f"{band[0]:g}–{band[1]:g} Hz excited",
        fontsize=10,
    )
    lines = textwrap.wrap("; ".join(notes), 130)
    if lines:
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=7, color="0.25", va="bottom")
    fig.tight_layout(rect=(0, 0.012 * (len(lines) + 1), 1, 1))
    return save(fig, path)


def _v(m) -> str:
    if m.value is None:
        return "—"
    s = f"{m.value:.4g}"
    if m.uncertainty is not None:
        s += f" [{m.uncertainty.low:.4g}, {m.uncertainty.high:.4g}]"
    return s + ("" if m.unit == "1" else f" {m.unit}")


def replay_figure(step, channel: str, judged_by: list[str], path: Path) -> Path:
    """Demanded and achieved ``channel`` of a replay step."""
    plt = pyplot()
    d = step.data
    if channel == "displacement":
        r, y, scale, unit = d.reference, d.displacement, 1e3, "mm"
    else:
        r = np.gradient(np.gradient(d.reference, 1 / d.fs), 1 / d.fs)
        y, scale, unit = d.acceleration, 1 / STANDARD_GRAVITY, "g"
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    ax.plot(d.time, r * scale, color="k", lw=1.0, label="demanded")
    ax.plot(d.time, y * scale, color="#1f5fa8", lw=0.9, alpha=0.85, label="achieved")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"table {channel} ({unit})")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(
        textwrap.fill(f"{step.name}: {channel}, judged by " + ", ".join(judged_by), 95), fontsize=9
    )
    fig.tight_layout()
    return save(fig, path)


def spectrum_figure(o, path: Path) -> Path:
    """TRS (with its 95 % band) against the RRS and the tolerance band of the rule."""
    plt = pyplot()
    g = STANDARD_GRAVITY
    d = o.data
    f, trs, rrs = d["frequency_hz"], d["trs"] / g, d["rrs"] / g
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    lo = (1 - d["lower"]) * rrs
    hi = (1 + d["upper"]) * rrs if d.get("upper") is not None else None
    ax.fill_between(
        f,
        lo,
        hi if hi is not None else rrs,
        color="#2e8b57",
        alpha=0.12,
        lw=0,
        label="tolerance: " + o.limit.split(": ", 1)[-1],
    )
    ax.plot(f, rrs, color="k", lw=1.3, label=f"RRS ({d['rrs_source']})")
    ax.plot(f, lo, color="#2e8b57", lw=0.8, ls="--")
    if hi is not None:
        ax.plot(f, hi, color="#2e8b57", lw=0.8, ls="--")
    ax.fill_between(
        f,
        d["trs_low"] / g,
        d["trs_high"] / g,
        color="#1f5fa8",
        alpha=0.25,
        lw=0,
        label="TRS 95 % interval",
    )
    ax.plot(f, trs, color="#1f5fa8", lw=1.3, label="TRS (achieved)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel(f"pseudo-acceleration (g), ζ = {d['damping']:.0%}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{o.name}: {o.outcome} ({o.conformity})", fontsize=9)
    fig.tight_layout()
    return save(fig, path)
