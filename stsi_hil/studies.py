"""The thesis' parametric studies (Xu 2022, Figs 4.4–4.9 and 5.15–5.30).

Each :class:`Study` varies one quantity of a table + SDOF specimen and produces

* a Bode diagram of a few representative values (the thesis' figure), and
* peak and notch ratios over a fine sweep of the quantity (the ratio figures), with a CSV
  of every indicator at every value.

Ratios follow the thesis' Fig. 5.16 definition: the FRF magnitude at the peak (notch)
divided by the magnitude, at the same frequency, of the same table carrying the
specimen's mass rigidly. Mass and damping studies hold the specimen's fixed-base
frequency and damping ratio (stiffness and damping coefficient scale with the mass); the
frequency study changes the stiffness only.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stsi_hil import model
from stsi_hil.indicators import indicators
from stsi_hil.io import atomic_write
from stsi_hil.plots import bode, xy_plot
from stsi_physics.parameters import SystemParameters
from stsi_physics.profiles import load_system

__all__ = ["Study", "STUDIES", "run_study", "vary"]

KIP_S2_IN = 4448.2216152605 / 0.0254  # kg per kip·s²/in (175 127)


def _sdof(p: SystemParameters) -> tuple[float, float, float]:
    return float(p.Ms[0, 0]), float(p.Ks[0, 0]), float(p.Cs[0, 0])


def vary(p: SystemParameters, quantity: str, value: float) -> SystemParameters:
    """One parameter set with ``quantity`` set to ``value``.

    Parameters
    ----------
    quantity : {"mass", "damping", "gain", "frequency"}
        ``mass``: specimen mass (kg) at constant frequency and damping ratio;
        ``damping``: damping ratio (fraction); ``gain``: proportional gain Gp;
        ``frequency``: fixed-base frequency (Hz) at constant mass and damping ratio.
    """
    m, k, c = _sdof(p)
    zeta = c / (2 * np.sqrt(k * m))
    wn = np.sqrt(k / m)
    if quantity == "gain":
        return p.with_(Gp=value)
    if quantity == "mass":
        m = value
    elif quantity == "damping":
        zeta = value
    elif quantity == "frequency":
        wn = 2 * np.pi * value
    else:
        raise ValueError(f"unknown study quantity {quantity!r}")
    k = m * wn**2
    c = 2 * zeta * np.sqrt(k * m)
    return p.with_(Ms=np.array([[m]]), Ks=np.array([[k]]), Cs=np.array([[c]]))


@dataclass(frozen=True)
class Study:
    """One parametric study."""

    name: str
    table: str
    specimen: str
    quantity: str
    curves: tuple[float, ...]
    sweep: tuple[float, float]
    figures: str
    label: Callable[[float], str]
    axis: str
    base_frequency_hz: float | None = None  # re-tune the specimen before varying

    def base(self) -> SystemParameters:
        p = load_system(self.table, self.specimen)
        if self.base_frequency_hz is not None:
            p = vary(p, "frequency", self.base_frequency_hz)
        return p


# a specimen mass below this share of the table's stands for "no specimen" in a study
_BARE_SHARE = 1e-4


def _kip(v: float) -> str:
    return f"Mst = {v / KIP_S2_IN:.3g} kip·s²/in ({v / 1000:.3g} t)"


def _tonne(v: float) -> str:
    return f"Mst = {v / 1000:.3g} t"


def _percent(v: float) -> str:
    return f"ζ = {v * 100:.3g} %"


_E, _N = ("eerc-foundation", "eerc-sdof"), ("nbut", "nbut-sdof")
STUDIES: dict[str, Study] = {
    s.name: s
    for s in [
        Study(
            "eerc-mass",
            *_E,
            "mass",
            (1e-6 * KIP_S2_IN, 0.04 * KIP_S2_IN, 0.34 * KIP_S2_IN),
            (0.005 * KIP_S2_IN, 0.6 * KIP_S2_IN),
            "Figs 4.4-4.5",
            _kip,
            "structural mass (kg)",
        ),
        Study(
            "eerc-damping",
            *_E,
            "damping",
            (0.20, 0.05, 0.01),
            (0.01, 0.20),
            "Figs 4.6-4.7",
            _percent,
            "structural damping ratio",
        ),
        Study(
            "eerc-gain",
            *_E,
            "gain",
            (1.67, 1.0, 2.0),
            (1.0, 2.0),
            "Figs 4.8-4.9, 5.15-5.16",
            lambda v: f"Gp = {v:g}",
            "proportional gain Gp",
        ),
        Study(
            "eerc-frequency",
            *_E,
            "frequency",
            (2.87, 8.0, 1.0),
            (0.8, 9.0),
            "Fig 5.17",
            lambda v: f"f_st = {v:g} Hz",
            "structural frequency (Hz)",
        ),
        Study(
            "nbut-gain-7hz",
            *_N,
            "gain",
            (1.67, 1.0, 2.0, 3.0),
            (1.0, 3.0),
            "Figs 5.18-5.19",
            lambda v: f"Gp = {v:g}",
            "proportional gain Gp",
        ),
        Study(
            "nbut-gain-1hz",
            *_N,
            "gain",
            (1.67, 1.0, 2.0, 3.0),
            (1.0, 3.0),
            "Figs 5.20-5.21",
            lambda v: f"Gp = {v:g}",
            "proportional gain Gp",
            1.0,
        ),
        Study(
            "nbut-mass-7hz",
            *_N,
            "mass",
            (1e-3, 3000.0, 6515.0, 15000.0),
            (500.0, 20000.0),
            "Figs 5.22-5.23",
            _tonne,
            "structural mass (kg)",
        ),
        Study(
            "nbut-mass-1hz",
            *_N,
            "mass",
            (1e-3, 3000.0, 6515.0, 15000.0),
            (500.0, 20000.0),
            "Figs 5.24-5.25",
            _tonne,
            "structural mass (kg)",
            1.0,
        ),
        Study(
            "nbut-damping-7hz",
            *_N,
            "damping",
            (0.01, 0.05, 0.20),
            (0.01, 0.20),
            "Figs 5.26-5.27",
            _percent,
            "structural damping ratio",
        ),
        Study(
            "nbut-damping-1hz",
            *_N,
            "damping",
            (0.01, 0.05, 0.20),
            (0.01, 0.20),
            "Figs 5.28-5.29",
            _percent,
            "structural damping ratio",
            1.0,
        ),
        Study(
            "nbut-frequency",
            *_N,
            "frequency",
            (1.0, 3.0, 7.0, 10.0),
            (0.8, 12.0),
            "Fig 5.30",
            lambda v: f"f_st = {v:g} Hz",
            "structural frequency (Hz)",
        ),
    ]
}

FREQ_HZ = np.geomspace(0.1, 40.0, 1500)


def curve_label(study: Study, base: SystemParameters, v: float) -> str:
    """A study curve's legend entry with its unit; a vanishing specimen mass is the bare
    table, and the profile's own value says so."""
    if study.quantity == "mass" and v < _BARE_SHARE * base.Mt:
        return "bare table (no specimen)"
    label = study.label(v)
    nominal = {"mass": float(base.Ms[0, 0]), "gain": base.Gp}.get(study.quantity)
    if study.quantity == "damping":
        m, k, c = _sdof(base)
        nominal = c / (2 * np.sqrt(k * m))
    elif study.quantity == "frequency":
        m, k, _ = _sdof(base)
        nominal = np.sqrt(k / m) / (2 * np.pi)
    if nominal is not None and abs(v - nominal) <= 1e-3 * abs(nominal):
        label += " (profile)"
    return label


