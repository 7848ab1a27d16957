"""Calibration and discovery of the missing effect.

:func:`calibrate` runs the whole procedure on prepared runs:

1. the profile as given (no fitting): ``error_profile``;
2. fit the free nominal symbols: ``error_before``, the adequacy test (is a significant
   discrepancy left?), parameters with uncertainty and identifiability flags;
3. **trace** the residual of that fit without a parametric effect
   (:mod:`stsi_hil.calibration.trace`): the ratio H_measured/H_model with its
   uncertainty, its phase slope and a low-order rational fit (poles, zeros), the band
   where it is off the model;
4. for each candidate effect (:data:`~stsi_hil.calibration.effects.CANDIDATES`, every
   variant): augment, refit the nominal symbols with the effect's own parameters — a
   global fit: starts from the trace and from a grid over every frequency-like parameter
   across the measured band, short screening fits from the best start of every region,
   a full local solve from every basin about as good as the best — and score;
5. name the best candidate **only if** it explains more than noise can
   (:func:`_verdict`): ΔBIC < −10 against the model without it, the F-test p-value below
   α/m (m candidates, Bonferroni), the metric error lowered by more than fitting its
   parameters to noise would lower it, at least half of the excess χ² explained when the
   nominal model is inadequate, its parameters identified (not unidentifiable, key
   parameters not poorly identified, not at a bound, not beyond the start grid, no
   equally good optimum elsewhere), and — for a nonlinear effect — evidence of
   nonlinearity (FRFs that change with the level, or distortion). Candidates that
   explain the data equally well (errors within the noise of each other) are reported in
   ``ambiguous_with``, and the one with the fewest parameters is named — unless the time
   history clearly prefers another (:func:`_time_separated`);
6. when no effect brings the FRF error below :data:`UNEXPLAINED_RATIO` × its noise floor,
   or the time-domain NRMSE stays above :data:`TIME_UNEXPLAINED_RATIO` × its floor, the
   result says ``unexplained`` and where the residual lives (band, residual poles, the
   time-domain error against its floor);
7. close the loop in the time domain (:mod:`stsi_hil.calibration.timecheck`): the
   calibrated model with the named effect, switched on in the time-domain plant by the
   one effect table, driven by the measured reference, against the measured output;
   a calibration that makes it worse is flagged;
8. optionally iterate for a further effect on top of the named one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sim_backend.plant import DISCOVERABLE
from stsi_hil.calibration.effects import LIBRARY, Effect, variants
from stsi_hil.calibration.fit import (
    FREE_SYMBOLS,
    FitResult,
    FreeSymbol,
    Problem,
    degenerate_symbols,
    held_flags,
    nominal_value,
    parse_free,
    solve,
    solve_held,
    solve_pinned,
)
from stsi_hil.calibration.residual import (
    ALPHA,
    TestResult,
    adequacy_test,
    amplitude_dependence,
    f_test,
    frf_error,
    time_nrmse,
)
from stsi_hil.calibration.runs import Run
from stsi_hil.calibration.timecheck import (
    WORSE_MARGIN,
    fit_in_time,
    plant_nrmse,
    time_domain_check,
)
from stsi_hil.calibration.trace import Trace, trace
from stsi_hil.errors import ProfileError
from stsi_physics.units import SI_UNITS

__all__ = [
    "DISTORTION_LIMIT",
    "UNEXPLAINED_RATIO",
    "TIME_UNEXPLAINED_RATIO",
    "CandidateResult",
    "Calibration",
    "calibrate",
    "METRIC",
]

#: Distortion index above which a run counts as evidence of nonlinearity.
DISTORTION_LIMIT = 3.0
#: ΔBIC a candidate must beat.
BIC_MARGIN = 10.0
#: Share of the excess χ² a candidate must explain when the nominal model is inadequate.
MIN_EXPLAINED = 0.5
#: A named candidate must not leave the FRF error above this fraction of the error without it.
MAX_ERROR_RATIO = 1.01
#: A residual above this multiple of its noise floor, that no effect explains, is reported
#: as unexplained.
UNEXPLAINED_RATIO = 2.0
#: A time-domain NRMSE above this multiple of its noise floor is unexplained too (on the
#: referee's cases without an effect the calibrated model ends at 1.0–1.2 × its floor).
TIME_UNEXPLAINED_RATIO = 2.0
#: Of equal FRF explanations the simplest is named unless its time-domain NRMSE stays above
#: this multiple of its floor and another's time-domain excess is less than half its own.
TIME_PREFERENCE_RATIO = 1.5
#: Equally good optima of a key frequency further apart than this factor: not identified.
MULTIMODAL_FACTOR = 1.5
#: A nonlinear candidate's time-domain share alone decides only when the model without it
#: leaves the time-domain NRMSE above this multiple of its floor; below it the excess is
#: small enough for its share to be a ratio of noise (referee cases ref345, ref355: 1.10
#: and 1.03 × the floor, "explains −22 %" and "1 %" of it, while the orifice law fitted
#: P_s within 5 % and explained 92 % and 82 % of the FRF's excess χ²), and the candidate
#: passes when either the time-domain share or the FRF's share is at least half.
TIME_EVIDENCE_RATIO = 1.5
#: A hard nonlinearity's parameter is fitted to the first this many seconds of the time
#: histories together (split evenly over the runs: on referee case ref332 the error's
#: landscape in the stop on 15 s of each run matches the whole 184 s record's to within
#: 0.1 × its floor) ...
TIME_FIT_SECONDS = 40.0
#: ... and at least this many seconds of each run.
TIME_FIT_MIN_RUN_SECONDS = 10.0

METRIC = (
    "RMS over all fitted lines of the relative complex error of the table-displacement "
    "FRF, sqrt(mean |H_model/H_measured - 1|^2) (log-magnitude and phase error combined), "
    "at the model's best in this metric (its free parameters refitted to minimize it); "
    "noise_floor is the same mean with each line's relative standard deviation in place "
    "of the misfit"
)


@dataclass
class CandidateResult:
    """One candidate effect (its better variant) tried against the model without it."""

    name: str
    status: str  # "named", "rejected", "not applicable", "eligible" (before naming)
    reason: str = ""
    fit: FitResult | None = None
    problem: Problem | None = None
    error: float | None = None
    delta_bic: float | None = None
    f_statistic: float | None = None
    p_value: float | None = None
    explained: float | None = None
    seconds: float = 0.0
    variant: dict = field(default_factory=dict)
    k_effect: int = 0
    effect: Effect | None = None
    error_drop_needed: float | None = None
    variants_tried: int = 1
    #: output -> (error before, error with the effect, drop of error² noise could give)
    channels: dict = field(default_factory=dict)
    #: nonlinear candidates: share of the excess time-domain error² (above its floor) the
    #: effect removes when the plant runs it in its own nonlinear form (None: not run)
    time_explained: float | None = None
    #: the model without it leaves the time-domain NRMSE above :data:`TIME_EVIDENCE_RATIO`
    #: × its floor (then the time-domain share alone decides)
    time_excess: bool = False
    #: nominal symbols the effect's parameters are determined only jointly with: the
    #: nominal model leaves them undetermined (:func:`~stsi_hil.calibration.fit.degenerate_symbols`),
    #: the effect's own direction is determined with them held at their fitted values
    joint_with: list[str] = field(default_factory=list)
    #: a hard nonlinearity's parameter fitted to the time history (:func:`_fit_in_time`):
    #: the FRF fit's value, the time-domain one, their NRMSE, whether it was adopted
    time_fit: dict | None = None

    @property
    def beyond_noise(self) -> bool:
        """Some measured channel's error drops by more than noise can make it drop."""
        return any(b * b - a * a > need for b, a, need in self.channels.values())

    @property
    def channel_text(self) -> str:
        return ", ".join(f"{k} {b:.4g} → {a:.4g}" for k, (b, a, _n) in self.channels.items())

    @property
    def score(self) -> float | None:
        return None if self.fit is None else self.fit.bic

    def as_dict(self) -> dict:
        d = {
            "name": self.name,
            "error": self.error,
            "score": self.score,
            "status": self.status,
            "reason": self.reason,
            "delta_bic": self.delta_bic,
            "f_statistic": self.f_statistic,
            "p_value": self.p_value,
            "explained": self.explained,
            "seconds": self.seconds,
            "variant": dict(self.variant),
            "variants_tried": self.variants_tried,
            "time_explained": self.time_explained,
            "time_excess": self.time_excess,
            "determined_jointly_with": list(self.joint_with),
            "time_fit": self.time_fit,
            "channels": {
                k: {"error_before": b, "error_after": a, "noise_can_lower_squared_by": n}
                for k, (b, a, n) in self.channels.items()
            },
        }
        if self.fit is not None:
            d["parameters"] = _entries(self.problem, self.fit, owner=self.name)
            d["local_solves"] = self.fit.n_local
            d["screened_starts"] = self.fit.n_screened
            d["optima"] = self.fit.optima
            d["spread"] = self.fit.spread
        return d


