"""What a person looks at after a calibration: plots, a Markdown report, a residual table.

* Bode diagram per run: measured lines, the profile as given, the calibrated nominal
  model ("before") and the model with the named effect ("after");
* residual vs frequency: |H_model − H_measured| before and after, against the noise floor
  σ of each line;
* time-history overlay: measured table displacement and the two models driven by the
  measured reference (when a time history was given).

Every file goes through :mod:`stsi_hil.io`'s atomic writers.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from stsi_hil.calibration.discover import Calibration
from stsi_hil.calibration.residual import simulate
from stsi_hil.frf import unwrapped_phase_deg
from stsi_hil.io import atomic_write, json_default
from stsi_hil.plots import pyplot, save

__all__ = [
    "model_responses",
    "overview_plot",
    "bode_plot",
    "residual_plot",
    "time_plot",
    "trace_plot",
    "write_report",
    "summary_markdown",
]


def model_responses(cal: Calibration) -> list[dict[str, np.ndarray]]:
    """Per run: measured H, σ and the profile / before / after model on the fitted lines."""
    out = []
    for i, run in enumerate(cal.runs):
        b = run.frf
        f = b.frequency_hz
        d = {"f": f, "measured": b.response, "sigma": b.sigma}
        d["profile"] = cal.problem_before.response_on(cal.theta_profile, i, f)
        d["before"] = cal.problem_before.response_on(cal.fit_before.theta, i, f)
        d["after"] = cal.problem_after.response_on(cal.fit_after.theta, i, f)
        out.append(d)
    return out


def _label_after(cal: Calibration) -> str:
    return "with " + " + ".join(cal.effects) if cal.effects else "no effect named"


def _bode_axes(ax_m, ax_p, cal, resp):
    for k, d in enumerate(resp):
        tag = f" ({k + 1})" if len(resp) > 1 else ""
        ax_m.plot(
            d["f"],
            np.abs(d["measured"]),
            ".",
            ms=2.5,
            color="k",
            label="measured" + tag if k == 0 or tag else None,
        )
        ax_p.plot(d["f"], unwrapped_phase_deg(d["measured"]), ".", ms=2.5, color="k")
        for key, ls, lab in (
            ("profile", ":", "profile as given"),
            ("before", "--", "calibrated nominal"),
            ("after", "-", _label_after(cal)),
        ):
            ax_m.plot(d["f"], np.abs(d[key]), ls, lw=1.2, label=lab if k == 0 else None)
            ax_p.plot(d["f"], unwrapped_phase_deg(d[key]), ls, lw=1.2)
    ax_m.set_xscale("log")
    ax_m.set_ylabel("amplitude ratio x_t/r")
    ax_p.set_ylabel("phase (deg)")
    ax_m.legend(fontsize=7)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)


def _residual_axes(ax, cal, resp):
    for k, d in enumerate(resp):
        lab = (lambda s: s) if k == 0 else (lambda s: None)  # noqa: E731
        ax.semilogy(
            d["f"],
            np.abs(d["before"] - d["measured"]),
            "--",
            lw=1,
            label=lab("|residual|, calibrated nominal"),
        )
        ax.semilogy(
            d["f"],
            np.abs(d["after"] - d["measured"]),
            "-",
            lw=1,
            label=lab("|residual|, " + _label_after(cal)),
        )
        ax.semilogy(d["f"], d["sigma"], ":", color="0.3", lw=1.2, label=lab("noise floor σ"))
    ax.set_xscale("log")
    ax.set_ylabel("|H_model − H_measured|")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def _time_axes(ax, cal) -> bool:
    for i, run in enumerate(cal.runs):
        if run.time is None:
            continue
        td = run.time
        f = td.f[td.excited]
        Hb = cal.problem_before.response_on(cal.fit_before.theta, i, f)
        Ha = cal.problem_after.response_on(cal.fit_after.theta, i, f)
        x = np.fft.irfft(td.X, td.n_fft)[: td.n]
        t = np.arange(td.n) / td.fs
        mid = td.n // 2
        w = slice(max(0, mid - int(2.5 * td.fs)), min(td.n, mid + int(2.5 * td.fs)))
        ax.plot(t[w], 1e3 * x[w], "k", lw=1.0, label="measured")
        ax.plot(t[w], 1e3 * simulate(run, Hb)[w], "--", lw=1.0, label="calibrated nominal")
        ax.plot(t[w], 1e3 * simulate(run, Ha)[w], "-", lw=0.8, label=_label_after(cal))
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"table displacement (mm), {Path(run.name).name}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        return True
    return False


def _trace_axes(ax_m, ax_p, cal) -> bool:
    """What is missing: the ratio H_measured/H_model of the calibrated nominal model with
    its ±2σ band, the rational fit of the ratio, its poles (dashed) and zeros (dotted)."""
    tr = cal.trace_before
    if tr is None or tr.f.size == 0:
        return False
    o = np.argsort(tr.f, kind="stable")
    f, rho, sig = tr.f[o], tr.ratio[o], tr.sigma[o]
    db = 20 * np.log10(np.abs(rho))
    band = 20 * np.log10(1 + np.minimum(2 * sig / np.abs(rho), 0.99))
    ax_m.fill_between(f, db - band, db + band, color="0.85", lw=0, label="±2σ")
    ax_m.plot(f, db, ".", ms=2.5, color="k", label="H_measured / H_model")
    ax_p.plot(f, np.degrees(np.angle(rho)), ".", ms=2.5, color="k")
    fm = np.geomspace(f.min(), f.max(), 600)
    R = tr.model(fm)
    lab = f"rational fit, degree {tr.degree}" + (
        f", delay {1e3 * tr.tau:+.3g} ms" if tr.tau else ""
    )
    ax_m.plot(fm, 20 * np.log10(np.abs(R)), "-", color="C3", lw=1.2, label=lab)
    ax_p.plot(fm, np.degrees(np.angle(R)), "-", color="C3", lw=1.2)
    for p in tr.poles:
        for ax in (ax_m, ax_p):
            ax.axvline(p["hz"], color="C0", ls="--", lw=0.8)
    for z in tr.zeros:
        for ax in (ax_m, ax_p):
            ax.axvline(z["hz"], color="C2", ls=":", lw=0.8)
    if tr.band:
        ax_m.axvspan(*tr.band, color="C1", alpha=0.08, label="off the model")
    ax_m.axhline(0, color="0.4", lw=0.6)
    ax_m.set_xscale("log")
    ax_p.set_xscale("log")
    ax_m.set_ylabel("missing (dB)")
    ax_p.set_ylabel("missing (deg)")
    ax_m.set_title("what is missing: poles --, zeros ··", fontsize=8)
    ax_m.legend(fontsize=6, loc="best")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    return True


def trace_plot(cal: Calibration, path: str | Path) -> Path | None:
    """The residual trace alone (:func:`_trace_axes`)."""
    plt = pyplot()
    fig, (am, ap) = plt.subplots(2, 1, figsize=(7.5, 4.8), sharex=True)
    if not _trace_axes(am, ap, cal):
        plt.close(fig)
        return None
    ap.set_xlabel("frequency (Hz)")
    fig.suptitle(cal.trace_before.summary(), fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def overview_plot(cal: Calibration, path: str | Path) -> Path:
    """One figure: Bode (magnitude, phase), what is missing (the trace), residual vs noise
    floor, time overlay."""
    plt = pyplot()
    resp = model_responses(cal)
    has_time = any(r.time is not None for r in cal.runs)
    n = 6 if has_time else 5
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 2.3 * n + 0.6))
    _bode_axes(axes[0], axes[1], cal, resp)
    axes[1].sharex(axes[0])
    _trace_axes(axes[2], axes[3], cal)
    _residual_axes(axes[4], cal, resp)
    axes[4].set_xlabel("frequency (Hz)")
    if has_time:
        _time_axes(axes[5], cal)
    fig.suptitle(_title(cal), fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def _title(cal: Calibration) -> str:
    e = ", ".join(cal.effects) or "no missing effect found"
    if cal.unexplained:
        e += " — residual unexplained"
    return f"{e}: FRF error {cal.error_before:.3g} → {cal.error_after:.3g} (noise floor {cal.noise_floor:.3g})"


def bode_plot(cal: Calibration, path: str | Path) -> Path:
    plt = pyplot()
    fig, (am, ap) = plt.subplots(2, 1, figsize=(7.5, 5.8), sharex=True)
    _bode_axes(am, ap, cal, model_responses(cal))
    ap.set_xlabel("frequency (Hz)")
    fig.suptitle(_title(cal), fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def residual_plot(cal: Calibration, path: str | Path) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    _residual_axes(ax, cal, model_responses(cal))
    ax.set_xlabel("frequency (Hz)")
    fig.tight_layout()
    return save(fig, path)


def time_plot(cal: Calibration, path: str | Path) -> Path | None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    if not _time_axes(ax, cal):
        plt.close(fig)
        return None
    fig.tight_layout()
    return save(fig, path)


def _fmt(v, unit=""):
    if v is None:
        return "—"
    return f"{v:.4g} {unit}".strip()


def _trace_markdown(t: dict) -> list[str]:
    """The report's section on what is missing: the residual poles and zeros of the
    calibrated nominal model's trace, its phase slope and rational fit."""
    lines = [
        "",
        "## What is missing (trace of the calibrated nominal model)",
        "",
        f"{t['summary']}.",
        "",
        "| | frequency (Hz) | damping ratio |",
        "| --- | --- | --- |",
    ]
    lines += [f"| residual pole | {p['hz']:.4g} | {p['zeta']:.3g} |" for p in t["poles"]]
    lines += [f"| residual zero | {z['hz']:.4g} | {z['zeta']:.3g} |" for z in t["zeros"]]
    lines.append(
        f"\nPhase slope {1e3 * t['delay_s']:+.4g} ms (± {1e3 * t['delay_std_s']:.2g}); "
        f"rational fit of degree {t['rational_degree']}, misfit {t['rational_misfit']:.3g} "
        "(1 = within noise)."
    )
    return lines


