"""A hard spool stop fitted to the time history, on data from the independent referee.

The referee (``benchmarks/referee``) shares no code with the calibration, the model or the
plant: its own state space, sampled-data controller, integrator and spool clipping. Its
declared profile is the truth here, so the stop is the only thing missing and the time
domain must put it where the referee clipped the spool — where the FRF fit, seeing only
the stop's equivalent gain, may not (docs/calibration.md §7, referee case ref332).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.calibration_matrix import case_runs  # noqa: E402
from benchmarks.referee import make_case  # noqa: E402
from sim_backend.plant import FLOW_LAW_OFF  # noqa: E402
from stsi_hil.calibration import prepare_runs  # noqa: E402
from stsi_hil.calibration.effects import FlowNonlinearity  # noqa: E402
from stsi_hil.calibration.fit import Problem  # noqa: E402
from stsi_hil.calibration.timecheck import fit_in_time, plant_nrmse  # noqa: E402

STOP = 0.07  # fraction of the rated flow, about 1.5 σ of the spool at the top level


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """Two levels, 20 s each, of the referee's EERC with its spool clipped at STOP."""
    case = make_case(
        table="eerc",
        effect="flow_saturation",
        effect_params={"spool_limit": STOP},
        levels=[1.5e-3, 4e-3],
        duration=20.0,
        loop_rate=1000.0,
        seed=231,
        name="stop",
    )
    ths, _res = case_runs(case, tmp_path_factory.mktemp("stop"))
    runs = prepare_runs(ths)
    eff = FlowNonlinearity()
    return runs, eff, Problem(runs, [], [eff])


def test_a_hard_stop_is_found_where_the_referee_clipped_the_spool(stopped):
    runs, eff, pr = stopped
    start = {"supply_pressure": 10 * FLOW_LAW_OFF, "max_opening": 0.6 * STOP}
    theta = np.log([start["supply_pressure"], start["max_opening"]])
    lo, hi = eff.time_range(runs, start, "max_opening")
    assert lo < STOP < hi
    res = fit_in_time(pr, theta, (eff.name, start, {}), "max_opening", lo, hi, seconds=10.0)
    assert res["value"] == pytest.approx(STOP, rel=0.05), res
    assert res["edge"] is None and res["evaluations"] <= 20
    # at the stop the plant follows the referee to near its noise; at the start it does not
    assert res["nrmse"] < 1.3 * res["floor"], res
    far = plant_nrmse(pr, theta, [(eff.name, start, {})], seconds=10.0)
    assert far[0] > 3 * res["nrmse"], (far, res)


def test_a_stop_beyond_the_operating_spool_is_not_searched(stopped):
    runs, eff, _pr = stopped
    reach = max(float(np.max(np.abs(r.samples["s"]))) for r in runs)
    assert eff.time_range(runs, {"max_opening": 1.01 * reach}, "max_opening") is None
    lo, hi = eff.time_range(runs, {"max_opening": STOP}, "supply_pressure")
    assert hi == 10 * FLOW_LAW_OFF and lo > max(float(np.max(np.abs(r.samples["P"]))) for r in runs)
    assert math.isfinite(lo)