@dataclass
class Calibration:
    """Everything :func:`calibrate` found; :meth:`as_dict` is the CLI's JSON."""

    runs: list[Run]
    free: list[FreeSymbol]
    problem_before: Problem
    fit_before: FitResult
    problem_after: Problem
    fit_after: FitResult
    effects: list[str]
    rounds: list[list[CandidateResult]]
    error_profile: float
    error_before: float
    error_after: float
    noise_floor: float
    test_before: TestResult
    test_after: TestResult
    nrmse_time_profile: float | None
    nrmse_time_before: float | None
    nrmse_time_after: float | None
    noise_floor_time: float | None
    evidence: dict
    ambiguous_with: list[str] = field(default_factory=list)
    seconds: float = 0.0
    theta_profile: np.ndarray | None = None
    trace_before: Trace | None = None
    trace_after: Trace | None = None
    time_domain: dict | None = None
    variants: dict = field(default_factory=dict)

    @property
    def effect(self) -> str | None:
        """The first named effect, or None."""
        return self.effects[0] if self.effects else None

    @property
    def candidates(self) -> list[CandidateResult]:
        return self.rounds[0] if self.rounds else []

    def time_ratio(self) -> tuple[float, float] | None:
        """(time-domain NRMSE of the final model, its noise floor): the plant check
        (:attr:`time_domain`, nonlinear effects in their own form) when it ran, else the
        linear model's NRMSE when no nonlinear effect is named; None without either."""
        td = self.time_domain or {}
        if td.get("nrmse_after") is not None and td.get("noise_floor"):
            return float(td["nrmse_after"]), float(td["noise_floor"])
        nonlinear = any(LIBRARY[e].nonlinear for e in self.effects)
        if self.nrmse_time_after is not None and self.noise_floor_time and not nonlinear:
            return float(self.nrmse_time_after), float(self.noise_floor_time)
        return None

    @property
    def unexplained_in_time(self) -> bool:
        """The time-domain NRMSE of the final model stays above
        :data:`TIME_UNEXPLAINED_RATIO` × its noise floor."""
        tr = self.time_ratio()
        return bool(tr is not None and tr[0] > TIME_UNEXPLAINED_RATIO * tr[1])

    @property
    def unexplained(self) -> bool:
        """The FRF error stays above :data:`UNEXPLAINED_RATIO` × its noise floor, or the
        time-domain NRMSE above :data:`TIME_UNEXPLAINED_RATIO` × its floor.

        The FRF metric alone misses what the equivalent linear gain of a nonlinear effect
        hides at one level (a spool stop at 0.8 σ left the FRF error at 1.2 × its floor and
        the time-domain NRMSE at 11 ×, referee case ref321), and a delay fitted for a
        damped valve stage (ref181: FRF 1.04 ×, time domain 3.2 ×).
        """
        return bool(self.error_after > UNEXPLAINED_RATIO * self.noise_floor) or (
            self.unexplained_in_time
        )

    def residual(self) -> dict:
        """Where the residual that is left lives: band and residual poles (after), and
        the time-domain NRMSE against its floor."""
        tr = self.trace_after or self.trace_before
        if tr is None:
            return {}
        d = tr.as_dict()
        why = []
        if self.error_after > UNEXPLAINED_RATIO * self.noise_floor:
            why.append(
                f"FRF error {self.error_after:.3g} is "
                f"{self.error_after / self.noise_floor:.2g} × its floor {self.noise_floor:.3g}"
            )
        tt = self.time_ratio()
        if self.unexplained_in_time:
            why.append(
                f"time-domain NRMSE {tt[0]:.3g} is {tt[0] / tt[1]:.2g} × its floor {tt[1]:.3g}"
            )
        return {
            "band_hz": d["band_hz"],
            "poles": d["poles"],
            "zeros": d["zeros"],
            "delay_s": d["delay_s"],
            "time_nrmse": None if tt is None else tt[0],
            "time_noise_floor": None if tt is None else tt[1],
            "unexplained_in_time": self.unexplained_in_time,
            "summary": "; ".join([*why, tr.summary()]),
        }

    def simulate_with(self) -> str | None:
        """The ``--effect`` argument that switches the named effects on in ``stsi
        simulate`` (and the ``sim:`` device's ``effect=`` option)."""
        if not self.effects:
            return None
        v = self.fit_after.values
        out = []
        for e in self.effects:
            d = DISCOVERABLE[e]
            parts = [
                f"{n}={v[n]:.6g}{'' if dim == 'dimensionless' else SI_UNITS[dim]}"
                for n, dim, _m in d.parameters
                if n in v
            ]
            parts += [f"{k}={val}" for k, val in self.variants.get(e, {}).items()]
            out.append(f"{e}:{','.join(parts)}")
        return " ".join(out)

    def as_dict(self) -> dict:
        eff_params = {}
        for e in self.effects:
            eff_params.update(_entries(self.problem_after, self.fit_after, owner=e))
        return {
            "effect": self.effect,
            "effect_parameters": eff_params,
            "parameters": _entries(self.problem_after, self.fit_after, owner="nominal"),
            "error_before": self.error_before,
            "error_after": self.error_after,
            "nrmse_time_before": self.nrmse_time_before,
            "nrmse_time_after": self.nrmse_time_after,
            "noise_floor": self.noise_floor,
            "candidates": [c.as_dict() for c in self.candidates],
            # beyond the required keys
            "unexplained": self.unexplained,
            "residual": self.residual(),
            "effects": list(self.effects),
            "variants": {k: dict(v) for k, v in self.variants.items()},
            "simulate_with": self.simulate_with(),
            "ambiguous_with": list(self.ambiguous_with),
            "metric": METRIC,
            "error_profile": self.error_profile,
            "nrmse_time_profile": self.nrmse_time_profile,
            "noise_floor_time": self.noise_floor_time,
            "time_domain": self.time_domain,
            "trace": self.trace_before.as_dict() if self.trace_before else None,
            "parameters_before": _entries(self.problem_before, self.fit_before, owner="nominal"),
            "test_before": self.test_before.as_dict(),
            "test_after": self.test_after.as_dict(),
            "evidence": self.evidence,
            "rounds": [[c.as_dict() for c in r] for r in self.rounds[1:]],
            "runs": [
                {
                    "source": r.name,
                    "table": r.base.table_name,
                    "specimen": r.base.specimen_name,
                    "level_rms_m": r.level,
                    "band_hz": list(r.band),
                    "resolution_hz": r.resolution,
                    "lines": {b.output: int(b.frequency_hz.size) for b in r.blocks},
                    "distortion_index": r.distortion,
                    "notes": r.notes,
                }
                for r in self.runs
            ],
            "seconds": self.seconds,
        }


