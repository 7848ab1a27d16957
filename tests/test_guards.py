"""Physics guards (stsi_hil.guards) and the plant's saturation accounting, against closed
forms and the time-domain plant: load pressure beyond supply, flow beyond rated, stroke
beyond limit, the default supply pressure stated, pressure-limited flow counted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim_backend.plant import (
    DEFAULT_SUPPLY_PRESSURE,
    PRESSURE_LIMITED_FRACTION,
    PlantEffects,
    simulate_closed_loop,
)
from stsi_hil.guards import (
    EXIT_LIMITS,
    check_run,
    predict,
    preflight,
    refuse_if_flagged,
    supply_pressure,
)
from stsi_hil.safety import PreflightError
from stsi_physics.profiles import load_system

from clisupport import run_cli

FS = 1000.0


def _nbut(**limits):
    p = load_system("nbut").with_(loop_rate=FS)
    return p.with_(limits={**p.limits, **limits}) if limits else p


def test_a_table_without_supply_pressure_states_the_default():
    p = _nbut()
    assert "supply_pressure" not in p.limits
    ps, why = supply_pressure(p)
    assert ps == DEFAULT_SUPPLY_PRESSURE == 21e6
    assert "default 21 MPa" in why and "nbut profile declares no [limits] supply_pressure" in why
    assert supply_pressure(_nbut(supply_pressure=28e6)) == (28e6, "the table profile's [limits]")
    eff = PlantEffects(supply_pressure=35e6)
    assert supply_pressure(p, eff) == (35e6, "--set supply_pressure")


def test_check_run_flags_each_limit_with_its_numbers():
    p = _nbut(supply_pressure=20e6)  # stroke 125 mm, rated 500 L/min, max opening 1
    t = np.arange(5) / FS
    res = {
        "time": t,
        "table_displacement": np.array([0, 0.1, -0.13, 0.05, 0]),
        "load_pressure": np.array([0, 5e6, 25e6, -1e6, 0]),
        "spool": np.array([0, 0.5, 1.2, -0.3, 0]),
    }
    flags = {f.limit: f for f in check_run(p, res)}
    assert set(flags) == {"load_pressure", "flow", "stroke"}
    lp, q, st = flags["load_pressure"], flags["flow"], flags["stroke"]
    assert (lp.peak, lp.bound, lp.time_s) == (25e6, 20e6, 0.002)
    assert q.peak == pytest.approx(1.2 * 500 / 60e3) and q.bound == pytest.approx(500 / 60e3)
    assert (st.peak, st.bound) == (0.13, 0.125)
    assert lp.message == (
        "load pressure 25 MPa exceeds the supply pressure 20 MPa at t = 0.002 s (25 % over)"
    )
    assert q.message.startswith("valve flow 600 L/min exceeds the rated flow 500 L/min")
    assert st.message.startswith("table displacement 130 mm exceeds the stroke ±125 mm")
    inside = {k: v / 2 for k, v in res.items() if k != "time"}
    assert check_run(p, {"time": t, **inside}) == []


def test_prediction_agrees_with_the_time_domain_plant():
    """The FFT prediction of the linear model against the plant's own integration, and the
    load pressure against the bare table's force balance A·P_L = Mt·ẍ + Ct·ẋ."""
    p = _nbut()
    t = np.arange(8000) / FS
    for f0, amp in ((0.5, 0.04), (2.0, 0.01), (6.0, 0.002)):
        r = amp * np.sin(2 * np.pi * f0 * t) * np.sin(np.pi * t / 8) ** 2
        pr = predict(p, r, FS)
        res = simulate_closed_loop(p, r)
        for k in ("table_displacement", "load_pressure"):
            err = np.max(np.abs(pr[k] - res[k])) / np.max(np.abs(res[k]))
            assert err < 1e-6, (f0, k, err)
        x = pr["table_displacement"]
        v = np.gradient(x, 1 / FS)
        force = p.Mt * np.gradient(v, 1 / FS) + p.Ct * v
        mid = slice(100, -100)
        np.testing.assert_allclose(
            p.A * pr["load_pressure"][mid], force[mid], atol=2e-3 * np.max(np.abs(force))
        )
        q = p.rated_flow * res["spool"]  # the plant's valve flow
        assert np.max(np.abs(pr["flow"] - q)) < 5e-3 * np.max(np.abs(q))


def test_preflight_refuses_in_one_line_naming_the_limit():
    p = _nbut()
    t = np.arange(8000) / FS
    r = 0.15 * np.sin(2 * np.pi * 1.0 * t) * np.sin(np.pi * t / 8) ** 2
    flags = preflight(p, r, FS)
    assert [f.limit for f in flags] == ["load_pressure", "flow", "stroke"]
    with pytest.raises(PreflightError) as err:
        refuse_if_flagged(flags, "nbut-sine")
    msg = str(err.value)
    assert msg.startswith("nbut-sine: predicted load pressure") and "(and 2 more limits)" in msg
    assert "\n" not in msg
    assert preflight(p, r / 100, FS) == []
    refuse_if_flagged([], "nothing")


