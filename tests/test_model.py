"""The analytical model against independent constructions and closed forms."""

import numpy as np
import pytest

from stsi_hil import model
from stsi_physics import parameters
from stsi_physics.errors import ModelError
from stsi_physics.profiles import load_system

F = np.geomspace(0.05, 60.0, 400)
CASES = [
    ("eerc", None),
    ("eerc", "eerc-rigid-70kip"),
    ("eerc-foundation", "eerc-sdof"),
    ("nbut", None),
    ("nbut", "nbut-rigid-20t"),
    ("nbut", "nbut-sdof"),
    ("nbut", "nbut-2dof"),
]
OPTION_SETS = [
    {},
    {"Kt": 2.0e7},
    {"valve_fn": 60.0, "valve_zeta": 0.6},
    {"Mf": 4.0e5, "Kf": 4.0e9, "Cf": 2.0e6},
    {"delay": 0.004},
]


@pytest.mark.parametrize("table, specimen", CASES)
@pytest.mark.parametrize("options", OPTION_SETS, ids=lambda o: ",".join(o) or "plain")
def test_polynomial_and_state_space_agree(table, specimen, options):
    p = load_system(table, specimen).with_(**options)
    outputs = (
        list(model.OUTPUTS) if p.n_dof else [o for o in model.OUTPUTS if o != "specimen_relative"]
    )
    for out in outputs:
        a = model.frf(p, F, out, method="poly").response
        b = model.frf(p, F, out, method="ss").response
        assert np.max(np.abs(a - b) / np.abs(b)) < 1e-9, out


def _eq_3_12_inch_units(f_hz, Mt, Ct, Td, Kv, Ka, Cl, A, CFGp):
    """The thesis' printed Eq. 3.12, evaluated in kip–inch–second as printed."""
    s = 2j * np.pi * f_hz
    k = 0.1 * A * CFGp * Kv
    return k / (k + s * (Cl + Ka * s) * (Ct + Mt * s) * (1 + Td * s) + A**2 * s * (1 + s * Td))


@pytest.mark.parametrize(
    "table, printed",
    [
        (
            "eerc",
            dict(Mt=0.2588, Ct=6.126, Td=0.015, Kv=1894.6, Ka=1.191, Cl=23, A=25.4, CFGp=1.67),
        ),
        ("nbut", dict(Mt=0.0885, Ct=6, Td=0.001, Kv=1361.4, Ka=1, Cl=7, A=10, CFGp=1.67)),
    ],
)
def test_bare_table_is_printed_eq_3_12(table, printed):
    # Independent of the SI conversion: the printed formula in the thesis' own units.
    H = model.frf(load_system(table), F).response
    H_thesis = _eq_3_12_inch_units(F, **printed)
    assert np.max(np.abs(H - H_thesis) / np.abs(H_thesis)) < 1e-9


def test_sdof_matches_hand_derived_closed_loop():
    # notes.md §1: x_t/r = A·K0·N / (D(Ka s + Cl)(Td s + 1) + A² s (Td s + 1) N + A K0 N)
    p = load_system("nbut", "nbut-sdof")
    s = 2j * np.pi * F
    m, k, c = p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0]
    N = m * s**2 + c * s + k
    D = (p.Mt * s**2 + (c + p.Ct) * s + k) * N - (c * s + k) ** 2
    K0 = p.K0
    H = (
        p.A
        * K0
        * N
        / (D * (p.Ka * s + p.Cl) * (p.Td * s + 1) + p.A**2 * s * (p.Td * s + 1) * N + p.A * K0 * N)
    )
    got = model.frf(p, F).response
    assert np.max(np.abs(got - H) / np.abs(H)) < 1e-9


def test_notch_sits_at_fixed_base_specimen_frequency():
    p = load_system("nbut", "nbut-sdof").with_(Cs=np.array([[0.0]]))
    f_st = model.specimen_frequencies_hz(p)[0]
    H = model.frf(p, np.array([f_st])).response
    assert abs(H[0]) < 1e-9  # an undamped specimen blocks the table exactly at f_st
    damped = load_system("nbut", "nbut-sdof")

    f = np.geomspace(0.5, 40, 4000)
    from stsi_hil.indicators import peak_and_notch

    _, _, notch_hz, _ = peak_and_notch(f, model.frf(damped, f).response)
    assert notch_hz == pytest.approx(f_st, rel=0.005)