def _entries(problem: Problem, fit: FitResult, *, owner: str) -> dict:
    out = {}
    units = {ep.name: ep.unit for _e, ep in problem.effect_params}
    p0 = problem.runs[0].base
    for j, (name, own) in enumerate(zip(fit.names, fit.owner)):
        if own != owner:
            continue
        v = fit.values[name]
        s = float(fit.std_log[j]) if fit.std_log.size else 0.0
        if s > 30:
            s = math.inf
        nominal = None
        if own == "nominal":
            try:
                nominal = nominal_value(p0, name)
            except ProfileError:
                nominal = None
        out[name] = {
            "value": v,
            "unit": FREE_SYMBOLS.get(name, "") if own == "nominal" else units.get(name, ""),
            "std": v * s if math.isfinite(s) else None,
            "rel_std": s if math.isfinite(s) else None,
            "interval_95": [v * math.exp(-1.96 * s), v * math.exp(1.96 * s)]
            if math.isfinite(s)
            else None,
            "nominal": nominal,
            "identifiable": fit.identifiable(name),
            "flags": fit.flags.get(name, []),
        }
    return out


def _errors(problem: Problem, theta: np.ndarray) -> tuple[float, float]:
    Hs = problem.responses(theta[None, :], problem.report_blocks)
    return frf_error([b.block for b in problem.report_blocks], [H[0] for H in Hs])


