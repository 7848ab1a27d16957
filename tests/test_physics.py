"""The shared physics: parameter layout, mechanics, valve, flow law, profile schema.

Referees: the thesis' equations written out here by hand (Eq. 3.5 with its stiffness matrix
corrected, the first- and second-order valve transfer functions, the orifice law), known
unit conversions, and a hand-written list of the thesis symbols.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_backend import _kernels
from stsi_hil.calibration.residual import amplitude_dependence
from stsi_hil.calibration.runs import Run
from stsi_hil.frf import FRF
from stsi_physics import mechanics, parameters
from stsi_physics.errors import ProfileError
from stsi_physics.profiles import load_system
from stsi_physics.schema import declare, read_value

#: every scalar of the model, as the thesis and the profiles name them
SYMBOLS = (
    "Mt Ct A Ka Cl Kv Td valve_gain CF Gp added_mass Kt delay loop_rate computation_delay "
    "valve_fn valve_zeta Mf Kf Cf"
).split()


def _random_system(rng, n_dof=1):
    base = load_system("nbut", "nbut-sdof" if n_dof == 1 else "nbut-2dof")
    # an undeclared computation delay is NaN: draw every symbol about 1 where unset
    val = {k: getattr(base, k) for k in SYMBOLS}
    val = {k: v if v == v and v else 1.0 for k, v in val.items()}
    return base.with_(**{k: rng.uniform(0.5, 2.0) * v for k, v in val.items()})


def test_the_layout_holds_every_symbol_and_batches_them_by_name():
    assert sorted(parameters.SCALARS) == sorted(SYMBOLS)
    rng = np.random.default_rng(3)
    sets = [_random_system(rng) for _ in range(5)]
    b = parameters.batch(sets)
    for k in SYMBOLS:
        np.testing.assert_array_equal(b[k], [getattr(p, k) for p in sets])
    np.testing.assert_allclose(b["K0"], [p.valve_gain * p.CF * p.Gp * p.Kv for p in sets])


@pytest.mark.parametrize("name", SYMBOLS + ["Cs", "Ks", "Ms"])
def test_runs_of_another_configuration_are_not_compared_for_amplitude_dependence(name):
    # two runs whose FRFs differ far beyond their noise, at levels 1 and 3: in one
    # configuration that is amplitude dependence; in two configurations it is nothing
    rng = np.random.default_rng(7)
    p = _random_system(rng)
    q = p.with_(**{name: getattr(p, name) * 1.3})
    f = np.linspace(1.0, 20.0, 40)
    a = FRF.from_sigma("table_displacement", f, np.ones(f.size), np.full(f.size, 1e-3))
    b = FRF.from_sigma("table_displacement", f, np.full(f.size, 1.2), np.full(f.size, 1e-3))
    same = amplitude_dependence([Run("a", p, [a], level=1e-3), Run("b", p, [b], level=3e-3)])
    assert same["available"] and same["significant"]
    other = amplitude_dependence([Run("a", p, [a], level=1e-3), Run("b", q, [b], level=3e-3)])
    assert not other["available"] and not other["significant"]


def test_mechanical_matrices_are_eq_3_5_with_its_stiffness_corrected():
    rng = np.random.default_rng(11)
    for _ in range(20):
        p = _random_system(rng)
        Mt, Ms, Ks, Cs = p.Mt + p.added_mass, p.Ms[0, 0], p.Ks[0, 0], p.Cs[0, 0]
        m = mechanics.mechanical_matrices(p)
        np.testing.assert_allclose(m.M[:2, :2], [[Mt, 0], [0, Ms]])
        np.testing.assert_allclose(m.K[:2, :2], [[Ks + p.Kt, -Ks], [-Ks, Ks]])
        np.testing.assert_allclose(m.C[:2, :2], [[Cs + p.Ct, -Cs], [-Cs, Cs]])
        # the reaction mass: its own spring and damper to ground, the force reversed on it
        assert m.names[-1] == "foundation" and m.foundation == 2 and m.top == 1
        np.testing.assert_allclose(np.diag(m.M)[2], p.Mf)
        np.testing.assert_allclose((m.K[2, 2], m.C[2, 2]), (p.Kf, p.Cf))
        np.testing.assert_array_equal(m.b, [1.0, 0.0, -1.0])


def test_a_compliant_connection_puts_the_base_mass_on_a_spring():
    p = load_system("nbut", "nbut-sdof").with_(added_mass=500.0)
    m = mechanics.mechanical_matrices(p, connection_stiffness=2e8, connection_damping=1e4)
    assert m.names == ["table", "specimen_base", "specimen1"]
    assert m.M[0, 0] == p.Mt and m.M[1, 1] == 500.0
    assert m.K[0, 0] == 2e8 + p.Kt and m.K[0, 1] == -2e8 and m.C[0, 1] == -1e4
    assert m.K[1, 1] == 2e8 + p.Ks[0, 0] and m.K[1, 2] == -p.Ks[0, 0]


@pytest.mark.parametrize("fn", [0.0, 35.0])
def test_valve_rows_and_transfer_function_are_the_same_valve(fn):
    Td, zeta = 2e-3, 0.6
    Av, Bv = mechanics.valve_state_space(Td, fn, zeta)
    Vn, Vd = mechanics.valve_polynomials(Td, fn, zeta)
    w = 2 * math.pi * fn
    for f in np.geomspace(0.1, 500, 25):
        s = 2j * math.pi * f
        ss = (np.linalg.solve(s * np.eye(Av.shape[0]) - Av, Bv))[0]
        tf = np.polyval(Vn[0, ::-1], s) / np.polyval(Vd[0, ::-1], s)
        thesis = 1 / (Td * s + 1) if fn == 0 else w**2 / (s**2 + 2 * zeta * w * s + w**2)
        assert ss == pytest.approx(thesis, rel=1e-12) and tf == pytest.approx(thesis, rel=1e-12)


def test_orifice_law_against_the_square_root_law_written_out():
    rng = np.random.default_rng(5)
    s = rng.uniform(-1, 1, 2000)
    P = rng.uniform(-30e6, 30e6, 2000)
    Ps, Qr = 21e6, 8e-3
    want = np.empty_like(s)
    for i, (si, Pi) in enumerate(zip(s, P)):
        drop = (Ps - Pi) / Ps if si > 0 else (Ps + Pi) / Ps  # across the open metering edge
        want[i] = Qr * si * math.sqrt(drop) if drop >= 0 else -Qr * si * math.sqrt(-drop)
    np.testing.assert_allclose(mechanics.orifice_flow(s, P, Qr, Ps), want, rtol=1e-12)
    # the plant's kernels compile the very same function
    got = [_kernels._orifice_flow(float(a), float(b), Qr, Ps) for a, b in zip(s[:50], P[:50])]
    np.testing.assert_allclose(got, want[:50], rtol=1e-12)


def test_oil_column_formula_is_the_thesis_form():
    # f = (A/π)·√(β/(V·m)) with Ka = V/(4β)
    A, V, beta, m = 6.45e-3, 4.16e-3, 6.9e8, 15_500.0
    assert mechanics.oil_column_hz(A, V / (4 * beta), m) == pytest.approx(
        A / math.pi * math.sqrt(beta / (V * m)), rel=1e-12
    )


@pytest.mark.parametrize(
    "raw, kind, want",
    [
        ({"value": 90, "unit": "deg"}, "in:deg", 90.0),
        ({"value": math.pi / 2, "unit": "rad"}, "in:deg", 90.0),
        ({"value": 5, "unit": "%"}, "in:%", 5.0),
        ({"value": 0.05, "unit": "1"}, "in:%", 5.0),
        ({"value": 0.12, "unit": "s"}, "in:ms", 120.0),
        ({"value": 2, "unit": "kHz"}, "in:Hz", 2000.0),
        (0.8, "in:1", 0.8),
        (3, "in:dB", 3.0),
        ({"value": 9.80665, "unit": "m/s^2"}, "in:g", 1.0),
        ({"value": 1, "unit": "in"}, "length", 0.0254),
        ({"value": 2, "unit": "kip"}, "force", 2 * 4448.2216152605),
    ],
)
def test_values_are_read_in_the_unit_they_are_declared_in(raw, kind, want):
    assert read_value("p.toml", "[x] k", raw, kind) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize(
    "raw, kind, needle",
    [
        (5, "in:%", "expected { value"),
        ({"value": 3, "unit": "Hz"}, "in:deg", "unit 'Hz' is a frequency"),
        ({"value": 3, "unit": "%"}, "in:dB", "does not fit"),
        ({"value": -1, "unit": "m"}, "length", "must not be negative"),
        ("linear", ("log", "lin"), "must be one of log, lin"),
        (1.5, "integer", "must be a int"),
    ],
)
def test_a_bad_value_is_one_line_naming_file_and_key(raw, kind, needle):
    with pytest.raises(ProfileError) as err:
        read_value("p.toml", "[x] k", raw, kind)
    msg = str(err.value)
    assert msg.startswith("p.toml: [x] k") and needle in msg and "\n" not in msg


def test_declarations_read_as_tables():
    d = declare("""
        f_low  frequency  required  lower band edge
        law    log|linear optional  sweep law
    """)
    assert d == {
        "f_low": ("frequency", True, "lower band edge"),
        "law": (("log", "linear"), False, "sweep law"),
    }


def test_the_kernels_were_compiled_for_this_layout():
    # the guard against numba's cache: slots are found by name in the layout
    assert _kernels.F_A == parameters.INDEX["A"] and _kernels.F_TD == parameters.INDEX["Td"]
    assert _kernels.N_FP == len(parameters.SCALARS) + len(_kernels.PLANT_FLOATS)
