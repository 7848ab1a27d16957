"""Fitting, uncertainty, identifiability, tests and equivalent linearization."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stsi_hil.calibration.effects import FlowNonlinearity, Friction
from stsi_hil.calibration.fit import Problem, parse_free, solve
from stsi_hil.calibration.loops import closed_loop, loop_batch
from stsi_hil.calibration.residual import adequacy_test, frf_error
from stsi_hil.calibration.runs import Run, TimeData
from stsi_hil.errors import ProfileError
from stsi_hil.frf import FRF
from stsi_physics.profiles import load_system

F = np.arange(0.25, 40.0, 0.25)
TRUE = dict(Ka=1.15, Cl=0.8, Gp=1.07, Td=0.9, Ct=1.2)  # factors on the nominal values


def _truth(base):
    return base.with_(**{k: getattr(base, k) * v for k, v in TRUE.items()})


def _run(base, truth, *, eps=0.01, seed=0, f=F):
    """An FRF 'measurement' of ``truth`` with complex Gaussian noise of known σ (κ = 1)."""
    H = closed_loop(loop_batch([truth]), f)[0]
    rng = np.random.default_rng(seed)
    sigma = eps * np.abs(H)
    noise = (rng.normal(size=f.size) + 1j * rng.normal(size=f.size)) * sigma / math.sqrt(2)
    b = FRF.from_sigma("table_displacement", f, H + noise, sigma, kappa=1.0, dof=1e6)
    return Run("synthetic", base, [b])


@pytest.mark.parametrize("table, specimen", [("eerc", None), ("nbut", "nbut-sdof")])
def test_recovers_parameters_within_their_uncertainty(table, specimen):
    base = load_system(table, specimen)
    run = _run(base, _truth(base))
    pr = Problem([run], parse_free(None, [run]))
    fit = solve(pr, pr.theta0()[None, :])
    z = []
    for j, name in enumerate(fit.names):
        est = math.exp(fit.theta[j])
        z.append(abs(math.log(est / TRUE[name])) / fit.std_log[j])
    assert max(z) < 4.5, dict(zip(fit.names, z))
    test = adequacy_test(fit.chi2_norm, fit.n_eff, fit.k)
    assert 0.8 < test.statistic < 1.25 and not test.significant


def test_adequacy_test_rejects_a_wrong_model_and_keeps_a_right_one():
    base = load_system("nbut", "nbut-sdof")
    good = wrong = 0
    for seed in range(12):
        run = _run(base, _truth(base), seed=seed)
        pr = Problem([run], parse_free(None, [run]))
        fit = solve(pr, pr.theta0()[None, :])
        good += not adequacy_test(fit.chi2_norm, fit.n_eff, fit.k).significant
        # the same data fitted without the free Td and with a 3 ms delay the truth lacks
        run_w = _run(base, _truth(base).with_(delay=0.003), seed=seed)
        prw = Problem([run_w], parse_free(None, [run_w]))
        fw = solve(prw, prw.theta0()[None, :])
        wrong += adequacy_test(fw.chi2_norm, fw.n_eff, fw.k).significant
    assert good >= 11 and wrong == 12


def test_uncertainty_matches_the_scatter_over_noise_realizations():
    base = load_system("eerc")
    est, std = [], []
    for seed in range(10):
        run = _run(base, _truth(base), seed=seed, eps=0.02)
        pr = Problem([run], parse_free("Ka,Gp,Td", [run]))
        fit = solve(pr, pr.theta0()[None, :])
        est.append(fit.theta)
        std.append(fit.std_log)
    spread = np.std(np.array(est), axis=0, ddof=1)
    predicted = np.mean(np.array(std), axis=0)
    assert np.all(spread / predicted > 0.4) and np.all(spread / predicted < 2.0)


def test_product_of_gains_is_flagged_unidentifiable():
    base = load_system("eerc")
    run = _run(base, _truth(base))
    pr = Problem([run], parse_free("Ka,Gp,CF", [run]))
    fit = solve(pr, pr.theta0()[None, :])
    for name in ("Gp", "CF"):
        assert not fit.identifiable(name)
        assert any(f.startswith("unidentifiable") for f in fit.flags[name])
    assert fit.identifiable("Ka")


def test_free_symbol_syntax():
    run = _run(load_system("eerc"), load_system("eerc"))
    fs = parse_free("Ka=0.5:2, Gp ,Kt", [run])
    assert [(s.name, s.factor) for s in fs] == [("Ka", True), ("Gp", True), ("Kt", False)]
    assert fs[0].lower == 0.5 and fs[0].upper == 2.0
    for bad in ("Kx", "Ka=2:1", "Ka=a:b", "Ka,Ka", "Mst"):
        with pytest.raises(ProfileError):
            parse_free(bad, [run])


def test_time_domain_fit_recovers_parameters():
    """Simulation error of the model driven by the measured reference (DFT lines)."""
    base = load_system("nbut", "nbut-sdof")
    truth = _truth(base)
    fs, n = 200.0, 12000
    rng = np.random.default_rng(4)
    r = np.convolve(rng.normal(size=n), np.ones(8) / 8, mode="same") * 1e-3
    nf = 2 * n
    f = np.fft.rfftfreq(nf, 1 / fs)
    R = np.fft.rfft(r, nf)
    H = np.zeros(f.size, complex)
    H[1:] = closed_loop(loop_batch([truth]), f[1:])[0]
    x = np.fft.irfft(H * R, nf)[:n] + rng.normal(0, 2e-6, n)
    X = np.fft.rfft(x, nf)
    G = np.full(64, 2 * (2e-6) ** 2 / fs)  # white noise PSD, one-sided
    td = TimeData(
        fs,
        n,
        nf,
        f,
        R,
        X,
        (f > 0) & (f < 40),
        4e-12,
        float(np.var(x)),
        np.linspace(0, fs / 2, 64),
        G,
    )
    blk = FRF.from_sigma(
        "table_displacement",
        np.arange(0.25, 40, 0.25),
        np.ones(159, complex),
        np.ones(159),
        1.0,
        60.0,
    )
    run = Run("t", base, [blk], band=(0.1, 35.0), time=td)
    pr = Problem([run], parse_free(None, [run]), domain="time")
    fit = solve(pr, pr.theta0()[None, :])
    got = {nm: math.exp(t) for nm, t in zip(fit.names, fit.theta)}
    for k, v in TRUE.items():
        assert got[k] == pytest.approx(v, rel=0.03), k


def test_error_metric_and_floor_are_the_documented_expressions():
    b = FRF.from_sigma(
        "table_displacement",
        np.array([1.0, 2.0]),
        np.array([1.0, 0.5j]),
        np.array([0.01, 0.02]),
        1.0,
        40.0,
    )
    err, floor = frf_error([b], [np.array([1.1, 0.5j * 0.8])])
    assert err == pytest.approx(math.sqrt((0.1**2 + 0.2**2) / 2))
    assert floor == pytest.approx(math.sqrt((0.01**2 + 0.04**2) / 2))


# ------------------------------------------------------------------ equivalent linearization


def test_coulomb_friction_is_the_describing_function_for_a_sine():
    t = np.linspace(0, 1, 20000, endpoint=False)
    V, Fc = 0.2, 500.0
    v = V * np.sin(2 * np.pi * 3 * t)
    assert Friction.equivalent_damping({"v": v}, Fc) == pytest.approx(
        4 * Fc / (math.pi * V), rel=1e-3
    )


def test_coulomb_friction_statistical_linearization_for_gaussian_velocity():
    v = np.random.default_rng(1).normal(0, 0.05, 400000)
    Fc = 800.0
    want = Fc * math.sqrt(2 / math.pi) / 0.05
    assert Friction.equivalent_damping({"v": v}, Fc) == pytest.approx(want, rel=0.01)


def test_flow_law_linearization_small_pressure():
    """Q/Q_r = s·√(1 − sgn(s)·P/P_s) ≈ s − |s|·P/(2P_s): with s and P independent and
    Gaussian, the regression gives k_s = 1 and k_p = −E|s|/(2P_s)."""
    rng = np.random.default_rng(2)
    s = rng.normal(0, 0.05, 400000)
    P = rng.normal(0, 0.2e6, 400000)
    ks, kp = FlowNonlinearity.gains({"s": s, "P": P}, 20e6, 1.0)
    assert ks == pytest.approx(1.0, abs=2e-3)
    assert kp == pytest.approx(-math.sqrt(2 / math.pi) * 0.05 / (2 * 20e6), rel=0.03)


def test_spool_saturation_gain_for_gaussian_command():
    """With P = 0 only the saturation acts: for Gaussian s (σ) limited at ±a·σ the
    equivalent gain is E[s·sat(s)]/E[s²] = erf(a/√2) (0.683 for a = 1)."""
    from scipy.special import erf

    s = np.random.default_rng(3).normal(0, 0.1, 400000)
    ks, kp = FlowNonlinearity.gains({"s": s, "P": np.zeros_like(s)}, 20e6, 0.1)
    assert ks == pytest.approx(erf(1 / math.sqrt(2)), rel=5e-3)
    assert kp == pytest.approx(0.0, abs=1e-12)


def test_sampled_runs_use_their_own_level():
    """Friction's equivalent damping falls with the run's velocity level."""
    v1 = np.random.default_rng(5).normal(0, 0.01, 50000)
    c1 = Friction.equivalent_damping({"v": v1}, 1000.0)
    c2 = Friction.equivalent_damping({"v": 10 * v1}, 1000.0)
    assert c1 == pytest.approx(10 * c2)


@pytest.mark.parametrize("size", [1, 2, 3, 4, 5])
def test_every_subset_size_of_free_symbols_fits(size):
    """``--free`` with one symbol once ended in an IndexError inside scipy's bounded
    trust-region step (issue 12, class 7). Every subset size, first and last subset of
    each: the fit runs and moves the freed symbols toward the truth."""
    from itertools import combinations

    base = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0, computation_delay=0.0)
    names = ("Ka", "Cl", "Gp", "Td", "Ct")
    subsets = list(combinations(names, size))
    for subset in {subsets[0], subsets[-1]}:
        truth = base.with_(**{k: getattr(base, k) * TRUE[k] for k in subset})
        run = _run(base, truth, eps=0.003, seed=size)
        pr = Problem([run], parse_free(",".join(subset), [run]))
        fit = solve(pr)
        assert fit.names == list(subset)
        assert (
            fit.chi2 < pr.residual(pr.theta0()[None, :])[0] @ pr.residual(pr.theta0()[None, :])[0]
        )
        for k in subset:
            if k != "Cl":  # C_l is weakly determined by the displacement FRF alone
                assert fit.values[k] == pytest.approx(getattr(truth, k), rel=0.05), (subset, k)