def test_pressure_limited_flow_is_counted_as_saturation():
    """A ramp at constant velocity v into the table's damping needs A·P_L = Ct·v. At
    0.9·P_s the flow is pressure-limited though the spool is far from its stop; at 0.3·P_s
    it is not."""
    p = _nbut()
    eff = PlantEffects(flow_law=True, spool_saturation=True)
    ps = DEFAULT_SUPPLY_PRESSURE
    fractions = {}
    for share in (0.3, 0.9):
        v = share * ps * p.A / p.Ct
        t = np.arange(6000) / FS
        x = v * np.clip(t - 0.5, 0, None)
        r = x - v * np.clip(t - 4.5, 0, None)  # ramp 0.5-4.5 s, then hold
        res = simulate_closed_loop(p, r, effects=eff)
        steady = (t > 2.0) & (t < 4.4)
        assert np.median(res["load_pressure"][steady]) == pytest.approx(share * ps, rel=0.03)
        assert not res["opening_saturated"][steady].any()
        assert np.all(np.abs(res["spool"][steady]) < 0.9)
        fractions[share] = float(np.mean(res["saturated"][steady]))
        assert np.array_equal(res["saturated"], res["opening_saturated"] | res["pressure_limited"])
    assert fractions[0.3] == 0.0 and fractions[0.9] > 0.95
    assert 0.3 < PRESSURE_LIMITED_FRACTION < 0.9


def test_flow_limit_is_counted_as_saturation():
    p = _nbut()
    cap = 0.2 * p.rated_flow
    eff = PlantEffects(flow_limit=cap)
    t = np.arange(3000) / FS
    r = 0.03 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / 3) ** 2  # needs 0.3 rated
    res = simulate_closed_loop(p, r, effects=eff)
    q = p.rated_flow * res["spool"]
    np.testing.assert_array_equal(res["flow_limited"], np.abs(q) >= cap * (1 - 1e-9))
    assert res["flow_limited"].any() and not res["opening_saturated"].any()


def _simulate(*args):
    proc = run_cli("simulate", "--table", "nbut", *args, "--json")
    return proc.returncode, (json.loads(proc.stdout) if proc.stdout.strip() else None), proc


def test_simulate_flags_the_run_and_exits_with_its_status():
    """The issue's runs: an earthquake on NBUT (no supply pressure declared) asks for more
    pressure than the default supply; a larger one leaves the stroke."""
    rc, s, proc = _simulate("--input", "example-nga", "--pga", "0.3g")
    assert rc == EXIT_LIMITS == 1, proc.stderr
    assert s["supply_pressure"]["pa"] == 21e6 and "default" in s["supply_pressure"]["source"]
    (flag,) = [f for f in s["flags"] if f["limit"] == "load_pressure"]
    assert flag["peak"] == pytest.approx(s["peaks"]["load_pressure_pa"])
    assert s["limits"]["load_pressure_exceeded"] is True
    # with the supply a lab declares, the same run is within it
    rc, s, proc = _simulate(
        "--input", "example-nga", "--pga", "0.3g", "--set", "supply_pressure=60MPa"
    )
    assert (
        rc == 0 and s["flags"] == [] and s["supply_pressure"]["source"] == "--set supply_pressure"
    )
    rc, s, _ = _simulate("--input", "sine:0.2Hz:12s:140mm")
    assert rc == 1 and "stroke" in {f["limit"] for f in s["flags"]}
    assert s["limits"]["stroke_exceeded"] is True
    text = run_cli("simulate", "--table", "nbut", "--input", "sine:0.2Hz:12s:140mm")
    assert text.returncode == 1
    assert "LIMIT table displacement" in text.stdout and "exceeds the stroke ±125 mm" in text.stdout
    assert "default 21 MPa: the nbut profile declares no [limits] supply_pressure" in " ".join(
        text.stdout.split()
    )


def test_simulate_with_the_flow_law_counts_pressure_limited_time():
    rc, s, proc = _simulate("--input", "example-nga", "--pga", "0.3g", "--effects", "valve")
    assert rc in (0, 1), proc.stderr
    vs = s["valve_saturation"]
    assert vs["pressure_limited_fraction"] > 0.01
    assert vs["fraction"] >= vs["pressure_limited_fraction"]
    assert math.isclose(vs["time_s"], vs["fraction"] * s["duration_s"], rel_tol=1e-9, abs_tol=1e-9)