def _rigid_equivalent(p: SystemParameters) -> SystemParameters:
    z = np.zeros((0, 0))
    return p.with_(Ms=z, Ks=z, Cs=z, added_mass=p.added_mass + float(p.Ms.sum()))


def _batch(ps: list[SystemParameters]) -> dict[str, np.ndarray]:
    keys = ("Mt", "Ct", "A", "Ka", "Cl", "Td", "Kt", "added_mass", "delay")
    d = {k: np.array([getattr(p, k) for p in ps]) for k in keys}
    d["K0"] = np.array([p.K0 for p in ps])
    if ps[0].n_dof:
        d["Mst"] = np.array([p.Ms[0, 0] for p in ps])
        d["Kst"] = np.array([p.Ks[0, 0] for p in ps])
        d["Cst"] = np.array([p.Cs[0, 0] for p in ps])
    return d


def run_study(study: Study, outdir: str | Path, *, n_sweep: int = 60) -> dict[str, Path]:
    """Run one study; write ``<name>-bode.png``, ``<name>-ratio.png``, ``<name>.csv``.

    Returns
    -------
    dict
        Paths written, by kind.
    """
    outdir = Path(outdir)
    base = study.base()
    f = FREQ_HZ
    rigid = f"table with a rigid {base.specimen_mass / 1000:.3g} t (the profile's specimen)"
    curves = [(rigid, f, model.frf(_rigid_equivalent(base), f).response)]
    for v in sorted(study.curves):  # the legend in the order of the value
        p = vary(base, study.quantity, v)
        curves.append((curve_label(study, base, v), f, model.frf(p, f).response))
    title = (
        f"{study.name}: {base.table_name} + {base.specimen_name}, x_t/r (m/m), varying the "
        f"{study.axis.split(' (')[0]} ({study.figures})"
    )
    styles = [(0, (1, 1.5))] + ["-", "--", "-.", (0, (5, 1)), (0, (3, 1, 1, 1)), ":"]
    bode_path = bode(
        curves, outdir / f"{study.name}-bode.png", title=title, styles=styles, quantity="x_t/r"
    )

    lo, hi = study.sweep
    values = np.geomspace(lo, hi, n_sweep) if hi / lo > 5 else np.linspace(lo, hi, n_sweep)
    ps = [vary(base, study.quantity, v) for v in values]
    H = model.frf_batch(_batch(ps), f)
    Hr = model.frf_batch(_batch([_rigid_equivalent(p) for p in ps]), f)
    rows = []
    for i, v in enumerate(values):
        ind = indicators(f, H[i])
        pr = nr = None
        if ind.peak_hz is not None:
            pr = ind.peak_mag / np.interp(ind.peak_hz, f, np.abs(Hr[i]))
        if ind.notch_hz is not None:
            nr = ind.notch_mag / np.interp(ind.notch_hz, f, np.abs(Hr[i]))
        rows.append({study.quantity: v, "peak_ratio": pr, "notch_ratio": nr, **ind.as_dict()})
    with atomic_write(outdir / f"{study.name}.csv", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if x is None else x) for k, x in r.items()})
    x = values / base.Mt if study.quantity == "mass" else values
    xlabel = "structural mass / table mass (1)" if study.quantity == "mass" else study.axis
    nanify = lambda key: np.array([np.nan if r[key] is None else r[key] for r in rows])  # noqa: E731
    ratio_path = xy_plot(
        [("peak ratio", x, nanify("peak_ratio")), ("notch ratio", x, nanify("notch_ratio"))],
        outdir / f"{study.name}-ratio.png",
        xlabel=xlabel,
        ylabel="|x_t/r| / |x_t/r with the mass rigid| (1)",
        title=f"{study.name}: peak and notch of x_t/r against the table with the mass rigid "
        f"({study.figures})",
    )
    return {"bode": bode_path, "ratio": ratio_path, "csv": outdir / f"{study.name}.csv"}
