"""Indicators on closed-form systems with known bandwidth, crossover, peak and margins."""

import numpy as np
import pytest

from stsi_hil.indicators import (
    bandwidth_3db_hz,
    indicators,
    margins,
    peak_and_notch,
    phase_crossover_hz,
)

F = np.geomspace(0.001, 200.0, 20000)
S = 2j * np.pi * F


def test_first_order_bandwidth_is_corner_and_no_crossover():
    fc = 5.0
    H = 1 / (1 + S / (2 * np.pi * fc))
    assert bandwidth_3db_hz(F, H) == pytest.approx(fc, rel=1e-4)
    assert phase_crossover_hz(F, H) is None


@pytest.mark.parametrize("zeta", [0.2, 0.5, 0.9])
def test_second_order_bandwidth_closed_form(zeta):
    fn = 8.0
    w = 2 * np.pi * fn
    H = w**2 / (S**2 + 2 * zeta * w * S + w**2)
    bw = fn * np.sqrt(1 - 2 * zeta**2 + np.sqrt(4 * zeta**4 - 4 * zeta**2 + 2))
    assert bandwidth_3db_hz(F, H) == pytest.approx(bw, rel=1e-4)
    assert phase_crossover_hz(F, H) is None  # a second-order lag only tends to −180°


def test_second_order_resonance_peak_closed_form():
    fn, zeta = 8.0, 0.15
    w = 2 * np.pi * fn
    H = w**2 / (S**2 + 2 * zeta * w * S + w**2)
    peak_hz, peak_mag, notch_hz, _ = peak_and_notch(F, H)
    assert peak_hz == pytest.approx(fn * np.sqrt(1 - 2 * zeta**2), rel=1e-4)
    assert peak_mag == pytest.approx(1 / (2 * zeta * np.sqrt(1 - zeta**2)), rel=1e-5)
    assert notch_hz is None


def test_third_order_lag_crossover_and_bandwidth():
    a = 3.0  # Hz
    H = 1 / (1 + S / (2 * np.pi * a)) ** 3
    assert phase_crossover_hz(F, H) == pytest.approx(a * np.sqrt(3), rel=1e-4)  # 3·atan(x) = 180°
    assert bandwidth_3db_hz(F, H) == pytest.approx(a * np.sqrt(2 ** (1 / 3) - 1), rel=1e-4)


def test_notch_of_a_lightly_damped_anti_resonance():
    f0, z_num = 7.0, 0.01
    w = 2 * np.pi * f0
    H = (S**2 + 2 * z_num * w * S + w**2) / (S**2 + 2 * 0.3 * w * S + w**2)
    _, _, notch_hz, notch_mag = peak_and_notch(F, H)
    assert notch_hz == pytest.approx(f0, rel=1e-3)
    assert notch_mag == pytest.approx(z_num / 0.3, rel=1e-2)


def test_peak_before_notch_is_reported():
    # two-mass "peak and notch": a resonance near 2.5 Hz below an anti-resonance near 2.87 Hz
    from scipy.optimize import minimize_scalar

    wp, wz = 2 * np.pi * 2.5, 2 * np.pi * 2.87

    def H_of(f):
        s = 2j * np.pi * np.asarray(f)
        return (
            (wp**2 / wz**2)
            * (s**2 + 2 * 0.02 * wz * s + wz**2)
            / (s**2 + 2 * 0.03 * wp * s + wp**2)
        )

    peak_hz, peak_mag, notch_hz, notch_mag = peak_and_notch(F, H_of(F))
    # independent: the extrema found by a bounded scalar optimizer on the exact function
    pk = minimize_scalar(
        lambda f: -abs(H_of(f)), bounds=(2.2, 2.7), method="bounded", options={"xatol": 1e-9}
    )
    nt = minimize_scalar(
        lambda f: abs(H_of(f)), bounds=(2.7, 3.1), method="bounded", options={"xatol": 1e-9}
    )
    assert peak_hz == pytest.approx(pk.x, rel=1e-4)
    assert notch_hz == pytest.approx(nt.x, rel=1e-4)
    assert peak_mag == pytest.approx(-pk.fun, rel=1e-4)
    assert notch_mag == pytest.approx(nt.fun, rel=1e-3)
    assert peak_hz < notch_hz


def test_margins_of_integrator_with_double_lag():
    # L = K/(s(τs+1)²): phase −180° at ω = 1/τ where |L| = Kτ/2 → GM = 2/(Kτ)
    K, tau = 20.0, 0.02
    L = K / (S * (tau * S + 1) ** 2)
    H = L / (1 + L)
    gm, pm = margins(F, H)
    assert gm == pytest.approx(20 * np.log10(2 / (K * tau)), abs=1e-3)
    # crossover |L| = 1: K = ω(1 + (τω)²) solved numerically
    from scipy.optimize import brentq

    wc = brentq(lambda w: K - w * (1 + (tau * w) ** 2), 1e-3, 1e4)
    assert pm == pytest.approx(180 - 90 - 2 * np.degrees(np.arctan(tau * wc)), abs=1e-3)
    assert indicators(F, H).stable is True


def test_unstable_loop_is_flagged():
    K, tau = 200.0, 0.02  # gain margin below 0 dB
    L = K / (S * (tau * S + 1) ** 2)
    ind = indicators(F, L / (1 + L))
    assert ind.gain_margin_db < 0
    assert ind.stable is False


def test_json_keys_are_complete_and_null_where_absent():
    H = 1 / (1 + S / (2 * np.pi * 5))
    d = indicators(F, H).as_dict()
    for key in (
        "bandwidth_3db_hz",
        "phase_crossover_hz",
        "oil_column_hz",
        "peak_hz",
        "peak_mag",
        "notch_hz",
        "notch_mag",
        "stable",
    ):
        assert key in d
    assert d["notch_hz"] is None and d["phase_crossover_hz"] is None


def test_bandwidth_is_the_roll_off_not_a_recovering_notch():
    # a deep notch at 3 Hz on a first-order 10 Hz loop: bandwidth stays 10 Hz
    w0, wc = 2 * np.pi * 3.0, 2 * np.pi * 10.0
    H = (S**2 + 2 * 0.01 * w0 * S + w0**2) / (S**2 + 2 * 0.3 * w0 * S + w0**2) / (1 + S / wc)
    assert abs(H[np.argmin(abs(F - 3.0))]) < 0.1
    # |H| = 1/√2 where the first-order factor alone gives −3 dB, the notch factor ≈ 1 there
    f_bw = bandwidth_3db_hz(F, H)
    assert f_bw == pytest.approx(10.0, rel=0.05)
    assert peak_and_notch(F, H)[2] == pytest.approx(3.0, rel=1e-3)