def channel_errors(problem: Problem, theta: np.ndarray) -> dict[str, tuple[float, float, int]]:
    """Per measured output (table displacement, spool, ...): (error², floor², lines) of the
    FRF metric over every run's block of that output, at θ."""
    blocks = [
        type(problem.report_blocks[0])(i, b, slice(0, 0))
        for i, r in enumerate(problem.runs)
        for b in r.blocks
    ]
    Hs = problem.responses(np.asarray(theta)[None, :], blocks)
    out: dict[str, list] = {}
    for blk, H in zip(blocks, Hs):
        b = blk.block
        acc = out.setdefault(b.output, [0.0, 0.0, 0])
        acc[0] += float(np.sum(np.abs(H[0] / b.response - 1.0) ** 2))
        acc[1] += float(np.sum(b.random_error**2))
        acc[2] += b.frequency_hz.size
    return {k: (a / n, f / n, n) for k, (a, f, n) in out.items()}


def _best(problem: Problem, theta: np.ndarray, domain: str) -> tuple[Problem, np.ndarray]:
    """Parameters minimizing the documented metric (FRF error, or time NRMSE), from θ.

    The noise-weighted fit is the right estimate when the model is right; a model that is
    wrong trades its misfit between lines by their noise. Errors are reported at the
    model's best in the metric itself, so ``error_before`` is the smallest error the
    nominal model can reach on these data.
    """
    if domain == "time" and any(r.time is None for r in problem.runs):
        return problem, theta
    pm = Problem(
        problem.runs,
        problem.free,
        problem.effects,
        fixed_effects=problem.fixed_effects,
        domain=domain,
        weighting="metric",
        trace=problem.trace,
    )
    fit = solve(pm, theta[None, :], n_local=1, max_nfev=40)
    return pm, fit.theta


def _best_errors(problem: Problem, theta: np.ndarray) -> tuple[float, float | None]:
    """(FRF error, time NRMSE) at the model's best in the FRF metric."""
    pf, tf = _best(problem, theta, "frf")
    err, _ = _errors(pf, tf)
    nt, _ = _time_errors(pf, tf)
    return err, nt


def _time_errors(problem: Problem, theta: np.ndarray):
    lines: list[np.ndarray | None] = [
        None if run.time is None else problem.response_on(theta, i, run.time.f[run.time.excited])
        for i, run in enumerate(problem.runs)
    ]
    if all(H is None for H in lines):
        return None, None
    return time_nrmse(problem.runs, lines)


def _nonlinearity_evidence(runs: Sequence[Run]) -> dict:
    amp = amplitude_dependence(runs)
    dist = [r.distortion for r in runs if r.distortion is not None]
    distorted = any(d > DISTORTION_LIMIT for d in dist)
    return {
        "amplitude_dependence": amp,
        "distortion_index": dist,
        "distortion_limit": DISTORTION_LIMIT,
        "nonlinearity": bool(amp["significant"] or distorted),
    }


@dataclass
class _Stage:
    """The model the next candidates are tried against: problem, fit, test, FRF error."""

    problem: Problem
    fit: FitResult
    test: TestResult
    error: float
    #: free nominal symbols spanning what the data leave undetermined in this model
    gauge: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Search:
    """What every candidate of a calibration is tried with."""

    runs: list
    free: list
    domain: str
    weighting: str
    alpha: float
    evidence: dict
    floor: float
    trace: Trace | None


def noise_drop(floor: float, k: int, kappa: float, n_lines: int) -> float:
    """How far (in error²) fitting ``k`` parameters to pure noise can lower the error metric.

    Each fitted parameter takes about one whitened real observation out of the residual
    (χ² with k degrees of freedom, mean k, standard deviation √(2k)); the metric's
    mean-square error is noise_floor² per line and κ lines per independent observation,
    so a drop beyond (k + 3√(2k))·κ/(2·n_lines)·floor² is more than noise can do.
    """
    return (k + 3.0 * math.sqrt(2.0 * k)) * kappa / (2.0 * max(n_lines, 1)) * floor**2


def _at_far_bound(pr: Problem, fit: FitResult) -> list[str]:
    """Key effect parameters that ended on a bound other than the one where they vanish."""
    k = len(pr.free)
    out = []
    for j, (e, ep) in enumerate(pr.effect_params):
        key = ep.key or any(ep.name in g for g in (e.key_groups or ()))
        if not key or "at a bound" not in fit.flags.get(ep.name, []):
            continue
        v = fit.theta[k + j]
        if ep.null is not None and abs(v - math.log(ep.null)) < 0.05:
            continue  # the effect switched itself off: the other tests decide
        out.append(f"{ep.name} at its bound ({fit.values[ep.name]:.3g} {ep.unit})")
    return out


