"""The referee (``benchmarks/referee``) checked before it judges anything.

The referee is an independently written generator (its own units, profile reader, state
space, sampled-data controller and integrator). This module is the one place where it
meets the project: its closed-loop FRFs — from its state space and from its time-domain
simulation — are held against closed forms (the thesis' printed Eq. 3.12 in kip–inch–
second, and the digital loop of Eq. 3.12 by a modified z-transform derived here) and
against the project's ``stsi_hil.model.frf`` and ``stsi_hil.calibration.loops``.

Where the project disagrees the test is marked ``xfail(strict=True)`` with the reason;
none is left: both ``model.frf`` and ``stsi_hil.calibration.loops`` read a declared
computation delay as itself (0 and any part of a period; issue 12, item 1).

Run as a script to print the agreement table (dB, degrees) over the specimens, tables and
computation delays::

    python tests/test_referee.py
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.referee import (  # noqa: E402
    DETECTABLE,
    LIBRARY_NAME,
    Loop,
    band_limited_random,
    continuous_frf,
    generate,
    make_case,
    read_specimen,
    read_table,
    sampled_frf,
    simulate,
    state_space,
    validation_matrix,
    write_case,
)
from benchmarks.referee.cases import CLASS_COUNTS, LOOP_RATES, stable  # noqa: E402
from benchmarks.referee.units import parse_unit  # noqa: E402
from stsi_hil import model  # noqa: E402
from stsi_hil.calibration import loops  # noqa: E402
from stsi_hil.datafiles import read_data  # noqa: E402
from stsi_physics.profiles import load_system  # noqa: E402

#: bare / rigid / SDOF / 2-DOF on both tables (the EERC SDOF with its foundation, case 3)
CONFIGS = [
    ("eerc", None),
    ("eerc", "eerc-rigid-70kip"),
    ("eerc-foundation", "eerc-sdof"),
    ("eerc", "nbut-2dof"),
    ("nbut", None),
    ("nbut", "nbut-rigid-20t"),
    ("nbut", "nbut-sdof"),
    ("nbut", "nbut-2dof"),
]
CONFIG_IDS = [f"{t}+{s or 'bare'}" for t, s in CONFIGS]
F = np.geomspace(0.1, 60.0, 400)
FS = 1000.0
T = 1.0 / FS
PRINTED = {
    "eerc": dict(Mt=0.2588, Ct=6.126, Td=0.015, Kv=1894.6, Ka=1.191, Cl=23, A=25.4, CFGp=1.67),
    "nbut": dict(Mt=0.0885, Ct=6, Td=0.001, Kv=1361.4, Ka=1, Cl=7, A=10, CFGp=1.67),
}


def _diff(a, b):
    """Largest |Δ| in dB and degrees between two complex responses."""
    e = np.asarray(a) / np.asarray(b)
    return float(np.max(np.abs(20 * np.log10(np.abs(e))))), float(
        np.max(np.abs(np.angle(e, deg=True)))
    )


def _referee(table, specimen, **truth):
    c = make_case(table=table, specimen=specimen, truth_overrides=truth or None)
    return c.plant(), c.loop()


def _project(table, specimen, **kw):
    return load_system(table, specimen).with_(**kw)


# ------------------------------------------------------------------- units and profiles


def test_unit_table_exact_definitions():
    inch, lbf = 0.0254, 0.45359237 * 9.80665
    cases = {
        "kip*s^2/in": 1000 * lbf / inch,  # 175 127 kg (notes §1)
        "kip*s/in": 1000 * lbf / inch,
        "in^3/s/%": inch**3 / 0.01,
        "in^3/ksi": inch**3 / (1e3 * lbf / inch**2),
        "in^3/(ksi*s)": inch**3 / (1e3 * lbf / inch**2),
        "gpm": 231 * inch**3 / 60,
        "L/min": 1e-3 / 60,
        "%/V": 0.01,
        "V/in": 1 / inch,
        "kip/in": 1000 * lbf / inch,
        "N*s/m": 1.0,
        "MPa": 1e6,
    }
    for text, si in cases.items():
        assert parse_unit(text).scale == pytest.approx(si, rel=1e-14), text
    assert parse_unit("kip*s^2/in").dim == (0, 1, 0, 0)
    assert parse_unit("in^3/(ksi*s)").dim == (4, -1, 1, 0)
    assert parse_unit("V/in").dim == (-1, 0, 0, 1)
    assert parse_unit("kip*s^2/in").scale == pytest.approx(175126.8, rel=1e-6)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
def test_referee_reads_profiles_as_the_project_does(table, specimen):
    # two independent unit tables and TOML readers must give the same SI values
    t, s, q = read_table(table), read_specimen(specimen), load_system(table, specimen)
    for k in ("Mt", "Ct", "A", "Ka", "Cl", "Kv", "Td", "valve_gain", "CF", "Gp"):
        assert t[k] == pytest.approx(getattr(q, k), rel=1e-12), k
    assert t["limits"]["rated_flow"] == pytest.approx(q.limits["rated_flow"], rel=1e-12)
    assert t["limits"]["stroke"] == pytest.approx(q.limits["stroke"], rel=1e-12)
    if s["kind"] == "rigid":
        assert s["mass"] == pytest.approx(q.added_mass, rel=1e-12)
    elif s["kind"] == "mdof":
        for a, b in ((s["M"], q.Ms), (s["C"], q.Cs), (s["K"], q.Ks)):
            np.testing.assert_allclose(a, b, rtol=1e-12)


# ------------------------------------------------------------------- closed forms


def _eq_3_12(f, Mt, Ct, Td, Kv, Ka, Cl, A, CFGp):
    """The printed Eq. 3.12, in kip–inch–second as printed."""
    s = 2j * np.pi * f
    k = 0.1 * A * CFGp * Kv
    return k / (k + s * (Cl + Ka * s) * (Ct + Mt * s) * (1 + Td * s) + A**2 * s * (1 + s * Td))


def _eq_3_12_sampled(f, fs, delay, Mt, Ct, Td, Kv, Ka, Cl, A, CFGp):
    """Eq. 3.12's loop closed by a sampled P controller: zero-order hold, output ``delay``
    (s) after each sample, the response at the sample instants.

    The open loop L(s) = k / (s·Q(s)) is expanded in partial fractions Σ rᵢ/(s − pᵢ) (one
    pole at 0). For a held unit pulse applied over [δ, δ + T), δ = (m + α)·T, the mode
    r/(s − p) answers at t_k = k·T with (derived here from the convolution integral)

        h_{m+1} = (r/p)·(e^{p(1−α)T} − 1)                       (α > 0; the part-period)
        h_{m+1+j} = (r/p)·(e^{pT} − 1)·e^{p(j−α)T},  j ≥ 1 (j ≥ 0 when α = 0)

    (r·T-limits for p = 0), whose z-transform gives L(z); x/r = L(z)/(1 + L(z)).
    """
    k = 0.1 * A * CFGp * Kv
    P = np.polynomial.polynomial
    Q = P.polyadd(
        P.polymul(P.polymul([Cl, Ka], [Ct, Mt]), [1, Td]), P.polymul([A**2], [1, Td])
    )  # lowest power first
    den = P.polymul([0, 1], Q)  # s·Q(s)
    poles = P.polyroots(den)
    dden = P.polyder(den)
    Ts = 1.0 / fs
    x = delay / Ts
    m = math.floor(x + 1e-12)
    al = x - m if x - m > 1e-12 else 0.0
    zi = np.exp(-2j * np.pi * f * Ts)  # z^-1
    L = np.zeros_like(zi)
    for p in poles:
        r = k / P.polyval(p, dden)
        if abs(p) < 1e-9 * np.max(np.abs(poles)):
            first = r * (1 - al) * Ts if al > 0 else 0.0
            geo = r * Ts * (zi if al > 0 else 1.0) / (1 - zi)
        else:
            e = np.exp(p * Ts)
            first = (r / p) * (np.exp(p * (1 - al) * Ts) - 1) if al > 0 else 0.0
            start = 1 if al > 0 else 0
            geo = (r / p) * (e - 1) * np.exp(-p * al * Ts) * e**start * zi**start / (1 - e * zi)
        L = L + zi ** (m + 1) * (first + geo)
    return L / (1 + L)


@pytest.mark.parametrize("table", ["eerc", "nbut"])
def test_bare_table_is_printed_eq_3_12(table):
    p, loop = _referee(table, None)
    H = continuous_frf(state_space(p), loop.gain, F)["table_displacement"]
    np.testing.assert_allclose(H, _eq_3_12(F, **PRINTED[table]), rtol=1e-11)


@pytest.mark.parametrize("table", ["eerc", "nbut"])
@pytest.mark.parametrize("fs", [500.0, 4000.0])
@pytest.mark.parametrize("fraction", [0.0, 0.5, 1.0, 1.75])
def test_digital_bare_table_is_sampled_eq_3_12(table, fs, fraction):
    # a delay beyond one period is computation delay T plus transport delay
    p, l0 = _referee(table, None)
    d = fraction / fs
    cd = min(d, 1 / fs)
    loop = Loop(l0.Gp, l0.CF, fs, cd)
    f = np.geomspace(0.1, min(60.0, 0.45 * fs), 300)
    H = sampled_frf(state_space(p.with_(delay=d - cd)), loop, f)["table_displacement"]
    H_cf = _eq_3_12_sampled(f, fs, d, **PRINTED[table])
    np.testing.assert_allclose(H, H_cf, rtol=1e-8)


# ------------------------------------------------------------------- against the project

OUTPUTS = ("table_displacement", "spool", "load_pressure", "table_acceleration", "valve_command")


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
def test_continuous_loop_agrees_with_project_model(table, specimen):
    p, loop = _referee(table, specimen)
    outs = OUTPUTS + (("specimen_relative",) if p.n_specimen else ())
    H = continuous_frf(state_space(p), loop.gain, F, outs)
    q = _project(table, specimen)
    for o in outs:
        np.testing.assert_allclose(H[o], model.frf(q, F, o).response, rtol=1e-9, err_msg=o)


@pytest.mark.parametrize("loop_rate", [0.0, FS], ids=["continuous", "1 kHz"])
@pytest.mark.parametrize("table", ["eerc", "nbut"])
def test_spool_output_agrees_with_project_model(table, loop_rate):
    p, l0 = _referee(table, None)
    q = _project(table, None, loop_rate=loop_rate, computation_delay=T if loop_rate else 0.0)
    if loop_rate:
        H = sampled_frf(state_space(p), Loop(l0.Gp, l0.CF, FS, T), F, ("spool",))["spool"]
    else:
        H = continuous_frf(state_space(p), l0.gain, F, ("spool",))["spool"]
    np.testing.assert_allclose(H, model.frf(q, F, "spool").response, rtol=1e-6)


def _digital_pair(table, specimen, cd, extra=0.0):
    p, l0 = _referee(table, specimen)
    loop = Loop(l0.Gp, l0.CF, FS, cd)
    outs = OUTPUTS + (("specimen_relative",) if p.n_specimen else ())
    H = sampled_frf(state_space(p.with_(delay=extra)), loop, F, outs)
    q = _project(table, specimen, loop_rate=FS, computation_delay=cd, delay=extra)
    return H, q, outs


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
@pytest.mark.parametrize("extra", [0.0, T], ids=["cd=T", "cd=T+delay T"])
def test_digital_loop_agrees_with_project_model(table, specimen, extra):
    H, q, outs = _digital_pair(table, specimen, T, extra)
    for o in outs:
        np.testing.assert_allclose(H[o], model.frf(q, F, o).response, rtol=1e-9, err_msg=o)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
@pytest.mark.parametrize("cd", [0.0, T / 4, T / 2], ids=["cd=0", "cd=T/4", "cd=T/2"])
@pytest.mark.parametrize("extra", [0.0, 0.3 * T], ids=["", "delay 0.3T"])
def test_digital_loop_zero_and_part_period_delay_agree_with_project_model(
    table, specimen, cd, extra
):
    H, q, outs = _digital_pair(table, specimen, cd, extra)
    for o in outs:
        np.testing.assert_allclose(H[o], model.frf(q, F, o).response, rtol=1e-9, err_msg=o)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
@pytest.mark.parametrize("cd", [T / 2, T / 4, T], ids=["cd=T/2", "cd=T/4", "cd=T"])
def test_digital_loop_agrees_with_project_calibration_loops(table, specimen, cd):
    H, q, _ = _digital_pair(table, specimen, cd)
    fit_outs = [o for o in OUTPUTS]
    L = loops.closed_loop_outputs(loops.loop_batch([q]), F, fit_outs)
    for o in fit_outs:
        np.testing.assert_allclose(H[o], L[o][0], rtol=1e-8, err_msg=o)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
def test_digital_loop_zero_delay_agrees_with_project_calibration_loops(table, specimen):
    H, q, _ = _digital_pair(table, specimen, 0.0)
    L = loops.closed_loop(loops.loop_batch([q]), F)[0]
    np.testing.assert_allclose(H["table_displacement"], L, rtol=1e-8)


_EFFECTS = {
    # name: (referee plant changes, project SystemParameters changes, loop_batch options)
    "table_stiffness": (dict(Kt=2e7), dict(Kt=2e7), {}),
    "second_order_valve": (
        dict(valve_fn=40.0, valve_zeta=0.6, Td=0.0),
        dict(valve_fn=40.0, valve_zeta=0.6),
        {},
    ),
    "foundation": (
        dict(Mf=4e4, Kf=4e4 * (2 * np.pi * 12) ** 2, Cf=3e5),
        dict(Mf=4e4, Kf=4e4 * (2 * np.pi * 12) ** 2, Cf=3e5),
        {},
    ),
    "sensor_filter": (dict(sensor_filter_hz=30.0), {}, dict(sensor_filter_hz=[30.0])),
    "pilot_and_main_stage": (
        dict(valve_fn=25.0, valve_zeta=0.5),
        dict(valve_fn=25.0, valve_zeta=0.5),
        dict(pilot_lag_s=[1e-3]),
    ),
    "transport_delay": (dict(delay=0.7e-3), dict(delay=0.7e-3), {}),
}


@pytest.mark.parametrize("effect", list(_EFFECTS))
@pytest.mark.parametrize("rate, cd", [(0.0, 0.0), (1000.0, 1e-3), (2000.0, 0.2e-3)])
def test_effects_agree_with_project_calibration_loops(effect, rate, cd):
    pr, qr, kw = _EFFECTS[effect]
    p, l0 = _referee("nbut", "nbut-sdof")
    p = p.with_(**pr)
    q = _project("nbut", "nbut-sdof", **qr, loop_rate=rate, computation_delay=cd)
    outs = ("measured_displacement", "spool", "load_pressure")
    if rate:
        H = sampled_frf(state_space(p), Loop(l0.Gp, l0.CF, rate, cd), F, outs)
    else:
        H = continuous_frf(state_space(p), l0.gain, F, outs)
    L = loops.closed_loop_outputs(
        loops.loop_batch([q], **kw), F, ["table_displacement", "spool", "load_pressure"]
    )
    np.testing.assert_allclose(H["measured_displacement"], L["table_displacement"][0], rtol=1e-8)
    np.testing.assert_allclose(H["spool"], L["spool"][0], rtol=1e-8)
    if effect != "sensor_filter":  # the project filters every measured channel; the referee's
        # filter sits on the displacement transducer only (a convention, both documented)
        np.testing.assert_allclose(H["load_pressure"], L["load_pressure"][0], rtol=1e-8)


# ------------------------------------------------------------------- time domain


def _welch_h1(table, specimen, cd, seconds=240.0, seed=7):
    p, l0 = _referee(table, specimen)
    loop = Loop(l0.Gp, l0.CF, FS, cd)
    r = band_limited_random(seconds, FS, 0.1, 60.0, 3e-3, np.random.default_rng(seed))
    x = simulate(p, loop, r)["table_displacement"]
    nper = int(16 * FS)
    f, Pxy = scipy.signal.csd(r, x, fs=FS, nperseg=nper, window="hann")
    _, Pxx = scipy.signal.welch(r, fs=FS, nperseg=nper, window="hann")
    _, coh = scipy.signal.coherence(r, x, fs=FS, nperseg=nper)
    sel = (f >= 0.3) & (f <= 40.0)
    return p, loop, f[sel], Pxy[sel] / Pxx[sel], coh[sel]


def _stats(H1, H):
    e = H1 / H
    db, dg = np.abs(20 * np.log10(np.abs(e))), np.abs(np.angle(e, deg=True))
    return np.median(db), np.percentile(db, 95), np.median(dg), np.percentile(dg, 95)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
@pytest.mark.parametrize("cd", [0.0, T / 2, T], ids=["cd=0", "cd=T/2", "cd=T"])
def test_time_domain_welch_h1_agrees_with_state_space(table, specimen, cd):
    # noise-free random excitation, Hann 16 s segments: only Welch leakage bias remains
    p, loop, f, H1, coh = _welch_h1(table, specimen, cd)
    H = sampled_frf(state_space(p), loop, f)["table_displacement"]
    med_db, p95_db, med_deg, p95_deg = _stats(H1, H)
    assert med_db < 0.01 and p95_db < 0.05, (med_db, p95_db)
    assert med_deg < 0.05 and p95_deg < 0.3, (med_deg, p95_deg)
    # a timing error of the hold or the delay is a phase slope: fitted on the coherent
    # lines it must stay below 1 % of a period (Welch leakage bias is not a slope)
    good = coh > 0.99
    ph = np.angle(H1[good] / H[good])
    slope = np.polyfit(2 * np.pi * f[good], ph, 1)[0]  # −(timing error) in s
    assert abs(slope) < 0.01 * T, slope


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
def test_time_domain_welch_h1_agrees_with_project_model(table, specimen):
    p, loop, f, H1, _ = _welch_h1(table, specimen, T)
    Hp = model.frf(_project(table, specimen, loop_rate=FS, computation_delay=T), f).response
    med_db, p95_db, med_deg, p95_deg = _stats(H1, Hp)
    assert med_db < 0.01 and p95_db < 0.05 and med_deg < 0.05 and p95_deg < 0.3


def _multisine(P=2000, periods=30, seed=3):
    k = np.arange(1, 121)  # 0.5 … 60 Hz every 0.5 Hz at 1 kHz, 2 s period
    n = np.arange(P)
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, k.size)
    x = np.cos(2 * np.pi * np.outer(n, k) / P + ph).sum(axis=1)
    return k, np.tile(x * 3e-3 / x.std(), periods)


@pytest.mark.parametrize("table, specimen", CONFIGS, ids=CONFIG_IDS)
@pytest.mark.parametrize("cd", [0.0, T / 2, T], ids=["cd=0", "cd=T/2", "cd=T"])
def test_time_domain_periodic_response_is_exact(table, specimen, cd):
    # whole periods, no window: the simulated response equals the sampled-data FRF
    P = 2000
    k, r = _multisine(P)
    p, l0 = _referee(table, specimen)
    loop = Loop(l0.Gp, l0.CF, FS, cd)
    out = simulate(p, loop, r)
    f = k * FS / P
    R = np.fft.rfft(r[-P:])[k]
    H = sampled_frf(state_space(p), loop, f, ("table_displacement", "load_pressure", "spool"))
    for o in ("table_displacement", "load_pressure", "spool"):
        Y = np.fft.rfft(out[o][-P:])[k]
        np.testing.assert_allclose(Y / R, H[o], rtol=1e-6, err_msg=o)
    if cd == T:  # and the project's model, independently
        Hp = model.frf(_project(table, specimen, loop_rate=FS, computation_delay=T), f).response
        np.testing.assert_allclose(
            np.fft.rfft(out["table_displacement"][-P:])[k] / R, Hp, rtol=1e-6
        )


def test_nonlinear_integrator_matches_solve_ivp():
    """Orifice law, spool end stops and Coulomb friction: the referee's exponential
    integrator against scipy's Radau on the equations written out here, SDOF specimen."""
    c = make_case(table="nbut", specimen="nbut-sdof")
    Fc = 0.03 * c.plant().moving_mass * 9.80665
    p = c.plant().with_(supply_pressure=8e6, spool_limit=0.04, coulomb_force=Fc)
    loop = Loop(c.loop().Gp, c.loop().CF, FS, 0.4e-3)
    r = band_limited_random(0.4, FS, 0.5, 30.0, 6e-3, np.random.default_rng(5), ramp=0.05)
    xmax = p.spool_limit * p.rated_flow / p.Kv
    vmax = xmax / p.valve_gain
    Ms, Ks, Cs, vs, eps = p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0], p.friction_velocity, 0.01

    def rhs(t, z, u):
        xt, xs, vt, vsp, P, xv = z
        xc = min(max(xv, -xmax), xmax)
        d = 1 - (1.0 if xc >= 0 else -1.0) * P / p.supply_pressure
        Q = p.Kv * xc * d / (d * d + eps * eps) ** 0.25
        ff = Fc * vt / math.sqrt(vt * vt + vs * vs)
        at = (p.A * P - p.Ct * vt + Ks * (xs - xt) + Cs * (vsp - vt) - ff) / p.Mt
        asp = (-Ks * (xs - xt) - Cs * (vsp - vt)) / Ms
        return [vt, vsp, at, asp, (Q - p.A * vt - p.Cl * P) / p.Ka, (p.valve_gain * u - xv) / p.Td]

    z, v, X = np.zeros(6), [], []
    for k in range(r.size):
        X.append(z.copy())
        v.append(loop.gain * (r[k] - z[0]))
        u_old = np.clip(v[k - 1] if k else 0.0, -vmax, vmax)
        u_new = np.clip(v[k], -vmax, vmax)
        for (a, b), u in (((0.0, 0.4e-3), u_old), ((0.4e-3, T), u_new)):
            z = solve_ivp(rhs, (a, b), z, args=(u,), method="Radau", rtol=1e-10, atol=1e-14).y[
                :, -1
            ]
    X = np.array(X)
    errs = []
    for sub in (1 / 10000, 1 / 20000):
        out = simulate(p, loop, r, substep=sub)
        ix = [out["state_names"].index(n) for n in ("x_t", "y_1", "v_t", "v_1", "P_L", "x_v")]
        Z = out["states"][:, ix]
        errs.append(np.max(np.abs(Z - X).max(0) / np.abs(X).max(0)))
    assert np.mean(np.abs(X[:, 5]) >= 0.999 * xmax) > 0.1  # the end stops are reached
    assert errs[1] < 2e-5, errs
    assert 3.0 < errs[0] / errs[1] < 5.0, errs  # second order: halving the step → ÷4


