"""What the figures show a test engineer: dB over log frequency, the quantity in the
title, indicators named in the legend (no labels over each other), measured against the
model with a residual in dB and degrees and the coherence, study legends sorted with
units and the bare table named. The drawn data are read back from the figure and checked
against the FRFs by hand (20·log10|H|, the angle of the ratio)."""

from __future__ import annotations

import numpy as np
import pytest

from stsi_hil import plots, studies
from stsi_hil.frf import FRF
from stsi_hil.studies import STUDIES, curve_label, run_study

from clisupport import REPO, run_cli


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions save (still written), for their data."""
    seen = []
    real = plots.save

    def keep(fig, path, **kw):
        seen.append(
            {
                "title": fig._suptitle.get_text() if fig._suptitle else "",
                "axes": [
                    {
                        "lines": [
                            (ln.get_label(), ln.get_xdata(), ln.get_ydata()) for ln in ax.lines
                        ],
                        "ylabel": ax.get_ylabel(),
                        "xscale": ax.get_xscale(),
                        "legend": [t.get_text() for t in ax.get_legend().get_texts()]
                        if ax.get_legend()
                        else [],
                        "texts": [t.get_text() for t in ax.texts],
                    }
                    for ax in fig.axes
                ],
            }
        )
        return real(fig, path, **kw)

    monkeypatch.setattr(plots, "save", keep)
    return seen


def _png_ok(path):
    from matplotlib.image import imread

    img = imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 500
    assert (img[..., :3].mean(axis=2) < 0.5).mean() > 0.003  # not blank


def test_bode_is_db_over_log_frequency_with_marks_in_the_legend(tmp_path, figures):
    f = np.geomspace(0.1, 50, 400)
    H = 1 / (1 - (f / 5) ** 2 + 0.2j * f / 5)
    path = plots.bode(
        [("x_t/r (m/m)", f, H)],
        tmp_path / "b.png",
        title="nbut: model x_t/r (m/m)",
        marks={"notch": 7.0, "−3 dB bandwidth": 4.3, "−180° crossover": 4.7},
        quantity="x_t/r",
    )
    _png_ok(path)
    (fig,) = figures
    mag, phase = fig["axes"][:2]
    assert mag["xscale"] == "log" and mag["ylabel"] == "|x_t/r| (dB)"
    label, x, y = mag["lines"][0]
    np.testing.assert_allclose(y, 20 * np.log10(np.abs(H)), rtol=1e-12)
    # marks: legend entries with their values, ordered by frequency; no text on the axes
    assert mag["legend"] == [
        "x_t/r (m/m)",
        "−3 dB bandwidth: 4.3 Hz",
        "−180° crossover: 4.7 Hz",
        "notch: 7 Hz",
    ]
    assert mag["texts"] == [] and phase["texts"] == []
    assert "x_t/r" in fig["title"]


def test_measured_against_model_has_residual_and_coherence(tmp_path, figures):
    f = np.linspace(0.5, 30, 60)
    model = 1 / (1 + 1j * f / 4)
    meas_H = model * 10 ** (0.5 / 20) * np.exp(1j * np.radians(3))  # +0.5 dB, +3°
    coh = np.full(60, 0.97)
    m = FRF(f, meas_H, "table_acceleration", coh, np.full(60, 0.02), 20, "H1")
    path = plots.bode_compare(m, model, tmp_path / "c.png", title="a_t/r", marks={"x": 5.0})
    _png_ok(path)
    (fig,) = figures
    mag, phase, resid, coh_ax, resid_deg = fig["axes"]
    assert mag["ylabel"] == "|a_t/r| (dB)"
    assert [ln[0] for ln in mag["lines"][:2]] == ["measured (H1, 20 averages)", "model"]
    np.testing.assert_allclose(resid["lines"][0][2], 0.5, atol=1e-9)  # dB
    np.testing.assert_allclose(resid_deg["lines"][0][2], 3.0, atol=1e-9)  # degrees
    assert resid["ylabel"] == "residual (dB)" and resid_deg["ylabel"] == "residual (deg)"
    np.testing.assert_allclose(coh_ax["lines"][0][2], coh)
    assert coh_ax["ylabel"] == "coherence γ²"
    assert "±1σ of the measurement (dB)" in mag["legend"] and "x: 5 Hz" in mag["legend"]


def test_study_legends_are_sorted_with_units_and_name_the_bare_table(tmp_path, figures):
    run_study(STUDIES["nbut-mass-7hz"], tmp_path, n_sweep=5)
    run_study(STUDIES["eerc-gain"], tmp_path, n_sweep=5)
    mass, _, gain, _ = figures
    labels = [ln[0] for ln in mass["axes"][0]["lines"]]
    assert labels == [
        "table with a rigid 6.51 t (the profile's specimen)",
        "bare table (no specimen)",
        "Mst = 3 t",
        "Mst = 6.51 t (profile)",
        "Mst = 15 t",
    ]
    assert not any("1e-06" in t or "0.001" in t for t in labels)
    assert "x_t/r" in mass["title"] and "varying the structural mass" in mass["title"]
    assert [ln[0] for ln in gain["axes"][0]["lines"]][1:] == [
        "Gp = 1",
        "Gp = 1.67 (profile)",
        "Gp = 2",
    ]
    for name in ("nbut-mass-7hz", "eerc-gain"):
        _png_ok(tmp_path / f"{name}-bode.png")
        _png_ok(tmp_path / f"{name}-ratio.png")


def test_curve_labels():
    s, base = STUDIES["eerc-mass"], STUDIES["eerc-mass"].base()
    assert curve_label(s, base, 1e-6 * studies.KIP_S2_IN) == "bare table (no specimen)"
    assert curve_label(s, base, 0.04 * studies.KIP_S2_IN) == "Mst = 0.04 kip·s²/in (7.01 t)"
    d = STUDIES["nbut-damping-7hz"]
    assert curve_label(d, d.base(), 0.2) == "ζ = 20 %"
    fq = STUDIES["nbut-frequency"]
    assert curve_label(fq, fq.base(), 3.0) == "f_st = 3 Hz"


def test_cli_model_plot_title_names_the_quantity(tmp_path):
    out = tmp_path / "m.png"
    proc = run_cli(
        "model", "frf", "--table", "nbut", "--output", "table_acceleration", "--plot", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    _png_ok(out)
    # the title is the quantity's words, not its internal tuple
    from stsi_hil.commands.model import system_title
    from stsi_physics.profiles import load_system

    assert system_title(load_system("nbut")) == "nbut, bare table"
    assert system_title(load_system("nbut", "nbut-sdof")) == "nbut + nbut-sdof"
    run = REPO / "docs" / "examples" / "run-log.h5"
    plot = tmp_path / "f.png"
    proc = run_cli("frf", str(run), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    _png_ok(plot)
