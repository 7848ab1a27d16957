"""The residual trace (H_measured/H_model, its phase slope and rational fit) on closed-form
residuals, the one effect table shared by the plant and the calibration, and the effects
switched on by name in ``stsi simulate`` and the ``sim:`` device."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim_backend.plant import DISCOVERABLE, PlantEffects, apply_effect, parse_effect
from stsi_hil.calibration.effects import CANDIDATES, LIBRARY
from stsi_hil.calibration.fit import Problem
from stsi_hil.calibration.loops import closed_loop, loop_batch
from stsi_hil.calibration.runs import Run
from stsi_hil.calibration.trace import trace
from stsi_hil.frf import FRF
from stsi_physics.errors import ModelError
from stsi_physics.profiles import load_system

F = np.geomspace(0.3, 40.0, 300)


def _run_with_residual(factor, eps=0.002, seed=1):
    """A 'measurement' = the nominal model × a known residual factor, plus noise."""
    base = load_system("nbut", "nbut-sdof")
    H = closed_loop(loop_batch([base]), F)[0] * factor
    rng = np.random.default_rng(seed)
    sigma = eps * np.abs(H)
    H = H + (rng.normal(size=F.size) + 1j * rng.normal(size=F.size)) * sigma / math.sqrt(2)
    b = FRF.from_sigma("table_displacement", F, H, sigma, kappa=1.0, dof=1e6)
    run = Run("closed form", base, [b])
    return Problem([run], []), run


def test_a_pure_delay_is_the_phase_slope():
    tau = 2.5e-3
    pr, _ = _run_with_residual(np.exp(-2j * np.pi * F * tau))
    tr = trace(pr, np.zeros(0))
    assert tr.tau == pytest.approx(tau, rel=0.01)
    assert tr.tau_std < 0.01 * tau
    assert tr.band is not None


def test_a_resonance_in_the_residual_is_a_pole_at_its_frequency():
    """ρ = (s² + 2ζ_z ω_z s + ω_z²)/(s² + 2ζ_p ω_p s + ω_p²)·ω_p²/ω_z²: a pole at 12 Hz
    (ζ 0.03) and a zero at 9 Hz, as a second specimen mode leaves them."""
    s = 2j * np.pi * F
    wp, wz = 2 * np.pi * 12.0, 2 * np.pi * 9.0
    rho = (s**2 + 2 * 0.04 * wz * s + wz**2) / (s**2 + 2 * 0.03 * wp * s + wp**2) * wp**2 / wz**2
    pr, _ = _run_with_residual(rho)
    tr = trace(pr, np.zeros(0))
    assert tr.misfit < 2.0  # the rational fit explains the ratio to the noise
    pole = min(tr.poles, key=lambda p: abs(p["hz"] - 12.0))
    zero = min(tr.zeros, key=lambda z: abs(z["hz"] - 9.0))
    assert pole["hz"] == pytest.approx(12.0, rel=0.01) and pole["zeta"] == pytest.approx(
        0.03, abs=0.01
    )
    assert zero["hz"] == pytest.approx(9.0, rel=0.01)
    assert 12.0 == pytest.approx(min(tr.seed_frequencies, key=lambda f: abs(f - 12)), rel=0.02)
    assert tr.band[0] < 9.0 < 12.0 < tr.band[1]


def test_a_correct_model_leaves_a_flat_trace():
    pr, _ = _run_with_residual(np.ones(F.size))
    tr = trace(pr, np.zeros(0))
    assert tr.band is None and tr.degree == 0 and tr.tau == 0.0
    assert tr.misfit == pytest.approx(1.0, abs=0.3)


# ------------------------------------------------------------------ one effect vocabulary


def test_the_calibration_library_and_the_plant_table_are_one_vocabulary():
    assert set(LIBRARY) == set(DISCOVERABLE)
    base = load_system("nbut", "nbut-sdof")
    for e in CANDIDATES:
        names = {n for n, _d, _m in DISCOVERABLE[e.name].parameters}
        run = Run(
            "x",
            base,
            [FRF.from_sigma("table_displacement", F, np.ones(F.size), np.ones(F.size), 1.0, 10)],
        )
        run.samples = {
            "s": np.ones(10) * 0.01,
            "v": np.ones(10),
            "u": np.ones(10),
            "P": np.ones(10),
        }
        assert {ep.name for ep in e.parameters([run])} == names, e.name


@pytest.mark.parametrize(
    "text, check",
    [
        ("transport_delay:tau=3ms", lambda p, e: p.delay == pytest.approx(3e-3)),
        ("sensor_filter:sensor_filter_hz=30Hz", lambda p, e: e.sensor_filter_hz == 30.0),
        ("friction:coulomb_force=2kN", lambda p, e: e.coulomb_force == 2000.0),
        (
            "flow_nonlinearity:supply_pressure=14MPa,max_opening=0.05",
            lambda p, e: e.flow_law and e.spool_saturation and p.max_opening == 0.05,
        ),
        (
            "specimen_mode:mode_mass=2t,mode_hz=20Hz,mode_zeta=0.02,attach=top",
            lambda p, e: p.n_dof == 2 and p.Ks[0, 1] < 0,
        ),
        (
            "foundation_compliance:Mf=200t,foundation_hz=12Hz,foundation_zeta=0.05",
            lambda p, e: p.Mf == 2e5 and p.Kf == pytest.approx(2e5 * (2 * math.pi * 12) ** 2),
        ),
        (
            "valve_dynamics:valve_fn=40Hz,valve_zeta=0.6",
            lambda p, e: p.valve_fn == 40 and e.valve_pilot,
        ),
    ],
)
def test_effects_are_switched_on_by_name(text, check):
    p0 = load_system("nbut", "nbut-sdof")
    name, values, options = parse_effect(text)
    p, e = apply_effect(p0, None, name, values, **options)
    assert check(p, e)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("gremlin:x=1", "unknown effect 'gremlin'"),
        ("transport_delay", "needs tau"),
        ("transport_delay:tau=3", "needs a unit"),
        ("transport_delay:tau=3kg", "tau"),
        ("transport_delay:tau=3ms,wobble=2", "unknown parameter 'wobble'"),
        ("specimen_mode:mode_mass=1t,mode_hz=3Hz,mode_zeta=0.1,attach=roof", "attach"),
    ],
)
def test_bad_effect_text_is_one_message(text, needle):
    with pytest.raises(ModelError, match=needle):
        name, values, options = parse_effect(text)
        apply_effect(load_system("nbut"), None, name, values, **options)


def test_the_two_stage_valve_of_the_plant_is_the_calibration_model():
    """valve_dynamics switched on in the plant (T_d pilot + second-order main stage) and in
    the calibration's loop: the same closed-loop response at the excited lines."""
    from sim_backend.plant import simulate_closed_loop

    fs = 1000.0
    p = load_system("eerc").with_(loop_rate=fs, computation_delay=1e-3)
    name, vals, opts = parse_effect("valve_dynamics:valve_fn=30Hz,valve_zeta=0.5")
    q, e = apply_effect(p, PlantEffects(), name, vals, **opts)
    n, per = 2**15, 2**12  # a periodic multisine, 8 periods
    k = np.arange(3, 160, 4)
    t = np.arange(n) / fs
    rng = np.random.default_rng(4)
    r = sum(np.cos(2 * np.pi * kk * fs / per * t + rng.uniform(0, 2 * np.pi)) for kk in k)
    r *= 1e-4 / np.std(r)
    x = simulate_closed_loop(q, r, effects=e, internal_rate=40_000.0)["table_displacement"]
    R = np.fft.fft(r[-per:])[k]
    X = np.fft.fft(x[-per:])[k]
    f = k * fs / per
    from stsi_hil.calibration.effects import get_effect

    qc, extra = get_effect("valve_dynamics").apply(p, vals, None)
    H = closed_loop(loop_batch([qc], pilot_lag_s=[extra["pilot_lag_s"]]), f)[0]
    assert np.max(np.abs(X / R - H) / np.abs(H)) < 2e-3