# ------------------------------------------------------------------- generation and files


def test_noise_and_quantization_match_the_declared_snr():
    c = make_case(table="eerc", duration=60.0, snr_db=30.0, seed=4)
    run = generate(c)["runs"][0]
    n = run["table_displacement"] - run["table_displacement_true"]
    q = 2 * c.noise["stroke"] / 2**16
    assert np.allclose(run["table_displacement"] / q, np.round(run["table_displacement"] / q))
    snr = 20 * np.log10(np.std(run["reference"]) / np.std(n))
    assert snr == pytest.approx(30.0, abs=0.1)


@pytest.mark.parametrize("specimen", [None, "eerc-rigid-70kip", "eerc-sdof", "nbut-2dof"])
def test_written_case_reads_back_through_the_project(tmp_path, specimen):
    c = make_case(
        table="eerc-foundation" if specimen == "eerc-sdof" else "eerc",
        specimen=specimen,
        duration=30.0,
        loop_rate=2048.0,
        computation_delay=0.0,
        declared_errors={"Ka": 0.3, "Ct": -0.2},
        seed=2,
    )
    res = generate(c)
    info = write_case(c, tmp_path, result=res)
    (th,) = read_data(info["csv"][0])
    run = res["runs"][0]
    for ch in (
        "reference",
        "table_displacement",
        "table_acceleration",
        "spool",
        "load_pressure",
        "valve_command",
    ):
        np.testing.assert_allclose(th.channels[ch], run[ch], rtol=1e-9, atol=1e-15, err_msg=ch)
    assert th.fs == pytest.approx(2048.0)
    q = th.config.system()
    assert q.loop_rate == 2048.0 and q.computation_delay == 0.0
    d = c.declared["table"]
    for k in ("Mt", "Ct", "A", "Ka", "Cl", "Kv", "Td", "valve_gain", "CF", "Gp"):
        assert getattr(q, k) == pytest.approx(d[k], rel=1e-10), k
    assert q.Ka == pytest.approx(1.3 * c.plant().Ka, rel=1e-10)
    truth = json.loads(info["case_json"].read_text())
    assert truth["truth"]["controller"]["computation_delay"] == 0.0
    assert "truth" not in info["csv"][0].read_text()[:2000]  # the analyst's file holds none