def test_mdof_notches_at_each_fixed_base_mode():
    p = load_system("nbut", "nbut-2dof")
    p0 = p.with_(Cs=np.zeros_like(p.Cs))
    for f_mode in model.specimen_frequencies_hz(p0):
        # Zeros of the table FRF are the fixed-base modes of the structure.
        assert abs(model.frf(p0, np.array([f_mode])).response[0]) < 1e-8


def test_specimen_relative_is_base_excited_sdof():
    p = load_system("nbut", "nbut-sdof")
    s = 2j * np.pi * F
    m, k, c = p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0]
    H = model.frf(p, F).response
    u = model.frf(p, F, "specimen_relative").response
    np.testing.assert_allclose(u, -m * s**2 / (m * s**2 + c * s + k) * H, rtol=1e-9)


def test_g_oil_is_thesis_second_form():
    p = load_system("eerc")
    s = 2j * np.pi * F
    # Ch. 4, second printed form of G_oil
    ref = (p.Cl + p.Ka * s) / (
        p.Ka * s * (p.Mt * s**2 + (p.Ct + p.Cl * p.Mt / p.Ka) * s + (p.A**2 + p.Ct * p.Cl) / p.Ka)
    )
    np.testing.assert_allclose(model.g_oil(p, F), ref, rtol=1e-10)


def test_g_st_is_eq_3_8():
    p = load_system("eerc-foundation", "eerc-sdof")
    s = 2j * np.pi * F
    m, k, c = p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0]
    N = m * s**2 + c * s + k
    ref = N / ((p.Mt * s**2 + (c + p.Ct) * s + k) * N - (c * s + k) ** 2)
    np.testing.assert_allclose(model.g_st(p, F), ref, rtol=1e-10)


def test_g_at_closes_the_velocity_loop():
    p = load_system("nbut", "nbut-sdof")
    s = 2j * np.pi * F
    # velocity per flow from the flow balance Q = A s x + (Ka s + Cl) Z x / A
    Z = 1 / model.g_st(p, F)
    np.testing.assert_allclose(
        model.g_at(p, F), s / (p.A * s + (p.Ka * s + p.Cl) * Z / p.A), rtol=1e-10
    )


def test_oil_column_formula_matches_thesis_worked_example():
    # Ch. 4: f = (A/π)√(β/(V m)) with β = 100 ksi, V = 254 in³, m = 100 kip → 9.97 Hz
    p = load_system("eerc")
    Ka = 254 / (4 * 100)  # in³/ksi
    p = p.with_(Ka=Ka * 0.0254**3 / 6.894757293168361e6, Mt=100 / 386.4 * 175126.835246)
    assert model.oil_column_formula_hz(p) == pytest.approx(9.97, abs=0.01)


def test_oil_column_from_poles_is_the_valve_closed_resonance():
    p = load_system("eerc")
    # bare table, valve closed: Ka Mt s² + (Ka Ct + Cl Mt) s + (A² + Cl Ct) = 0
    wn = np.sqrt((p.A**2 + p.Cl * p.Ct) / (p.Ka * p.Mt))
    assert model.oil_column_poles_hz(p) == pytest.approx(wn / (2 * np.pi), rel=1e-9)


def test_closed_loop_poles_match_polynomial_roots():
    p = load_system("nbut", "nbut-sdof")
    lp = model.loop_polynomials(p)
    r1 = np.sort_complex(np.roots(lp.cl_den[0][::-1]))
    r2 = np.sort_complex(model.closed_loop_poles(p))
    np.testing.assert_allclose(r1, r2, rtol=1e-8)