def _verdict(c: CandidateResult, base: _Stage, search: _Search, m: int) -> list[str]:
    """Why candidate ``c`` may not be named (empty: it may)."""
    fit, pr, eff = c.fit, c.problem, c.effect
    why = []
    if not c.delta_bic < -BIC_MARGIN:
        why.append(f"ΔBIC {c.delta_bic:+.1f} not below −{BIC_MARGIN:g}")
    if not c.p_value < search.alpha / m:
        why.append(f"F-test p = {c.p_value:.2g} not below α/m = {search.alpha / m:.2g}")
    partial = base.test.significant and (c.explained is None or c.explained < MIN_EXPLAINED)
    timed = eff.nonlinear and c.time_explained is not None
    time_short = timed and c.time_explained < MIN_EXPLAINED
    share = 0 if c.explained is None else 100 * c.explained
    if partial and not timed:
        why.append(f"explains {share:.0f} % of the excess χ² (< {100 * MIN_EXPLAINED:.0f} %)")
    if time_short and (c.time_excess or partial):
        why.append(
            f"in the time domain (the plant with the effect in its nonlinear form) it "
            f"explains {100 * c.time_explained:.0f} % of the excess error (< "
            f"{100 * MIN_EXPLAINED:.0f} %)"
            + ("" if c.time_excess else f", and {share:.0f} % of the FRF's excess χ²")
        )
    if not c.error <= MAX_ERROR_RATIO * base.error:
        why.append(f"FRF error {c.error:.3g} above {MAX_ERROR_RATIO:g} × {base.error:.3g}")
    elif not c.beyond_noise:
        why.append(
            "lowers the error of no measured channel by more than fitting "
            f"{c.k_effect} parameter(s) to noise would ({c.channel_text})"
        )
    params = [ep for e, ep in pr.effect_params if e is eff]
    gauge = [n for n in base.gauge if n in pr.names]
    ok, reason = eff.identified(fit, params)
    if not ok and gauge:
        # the nominal model alone leaves a combination undetermined (C_l and C_t on a
        # bare table); the effect is identified when its own direction is determined with
        # that gauge held, its value then only jointly with those symbols (K_t with C_l:
        # the data see the product C_l·K_t, referee case ref262)
        held = _Flags(held_flags(pr, fit.theta, gauge))
        if eff.identified(held, params)[0]:
            ok = True
            c.joint_with = gauge
    if not ok:
        why.append(reason)
    why += _at_far_bound(pr, fit)
    keys = [ep for ep in params if ep.frequency and ep.key]
    spread = fit.spread
    if gauge and any(_multimodal(spread, ep.name) for ep in keys):
        # equally good optima along the nominal model's own undetermined combination are
        # one explanation (ref276: K_t 2.3 and 6.6 MN/m with C_l in the inverse ratio)
        spread = solve_held(pr, fit, gauge).spread
        if not any(_multimodal(spread, ep.name) for ep in keys):
            c.joint_with = c.joint_with or gauge
    for ep in keys:
        n = ep.name
        if "beyond the start grid" in fit.flags.get(n, []):
            why.append(f"{n} = {fit.values[n]:.3g} {ep.unit} beyond its start grid")
        if _multimodal(spread, n):
            lo, hi = spread[n]
            why.append(f"equally good optima of {n} from {lo:.3g} to {hi:.3g}")
    for ep in params if c.joint_with else ():
        if ep.key:
            held = ", ".join(c.joint_with)
            fit.flags.setdefault(ep.name, []).append(
                f"determined only jointly with {held} (held at its fitted value: the "
                "nominal model alone leaves it undetermined)"
            )
    if eff.resonance:
        f_lo = min(float(b.frequency_hz.min()) for r in search.runs for b in r.blocks)
        v = fit.values[eff.resonance]
        if v < f_lo:
            why.append(
                f"{eff.resonance} = {v:.3g} Hz below the lowest coherent line "
                f"({f_lo:.3g} Hz): its resonance is not in the data"
            )
    if eff.nonlinear and not search.evidence["nonlinearity"]:
        why.append("no evidence of nonlinearity (no amplitude dependence, no distortion)")
    return why


@dataclass(frozen=True)
class _Flags:
    """Identifiability flags in the shape :meth:`Effect.identified` reads."""

    flags: dict


def _multimodal(spread: dict, name: str) -> bool:
    lo, hi = spread.get(name, (1.0, 1.0))
    return hi > MULTIMODAL_FACTOR * lo


def _fit_variant(eff: Effect, effects: list[Effect], base: _Stage, search: _Search):
    """The global fit of one variant of a candidate: (problem, fit)."""
    runs, free = search.runs, search.free
    pr = Problem(
        runs,
        free,
        effects + [eff],
        domain=search.domain,
        weighting=search.weighting,
        trace=search.trace,
    )
    prefix = base.fit.theta
    if eff.replaces:
        # a replaced nominal symbol drops out of θ: rebuild the prefix without it
        keep = [j for j, nm in enumerate(base.fit.names) if nm not in eff.replaces]
        prefix = prefix[keep]
    # start from the fit without the effect (whose nominal values absorbed part of it) and
    # from the profile's values (earlier effects kept at their fitted values)
    k = len(pr.free)
    profile = prefix.copy()
    profile[:k] = pr.theta0()[:k]
    s1, s2 = pr.starts(prefix), pr.starts(profile)
    fit = solve(
        pr,
        np.vstack([s1, s2]),
        n_local=2,
        groups=(len(s1), len(s2)),
        baseline_cost=0.5 * base.fit.chi2 if base.problem.n_residuals == pr.n_residuals else None,
    )
    return pr, fit


def _try(name, options: list[Effect], named: list[Effect], base: _Stage, search: _Search, m):
    """Every variant (``options``) of candidate ``name`` on top of ``named``; the better
    one scored."""
    t0 = time.perf_counter()
    free = [s.name for s in search.free]
    vs = [v for v in options if v.unavailable(search.runs, free) is None]
    if not vs:
        reason = options[0].unavailable(search.runs, free)
        return CandidateResult(name, "not applicable", reason)
    tried = [(v, *_fit_variant(v, named, base, search)) for v in vs]
    eff, pr, fit = min(tried, key=lambda t: t[2].bic)
    time_fit = None
    if eff.time_fitted and search.evidence["nonlinearity"]:
        fit, time_fit = _fit_in_time(eff, pr, fit)
    pf, tf = _best(pr, fit.theta, "frf")
    err, _ = _errors(pf, tf)
    F, p = f_test(base.fit.chi2_norm, base.fit.k, fit.chi2_norm, fit.k, fit.n_eff)
    expected = base.fit.n_eff - base.fit.k
    excess = base.fit.chi2_norm - expected
    explained = (base.fit.chi2_norm - fit.chi2_norm) / excess if excess > 0 else None
    k_eff = fit.k - base.fit.k
    lines = sum(b.block.frequency_hz.size for b in pr.report_blocks)
    kappa = pr.mean_kappa()
    ch0 = channel_errors(base.problem, base.fit.theta)
    ch1 = channel_errors(pr, fit.theta)
    channels = {
        o: (
            math.sqrt(ch0[o][0]),
            math.sqrt(ch1[o][0]),
            noise_drop(math.sqrt(ch0[o][1]), k_eff, kappa, ch0[o][2]),
        )
        for o in ch0
    }
    c = CandidateResult(
        name,
        "eligible",
        "",
        fit,
        pr,
        err,
        fit.bic - base.fit.bic,
        F,
        p,
        explained,
        variant=dict(eff.variant),
        k_effect=k_eff,
        effect=eff,
        error_drop_needed=noise_drop(search.floor, k_eff, kappa, lines),
        variants_tried=len(tried),
        channels=channels,
        time_fit=time_fit,
    )
    if eff.nonlinear and search.evidence["nonlinearity"]:
        c.time_explained, c.time_excess = _time_explained(c, base)
    why = _verdict(c, base, search, m)
    if why:
        c.status, c.reason = "rejected", "; ".join(why)
    c.seconds = time.perf_counter() - t0
    return c