def _time_domain_markdown(td: dict) -> list[str]:
    """The report's time-domain section: the plant's NRMSE driven by the measured
    reference, profile as given, calibrated nominal and with the effect."""
    return [
        "",
        "## Time domain (the plant, driven by the measured reference)",
        "",
        "| profile as given | calibrated nominal | with the effect | noise floor |",
        "| --- | --- | --- | --- |",
        f"| {td['nrmse_profile']:.4g} | {td['nrmse_before']:.4g} | {td['nrmse_after']:.4g} | "
        f"{_fmt(td['noise_floor'])} |",
        "",
        ("**The calibration worsens the time-domain fit.** " if td["worsened"] else "")
        + ("**It ends worse than the profile as given.** " if td["worse_than_profile"] else "")
        + f"({td['simulator']}; delays rounded by at most {1e6 * td['delay_rounding_s']:.3g} µs.)",
    ]


def _candidates_markdown(candidates: list[dict]) -> list[str]:
    """The report's table of the candidate effects: status, FRF error, BIC, cost, reason."""
    lines = [
        "",
        "## Candidates",
        "",
        "| effect | status | FRF error | BIC | ΔBIC | local solves | seconds | reason |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in candidates:
        lines.append(
            f"| {c['name']} | {c['status']} | {_fmt(c['error'])} | {_fmt(c['score'])} | "
            f"{_fmt(c['delta_bic'])} | {c.get('local_solves', '—')} | {c['seconds']:.2f} | "
            f"{c['reason']} |"
        )
    return lines


def summary_markdown(cal: Calibration) -> str:
    """A short Markdown report of the calibration."""
    d = cal.as_dict()
    lines = ["# Calibration report", ""]
    lines.append(f"**Missing effect:** {d['effect'] or 'none found'}")
    for k, v in d["variants"].items():
        if v:
            lines.append(f"({k}: {', '.join(f'{a}={b}' for a, b in v.items())})")
    if d["ambiguous_with"]:
        lines.append(
            f"(as good an explanation: {', '.join(d['ambiguous_with'])}; the one with the "
            "fewest parameters is named)"
        )
    if d["unexplained"]:
        lines += [
            "",
            "**Unexplained:** the error stays above 2 × its noise floor (the FRF metric or "
            f"the time-domain NRMSE) and no candidate explains it: "
            f"{d['residual'].get('summary', '')}.",
        ]
    if d["simulate_with"]:
        lines += [
            "",
            f"Switch it on in a simulation: `stsi simulate --effect {d['simulate_with']}`.",
        ]
    if d["trace"]:
        lines += _trace_markdown(d["trace"])
    td = d["time_domain"]
    if td and "error" not in td:
        lines += _time_domain_markdown(td)
    lines += [
        "",
        f"Error metric: {d['metric']}.",
        "",
        "| | profile as given | calibrated nominal | with the effect | noise floor |",
        "| --- | --- | --- | --- | --- |",
        f"| FRF error | {_fmt(d['error_profile'])} | {_fmt(d['error_before'])} | {_fmt(d['error_after'])} | {_fmt(d['noise_floor'])} |",
        f"| time NRMSE | {_fmt(d['nrmse_time_profile'])} | {_fmt(d['nrmse_time_before'])} | {_fmt(d['nrmse_time_after'])} | {_fmt(d['noise_floor_time'])} |",
        "",
        f"Adequacy test ({d['test_before']['test']}, α = {d['test_before']['alpha']:g}): "
        f"before χ²/dof = {d['test_before']['statistic']:.3g} (p = {d['test_before']['p_value']:.2g}), "
        f"after χ²/dof = {d['test_after']['statistic']:.3g} (p = {d['test_after']['p_value']:.2g}).",
        "",
        "## Parameters",
        "",
        "| symbol | value | ± (1σ) | nominal | unit | notes |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, e in {**d["parameters"], **d["effect_parameters"]}.items():
        lines.append(
            f"| {name} | {e['value']:.5g} | {_fmt(e['std'])} | {_fmt(e['nominal'])} | {e['unit']} | {'; '.join(e['flags'])} |"
        )
    lines += _candidates_markdown(d["candidates"])
    ev = d["evidence"]
    lines += [
        "",
        "## Evidence of nonlinearity",
        "",
        f"- amplitude dependence between runs: {'significant' if ev['amplitude_dependence']['significant'] else 'not significant' if ev['amplitude_dependence']['available'] else 'not available (one level)'}",
        f"- distortion index per run (limit {ev['distortion_limit']:g}): {', '.join(f'{x:.3g}' for x in ev['distortion_index']) or '—'}",
        "",
        "## Runs",
        "",
    ]
    for r in d["runs"]:
        lines.append(
            f"- {r['source']}: {r['table']} + {r['specimen']}, band {r['band_hz'][0]:.3g}–{r['band_hz'][1]:.3g} Hz, "
            f"lines {r['lines']}"
            + (f", rms reference {1e3 * r['level_rms_m']:.3g} mm" if r["level_rms_m"] else "")
        )
    return "\n".join(lines) + "\n"


def write_report(cal: Calibration, directory: str | Path) -> dict[str, str]:
    """Write calibration.json, report.md, residual.csv and the plots into ``directory``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    resp = model_responses(cal)
    with atomic_write(out / "residual.csv", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "run",
                "frequency_hz",
                "re_measured",
                "im_measured",
                "sigma",
                "abs_residual_before",
                "abs_residual_after",
            ]
        )
        for i, d in enumerate(resp):
            for k in range(d["f"].size):
                w.writerow(
                    [
                        i + 1,
                        f"{d['f'][k]:.8g}",
                        f"{d['measured'][k].real:.8g}",
                        f"{d['measured'][k].imag:.8g}",
                        f"{d['sigma'][k]:.4g}",
                        f"{abs(d['before'][k] - d['measured'][k]):.4g}",
                        f"{abs(d['after'][k] - d['measured'][k]):.4g}",
                    ]
                )
    files["residual"] = str(out / "residual.csv")
    files["bode"] = str(bode_plot(cal, out / "bode.png"))
    files["residual_plot"] = str(residual_plot(cal, out / "residual.png"))
    tp = time_plot(cal, out / "time.png")
    if tp is not None:
        files["time_plot"] = str(tp)
    tr = trace_plot(cal, out / "trace.png")
    if tr is not None:
        files["trace_plot"] = str(tr)
    with atomic_write(out / "report.md") as fh:
        fh.write(summary_markdown(cal))
    files["report"] = str(out / "report.md")
    with atomic_write(out / "calibration.json") as fh:
        json.dump(cal.as_dict(), fh, indent=2, default=json_default)
        fh.write("\n")
    files["json"] = str(out / "calibration.json")
    return files
