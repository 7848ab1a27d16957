"""The time-domain plant against independent results: the analytical model's FRF, closed
forms for steady velocity, exact time shifts for the transport delay, and physics for
the nonlinear effects."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest

from sim_backend.plant import (
    DEFAULT_SUPPLY_PRESSURE,
    Measurement,
    Plant,
    PlantEffects,
    fixed_base_response,
    simulate_closed_loop,
)
from stsi_hil import model
from stsi_hil.errors import ModelError
from stsi_hil.signals import multisine
from stsi_physics.profiles import load_system

CASES = [
    ("eerc", None, {}),
    ("eerc-foundation", "eerc-sdof", {}),
    ("eerc", "eerc-rigid-70kip", {}),
    ("nbut", None, {}),
    ("nbut", "nbut-sdof", {}),
    ("nbut", "nbut-2dof", {}),
    # the options the model also has: second-order valve, reaction mass, table-to-ground
    # spring and a transport delay of one period
    (
        "nbut",
        "nbut-sdof",
        dict(
            valve_fn=60.0,
            valve_zeta=0.6,
            Mf=40e3,
            Kf=40e3 * (2 * np.pi * 30) ** 2,
            Cf=2 * 0.2 * 40e3 * 2 * np.pi * 30,
            Kt=2e6,
            delay=1e-3,
        ),
    ),
]


@pytest.mark.parametrize(
    "table,specimen,extra",
    CASES,
    ids=lambda c: str(c) if not isinstance(c, dict) else "opts" if c else "",
)
def test_small_amplitude_frf_equals_model(table, specimen, extra):
    """Issue requirement: every nonlinear effect off, the FRF estimated from simulated time
    histories equals the model's digital-loop FRF within 0.2 dB and 2° from 0.5 to 40 Hz.
    A random-phase multisine with whole periods gives a leakage-free estimate; we hold it
    to 0.01 dB / 0.1°, which a timing error of one internal step (1.4° at 40 Hz) breaks."""
    p = load_system(table, specimen).with_(loop_rate=1000.0, **extra)
    ms = multisine(0.5, 40.0, 2.0, 1e-3, fs=1000.0, periods=12, seed=4)
    res = simulate_closed_loop(p, ms.signal)
    R = ms.line_spectrum(res["reference"], skip_periods=8)
    outputs = ["table_displacement", "table_acceleration", "load_pressure"]
    if p.n_dof:
        outputs.append("specimen_relative")
    for out in outputs:
        H = ms.line_spectrum(res[out], skip_periods=8) / R
        Hm = model.frf(p, ms.frequencies, out).response
        ratio = H / Hm
        db = 20 * np.log10(np.abs(ratio))
        deg = np.degrees(np.angle(ratio))
        assert np.max(np.abs(db)) < 0.2 and np.max(np.abs(deg)) < 2.0, out
        assert np.max(np.abs(db)) < 0.01, (out, np.max(np.abs(db)))
        assert np.max(np.abs(deg)) < 0.1, (out, np.max(np.abs(deg)))


@pytest.mark.parametrize("cd", [0.0, 0.5e-3, 2e-3], ids=["cd=0", "cd=T/2", "cd=2T"])
def test_computation_delay_means_itself_in_plant_and_model(cd):
    """A declared computation delay is that delay in both the plant and the model: 0 is
    the sample instant, T/2 half a period (a part of a period), not one period."""
    p = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0, computation_delay=cd)
    assert p.effective_computation_delay == cd
    ms = multisine(0.5, 40.0, 2.0, 1e-3, fs=1000.0, periods=12, seed=4)
    res = simulate_closed_loop(p, ms.signal)
    R = ms.line_spectrum(res["reference"], skip_periods=8)
    H = ms.line_spectrum(res["table_displacement"], skip_periods=8) / R
    ratio = H / model.frf(p, ms.frequencies).response
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.01
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 0.1
    # and it is not the undeclared default (one period): 0.5 ms is 7° at 40 Hz
    one = model.frf(p.with_(computation_delay=float("nan")), ms.frequencies).response
    assert np.max(np.abs(np.degrees(np.angle(H / one)))) > 1.0


def test_sensor_filter_is_scipys_butterworth():
    """The closed-form second-order Butterworth equals scipy.signal.butter's design over
    seeded random cut-offs and rates (scipy is the referee, not used by the plant)."""
    import scipy.signal

    from sim_backend.plant import butterworth2

    rng = np.random.default_rng(12)
    worst = 0.0
    for _ in range(500):
        fs = float(rng.choice([1e3, 1e4, 2e4, 5e4]))
        fc = float(rng.uniform(1e-4, 0.449)) * fs
        b, a = butterworth2(fc, fs)
        B, A = scipy.signal.butter(2, fc, fs=fs)
        worst = max(worst, np.max(np.abs(b / B - 1)), np.max(np.abs(a[1:] / A[1:] - 1)))
        assert a[0] == 1.0
    assert worst < 1e-11, worst


def _bare_eerc(**changes):
    return load_system("eerc").with_(**changes)


def test_constant_command_gives_flow_velocity():
    """Steady state of a constant opening u: Q = rated_flow·u = A·v + Cl·P_L with the
    actuator force A·P_L = Ct·v, so v = Q/(A + Cl·Ct/A)."""
    p = _bare_eerc()
    u = 0.05
    res = Plant(p).run(np.full(4000, u))
    v_expected = p.rated_flow * u / (p.A + p.Cl * p.Ct / p.A)
    assert res["table_velocity"][-1] == pytest.approx(v_expected, rel=1e-9)
    assert res["load_pressure"][-1] == pytest.approx(p.Ct * v_expected / p.A, rel=1e-9)
    assert res["table_acceleration"][-1] == pytest.approx(0.0, abs=1e-9)
    # displacement grows at that velocity
    dx = res["table_displacement"][-1] - res["table_displacement"][-1001]
    assert dx == pytest.approx(v_expected * 1.0, rel=1e-6)


def test_flow_law_steady_velocity_closed_form():
    """With the square-root law the steady velocity solves a²v² + q²c·v − q² = 0,
    a = A + Cl·Ct/A, q = rated_flow·u, c = Ct/(A·P_s)."""
    p = _bare_eerc()
    u = 0.05
    res = Plant(p, effects=PlantEffects(flow_law=True)).run(np.full(4000, u))
    a = p.A + p.Cl * p.Ct / p.A
    q = p.rated_flow * u
    c = p.Ct / (p.A * DEFAULT_SUPPLY_PRESSURE)
    v = (-(q**2) * c + math.sqrt(q**4 * c**2 + 4 * a**2 * q**2)) / (2 * a**2)
    assert res["table_velocity"][-1] == pytest.approx(v, rel=1e-9)
    assert v < q / a  # the load pressure costs flow


def test_saturation_caps_velocity_at_rated_flow():
    """Beyond full opening the flow stays at Q_max = rated_flow·max_opening: the velocity
    is capped at Q_max/A (less the leakage the load pressure drives)."""
    p = _bare_eerc()
    u = 3.0
    qmax = p.rated_flow * p.limits["max_opening"]
    sat = Plant(p, effects=PlantEffects(spool_saturation=True)).run(np.full(3000, u))
    lin = Plant(p).run(np.full(3000, u))
    v_sat = qmax / (p.A + p.Cl * p.Ct / p.A)
    assert sat["table_velocity"][-1] == pytest.approx(v_sat, rel=1e-9)
    assert np.max(sat["table_velocity"]) <= qmax / p.A
    assert np.max(np.abs(sat["spool"])) <= p.limits["max_opening"] + 1e-12
    assert sat["saturated"].all()
    assert lin["table_velocity"][-1] == pytest.approx(u * v_sat, rel=1e-9)  # linear: no cap


def test_coulomb_friction_lowers_steady_velocity_by_closed_form():
    """Coulomb + viscous friction: A·P_L = (Ct + Cv)·v + Fc, so
    v = (Q − Cl·Fc/A)/(A + Cl·(Ct + Cv)/A): slower, as physics says."""
    p = _bare_eerc()
    u = 0.05
    Fc, Cv = 20e3, 2e5
    eff = PlantEffects(coulomb_force=Fc, viscous_friction=Cv, coulomb_velocity=1e-4)
    res = Plant(p, effects=eff).run(np.full(4000, u))
    q = p.rated_flow * u
    v = (q - p.Cl * Fc / p.A) / (p.A + p.Cl * (p.Ct + Cv) / p.A)
    assert res["table_velocity"][-1] == pytest.approx(v, rel=1e-7)
    assert v < q / (p.A + p.Cl * p.Ct / p.A)


def test_friction_increases_closed_loop_tracking_error():
    p = load_system("nbut", "nbut-sdof")
    t = np.arange(4000) / 1000.0
    ref = 2e-3 * np.sin(2 * np.pi * 1.0 * t) * np.minimum(t, 1.0)
    clean = simulate_closed_loop(p, ref)
    fric = simulate_closed_loop(p, ref, effects=PlantEffects(coulomb_force=0.05 * 22e3 * 9.81))
    e0 = np.sqrt(np.mean((clean["reference"] - clean["table_displacement"]) ** 2))
    e1 = np.sqrt(np.mean((fric["reference"] - fric["table_displacement"]) ** 2))
    assert e1 > 1.05 * e0
    # friction dissipates: the table moves less
    assert np.max(np.abs(fric["table_displacement"])) < np.max(np.abs(clean["table_displacement"]))


def test_transport_delay_shifts_the_open_loop_response_exactly():
    """A pure delay τ on the valve command of an LTI plant shifts its output by τ."""
    p = load_system("nbut", "nbut-sdof")
    rng = np.random.default_rng(1)
    u = np.repeat(rng.uniform(-0.02, 0.02, 300), 5)
    base = Plant(p).run(u)
    late = Plant(p.with_(delay=3e-3)).run(u)
    for k in ("table_displacement", "table_acceleration", "load_pressure", "specimen_relative"):
        np.testing.assert_allclose(
            late[k][3:], base[k][:-3], rtol=1e-12, atol=1e-15 * np.max(np.abs(base[k]))
        )
        assert np.all(late[k][:3] == 0)


def test_delay_costs_closed_loop_phase():
    """In the loop a delay adds phase lag at every frequency (5 Hz here)."""
    p = load_system("nbut").with_(loop_rate=1000.0)
    t = np.arange(6000) / 1000.0
    ref = 1e-3 * np.sin(2 * np.pi * 5.0 * t)
    lags = []
    for d in (0.0, 4e-3):
        r = simulate_closed_loop(p.with_(delay=d), ref)
        seg = slice(2000, 6000)  # 20 whole periods after the transient
        z = np.exp(-2j * np.pi * 5.0 * t[seg])
        lags.append(np.angle(np.sum(r["table_displacement"][seg] * z) / np.sum(ref[seg] * z)))
    assert lags[1] < lags[0] - np.radians(5)


def test_step_and_run_agree_and_reset_restarts():
    p = load_system("nbut", "nbut-2dof")
    eff = PlantEffects.typical(p)
    u = 0.3 * np.sin(2 * np.pi * 3 * np.arange(400) / 1000.0)
    a = Plant(p, effects=eff, seed=7)
    steps = [a.step(x) for x in u]
    assert isinstance(steps[0], Measurement)
    assert a.time == pytest.approx(0.4)
    b = Plant(p, effects=eff, seed=7)
    res = b.run(u)
    for i, name in enumerate(Measurement._fields):
        col = np.array([s[i] for s in steps])
        np.testing.assert_array_equal(col, res[name], err_msg=name)
    b.reset()
    assert b.time == 0.0 and not b.state.any()
    again = b.run(u)
    np.testing.assert_array_equal(again["table_displacement"], res["table_displacement"])


def _random_plant(rng):
    """A seeded random configuration of the plant over its declared options and effects."""
    table, specimen = [("nbut", "nbut-sdof"), ("nbut", "nbut-2dof"), ("eerc", None)][
        rng.integers(3)
    ]
    p = load_system(table, specimen) if specimen else load_system(table)
    ch = {}
    if rng.random() < 0.5:
        ch.update(valve_fn=float(rng.uniform(50, 150)), valve_zeta=0.7)
    if rng.random() < 0.5:
        ch.update(delay=float(rng.integers(1, 15)) * 1e-4)
    if rng.random() < 0.3:
        mf, w = 5e4, 2 * np.pi * 25.0
        ch.update(Mf=mf, Kf=mf * w * w, Cf=2 * 0.1 * mf * w)
    p = p.with_(**ch)
    on = [bool(rng.random() < 0.5) for _ in range(8)]
    eff = PlantEffects(
        spool_saturation=on[0],
        flow_law=on[1],
        supply_pressure=float(rng.uniform(5e6, 2e7)) if on[1] else None,
        flow_limit=float(rng.uniform(0.2, 0.9)) * p.rated_flow if on[2] else 0.0,
        coulomb_force=0.01 * (p.Mt + p.specimen_mass) * 9.81 if on[3] else 0.0,
        chamber_half_length=1.1 * float(p.limits.get("stroke", 0.1)) if on[4] else 0.0,
        displacement_noise=1e-6 if on[5] else 0.0,
        pressure_resolution=1e3 if on[5] else 0.0,
        sensor_filter_hz=300.0 if on[6] else 0.0,
        valve_pilot=on[7],
    )
    return p, eff


def test_step_and_run_agree_over_random_configurations():
    # step() takes the packed buffers and judges saturation in the compiled kernel; run()
    # takes the plant's arrays one by one and judges it with limited_flow() on numpy
    # arrays: the same numbers, bit for bit, and the types a Measurement promises
    rng = np.random.default_rng(15)
    limited = 0
    for _ in range(12):
        p, eff = _random_plant(rng)
        seed = int(rng.integers(1000))
        u = float(rng.uniform(0.1, 1.5)) * np.sin(2 * np.pi * 8.0 * np.arange(300) * 1e-3)
        a = Plant(p, effects=eff, seed=seed)
        a.run(u[:50])  # a used plant: reset must restart it in place
        a.step(0.5)
        a.measure()
        a.reset()
        steps = [a.step(x) for x in u]
        b = Plant(p, effects=eff, seed=seed)
        res = b.run(u)
        for i, name in enumerate(Measurement._fields):
            np.testing.assert_array_equal([s[i] for s in steps], res[name], err_msg=name)
        assert all(type(v) is float for s in steps for v in s[:6])
        assert all(type(s.saturated) is bool for s in steps)
        np.testing.assert_array_equal(a.state, b.state)
        assert a.time == b.time
        limited += int(res["pressure_limited"].any() or res["flow_limited"].any())
    assert limited >= 2  # the verdict's flow-law and flow-limit branches were exercised


def test_control_period_and_internal_steps():
    p = load_system("nbut")
    pl = Plant(p, control_period=2.5e-4, internal_rate=10_000.0)  # a 4 kHz loop
    assert pl.n_substeps == 3 and pl.internal_step == pytest.approx(2.5e-4 / 3)
    pl.step(0.01)
    pl.step(0.01)
    assert pl.time == pytest.approx(5e-4)


def test_sensor_noise_and_quantization():
    p = load_system("nbut")
    sigma, lsb = 5e-6, 2e-6
    eff = PlantEffects(displacement_noise=sigma, displacement_resolution=lsb, pressure_noise=1e4)
    res = Plant(p, effects=eff, seed=3).run(np.zeros(20000))
    x = res["table_displacement"]
    assert np.allclose(x / lsb, np.round(x / lsb), atol=1e-9)
    # quantizing adds lsb²/12 to the variance
    assert np.std(x) == pytest.approx(math.sqrt(sigma**2 + lsb**2 / 12), rel=0.03)
    assert np.std(res["load_pressure"]) == pytest.approx(1e4, rel=0.03)
    assert np.all(res["table_velocity"] == 0)  # the plant itself did not move


def test_sensor_filter_is_minus_3_db_and_minus_90_deg_at_cutoff():
    """The second-order Butterworth sensor filter at its cut-off: gain 1/√2, phase −90°."""
    p = load_system("nbut")
    fc = 20.0
    t = np.arange(3000) / 1000.0
    u = 0.01 * np.sin(2 * np.pi * fc * t)
    raw = Plant(p).run(u)["table_velocity"]
    filt = Plant(p, effects=PlantEffects(sensor_filter_hz=fc)).run(u)["table_velocity"]
    seg = slice(1000, 3000)
    z = np.exp(-2j * np.pi * fc * t[seg])
    H = np.sum(filt[seg] * z) / np.sum(raw[seg] * z)
    assert abs(H) == pytest.approx(1 / math.sqrt(2), rel=0.01)
    assert np.degrees(np.angle(H)) == pytest.approx(-90.0, abs=1.5)


def test_stiff_connection_tends_to_the_rigid_one():
    """A very stiff specimen-to-table connection behaves as the rigid payload; a soft one
    does not."""
    p = load_system("nbut", "nbut-sdof").with_(added_mass=2000.0)
    t = np.arange(3000) / 1000.0
    ref = 1e-3 * np.sin(2 * np.pi * 4 * t) * np.minimum(t, 1.0)
    rigid = simulate_closed_loop(p, ref)
    stiff = simulate_closed_loop(
        p, ref, effects=PlantEffects(connection_stiffness=1e11, connection_damping=1e6)
    )
    soft = simulate_closed_loop(
        p, ref, effects=PlantEffects(connection_stiffness=5e6, connection_damping=1e3)
    )
    scale = np.max(np.abs(rigid["specimen_relative"]))
    assert np.max(np.abs(stiff["specimen_relative"] - rigid["specimen_relative"])) < 1e-3 * scale
    assert np.max(np.abs(soft["specimen_relative"] - rigid["specimen_relative"])) > 0.05 * scale


def test_connection_needs_a_base_mass():
    with pytest.raises(ModelError, match="base mass"):
        Plant(load_system("nbut", "nbut-sdof"), effects=PlantEffects(connection_stiffness=1e8))


def test_too_long_internal_step_is_refused():
    p = load_system("nbut").with_(valve_fn=5000.0)
    with pytest.raises(ModelError, match="internal_rate"):
        Plant(p)
    Plant(p, internal_rate=50_000.0)  # fine at a shorter step


def test_chamber_stiffening_raises_oil_column_frequency_off_centre():
    """With chamber volumes V0 ± A·x the oil spring is A²/(Ka·(1 − (x/L)²)): away from the
    centre the free oil-column ringing (valve closed) is faster by 1/√(1 − (x/L)²)."""
    p = load_system("nbut")
    p = p.with_(Ct=0.02 * p.Ct)  # lightly damped, so the oil column rings
    L = 0.135
    eff = PlantEffects(chamber_half_length=L)
    lam0 = np.max(np.abs(np.linalg.eigvals(Plant(p).jacobian()).imag))
    lam1 = np.max(np.abs(np.linalg.eigvals(Plant(p, effects=eff).jacobian()).imag))
    assert lam1 == pytest.approx(lam0, rel=1e-6)  # the same at the centre
    # drive towards the end of the stroke, then close the valve and let it ring
    u = np.concatenate([np.full(150, 0.3), np.zeros(3000)])
    freq, pos = [], []
    for e in (PlantEffects(), eff):
        r = Plant(p, effects=e).run(u)
        a = r["table_acceleration"][300:2000]
        zc = np.flatnonzero(np.diff(np.sign(a)) != 0)
        freq.append((zc.size - 1) / 2 / ((zc[-1] - zc[0]) * 1e-3))
        pos.append(np.mean(r["table_displacement"][300:2000]))
    assert pos[1] / L > 0.3
    expected = 1 / math.sqrt(1 - (pos[1] / L) ** 2)
    assert freq[1] / freq[0] == pytest.approx(expected, rel=0.02)


def test_fixed_base_response_matches_sdof_closed_form():
    """Steady sine on rigid ground: |u/x_g| = r²/√((1 − r²)² + (2ζr)²)."""
    p = load_system("nbut", "nbut-sdof")
    m, k, c = p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0]
    fn = math.sqrt(k / m) / (2 * math.pi)
    zeta = c / (2 * math.sqrt(k * m))
    f = 0.8 * fn
    dt = 1e-3
    t = np.arange(40000) * dt
    xg = 1e-3 * np.sin(2 * np.pi * f * t)
    u = fixed_base_response(p, xg, dt)
    r = f / fn
    expected = r**2 / math.sqrt((1 - r**2) ** 2 + (2 * zeta * r) ** 2) * 1e-3
    assert np.max(np.abs(u[-5000:])) == pytest.approx(expected, rel=2e-3)


def test_effects_validate():
    with pytest.raises(ModelError, match="coulomb_force"):
        PlantEffects(coulomb_force=-1.0)
    with pytest.raises(ModelError, match="unknown plant effect"):
        PlantEffects().with_(colomb_force=1.0)
    assert not PlantEffects().any_on and PlantEffects.valve_nonlinear().any_on


@pytest.mark.parametrize("how", ["copy", "deepcopy", "pickle"])
def test_a_copied_plant_is_independent_and_steps_as_its_twin(how):
    """A copy (shallow, deep or through pickle) of a plant that has run continues as a
    twin plant given the same commands does, resets to a fresh plant, and leaves the
    original alone: the copy has buffers of its own, its views into them made again."""
    effects = PlantEffects(
        flow_law=True, flow_limit=1e-3, spool_saturation=True, displacement_noise=1e-5
    )

    def plant():
        return Plant(load_system("nbut", "nbut-sdof"), effects=effects, seed=3)

    u = 0.3 * np.sin(np.arange(150) * 0.05)
    original, twin = plant(), plant()
    for k in range(20):
        original.step(u[k])
        twin.step(u[k])
    dup = {
        "copy": copy.copy,
        "deepcopy": copy.deepcopy,
        "pickle": lambda p: pickle.loads(pickle.dumps(p)),
    }[how](original)
    expected = [twin.step(x) for x in u[20:]]
    assert [dup.step(x) for x in u[20:]] == expected
    assert np.any(dup.state != 0)
    dup.reset()
    fresh = plant()
    assert [dup.step(x) for x in u] == [fresh.step(x) for x in u]
    assert [original.step(x) for x in u[20:]] == expected  # the copy's reset left it alone