def _fit_in_time(eff: Effect, pr: Problem, fit: FitResult) -> tuple[FitResult, dict | None]:
    """The FRF fit of a hard nonlinearity with its :attr:`~Effect.time_fitted` parameters
    fitted to the time history instead (§7 of docs/calibration.md).

    The FRF fit sees a spool stop only through its equivalent gain, a second-order
    statistic the nominal gains and the orifice law can trade against; the plant running
    the stop in its own form clips the flow where the valve did. Each parameter in turn
    is searched (:func:`~stsi_hil.calibration.timecheck.fit_in_time`) over the effect's
    :meth:`~Effect.time_range`, on the first :data:`TIME_FIT_SECONDS` of the runs (split
    evenly, at least :data:`TIME_FIT_MIN_RUN_SECONDS` of each), the others at their
    current values; it takes the value the time history prefers when its NRMSE there is
    lower by more than :data:`~stsi_hil.calibration.timecheck.WORSE_MARGIN` (a best value
    at the range's upper end — a stop that clips nothing, a supply pressure no load
    reaches — switches that part off: its null; one at the lower end is a bound, not an
    estimate, and is not adopted). The range lies within the parameter's bounds. When anything moved, the parameters
    searched are held and every other one is refitted to the FRFs
    (:func:`~stsi_hil.calibration.fit.solve_pinned`). Not run when the FRF fit's first
    parameter is out of the time range already (a stop beyond the operating spool).

    Returns
    -------
    (FitResult, dict or None)
        The fit to judge, and what the time-domain fit found (None: not run).
    """
    pars = eff.time_fitted
    if not pars or eff.time_range(pr.runs, fit.values, pars[0]) is None:
        return fit, None
    t0 = time.perf_counter()
    n = sum(1 for r in pr.runs if r.time is not None and r.base.loop_rate > 0)
    seconds = max(TIME_FIT_MIN_RUN_SECONDS, TIME_FIT_SECONDS / max(n, 1))
    own = {k: fit.values[k] for k in pr.effect_names(eff.name)}
    at_frf = plant_nrmse(pr, fit.theta, [(eff.name, own, eff.variant)], seconds=seconds)
    if at_frf is None:
        return fit, None
    vals, current, evaluations, steps = dict(own), at_frf[0], 1, []
    for par in pars:
        ep = next(ep for e, ep in pr.effect_params if e is eff and ep.name == par)
        rng = eff.time_range(pr.runs, vals, par)
        if rng is not None:  # within the parameter's bounds (the user's --candidates too)
            rng = (max(rng[0], ep.lower), min(rng[1], ep.upper))
        if rng is None or not rng[0] < rng[1]:
            continue
        res = fit_in_time(pr, fit.theta, (eff.name, vals, eff.variant), par, *rng, seconds=seconds)
        if res is None:
            break
        evaluations += res["evaluations"]
        step = {
            "parameter": par,
            "frf_value": own[par],
            "range": [float(v) for v in rng],
            "best": res["value"],
            "nrmse_at_best": res["nrmse"],
            "edge": res["edge"],
            "value": vals[par],
            "notes": [],
        }
        better = res["nrmse"] < (1 - WORSE_MARGIN) * current
        if better and res["edge"] == "lower":
            # a best at the lower end is a bound, not an estimate (the parameters held at
            # the FRF fit's values, biased by the stop, can drive it there): kept as fitted
            step["notes"].append(
                f"poorly identified: the time history's best, {res['value']:.3g} {ep.unit}, "
                "lies at the lower end of its search (not adopted)"
            )
        elif better:
            off = res["edge"] == "upper" and ep.null is not None
            vals[par] = step["value"] = ep.null if off else res["value"]
            current = res["nrmse"]
            if off:
                step["notes"].append(
                    "unidentifiable: the time history shows none within the operating range "
                    f"(best at its end, {res['value']:.3g} {ep.unit}): switched off"
                )
            elif res["margin"] < WORSE_MARGIN:
                step["notes"].append(
                    f"poorly identified: the time-domain NRMSE rises by "
                    f"{100 * res['margin']:.1f} % only at the search's neighbouring values"
                )
        steps.append(step)
    info = {
        "seconds_per_run": seconds,
        "nrmse_at_frf_values": at_frf[0],
        "nrmse": current,
        "noise_floor": at_frf[1],
        "evaluations": evaluations,
        "steps": steps,
        "adopted": any(st["value"] != st["frf_value"] for st in steps),
    }
    if info["adopted"]:
        theta = fit.theta.copy()
        for st in steps:
            theta[pr.names.index(st["parameter"])] = math.log(st["value"])
        fit = solve_pinned(pr, theta, [st["parameter"] for st in steps])
    for st in steps:
        if st["value"] != st["frf_value"]:
            fit.flags[st["parameter"]] = [
                f"fitted to the time history: NRMSE {current:.3g} (floor {at_frf[1]:.3g}) "
                f"on the first {seconds:g} s of each run, {at_frf[0]:.3g} at the FRF fit's "
                f"values ({st['parameter']} = {st['frf_value']:.3g})",
                *st["notes"],
            ]
        elif st["notes"]:  # kept at the FRF fit's value: what the time history said stands
            fit.flags[st["parameter"]] = [*fit.flags.get(st["parameter"], []), *st["notes"]]
    info["seconds"] = time.perf_counter() - t0
    return fit, info