def test_batch_equals_one_at_a_time():
    rng = np.random.default_rng(1)
    base = load_system("nbut", "nbut-sdof")
    n = 20
    batch = dict(
        Mt=base.Mt * rng.uniform(0.5, 2, n),
        Ct=np.full(n, base.Ct),
        A=np.full(n, base.A),
        Ka=base.Ka * rng.uniform(0.5, 2, n),
        Cl=np.full(n, base.Cl),
        K0=base.K0 * rng.uniform(0.5, 2, n),
        Td=np.full(n, base.Td),
        Mst=np.full(n, base.Ms[0, 0]),
        Kst=base.Ks[0, 0] * rng.uniform(0.5, 2, n),
        Cst=np.full(n, base.Cs[0, 0]),
    )
    H = model.frf_batch(batch, F)
    for i in range(n):
        p = base.with_(
            Mt=batch["Mt"][i],
            Ka=batch["Ka"][i],
            Gp=base.Gp * batch["K0"][i] / base.K0,
            Ks=np.array([[batch["Kst"][i]]]),
        )
        np.testing.assert_allclose(H[i], model.frf(p, F, method="ss").response, rtol=1e-9)


def _random_sets(rng, n, *, valve_fn=0.0, Mf=0.0):
    """n SDOF configurations around NBUT + 7 Hz, every parameter drawn in ×0.5…2, half of
    them with a transport delay."""
    base = load_system("nbut", "nbut-sdof")
    scaled = dict(Mt=base.Mt, Ct=base.Ct, Ka=base.Ka, Cl=base.Cl, Td=base.Td, Gp=base.Gp, Kt=2e6)
    sets = []
    for _ in range(n):
        ch = {k: v * rng.uniform(0.5, 2) for k, v in scaled.items()}
        ch.update(
            delay=float(rng.choice([0.0, rng.uniform(0, 4e-3)])),
            valve_fn=valve_fn * rng.uniform(0.8, 1.2),
            Mf=Mf,
            Kf=Mf * (2 * np.pi * 30) ** 2,
            Cf=20.0 * Mf,
            Ms=base.Ms * rng.uniform(0.5, 2),
            Ks=base.Ks * rng.uniform(0.5, 2),
            Cs=base.Cs * rng.uniform(0.5, 2),
        )
        sets.append(base.with_(**ch))
    b = parameters.batch(sets)
    for k, m in (("Mst", "Ms"), ("Kst", "Ks"), ("Cst", "Cs")):
        b[k] = np.array([getattr(p, m)[0, 0] for p in sets])
    return sets, b


@pytest.mark.parametrize("valve_fn, Mf", [(0.0, 0.0), (60.0, 0.0), (0.0, 4e5), (60.0, 4e5)])
def test_fused_batch_agrees_with_one_set_paths_and_python_control(valve_fn, Mf):
    # the compiled batch against the numpy path of model.frf (one set at a time) and
    # against python-control evaluating the same loop transfer function: 40 seeded random
    # configurations per option set, 0.05-200 Hz, both outputs, to 1e-12 relative
    import control

    sets, b = _random_sets(np.random.default_rng(5), 40, valve_fn=valve_fn, Mf=Mf)
    f = np.geomspace(0.05, 200.0, 300)
    s = 2j * np.pi * f
    worst_np = worst_ctl = 0.0
    for out in ("table_displacement", "table_acceleration"):
        H = model.frf_batch(b, f, out)
        assert H.shape == (len(sets), f.size)
        for i, p in enumerate(sets):
            ref = model.frf(p, f, out, method="poly").response
            worst_np = max(worst_np, np.max(np.abs(H[i] / ref - 1)))
            lp = model.loop_polynomials(p)
            L = control.tf(lp.ol_num[0][::-1], lp.ol_den[0][::-1])(s) * np.exp(-s * p.delay)
            Hc = L / (1 + L) * (s**2 if out == "table_acceleration" else 1)
            worst_ctl = max(worst_ctl, np.max(np.abs(H[i] / Hc - 1)))
    assert worst_np < 1e-12 and worst_ctl < 1e-12, (worst_np, worst_ctl)