def test_calibrate_cli_names_a_plain_delay_on_a_referee_file(tmp_path, cli):
    c = make_case(
        table="nbut", duration=40.0, effect="transport_delay", effect_params={"tau": 4e-3}, seed=9
    )
    info = write_case(c, tmp_path)
    proc = cli("calibrate", info["csv"][0].name, "--json", cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["effect"] == "transport_delay"
    tau = out["effect_parameters"]["tau"]["value"]
    assert tau == pytest.approx(4e-3, rel=0.05)


def test_validation_matrix_is_reproducible_and_within_its_declared_ranges():
    counts = {k: 1 for k in CLASS_COUNTS}
    a = validation_matrix(seed=11, counts=counts)
    b = validation_matrix(seed=11, counts=counts)
    assert [x.to_dict() for x in a] == [x.to_dict() for x in b]
    assert validation_matrix(seed=12, counts={"null": 1})[0].to_dict() != a[0].to_dict()
    assert sum(CLASS_COUNTS.values()) >= 300 and CLASS_COUNTS["null"] == 60
    assert {x.klass for x in a} == set(CLASS_COUNTS)
    for x in a:
        T_ = 1 / x.loop_truth["loop_rate"]
        assert x.loop_truth["loop_rate"] in LOOP_RATES
        assert 0 <= x.loop_truth["computation_delay"] <= T_
        assert 20 <= x.noise["snr_db"] <= 60 and 30 <= x.excitation["duration"] <= 240
        assert x.expected == LIBRARY_NAME[x.klass]
        assert stable(x.plant(), x.loop())
        for k, e in x.declared["errors"].items():
            truth = x.loop_truth[k] if k in ("Gp", "CF") else getattr(x.base_plant(), k)
            assert 0 < abs(e) <= 0.5
            assert x.declared["table"][k] / truth == pytest.approx(1 + e, rel=1e-12), k
        if x.klass in DETECTABLE and "value" in x.magnitude:
            _, lo, hi = DETECTABLE[x.klass]
            assert lo * 0.999 <= x.magnitude["value"] <= hi * 1.001, (x.klass, x.magnitude)
        if x.klass == "zero_computation_delay":
            assert x.loop_truth["computation_delay"] == 0 and x.declared["computation_delay"] == 0
        if x.klass == "leakage":
            assert "Cl" not in x.declared["free"]


# ------------------------------------------------------------------- the agreement table


def agreement_table() -> list[tuple]:
    """Rows (config, loop, referee SS vs project, Welch H1 vs referee SS, Welch H1 vs
    project, referee SS vs printed Eq. 3.12): each (max |ΔdB|, max |Δdeg|) or None."""
    rows = []
    for (table, specimen), cid in zip(CONFIGS, CONFIG_IDS):
        p, l0 = _referee(table, specimen)
        ss = state_space(p)
        Hc = continuous_frf(ss, l0.gain, F)["table_displacement"]
        eq = _eq_3_12(F, **PRINTED[table]) if specimen is None else None
        rows.append(
            (
                cid,
                "continuous",
                _diff(Hc, model.frf(_project(table, specimen), F).response),
                None,
                None,
                _diff(Hc, eq) if eq is not None else None,
            )
        )
        for name, cd in (("cd=0", 0.0), ("cd=T/2", T / 2), ("cd=T", T)):
            loop = Loop(l0.Gp, l0.CF, FS, cd)
            Hd = sampled_frf(ss, loop, F)["table_displacement"]
            q = _project(table, specimen, loop_rate=FS, computation_delay=cd)
            try:
                proj = _diff(Hd, model.frf(q, F).response)
                src = "model.frf"
            except Exception:  # model.frf refuses a delay that is not whole periods
                proj = _diff(Hd, loops.closed_loop(loops.loop_batch([q]), F)[0])
                src = "calibration.loops"
            _, _, f, H1, _ = _welch_h1(table, specimen, cd)
            Hs = sampled_frf(ss, loop, f)["table_displacement"]
            try:
                Hp = model.frf(q, f).response
            except Exception:
                Hp = loops.closed_loop(loops.loop_batch([q]), f)[0]
            eqd = (
                _diff(Hd, _eq_3_12_sampled(F, FS, cd, **PRINTED[table]))
                if specimen is None
                else None
            )
            rows.append((cid, f"1 kHz {name} ({src})", proj, _stats(H1, Hs), _stats(H1, Hp), eqd))
    return rows


if __name__ == "__main__":
    print("max |Δ| dB / deg; Welch columns: median/p95 dB, median/p95 deg (0.3–40 Hz)")
    hdr = ("config", "loop", "referee vs project", "H1 vs referee", "H1 vs project", "vs Eq 3.12")
    print(" | ".join(hdr))
    fmt2 = lambda t: "—" if t is None else f"{t[0]:.1e} dB, {t[1]:.1e}°"  # noqa: E731
    fmt4 = lambda t: "—" if t is None else f"{t[0]:.3f}/{t[1]:.3f} dB, {t[2]:.2f}/{t[3]:.2f}°"  # noqa: E731
    for cid, lp, proj, h1s, h1p, eq in agreement_table():
        print(" | ".join((cid, lp, fmt2(proj), fmt4(h1s), fmt4(h1p), fmt2(eq))))