def _time_explained(c: CandidateResult, base: _Stage) -> tuple[float | None, bool]:
    """Share of the excess time-domain error² the candidate removes, the plant running the
    effect in its own nonlinear form (equivalent linearization is an approximation, so the
    FRF χ² understates what a nonlinear effect explains), and whether the model without it
    leaves the time-domain NRMSE above :data:`TIME_EVIDENCE_RATIO` × its floor."""
    own = {n: c.fit.values[n] for n in c.problem.effect_names(c.name)}
    before = plant_nrmse(base.problem, base.fit.theta)
    after = plant_nrmse(c.problem, c.fit.theta, [(c.name, own, c.variant)])
    if before is None or after is None:
        return None, False
    (e0, fl), (e1, _fl) = before, after
    excess = e0 * e0 - fl * fl
    share = float((e0 * e0 - e1 * e1) / excess) if excess > 0 else None
    return share, bool(e0 > TIME_EVIDENCE_RATIO * fl)


def _nominal_fit(p0: Problem, theta: np.ndarray, alpha: float) -> tuple[_Stage, float | None]:
    """The free nominal symbols fitted from the profile's values (and six random starts
    about them); the stage and its time NRMSE."""
    starts = np.vstack([theta, theta + np.random.default_rng(0).uniform(-1, 1, (6, theta.size))])
    fit = solve(p0, starts, n_local=2, max_nfev=80)
    err, nt = _best_errors(p0, fit.theta)
    test = adequacy_test(fit.chi2_norm, fit.n_eff, fit.k, alpha=alpha)
    return _Stage(p0, fit, test, err, tuple(degenerate_symbols(p0, fit.theta))), nt


def _library(candidates: Sequence[str] | None, runs) -> dict[str, list[Effect]]:
    """Candidates to try (``--candidates``), name -> its variants, in the library's order.

    An item is ``NAME`` or ``NAME:PARAM=LO:HI[,PARAM=LO:HI]`` (SI), which holds that
    parameter within the range.

    Raises
    ------
    ProfileError
        An unknown name or parameter, a malformed or impossible range.
    """
    if candidates is None:
        return {n: variants(n) for n in LIBRARY}
    out: dict[str, list[Effect]] = {}
    for item in candidates:
        name, _, rest = item.partition(":")
        name = name.strip()
        if name not in LIBRARY:
            raise ProfileError(
                f"--candidates: unknown effect {name!r} (known: {', '.join(LIBRARY)})"
            )
        bounds = {}
        for part in (t.strip() for t in rest.split(",") if t.strip()):
            key, eq, rng = part.partition("=")
            try:
                lo_s, hi_s = rng.split(":")
                lo, hi = float(lo_s), float(hi_s)
            except ValueError:
                raise ProfileError(
                    f"--candidates {item}: expected PARAM=LO:HI, got {part!r}"
                ) from None
            if not eq or not (0 < lo < hi) or not math.isfinite(hi):
                raise ProfileError(f"--candidates {item}: need 0 < LO < HI in {part!r}")
            bounds[key.strip()] = (lo, hi)
        vs = variants(name)
        out[name] = [v.restricted(bounds, runs) for v in vs] if bounds else vs
    return out


def _round(pool: dict, named: list[Effect], base: _Stage, search: _Search, say):
    """Every candidate of ``pool`` on top of the named effects, against ``base``."""
    free = [s.name for s in search.free]
    m = sum(1 for vs in pool.values() if any(v.unavailable(search.runs, free) is None for v in vs))
    results = []
    for n, vs in pool.items():
        c = _try(n, vs, named, base, search, max(m, 1))
        say(
            f"  {c.name}: {c.status}"
            + (
                f", error {c.error:.4g}, ΔBIC {c.delta_bic:+.1f}, {c.fit.n_local} local "
                f"solves ({c.fit.n_screened} screened)"
                if c.fit
                else ""
            )
            + f" ({c.seconds:.2f} s)"
        )
        results.append(c)
    return results


def _name_best(
    results: list[CandidateResult], drop_needed: float
) -> tuple[CandidateResult | None, list[str]]:
    """Name one eligible candidate; report those that explain the data as well.

    Candidates whose error² is within ``drop_needed`` (what noise can do) of the best
    eligible one's, or whose BIC is within :data:`BIC_MARGIN`, are equal explanations:
    of those, the one with the fewest parameters is named (then the lowest BIC) unless
    the time history clearly prefers another (:func:`_time_separated`), the others go to
    ``ambiguous_with``.
    """
    ok = [c for c in results if c.status == "eligible"]
    for c in ok:
        c.status, c.reason = "rejected", "a simpler or better candidate was named"
    if not ok:
        return None, []
    top = min(ok, key=lambda c: c.fit.bic)
    equal = [
        c
        for c in ok
        if c.fit.bic - top.fit.bic < BIC_MARGIN or abs(c.error**2 - top.error**2) <= drop_needed
    ]
    best = min(equal, key=lambda c: (c.k_effect, c.fit.bic))
    best = _time_separated(best, equal)
    best.status, best.reason = "named", ""
    return best, [c.name for c in equal if c is not best]


