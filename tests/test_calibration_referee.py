"""Effect discovery judged by the independent referee (``benchmarks/referee``), on a seeded
subset: the failure classes of issue 12, short records, one case each.

The referee shares no code with the calibration, the model or the plant (its own units,
profiles, state space, sampled-data controller and integrator). The cases go in as a user
gives them: the declared profiles written as TOML in the thesis' units, the time histories
with the metadata of their CSV files. The whole 360-case matrix is
``benchmarks/calibration_matrix.py`` (figures in docs/calibration.md), not a test.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.calibration_matrix import case_runs  # noqa: E402
from benchmarks.referee import make_case, read_specimen  # noqa: E402
from stsi_hil.calibration import calibrate, prepare_runs  # noqa: E402

pytestmark = pytest.mark.slow

_M1 = float(read_specimen("nbut-sdof")["M"][0, 0])

#: (id, make_case arguments, the name a right answer gives)
CASES = [
    (
        "zero-computation-delay",
        dict(table="nbut", specimen="nbut-sdof", computation_delay=0.0, seed=201),
        None,
    ),
    (
        "second-mode-above-the-first",
        dict(
            table="nbut",
            specimen="nbut-sdof",
            effect="specimen_mode",
            effect_params={"mass": 0.25 * _M1, "fn": 20.0, "zeta": 0.02, "attach": "top"},
            seed=202,
        ),
        "specimen_mode",
    ),
    (
        "compliant-reaction-mass",
        dict(
            table="eerc-foundation",
            specimen="eerc-sdof",
            effect="foundation_compliance",
            effect_params={"Mf": 260e3, "fn": 12.0, "zeta": 0.05},
            seed=203,
        ),
        "foundation_compliance",
    ),
    ("null", dict(table="eerc", seed=204, declared_errors={"Ka": 0.3, "Ct": -0.2}), None),
    (
        "half-sample-delay",
        dict(table="nbut", effect="transport_delay", effect_params={"tau": 0.5e-3}, seed=205),
        "transport_delay",
    ),
]


@pytest.mark.parametrize("case_id, kw, want", CASES, ids=[c[0] for c in CASES])
def test_names_what_the_referee_put_in(tmp_path, case_id, kw, want):
    case = make_case(duration=40.0, name=case_id, **kw)
    runs, _res = case_runs(case, tmp_path)
    cal = calibrate(prepare_runs(runs), free=list(case.declared["free"]))
    why = [(c.name, c.status, c.reason) for c in cal.candidates]
    assert cal.effect == want, why
    assert not cal.unexplained, cal.residual()
    td = cal.time_domain
    if want is None:
        assert cal.error_after == cal.error_before
        assert td["nrmse_after"] == td["nrmse_before"]
        return
    # the named model explains the data to 2 x its noise floor (no residual left
    # unexplained; the matrix reports how many reach 1.5 x), and simulated in the
    # time domain (the plant, the measured reference) it is no worse than before
    assert cal.error_after <= 2.0 * cal.noise_floor, (cal.error_after, cal.noise_floor)
    assert not td["worsened"] and not td["worse_than_profile"], td
    v = cal.fit_after.values
    if want == "transport_delay":
        assert v["tau"] == pytest.approx(0.5e-3, rel=0.1)
        assert "valve_dynamics" in cal.ambiguous_with or len(cal.ambiguous_with) == 0
    elif want == "foundation_compliance":
        assert v["foundation_hz"] == pytest.approx(12.0, rel=0.05)
    elif want == "specimen_mode":
        assert v["mode_hz"] == pytest.approx(20.0, rel=0.1)


def test_flow_saturation_with_the_orifice_law_at_two_levels(tmp_path):
    """The flow law with a spool stop (issue 12, class 6), two levels: named as
    flow_nonlinearity with the stop near the truth, not at a bound."""
    case = make_case(
        table="nbut",
        effect="flow_nonlinearity",
        effect_params={"Ps": 14e6, "spool_limit": 0.08},
        levels=[1e-3, 3e-3],
        duration=40.0,
        seed=206,
        name="flow",
    )
    runs, _res = case_runs(case, tmp_path)
    cal = calibrate(prepare_runs(runs), free=list(case.declared["free"]))
    assert cal.effect == "flow_nonlinearity", [(c.name, c.reason) for c in cal.candidates]
    assert cal.evidence["nonlinearity"]
    v = cal.fit_after.values
    assert v["max_opening"] == pytest.approx(0.08, rel=0.25)
    assert 3e6 < v["supply_pressure"] < 60e6
    assert cal.time_domain["nrmse_after"] < 0.5 * cal.time_domain["nrmse_before"]


def test_operating_samples_carry_no_sensor_noise(tmp_path):
    """The table velocity the nonlinear candidates are linearized on has the spread of the
    referee's true velocity, not of the differentiated sensor noise: at the lowest of three
    levels recorded at 20 dB the noisy estimate was 2.4 × the truth, and the Coulomb force
    fitted through c_eq = F_c·E|v|/E[v²] 2.4 × too large (matrix case ref300)."""
    case = make_case(
        table="eerc",
        effect="friction",
        effect_params={"Fc": 8e3, "viscous": 5e4},
        levels=[1e-3, 2e-3, 4e-3],
        snr_db=20.0,
        duration=40.0,
        seed=207,
        name="friction-noise",
    )
    ths, res = case_runs(case, tmp_path)
    runs = prepare_runs(ths)
    for run, truth in zip(runs, res["runs"]):
        states = np.asarray(truth["states"])
        j = truth["state_names"].index("v_t")
        v_true = states[:, j] if states.shape[0] == len(truth["time"]) else states[j]
        assert np.std(run.samples["v"]) == pytest.approx(np.std(v_true), rel=0.15)


def test_a_time_domain_residual_far_above_its_floor_is_unexplained(tmp_path):
    """A spool stop at 0.9 σ of the spool recorded at one level: no amplitude evidence, so
    no nonlinear effect is named, and the FRF error stays near its floor (the equivalent
    gain hides in CF·G_p) — but the time history is far off the linear model, and the
    answer must say so (issue 12: a residual far above its floor never reads as nothing
    missing)."""
    case = make_case(
        table="nbut",
        specimen="nbut-sdof",
        effect="flow_saturation",
        effect_params={"spool_limit": 0.06},
        duration=40.0,
        seed=208,
        name="stop-one-level",
    )
    runs, _res = case_runs(case, tmp_path)
    cal = calibrate(prepare_runs(runs), free=list(case.declared["free"]))
    res = cal.residual()
    nt, floor = cal.time_ratio()
    assert nt > 2.0 * floor, (nt, floor)
    assert cal.unexplained and res["unexplained_in_time"], res
    assert "time-domain NRMSE" in res["summary"]
    assert cal.as_dict()["unexplained"] is True


def test_the_time_history_separates_equal_frf_explanations(tmp_path):
    """A 29 Hz valve stage with ζ 0.86 (matrix case ref181): below its corner it is a
    delay to the FRF (both fit it to 1.04 × the floor), but the delay leaves the
    time-domain NRMSE at 3 × its floor and the valve at its floor: the valve is named,
    the delay listed as as good in the FRF."""
    from benchmarks.referee import validation_matrix

    case = next(c for c in validation_matrix(seed=2026) if c.name == "ref181-valve_dynamics")
    runs, _res = case_runs(case, tmp_path)
    cal = calibrate(prepare_runs(runs), free=list(case.declared["free"]))
    assert cal.effect == "valve_dynamics", [(c.name, c.reason) for c in cal.candidates]
    assert "transport_delay" in cal.ambiguous_with
    v = cal.fit_after.values
    assert v["valve_fn"] == pytest.approx(case.effect_params["fn"], rel=0.1)
    td = cal.time_domain
    assert td["nrmse_after"] < 1.5 * td["noise_floor"], td


def test_a_table_spring_on_a_bare_table_is_named_with_the_leakage_it_trades_with(tmp_path):
    """A table-to-ground spring on the bare EERC table at about 1 Hz, C_l and C_t free:
    the data see only C_l·K_t and a combination of C_l and C_t (which the nominal model
    leaves undetermined already), so K_t's own value is not determined — but its direction
    is, with C_l or C_t held. The one-parameter spring is named (by the fewer-parameters
    rule over a three-parameter low specimen mode, matrix cases ref262, ref276) and
    reported as determined jointly with the held symbol."""
    case = make_case(
        table="eerc",
        effect="table_stiffness",
        effect_params={"Kt": 2.0e6},
        declared_errors={"Cl": 0.2, "Ct": -0.2},
        duration=40.0,
        seed=209,
        name="bare-spring",
    )
    runs = prepare_runs(case_runs(case, tmp_path)[0])
    cal = calibrate(runs, free=list(case.declared["free"]), time_check=False)
    ts = next(c for c in cal.candidates if c.name == "table_stiffness")
    assert cal.effect == "table_stiffness", [(c.name, c.reason) for c in cal.candidates]
    assert set(ts.joint_with) & {"Cl", "Ct"}, ts.as_dict()["parameters"]
    assert ts.as_dict()["determined_jointly_with"] == ts.joint_with
    flags = cal.as_dict()["effect_parameters"]["Kt"]["flags"]
    assert any(f.startswith("determined only jointly with") for f in flags), flags
    assert cal.error_after <= 1.5 * cal.noise_floor


def test_a_resonance_below_the_lowest_coherent_line_is_not_named(tmp_path):
    """Below the lowest coherent line only a mode's quasi-static tail is in the data, which
    a stiffness, damping or gain change mimics: a 0.31 Hz reaction-mass mode under the
    lowest line at 0.375 Hz explained 99 % of the excess χ² of an orifice law recorded at
    one level and was named (matrix case ref347). Held below the lowest line fitted (here
    1 Hz), a mode is rejected for that reason, whatever else it explains."""
    case = make_case(table="eerc", band=(1.0, 40.0), duration=30.0, seed=211, name="low-mode")
    # the user's lower frequency limit (``stsi calibrate --fmin``) sets the lowest line
    runs = prepare_runs(case_runs(case, tmp_path)[0], fmin=1.0)
    f_lo = min(float(b.frequency_hz.min()) for r in runs for b in r.blocks)
    assert f_lo >= 1.0, f_lo
    cal = calibrate(
        runs,
        free=list(case.declared["free"]),
        candidates=[
            f"foundation_compliance:foundation_hz=0.3:{0.9 * f_lo}",
            f"specimen_mode:mode_hz=0.3:{0.9 * f_lo}",
        ],
        time_check=False,
    )
    assert cal.effect is None
    for c in cal.candidates:
        assert "below the lowest coherent line" in c.reason, (c.name, c.reason)


def test_a_time_history_within_its_noise_does_not_veto_a_nonlinear_effect(tmp_path):
    """The orifice law at two levels recorded at 25 dB: the linear model already leaves the
    time-domain NRMSE within 1.5 × its floor, so the share of that excess the effect
    removes may be a ratio of noise (matrix cases ref345, ref355: "−22 %" and "1 %", which
    vetoed a flow law fitted to P_s within 5 %); there the FRF's χ² share counts too, and
    the orifice law is named with P_s near the truth."""
    from stsi_hil.calibration.discover import TIME_EVIDENCE_RATIO
    from stsi_hil.calibration.timecheck import plant_nrmse

    case = make_case(
        table="eerc",
        effect="flow_nonlinearity",
        effect_params={"Ps": 12e6},
        levels=[2e-3, 4e-3],
        snr_db=25.0,
        duration=40.0,
        seed=210,
        name="orifice-noisy",
    )
    runs = prepare_runs(case_runs(case, tmp_path)[0])
    cal = calibrate(runs, free=list(case.declared["free"]), time_check=False)
    nt, floor = plant_nrmse(cal.problem_before, cal.fit_before.theta)
    assert nt <= TIME_EVIDENCE_RATIO * floor, (nt, floor)
    fn = next(c for c in cal.candidates if c.name == "flow_nonlinearity")
    assert fn.time_explained is not None and not fn.time_excess
    assert fn.explained >= 0.5
    assert cal.effect == "flow_nonlinearity", [(c.name, c.reason) for c in cal.candidates]
    assert cal.fit_after.values["supply_pressure"] == pytest.approx(12e6, rel=0.15)