def test_simulate_switches_on_the_effect_calibrate_reports(tmp_path, cli):
    base = ["simulate", "--table", "nbut", "--input", "sine:7Hz:2s:1mm", "--json"]
    a = json.loads(cli(*base).stdout)
    b = json.loads(cli(*base, "--effect", "transport_delay:tau=5ms").stdout)
    assert b["effect"] == ["transport_delay:tau=5ms"]
    # the same as the plant run in process with the delay in the parameters
    from sim_backend.plant import simulate_closed_loop
    from stsi_hil.excitation import load_excitation

    ref = load_excitation("sine:7Hz:2s:1mm", fs=1000.0).displacement
    p = load_system("nbut").with_(loop_rate=1000.0, delay=5e-3)
    x = simulate_closed_loop(p, ref, seed=0)["table_displacement"]
    assert b["peaks"]["table_displacement_m"] == pytest.approx(np.abs(x).max(), rel=1e-9)
    assert b["peaks"]["table_displacement_m"] != pytest.approx(
        a["peaks"]["table_displacement_m"], rel=1e-3
    )
    bad = cli(*base, "--effect", "transport_delay:tau=5")
    assert bad.returncode == 2 and "needs a unit" in bad.stderr and "Traceback" not in bad.stderr


def test_sim_device_takes_the_effect_option():
    from drivers.registry import open_device

    with open_device(
        "sim:nbut?effect=transport_delay:tau=2ms;sensor_filter:sensor_filter_hz=40Hz"
    ) as dev:
        plant = dev.simulator.plant
        assert plant.params.delay == pytest.approx(2e-3)
        assert plant.effects.sensor_filter_hz == 40.0
    with pytest.raises(Exception, match="unknown effect 'gremlin'"):
        open_device("sim:nbut?effect=gremlin:x=1")
