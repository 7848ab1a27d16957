"""Calibration of the table model against measured data, residual diagnosis, and the
search for the effect the nominal model lacks (``docs/calibration.md``).

Typical use::

    from stsi_hil.datafiles import read_data
    from stsi_hil.calibration import prepare_runs, calibrate

    runs = prepare_runs(read_data("run.csv"), table="eerc")
    cal = calibrate(runs)           # fit Ka, Cl, CF·Gp, Td, Ct; try every candidate
    cal.effect, cal.error_before, cal.error_after, cal.as_dict()

Modules: :mod:`~stsi_hil.calibration.loops` (fast closed-loop responses, sampled-data
loop, sensor filter), :mod:`~stsi_hil.calibration.runs` (measured runs),
:mod:`~stsi_hil.calibration.effects` (the candidate library),
:mod:`~stsi_hil.calibration.fit` (least squares, uncertainty),
:mod:`~stsi_hil.calibration.residual` (metrics and tests),
:mod:`~stsi_hil.calibration.discover` (the procedure), :mod:`~stsi_hil.calibration.report`
(plots and reports), :mod:`~stsi_hil.calibration.indicators_fit` (fitting reported
indicators when no curve is available).
"""

from stsi_hil.calibration.discover import Calibration, CandidateResult, calibrate
from stsi_hil.calibration.effects import LIBRARY, Effect, get_effect
from stsi_hil.calibration.fit import DEFAULT_FREE, FitResult, Problem, parse_free, solve
from stsi_hil.calibration.loops import closed_loop, loop_batch
from stsi_hil.calibration.runs import Run, prepare_runs

__all__ = [
    "Calibration",
    "CandidateResult",
    "calibrate",
    "LIBRARY",
    "Effect",
    "get_effect",
    "DEFAULT_FREE",
    "FitResult",
    "Problem",
    "parse_free",
    "solve",
    "closed_loop",
    "loop_batch",
    "Run",
    "prepare_runs",
]
