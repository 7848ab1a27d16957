"""The loop closed in the time domain: the calibrated model, with the named effect switched
on in the time-domain plant, driven by the measured reference, against the measured output.

The frequency-domain fit judges a model by its FRF; a person judges it by the time
history it predicts. :func:`time_domain_check` runs :func:`sim_backend.plant.simulate_closed_loop`
(the thesis' digital P loop around the plant, RK4 at ≥ 10 kHz) on each run's own reference
three times — the profile as given, the calibrated nominal model, and the calibrated model
with the named effects applied through the one effect table
(:data:`sim_backend.plant.DISCOVERABLE`, nonlinear effects in their own nonlinear form, not
linearized) — and compares the simulated table displacement with the measured one:

    NRMSE = sqrt(Σ (x − x̂)² / Σ (x − x̄)²)   over the samples of every run,

with the measurement-noise floor sqrt(noise variance / Σ (x − x̄)²/n) beside it. A
calibration whose NRMSE after exceeds the one before (or the profile's) by more than
:data:`WORSE_MARGIN` is flagged ``worsened``.

A log taken every k-th loop period (``fs`` = loop rate / k) is upsampled to the loop rate
by a band-limited polyphase filter and the plant's output compared at the log's instants.
The plant applies a computation delay in whole control periods and a transport delay in
whole internal steps: their sum is applied as one delay, rounded to the nearest internal
step (reported as ``delay_rounding_s``, at most half a step).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, signal

from sim_backend.plant import PlantEffects, apply_effect, simulate_closed_loop
from stsi_hil.errors import ModelError, ProfileError
from stsi_physics.parameters import SystemParameters

__all__ = ["time_domain_check", "plant_nrmse", "fit_in_time", "WORSE_MARGIN", "INTERNAL_RATE"]

#: Relative increase of the NRMSE that counts as worse.
WORSE_MARGIN = 0.02
#: Lowest internal rate of the plant (Hz).
INTERNAL_RATE = 10_000.0


def _signals(run) -> tuple[np.ndarray, np.ndarray]:
    td = run.time
    r = np.fft.irfft(td.R, td.n_fft)[: td.n]
    x = np.fft.irfft(td.X, td.n_fft)[: td.n]
    return r, x


def _upsampling(run) -> int:
    """Loop periods per logged sample (a log may be decimated from the loop rate).

    Raises
    ------
    ModelError
        When the loop rate is not a whole multiple of the log's sample rate.
    """
    k = run.base.loop_rate / run.time.fs
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise ModelError(
            f"the log's {run.time.fs:g} Hz is not the loop's {run.base.loop_rate:g} Hz "
            "divided by a whole number"
        )
    return int(round(k))


def _simulate(
    p: SystemParameters, eff: PlantEffects, r: np.ndarray, k: int = 1
) -> tuple[np.ndarray, float]:
    """Plant displacement for reference ``r`` logged every ``k`` loop periods (upsampled to
    the loop rate by a band-limited polyphase filter, the output taken back at the log's
    instants), and the delay rounding (s)."""
    if k > 1:
        r = signal.resample_poly(r, k, 1)
    T = 1.0 / p.loop_rate
    nsub = max(1, math.ceil(T * INTERNAL_RATE - 1e-9))
    h = T / nsub
    total = p.delay + p.effective_computation_delay
    steps = round(total / h)
    q = p.with_(delay=steps * h, computation_delay=0.0)
    out = simulate_closed_loop(
        q, r, effects=eff, internal_rate=nsub / T, control_period=T, computation_delay=0.0
    )
    return out["table_displacement"][::k], steps * h - total


def time_domain_check(cal) -> dict | None:
    """Time-domain NRMSE of the profile, the calibrated nominal model and the model with the
    named effects (module docstring); None without time histories.

    Returns
    -------
    dict
        ``simulator``, ``nrmse_profile``, ``nrmse_before``, ``nrmse_after``,
        ``noise_floor``, ``worsened`` (after worse than before), ``worse_than_profile``
        (the calibrated model, with the effect, worse than the profile), ``effects`` (what
        was switched on, with the ``--effect`` text), ``delay_rounding_s``, or ``error``
        when the plant could not run it.
    """
    idx = [i for i, r in enumerate(cal.runs) if r.time is not None and r.base.loop_rate > 0]
    if not idx:
        return None
    err = {"profile": [], "before": [], "after": []}
    dev, noise, rounding = [], 0.0, 0.0
    values = cal.fit_after.values
    try:
        for i in idx:
            run = cal.runs[i]
            r, x = _signals(run)
            k = _upsampling(run)
            models = {
                "profile": (run.base, PlantEffects()),
                "before": (
                    cal.problem_before.nominal_system(cal.fit_before.theta, i),
                    PlantEffects(),
                ),
            }
            p = cal.problem_after.nominal_system(cal.fit_after.theta, i)
            eff = PlantEffects()
            for name in cal.effects:
                own = {n: values[n] for n in cal.problem_after.effect_names(name)}
                p, eff = apply_effect(p, eff, name, own, **cal.variants.get(name, {}))
            models["after"] = (p, eff)
            for key, (q, e) in models.items():
                if key == "after" and not cal.effects:  # the same model as before
                    err[key].append(err["before"][-1])
                    continue
                xs, dr = _simulate(q, e, r, k)
                err[key].append(x - xs)
                rounding = max(rounding, abs(dr))
            dev.append(x - x.mean())
            noise += run.time.noise_var * run.time.n
    except (ModelError, ProfileError, FloatingPointError) as exc:
        return {"simulator": "sim_backend.plant", "error": str(exc)}
    d = np.concatenate(dev)
    ss = float(d @ d)

    def nr(key):
        e = np.concatenate(err[key])
        return float(math.sqrt(float(e @ e) / ss)) if ss > 0 else math.inf

    out = {
        "simulator": "sim_backend.plant (RK4, nonlinear effects in their own form)",
        "nrmse_profile": nr("profile"),
        "nrmse_before": nr("before"),
        "nrmse_after": nr("after"),
        "noise_floor": math.sqrt(noise / ss) if ss > 0 else None,
        "effects": cal.simulate_with(),
        "delay_rounding_s": rounding,
    }
    out["worsened"] = bool(out["nrmse_after"] > (1 + WORSE_MARGIN) * out["nrmse_before"])
    out["worse_than_profile"] = bool(out["nrmse_after"] > (1 + WORSE_MARGIN) * out["nrmse_profile"])
    return out


def plant_nrmse(
    problem, theta: np.ndarray, effects=(), *, seconds: float | None = None
) -> tuple[float, float] | None:
    """Time-domain NRMSE of ``problem``'s nominal model at ``theta`` with ``effects``
    ((name, values, variant) each, switched on in the plant by the effect table), and its
    noise floor; None when the runs have no time history or the plant cannot run it.

    ``seconds`` limits the comparison to the first ``seconds`` of each run (the plant
    started from rest at the record's start, as for the whole record): a cheaper error
    for a search, the whole record for a verdict."""
    idx = [i for i, r in enumerate(problem.runs) if r.time is not None and r.base.loop_rate > 0]
    if not idx:
        return None
    num = ss = noise = 0.0
    try:
        for i in idx:
            run = problem.runs[i]
            r, x = _signals(run)
            if seconds is not None:
                m = max(2, min(x.size, int(round(seconds * run.time.fs))))
                r, x = r[:m], x[:m]
            p, eff = problem.nominal_system(theta, i), PlantEffects()
            for name, values, variant in effects:
                p, eff = apply_effect(p, eff, name, values, **variant)
            xs, _dr = _simulate(p, eff, r, _upsampling(run))
            e, d = x - xs, x - x.mean()
            num += float(e @ e)
            ss += float(d @ d)
            noise += run.time.noise_var * x.size
    except (ModelError, ProfileError, FloatingPointError):
        return None
    if ss <= 0:
        return None
    return math.sqrt(num / ss), math.sqrt(noise / ss)


def fit_in_time(
    problem,
    theta: np.ndarray,
    effect: tuple[str, dict, dict],
    parameter: str,
    lower: float,
    upper: float,
    *,
    seconds: float | None = None,
    n_grid: int = 6,
    xatol: float = 0.02,
) -> dict | None:
    """One effect parameter fitted to the time history: the value in [``lower``,
    ``upper``] that minimizes the time-domain NRMSE of ``problem``'s nominal model at
    ``theta`` with ``effect`` ((name, values, variant), ``parameter`` varied) switched on
    in the plant, on the first ``seconds`` of each run (:func:`plant_nrmse`).

    A hard nonlinearity (a spool stop) clips the signal at its level: the error is sharp
    in it where an equivalent gain is not. The search: ``n_grid`` log-spaced values, then a
    bounded scalar minimization (in log) between the best one's neighbours, to ``xatol``
    (≈ relative).

    Returns
    -------
    dict or None
        ``value``, ``nrmse`` and ``floor`` at it, ``edge`` (``"lower"``/``"upper"`` when the
        best value lies at that end of the range, else None), ``margin`` (relative NRMSE
        rise from the best value to the better of its grid neighbours), ``evaluations``;
        None when the plant cannot run it.
    """
    name, values, variant = effect
    floor = [None]
    count = [0]

    def err(logv: float) -> float:
        count[0] += 1
        out = plant_nrmse(
            problem,
            theta,
            [(name, {**values, parameter: math.exp(logv)}, variant)],
            seconds=seconds,
        )
        if out is None:
            return math.inf
        floor[0] = out[1]
        return out[0]

    grid = np.linspace(math.log(lower), math.log(upper), max(3, n_grid))
    errs = np.array([err(g) for g in grid])
    if not np.isfinite(errs).any():
        return None
    i = int(np.argmin(errs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = optimize.minimize_scalar(
        err, bounds=(a, b), method="bounded", options={"xatol": xatol, "maxiter": 8}
    )
    best_x, best_e = (float(res.x), float(res.fun)) if res.fun < errs[i] else (grid[i], errs[i])
    nb = [errs[j] for j in (i - 1, i + 1) if 0 <= j < grid.size]
    edge = None
    if best_x - grid[0] < 0.5 * (grid[1] - grid[0]):
        edge = "lower"
    elif grid[-1] - best_x < 0.5 * (grid[1] - grid[0]):
        edge = "upper"
    return {
        "value": math.exp(best_x),
        "nrmse": best_e,
        "floor": floor[0],
        "edge": edge,
        "margin": float(min(nb) / best_e - 1.0) if best_e > 0 else math.inf,
        "evaluations": count[0],
    }
