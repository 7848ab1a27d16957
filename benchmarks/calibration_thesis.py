"""Close the loop on the thesis (docs/calibration.md, item 7): prints the tables and writes
them into docs/calibration.md between the ``thesis`` markers.

(a) The EERC indicators the thesis reports (out-of-phase 10.2 Hz, 3 dB bandwidth
10.95 Hz, SDOF peak 2.2, notch 0.7) against Table 3.1 as printed: which parameters and
which effects close the gap. Only the four numbers exist (no curves), so the model's
indicators are fitted to them, each with an assumed relative uncertainty.

(b) An FRF measured with the 1 kHz digital loop against the continuous thesis model: the
digital loop's delay must come out as the missing effect. The "measurement" is
:func:`stsi_hil.model.frf` with ``loop_rate = 1000`` plus 1 % complex random error (a
measurement over the virtual bus can replace it).

Run: python benchmarks/calibration_thesis.py [--no-write] [--quick]  (--quick writes nothing)
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks._report import add_quick  # noqa: E402

BEGIN, END = "<!-- thesis:begin -->", "<!-- thesis:end -->"
KA_UNIT = 0.0254**3 / 6.894757293168e6  # 1 in³/ksi in m³/Pa
CL_UNIT = KA_UNIT  # 1 in³/(ksi·s) in m³/(Pa·s)


def part_a() -> list[str]:
    from stsi_hil.calibration.effects import LIBRARY, EffectParameter
    from stsi_hil.calibration.indicators_fit import IndicatorTarget, fit_indicators, model_indicator
    from stsi_physics.profiles import load_system

    bare = load_system("eerc")
    sdof = load_system("eerc-foundation", "eerc-sdof")
    meas = [
        ("bare", bare, "phase_crossover_hz", 10.2, 0.02, "bare: out-of-phase (Hz)"),
        ("bare", bare, "bandwidth_3db_hz", 10.95, 0.02, "bare: 3 dB bandwidth (Hz)"),
        ("sdof", sdof, "peak_mag", 2.2, 0.05, "SDOF: peak amplitude"),
        ("sdof", sdof, "notch_mag", 0.7, 0.05, "SDOF: notch amplitude"),
    ]
    targets = [IndicatorTarget(c, p, ind, v, u) for c, p, ind, v, u, _ in meas]
    printed = [model_indicator(p, ind) for _c, p, ind, _v, _u, _ in meas]
    rel = [(m / v - 1) for m, (_c, _p, _i, v, _u, _l) in zip(printed, meas)]
    err_printed = math.sqrt(np.mean(np.square(rel)))
    chi_printed = sum(
        (math.log(m / v) / u) ** 2 for m, (_c, _p, _i, v, u, _l) in zip(printed, meas)
    )

    fits = {}
    fits["Ka, Cl, CF·Gp"] = fit_indicators(targets, free=("Ka", "Cl", "Gp"))
    fits["Ka, CF·Gp"] = fit_indicators(
        targets, free=("Ka", "Gp"), starts=[(0.3, 1.0), (0.5, 3.0), (0.3, 3.0), (1, 1)]
    )
    fits["Ka, Cl, CF·Gp, Td"] = fit_indicators(
        targets, free=("Ka", "Cl", "Gp", "Td"), starts=[(0.4, 0.4, 1.5, 1.0)]
    )
    eff = {
        "transport_delay": [EffectParameter("tau", "s", 1e-5, 0.05, (1e-3, 3e-3, 1e-2))],
        "sensor_filter": [EffectParameter("sensor_filter_hz", "Hz", 1.0, 1e4, (20.0, 50.0, 150.0))],
        "table_stiffness": [EffectParameter("Kt", "N/m", 1e5, 1e10, (1e6, 1e7, 7e7))],
        "leakage": [EffectParameter("Cl_factor", "1", 0.01, 100.0, (0.1, 0.3, 1.0))],
    }
    efits = {}
    for name, eps in eff.items():
        efits[name] = fit_indicators(
            targets,
            free=("Ka", "Gp"),
            effect=LIBRARY[name],
            effect_parameters=eps,
            starts=[(0.3, 1.0), (0.5, 3.0), (0.3, 3.0), (1, 1)],
        )
    out = ["**(a) EERC: the reported indicators against Table 3.1 as printed**", ""]
    out.append("| indicator | reported (EERC) | Table 3.1 as printed | fitted Ka, Cl, CF·Gp |")
    out.append("| --- | --- | --- | --- |")
    best = fits["Ka, Cl, CF·Gp"]
    for (lab, v), m, fm in zip([(x[5], x[3]) for x in meas], printed, best.model.values()):
        out.append(f"| {lab} | {v:g} | {m:.3g} | {fm:.3g} |")
    out.append(
        f"| **RMS relative error** | | **{err_printed:.3f}** | **{best.rms_relative_error:.3f}** |"
    )
    out.append("")
    out.append(
        "Assumed uncertainties: 2 % on the two frequencies, 5 % on the two amplitudes; "
        "χ² = Σ (ln(model/reported)/u)²."
    )
    out.append("")
    out.append("| free parameters (+ effect) | values | RMS rel. error | χ² | dof |")
    out.append("| --- | --- | --- | --- | --- |")
    out.append(
        f"| none (Table 3.1 as printed) | Ka = 1.191 in³/ksi, Cl = 23 in³/(ksi·s), CF·Gp = 1.67 V/in | {err_printed:.3f} | {chi_printed:.0f} | 4 |"
    )

    def vals(fit):
        parts = []
        for k, v in fit.values.items():
            if k == "Ka":
                parts.append(f"Ka = {v / KA_UNIT:.3g} in³/ksi")
            elif k == "Cl":
                parts.append(f"Cl = {v / CL_UNIT:.3g} in³/(ksi·s)")
            elif k == "Gp":
                parts.append(f"CF·Gp = {v:.3g} V/in")
            elif k == "Td":
                parts.append(f"Td = {1e3 * v:.3g} ms")
            elif k == "tau":
                parts.append(f"τ = {1e3 * v:.3g} ms")
            elif k == "sensor_filter_hz":
                parts.append(f"f_c = {v:.3g} Hz")
            elif k == "Kt":
                parts.append(f"Kt = {v / 175126.8:.3g} kip/in")
            elif k == "Cl_factor":
                parts.append(f"Cl × {v:.3g} (= {v * 23:.3g} in³/(ksi·s))")
        return ", ".join(parts)

    for k, f in fits.items():
        out.append(f"| {k} | {vals(f)} | {f.rms_relative_error:.3f} | {f.chi2:.2f} | {f.dof} |")
    for k, f in efits.items():
        out.append(
            f"| Ka, CF·Gp + {k} | {vals(f)} | {f.rms_relative_error:.3f} | {f.chi2:.2f} | {f.dof} |"
        )
    out.append("")
    return out


def part_b() -> list[str]:
    from stsi_hil import model
    from stsi_hil.calibration import calibrate, prepare_runs
    from stsi_hil.datafiles.csvtable import DataConfig
    from stsi_hil.frf import FRF
    from stsi_physics.profiles import load_system

    p = load_system("eerc")
    f = np.arange(0.2, 60.0, 0.1)
    H = model.frf(p.with_(loop_rate=1000.0), f).response
    rng = np.random.default_rng(7)
    eps = 0.01
    noisy = H * (1 + eps * (rng.normal(size=f.size) + 1j * rng.normal(size=f.size)) / np.sqrt(2))
    coh = np.full(f.size, 1 / (1 + 2 * 30 * eps**2))
    m = FRF(f, noisy, "table_displacement", coh, np.full(f.size, eps), 30, "H1", None)
    data = m.with_(source="digital loop", config=DataConfig(table="eerc"), kappa=1.0)
    cal = calibrate(prepare_runs([data]))
    out = [
        "**(b) EERC measured through the 1 kHz digital loop, against the continuous thesis model**",
        "",
    ]
    out.append(
        f"Named: **{cal.effect}**, τ = {1e3 * cal.fit_after.values['tau']:.3f} ms "
        f"(± {1e3 * cal.fit_after.values['tau'] * cal.fit_after.std_log[cal.fit_after.names.index('tau')]:.3f} ms) "
        f"= {cal.fit_after.values['tau'] * 1000:.2f} sample periods (expected ≈ 1.5: half a period of "
        "zero-order hold plus one period of computation delay)."
    )
    out.append("")
    out.append("| | profile as given | calibrated nominal | with the effect | noise floor |")
    out.append("| --- | --- | --- | --- | --- |")
    out.append(
        f"| FRF error | {cal.error_profile:.4f} | {cal.error_before:.4f} | {cal.error_after:.4f} | {cal.noise_floor:.4f} |"
    )
    out.append(
        f"| χ²/dof | | {cal.test_before.statistic:.3g} (p = {cal.test_before.p_value:.2g}) | "
        f"{cal.test_after.statistic:.3g} (p = {cal.test_after.p_value:.2g}) | 1 |"
    )
    out.append("")
    out.append("| candidate | status | FRF error | ΔBIC |")
    out.append("| --- | --- | --- | --- |")
    for c in sorted(cal.candidates, key=lambda c: (c.delta_bic is None, c.delta_bic or 0)):
        out.append(
            f"| {c.name} | {c.status} | {'—' if c.error is None else f'{c.error:.4f}'} | "
            f"{'—' if c.delta_bic is None else f'{c.delta_bic:+.0f}'} |"
        )
    out.append("")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true")
    add_quick(ap)
    args = ap.parse_args()
    md = "\n".join(part_a() + part_b()) + "\n"
    print(md)
    if not (args.no_write or args.quick):
        from stsi_hil.io import atomic_write

        doc = ROOT / "docs" / "calibration.md"
        text = doc.read_text()
        if BEGIN not in text:
            print(f"{doc}: no thesis markers", file=sys.stderr)
            return 1
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        with atomic_write(doc) as fh:
            fh.write(head + BEGIN + "\n" + md + END + tail)
        print(f"wrote {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
