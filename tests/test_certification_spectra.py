"""Response spectra against closed forms; match rules; required spectra; RRS tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stsi_hil.certification import spectra as sp
from stsi_hil.errors import InputDataError


@pytest.mark.parametrize("zeta", [0.0, 0.02, 0.05, 0.2])
@pytest.mark.parametrize("f_osc", [0.5, 3.0, 25.0])
def test_step_acceleration_closed_form(zeta, f_osc):
    # u(t) = −A/ω²·(1 − e^{−ζωt}(cos ωd t + ζ/√(1−ζ²) sin ωd t)): first peak at t = π/ωd,
    # |u|max = A/ω²·(1 + exp(−πζ/√(1−ζ²))), so PSA = A·(1 + exp(−πζ/√(1−ζ²)))
    A, dt = 2.0, 0.01  # 25 Hz has 4 samples per period: sub-stepping must catch the peak
    a = np.full(int(3 / f_osc / dt) + 50, A)
    r = sp.response_spectrum(a, dt, [f_osc], damping=zeta, samples_per_period=200)
    expected = A * (1 + math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)))
    assert r.psa[0] == pytest.approx(expected, rel=2e-4)


def test_overdamped_step_creeps_to_static():
    # ζ ≥ 1: no overshoot, u → −A/ω²: PSA → A from below
    a = np.full(20000, 1.5)
    r = sp.response_spectrum(a, 0.005, [2.0], damping=2.0)
    assert r.psa[0] == pytest.approx(1.5, rel=1e-6)
    assert r.psa[0] <= 1.5 * (1 + 1e-12)


def harmonic_from_rest(A, Om, w, z, t):
    """Exact u(t) of ü + 2zwu̇ + w²u = −A sin(Om t) from rest (particular + homogeneous)."""
    # particular u_p = P sin(Om t) + Q cos(Om t)
    den = (w * w - Om * Om) ** 2 + (2 * z * w * Om) ** 2
    P = -A * (w * w - Om * Om) / den
    Q = A * 2 * z * w * Om / den
    wd = w * math.sqrt(1 - z * z)
    C1 = -Q  # u(0) = 0
    C2 = (-(P * Om) + z * w * C1) / wd  # u̇(0) = 0
    return (
        P * np.sin(Om * t)
        + Q * np.cos(Om * t)
        + np.exp(-z * w * t) * (C1 * np.cos(wd * t) + C2 * np.sin(wd * t))
    )


@pytest.mark.parametrize("ratio", [0.3, 1.0, 2.5])
def test_harmonic_base_acceleration_closed_form(ratio):
    A, f_in, z = 1.0, 2.0, 0.05
    Om, w = 2 * math.pi * f_in, 2 * math.pi * f_in / ratio
    dt, T = 0.002, 30.0
    t = np.arange(int(T / dt)) * dt
    r = sp.response_spectrum(A * np.sin(Om * t), dt, [w / (2 * math.pi)], damping=z)
    tf = np.linspace(0, t[-1], 2_000_001)
    exact = w * w * np.max(np.abs(harmonic_from_rest(A, Om, w, z, tf)))
    # the sampled sine is piecewise linear: error O((Ω·dt)²/8) ≈ 3e-5
    assert r.psa[0] == pytest.approx(exact, rel=5e-4)


def test_two_constructions_of_the_recurrence_agree():
    for z in (0.0, 0.05, 0.7):
        A1, B1 = sp.nigam_jennings_coefficients(12.0, z, 0.003)
        A2, B2 = sp._expm_coefficients(12.0, z, 0.003)
        assert np.allclose(A1, A2, rtol=1e-10, atol=1e-14)
        assert np.allclose(B1, B2, rtol=1e-9, atol=1e-14)


def test_bad_input_is_one_clear_error():
    with pytest.raises(InputDataError, match="damping"):
        sp.response_spectrum(np.ones(10), 0.01, [1.0], damping=-0.1)
    with pytest.raises(InputDataError, match="frequencies"):
        sp.response_spectrum(np.ones(10), 0.01, [0.0])
    with pytest.raises(InputDataError, match="NaN"):
        sp.response_spectrum(np.array([0.0, np.nan]), 0.01, [1.0])


def test_srp_frequencies_density():
    f = sp.srp_frequencies()
    assert f[0] == pytest.approx(0.1) and f[-1] == pytest.approx(50.0)
    assert (f.size - 1) / math.log10(500) >= 100


def test_srp_rule_counts_adjacent_points():
    f = sp.srp_frequencies(1, 10)
    rrs = np.ones(f.size)
    trs = np.ones(f.size) * 1.1
    trs[20:29] = 0.95  # 9 adjacent points 5 % below: allowed
    assert sp.srp_371_match(f, trs, rrs).passed
    trs[20:30] = 0.95  # 10: not allowed
    res = sp.srp_371_match(f, trs, rrs)
    assert not res.passed and res.max_adjacent_below == 10
    trs[20:30] = 1.1
    trs[50] = 0.89  # one point 11 % below
    assert not sp.srp_371_match(f, trs, rrs).passed
    trs[50] = 1.31
    assert not sp.srp_371_match(f, trs, rrs).passed
    coarse = np.geomspace(1, 10, 50)
    assert not sp.srp_371_match(coarse, np.ones(50), np.ones(50)).passed


def test_ac156_parameters():
    # A_FLX-H = S_DS(1 + 2z/h), capped 1.6 S_DS; A_RIG-H = 0.4 S_DS(1 + 2z/h), cap 1.2 S_DS
    r = sp.ac156_rrs(sds=1.0, z_over_h=0.5)
    g = sp.G
    assert r(np.array([1.3, 5.0, 8.3])) == pytest.approx([1.6 * g] * 3)
    assert r(33.3) == pytest.approx(0.8 * g)
    r0 = sp.ac156_rrs(sds=0.5, z_over_h=0.0)
    assert r0(3.0) == pytest.approx(0.5 * g) and r0(50.0) == pytest.approx(0.2 * g)
    assert r0.band_hz == (1.3, 33.3)


def test_ieee693_parameters():
    # β(2 %) = (3.21 − 0.68 ln 2)/2.1156 = 1.2946; plateau 1.25β g, ZPA 0.5 g (high)
    beta = (3.21 - 0.68 * math.log(2)) / 2.1156
    hi = sp.ieee693_rrs(level="high", damping=0.02)
    assert hi(4.0) == pytest.approx(1.25 * beta * sp.G, rel=1e-3)
    assert hi(50.0) == pytest.approx(0.5 * sp.G, rel=1e-3)
    # the 8–33 Hz branch meets the ZPA at 33 Hz and the plateau at 8 Hz
    assert hi(33.0) == pytest.approx(0.5 * sp.G, rel=2e-3)
    assert hi(8.0) == pytest.approx(1.25 * beta * sp.G, rel=2e-3)
    mod = sp.ieee693_rrs(level="moderate", damping=0.02)
    assert mod(4.0) == pytest.approx(0.5 * hi(4.0))


def test_rrs_csv(tmp_path):
    p = tmp_path / "rrs.csv"
    p.write_text("# lab RRS\nfrequency [Hz],psa [g]\n1,0.5\n10,1.0\n30,0.4\n")
    r = sp.read_rrs_csv(p)
    assert r(10.0) == pytest.approx(sp.G)
    assert r(math.sqrt(10)) == pytest.approx(math.sqrt(0.5) * sp.G)  # log-log midpoint
    p.write_text("frequency [Hz],psa [g]\n1,0.5\n10,x\n")
    with pytest.raises(InputDataError, match=r"rrs.csv: row 3"):
        sp.read_rrs_csv(p)
    p.write_text("frequency,psa\n1,0.5\n10,1\n")
    with pytest.raises(InputDataError, match="unit in brackets"):
        sp.read_rrs_csv(p)