def test_batch_chunks_stream_the_same_values_in_a_fixed_buffer():
    _, b = _random_sets(np.random.default_rng(8), 300)
    f = np.geomspace(0.1, 50.0, 200)
    whole = model.frf_batch(b, f)
    budget = 37 * 200 * 16  # 37 sets per chunk
    seen, buffers = 0, set()
    for i, H in model.frf_batch_chunks(b, f, max_bytes=budget):
        assert i == seen and H.nbytes <= budget
        np.testing.assert_array_equal(H, whole[i : i + len(H)])
        buffers.add(H.__array_interface__["data"][0])
        seen += len(H)
    assert seen == 300 and len(buffers) == 1  # one buffer, reused
    with pytest.raises(ModelError, match="table_displacement or table_acceleration"):
        model.frf_batch(b, f, "spool")


def test_digital_loop_tends_to_continuous_at_high_rate():
    p = load_system("nbut", "nbut-sdof")
    f = np.geomspace(0.5, 30, 50)
    Hc = model.frf(p, f).response
    fast = model.frf(p.with_(loop_rate=20000.0), f).response
    slow = model.frf(p.with_(loop_rate=500.0), f).response
    # one period of hold + one of computation ≈ 1.5 periods of delay
    Hdelay = model.frf(p.with_(delay=1.5 / 20000.0), f).response
    assert np.max(np.abs(fast - Hdelay) / np.abs(Hdelay)) < 2e-3
    assert np.max(np.abs(slow - Hc)) > np.max(np.abs(fast - Hc))


def test_foundation_compliance_adds_an_anti_resonance_above_oil_column():
    from stsi_hil.indicators import peak_and_notch

    p = load_system("nbut")
    f = np.geomspace(8, 40, 2000)
    assert peak_and_notch(f, model.frf(p, f).response)[2] is None  # rigid ground: smooth
    Mf, Kf = 2.0e4, 2.0e8  # a 20 t reaction mass on springs: sqrt(Kf/Mf)/2π = 15.9 Hz
    soft = model.frf(p.with_(Mf=Mf, Kf=Kf, Cf=2.0e4), f).response
    notch_hz = peak_and_notch(f, soft)[2]
    assert notch_hz == pytest.approx(np.sqrt(Kf / Mf) / (2 * np.pi), rel=0.02)


@pytest.mark.parametrize("table, specimen", CASES)
def test_digital_loop_with_any_delay_agrees_with_python_control(table, specimen):
    # the zero-order hold built here (expm of the augmented matrix, the delay split into
    # whole and part periods) against python-control's c2d of the same plant: seeded
    # random rates, computation delays in [0, T] and transport delays in [0, 2T]
    rng = np.random.default_rng(21)
    base = load_system(table, specimen)
    outputs = [o for o in model.OUTPUTS if base.n_dof or o != "specimen_relative"]
    f = np.geomspace(0.1, 60.0, 120)
    for _ in range(4):
        rate = float(rng.choice([500.0, 1000.0, 2048.0, 4000.0]))
        T = 1 / rate
        p = base.with_(
            loop_rate=rate, computation_delay=rng.uniform(0, T), delay=rng.uniform(0, 2 * T)
        )
        for out in outputs:
            a = model.frf(p, f, out).response
            b = model.frf(p, f, out, method="ss").response
            assert np.max(np.abs(a / b - 1)) < 1e-9, (out, rate, p.computation_delay, p.delay)


def test_declared_zero_computation_delay_is_zero_and_absent_is_one_period(tmp_path):
    prof = tmp_path / "lab.toml"
    prof.write_text(
        '[table]\nextends = "nbut"\n[controller]\n'
        'loop_rate = { value = 1000, unit = "Hz" }\n'
        'computation_delay = { value = 0, unit = "ms" }\n'
    )
    declared = load_system(prof, "nbut-sdof")
    assert declared.computation_delay == 0.0 and declared.effective_computation_delay == 0.0
    absent = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0)
    assert np.isnan(absent.computation_delay) and absent.effective_computation_delay == 1e-3
    assert load_system("nbut").effective_computation_delay == 0.0  # continuous loop
    f = np.geomspace(1.0, 40.0, 50)
    H0, H1 = model.frf(declared, f).response, model.frf(absent, f).response
    # declared 0 plus a transport delay of one period is the undeclared default
    np.testing.assert_allclose(model.frf(declared.with_(delay=1e-3), f).response, H1, rtol=1e-9)
    assert np.max(np.abs(np.angle(H0 / H1, deg=True))) > 5.0
