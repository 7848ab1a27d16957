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