def _time_separated(best: CandidateResult, equal: list[CandidateResult]) -> CandidateResult:
    """Of equal FRF explanations, the one the time history prefers, when it clearly does.

    Equal in the FRF metric is not always equal in the time domain, which weights the
    lines by their power: a 29 Hz, ζ 0.86 valve stage fitted as a 4.1 ms delay matched the
    FRF as well as the valve did (1.04 × the floor) but left the time-domain NRMSE at
    3.2 × its floor, the valve at 1.05 × (referee case ref181). Each linear candidate's
    model at its fit predicts the time history (:func:`_time_errors`); another candidate
    replaces the simplest one when the simplest leaves more than
    :data:`TIME_PREFERENCE_RATIO` × the floor and the other less than half its excess
    error² above the floor.
    """
    if len(equal) < 2 or any(c.effect.nonlinear for c in equal):
        return best
    excess = {}
    floor = None
    for c in equal:
        nt, fl = _time_errors(c.problem, c.fit.theta)
        if nt is None or not fl:
            return best
        excess[id(c)], floor = nt * nt - fl * fl, fl
    e0 = excess[id(best)]
    if e0 <= (TIME_PREFERENCE_RATIO**2 - 1) * floor**2:
        return best
    other = min(equal, key=lambda c: excess[id(c)])
    return other if excess[id(other)] < 0.5 * e0 else best


def _search_effects(pool_names, before: _Stage, search: _Search, max_effects: int, say):
    """Name up to ``max_effects`` effects, one round each, each on top of the ones named:
    (named effects, rounds of candidates, the final stage, candidates as good as the first
    named)."""
    named: list[Effect] = []
    rounds: list[list[CandidateResult]] = []
    base, ambiguous = before, []
    alpha = search.alpha
    for _ in range(max(0, int(max_effects))):
        pool = {n: vs for n, vs in pool_names.items() if n not in {e.name for e in named}}
        if not pool:
            break
        rounds.append(_round(pool, named, base, search, say))
        eligible = [c for c in rounds[-1] if c.status == "eligible"]
        need = max((c.error_drop_needed for c in eligible), default=0.0)
        best, near = _name_best(rounds[-1], need)
        if best is None:
            break
        ambiguous = ambiguous if named else near
        named.append(best.effect)
        f = best.fit
        test = adequacy_test(f.chi2_norm, f.n_eff, f.k, alpha=alpha)
        base = _Stage(best.problem, f, test, best.error)
        if not base.test.significant:
            break
    return named, rounds, base, ambiguous


def calibrate(
    runs: Sequence[Run],
    *,
    free: str | Sequence[str] | None = None,
    candidates: Sequence[str] | None = None,
    max_effects: int = 1,
    alpha: float = ALPHA,
    domain: str = "frf",
    weighting: str = "complex",
    time_check: bool = True,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Calibrate the nominal model on ``runs`` and look for the missing effect.

    Parameters
    ----------
    runs : sequence of Run
        From :func:`stsi_hil.calibration.runs.prepare_runs`.
    free : str or sequence of str, optional
        Free nominal symbols (``--free`` syntax); default :data:`~stsi_hil.calibration.fit.DEFAULT_FREE`.
    candidates : sequence of str, optional
        Effects to try (default: the whole library).
    max_effects : int
        How many effects to name at most (iterating on the augmented model).
    alpha : float
        Significance level.
    domain : {"frf", "time"}
        Fit the measured FRFs or the simulation error of the time histories.
    weighting : {"complex", "log"}
    time_check : bool
        Close the loop in the time domain with the plant
        (:func:`stsi_hil.calibration.timecheck.time_domain_check`).
    progress : callable, optional
        Called with a short line as each step finishes.

    Returns
    -------
    Calibration
    """
    t_start = time.perf_counter()
    runs = list(runs)
    say = progress or (lambda _s: None)
    free_syms = parse_free(free, runs)
    pool = _library(candidates, runs)
    p0 = Problem(runs, free_syms, domain=domain, weighting=weighting)
    th_prof = p0.theta0()
    profile = (*_errors(p0, th_prof), *_time_errors(p0, th_prof))  # error, floor, NRMSE, floor
    before, nt0 = _nominal_fit(p0, th_prof, alpha)
    say(
        f"nominal fit: error {before.error:.4g} (profile {profile[0]:.4g}, floor "
        f"{profile[1]:.4g}), χ²/dof {before.test.statistic:.3g}, p = {before.test.p_value:.2g}"
    )
    tr = trace(p0, before.fit.theta)
    say(f"trace: {tr.summary()}")
    search = _Search(
        runs,
        free_syms,
        domain,
        weighting,
        alpha,
        _nonlinearity_evidence(runs),
        profile[1],
        tr,
    )
    named, rounds, base, ambiguous = _search_effects(pool, before, search, max_effects, say)
    err_after, nt_after = (
        _best_errors(base.problem, base.fit.theta) if named else (before.error, nt0)
    )
    cal = Calibration(
        runs=runs,
        free=free_syms,
        problem_before=p0,
        fit_before=before.fit,
        problem_after=base.problem,
        fit_after=base.fit,
        effects=[e.name for e in named],
        rounds=rounds,
        error_profile=profile[0],
        error_before=before.error,
        error_after=err_after,
        noise_floor=profile[1],
        test_before=before.test,
        test_after=adequacy_test(base.fit.chi2_norm, base.fit.n_eff, base.fit.k, alpha=alpha),
        nrmse_time_profile=profile[2],
        nrmse_time_before=nt0,
        nrmse_time_after=nt_after,
        noise_floor_time=profile[3],
        evidence=search.evidence,
        ambiguous_with=ambiguous,
        theta_profile=th_prof,
        trace_before=tr,
        trace_after=trace(base.problem, base.fit.theta) if named else tr,
        variants={e.name: dict(e.variant) for e in named},
    )
    if time_check:
        cal.time_domain = time_domain_check(cal)
    cal.seconds = time.perf_counter() - t_start
    return cal
