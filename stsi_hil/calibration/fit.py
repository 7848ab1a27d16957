"""Fit model parameters to measured runs: log-parameters with bounds, Jacobian uncertainty,
identifiability flags.

The residual of one FRF line is the complex misfit whitened by the line's standard
deviation, (H_model − H_measured)/σ, its real and imaginary parts two residuals
(``weighting="complex"``; the maximum-likelihood criterion for Gaussian estimation noise).
``weighting="log"`` uses log(H_model/H_measured)·|H|/σ instead — log-magnitude and phase,
each weighted by the same random error; it is more forgiving of a gross misfit near a
deep notch. ``weighting="metric"`` is the unweighted error of the documented metric
(:mod:`stsi_hil.calibration.residual`) on the table-displacement FRFs (or, in the time
domain, the simulation error): its minimum is the best the model can do in that metric. In the time domain (``domain="time"``) the residual is the simulation error
of the model driven by the measured reference, evaluated line by line on the zero-padded
DFT of the record (Parseval: the same sum of squares as in time) and whitened by the
measured noise spectrum.

Parameters are fitted as θ = ln(value) (or ln(factor) of the nominal value) with
:func:`scipy.optimize.least_squares` (trust region reflective, bounds), from the best of
several start points evaluated as one batch. The covariance of θ is
κ·s²·(JᵀJ)⁻¹ with J the Jacobian of the whitened residual, s² the larger of the expected
and the observed residual mean square and κ the line-correlation factor.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from stsi_hil.calibration.effects import Effect
from stsi_hil.calibration.loops import closed_loop_outputs, loop_batch
from stsi_hil.calibration.runs import Run
from stsi_hil.errors import InputDataError, ModelError, ProfileError
from stsi_hil.frf import FRF
from stsi_physics.parameters import SystemParameters
from stsi_physics.profiles import TABLE_KEYS
from stsi_physics.units import SI_UNITS

__all__ = [
    "DEFAULT_FREE",
    "FREE_SYMBOLS",
    "FreeSymbol",
    "nominal_value",
    "parse_free",
    "Problem",
    "FitResult",
    "solve",
    "jacobian",
    "degenerate_symbols",
    "held_flags",
    "solve_held",
    "solve_pinned",
]

_SQRT2 = math.sqrt(2.0)

#: Default free parameters: K_a, C_l, loop gain CF·G_p (as G_p), T_d, C_t.
DEFAULT_FREE = ("Ka", "Cl", "Gp", "Td", "Ct")

#: Symbols that may be freed: name -> SI unit. Specimen symbols act on an SDOF specimen
#: (Mst, Kst, Cst) or scale the matrices of an MDOF one (Ms, Ks, Cs).
FREE_SYMBOLS: dict[str, str] = {}
for _sec in ("parameters", "controller", "options"):
    for _k, (_dim, _req, _m) in TABLE_KEYS[_sec].items():
        if _k != "Kt_reference":
            FREE_SYMBOLS[_k] = SI_UNITS[_dim]
FREE_SYMBOLS.update(
    {"added_mass": "kg", "Mst": "kg", "Kst": "N/m", "Cst": "N*s/m", "Ms": "1", "Ks": "1", "Cs": "1"}
)

# default absolute bounds for symbols whose nominal value is 0 (SI)
_ZERO_BOUNDS = {
    "Kt": (1e2, 1e11),
    "delay": (1e-5, 0.2),
    "valve_fn": (0.5, 5000.0),
    "Mf": (1.0, 1e7),
    "Kf": (1e3, 1e12),
    "Cf": (1.0, 1e9),
    "added_mass": (1.0, 1e7),
    "computation_delay": (1e-5, 0.1),
    "Ct": (1.0, 1e9),
    "Cl": (1e-16, 1e-8),
}


@dataclass(frozen=True)
class FreeSymbol:
    """A nominal symbol to fit.

    Attributes
    ----------
    name : str
    factor : bool
        True: fitted as a factor on each run's nominal value (nominal > 0); False: an
        absolute SI value (nominal 0).
    lower, upper : float
        Bounds: factors, or SI values when ``factor`` is False.
    """

    name: str
    factor: bool
    lower: float
    upper: float


def nominal_value(p: SystemParameters, name: str) -> float:
    """The value a free symbol starts from in configuration ``p`` (SI; 1 for a matrix
    scale)."""
    if name in ("Mst", "Kst", "Cst"):
        if p.n_dof != 1:
            raise ProfileError(
                f"--free {name}: needs an SDOF specimen (use Ms/Ks/Cs to scale an MDOF one)"
            )
        return float({"Mst": p.Ms, "Kst": p.Ks, "Cst": p.Cs}[name][0, 0])
    if name in ("Ms", "Ks", "Cs"):
        if p.n_dof == 0:
            raise ProfileError(f"--free {name}: the configuration has no flexible specimen")
        return 1.0
    if name == "computation_delay":
        return p.effective_computation_delay
    return float(getattr(p, name))


def parse_free(spec: str | Sequence[str] | None, runs: Sequence[Run]) -> list[FreeSymbol]:
    """Read ``--free`` items: ``NAME`` or ``NAME=LO:HI``.

    Bounds are factors of the nominal value (default 1/20..20, T_d 1/50..50); for a symbol
    whose nominal value is 0 they are SI values (defaults per symbol).

    Raises
    ------
    ProfileError
        Unknown symbol or malformed bounds.
    """
    if spec is None:
        items = list(DEFAULT_FREE)
    elif isinstance(spec, str):
        items = [s for s in (t.strip() for t in spec.split(",")) if s]
    else:
        items = [s.strip() for it in spec for s in it.split(",") if s.strip()]
    p = runs[0].base
    out: list[FreeSymbol] = []
    seen = set()
    for it in items:
        name, _, rng = it.partition("=")
        name = name.strip()
        if name == "CF*Gp":
            name = "Gp"
        if name not in FREE_SYMBOLS:
            raise ProfileError(
                f"--free: unknown symbol {name!r} (known: {', '.join(FREE_SYMBOLS)})"
            )
        if name in seen:
            raise ProfileError(f"--free: {name} given twice")
        seen.add(name)
        nom = nominal_value(p, name)
        factor = nom > 0
        if rng:
            try:
                lo_s, hi_s = rng.split(":")
                lo, hi = float(lo_s), float(hi_s)
            except ValueError:
                raise ProfileError(f"--free {it}: bounds must be LO:HI numbers") from None
            if not (0 < lo < hi) or not math.isfinite(hi):
                raise ProfileError(f"--free {it}: need 0 < LO < HI")
        elif factor:
            lo, hi = (1 / 50, 50.0) if name == "Td" else (1 / 20, 20.0)
        else:
            lo, hi = _ZERO_BOUNDS.get(name, (1e-6, 1e6))
        if name == "Td" and p.valve_fn > 0:
            continue  # the second-order valve does not use Td
        out.append(FreeSymbol(name, factor, lo, hi))
    return out


@dataclass
class _Blk:
    """One FRF of one run in the residual vector (slice ``sl``); a time-domain block also
    holds the reference and response DFTs and σ of the response on its lines."""

    run: int
    block: FRF
    sl: slice
    R: np.ndarray | None = None
    X: np.ndarray | None = None
    sigma_x: np.ndarray | None = None


class Problem:
    """Free nominal symbols plus (optionally) one or more effects, against measured runs.

    Parameters
    ----------
    runs : sequence of Run
    free : sequence of FreeSymbol
    effects : sequence of Effect
        Augmentations, applied in order; their parameters follow the nominal ones in θ.
    fixed : dict, optional
        Effect parameter values held fixed (from an earlier iteration), name -> SI.
    domain : {"frf", "time"}
    weighting : {"complex", "log", "metric"}
    trace : stsi_hil.calibration.trace.Trace, optional
        The residual trace whose frequencies and phase slope seed the effects' starts.
    """

    def __init__(
        self,
        runs: Sequence[Run],
        free: Sequence[FreeSymbol],
        effects: Sequence[Effect] = (),
        *,
        fixed_effects: Sequence[tuple[Effect, dict]] = (),
        domain: str = "frf",
        weighting: str = "complex",
        trace=None,
    ):
        if domain not in ("frf", "time"):
            raise ModelError(f"unknown fit domain {domain!r} (frf or time)")
        if weighting not in ("complex", "log", "metric"):
            raise ModelError(f"unknown weighting {weighting!r} (complex, log or metric)")
        self.runs = list(runs)
        self.effects = list(effects)
        self.fixed_effects = list(fixed_effects)
        drop = {s for e in self.effects for s in e.replaces}
        self.free = [s for s in free if s.name not in drop]
        self.domain = domain
        self.weighting = weighting
        self.names: list[str] = [s.name for s in self.free]
        self.owner: list[str] = ["nominal"] * len(self.free)
        lo = [math.log(s.lower) for s in self.free]
        hi = [math.log(s.upper) for s in self.free]
        self.effect_params = []
        self.trace = trace
        self._eparams = {e.name: e.bounded_parameters(self.runs, trace) for e in self.effects}
        for e in self.effects:
            for ep in self._eparams[e.name]:
                self.effect_params.append((e, ep))
                self.names.append(ep.name)
                self.owner.append(e.name)
                lo.append(math.log(ep.lower))
                hi.append(math.log(ep.upper))
        self.lower = np.array(lo)
        self.upper = np.array(hi)
        self.fit_blocks: list[_Blk] = []
        self.report_blocks: list[_Blk] = []
        n = 0
        for i, run in enumerate(self.runs):
            blocks = list(run.blocks)
            if domain == "time":
                if run.time is None:
                    raise InputDataError(f"{run.name}: a time-domain fit needs a time history")
                blocks = [_time_block(i, run)]
            else:
                chosen = [run.blocks[0]] if weighting == "metric" else run.blocks
                blocks = [_Blk(i, b, slice(0, 0)) for b in chosen]
            for b in blocks:
                m = 2 * b.block.frequency_hz.size
                b.sl = slice(n, n + m)
                self.fit_blocks.append(b)
                n += m
            self.report_blocks.append(_Blk(i, run.blocks[0], slice(0, 0)))
        self.n_residuals = n
        if weighting == "metric":
            # normalize so that Σ r² is the metric squared
            if domain == "time":
                den = sum(float(np.sum(np.abs(_time_x(r.time)[1:]) ** 2)) * 2 for r in self.runs)
            else:
                den = sum(b.block.frequency_hz.size for b in self.fit_blocks)
            self._metric_scale = 1.0 / math.sqrt(den)

    # ---------------------------------------------------------------- parameters
    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def frequency_index(self) -> list[int]:
        """Positions in θ of the effects' frequency-like parameters."""
        k = len(self.free)
        return [k + j for j, (_e, ep) in enumerate(self.effect_params) if ep.frequency]

    def start_range(self, i: int) -> tuple[float, float]:
        """Lowest and highest start value (θ) of effect parameter ``i`` of θ."""
        ep = self.effect_params[i - len(self.free)][1]
        v = np.log(np.array(ep.starts, dtype=float))
        return float(v.min()), float(v.max())

    def theta0(self) -> np.ndarray:
        """Nominal values for the nominal symbols (factor 1, clipped into bounds); the
        first start of every effect parameter."""
        t = []
        for s in self.free:
            if s.factor:
                t.append(0.0)
            else:
                t.append(0.5 * (math.log(s.lower) + math.log(s.upper)))
        for _e, ep in self.effect_params:
            t.append(math.log(ep.starts[0]))
        return np.clip(np.array(t), self.lower, self.upper)

    def starts(self, prefix: np.ndarray | None = None, limit: int = 400) -> np.ndarray:
        """Start points: θ[:len(prefix)] = ``prefix`` (e.g. an earlier fit), the remaining
        effect parameters on the grid of their start values."""
        base = self.theta0()
        k0 = len(self.free)
        if prefix is not None:
            prefix = np.asarray(prefix, dtype=float)
            base[: prefix.size] = prefix
            k0 = max(k0, prefix.size)
        k = len(self.free)
        idx = [k + j for j in range(len(self.effect_params)) if k + j >= k0]
        grids = [np.log(np.array(self.effect_params[i - k][1].starts)) for i in idx]
        if not grids:
            return np.clip(base[None, :], self.lower, self.upper)
        mesh = np.meshgrid(*grids, indexing="ij")
        combos = np.stack([m.ravel() for m in mesh], axis=1)[:limit]
        nulls = [self.effect_params[i - k][1].null for i in idx]
        if all(v is not None for v in nulls):
            # the point where the new effects vanish: the model without them
            combos = np.vstack([np.log(np.array(nulls, dtype=float))[None, :], combos])
        out = np.repeat(base[None, :], combos.shape[0], axis=0)
        out[:, idx] = combos
        return np.clip(out, self.lower, self.upper)

    def values(self, theta: np.ndarray, run: int = 0) -> dict[str, float]:
        """SI values of every parameter for one run's configuration."""
        p = self.runs[run].base
        out = {}
        for j, s in enumerate(self.free):
            out[s.name] = (
                float(nominal_value(p, s.name) * math.exp(theta[j]))
                if s.factor
                else float(math.exp(theta[j]))
            )
        k = len(self.free)
        for j, (_e, ep) in enumerate(self.effect_params):
            out[ep.name] = float(math.exp(theta[k + j]))
        return out

    def nominal_system(self, theta: np.ndarray, run: int) -> SystemParameters:
        """The nominal parameters of one run at θ, without any effect."""
        r = self.runs[run]
        p = r.base
        changes, mats = {}, {}
        for j, s in enumerate(self.free):
            val = math.exp(theta[j])
            if s.name in ("Mst", "Kst", "Cst"):
                key = {"Mst": "Ms", "Kst": "Ks", "Cst": "Cs"}[s.name]
                mats[key] = getattr(p, key) * val
            elif s.name in ("Ms", "Ks", "Cs"):
                mats[s.name] = getattr(p, s.name) * val
            elif s.name == "computation_delay":
                changes[s.name] = val if not s.factor else p.effective_computation_delay * val
            else:
                changes[s.name] = getattr(p, s.name) * val if s.factor else val
        return p.with_(**changes, **mats) if changes or mats else p

    def effect_names(self, effect: str) -> list[str]:
        """Parameter names of one of the problem's effects."""
        return [ep.name for e, ep in self.effect_params if e.name == effect]

    def system(self, theta: np.ndarray, run: int) -> tuple[SystemParameters, dict]:
        """Parameters (and extra loop blocks, see :meth:`Effect.apply`) of one run at θ."""
        r = self.runs[run]
        p = self.nominal_system(theta, run)
        extra: dict = {}
        for e, vals in self.fixed_effects:
            p, x = e.apply(p, vals, r)
            extra.update(x)
        j = len(self.free)
        for e in self.effects:
            vals = {}
            for ep in self._eparams[e.name]:
                vals[ep.name] = math.exp(theta[j])
                j += 1
            p, x = e.apply(p, vals, r)
            extra.update(x)
        return p, extra

    # ---------------------------------------------------------------- model responses
    def responses(self, Theta: np.ndarray, blocks: Sequence[_Blk]) -> list[np.ndarray]:
        """Model responses (P, F) of each block for the parameter rows of Θ."""
        Theta = np.atleast_2d(Theta)
        out: list[np.ndarray | None] = [None] * len(blocks)
        by_run: dict[int, list[int]] = {}
        for bi, b in enumerate(blocks):
            by_run.setdefault(b.run, []).append(bi)
        for ri, bis in by_run.items():
            sets = [self.system(th, ri) for th in Theta]
            batch = loop_batch(
                [s[0] for s in sets],
                sensor_filter_hz=np.array([s[1].get("sensor_filter_hz", 0.0) for s in sets]),
                pilot_lag_s=np.array([s[1].get("pilot_lag_s", 0.0) for s in sets]),
            )
            # every output of the run on the union of its lines, the loop built once
            fs = [blocks[bi].block.frequency_hz for bi in bis]
            outs = sorted({blocks[bi].block.output for bi in bis})
            if len(bis) == 1:
                res = closed_loop_outputs(batch, fs[0], outs)
                out[bis[0]] = res[blocks[bis[0]].block.output]
                continue
            fu, inv = np.unique(np.concatenate(fs), return_inverse=True)
            res = closed_loop_outputs(batch, fu, outs)
            pos = 0
            for bi, fb in zip(bis, fs):
                idx = inv[pos : pos + fb.size]
                pos += fb.size
                out[bi] = res[blocks[bi].block.output][:, idx]
        return out  # type: ignore[return-value]

    def residual(self, Theta: np.ndarray) -> np.ndarray:
        """Whitened residuals (P, n_residuals) for parameter rows Θ (P, n)."""
        Theta = np.atleast_2d(Theta)
        Hs = self.responses(Theta, self.fit_blocks)
        out = np.empty((Theta.shape[0], self.n_residuals))
        for b, Hm in zip(self.fit_blocks, Hs):
            out[:, b.sl] = self._whitened(b, Hm)
        return out

    def _whitened(self, b: _Blk, Hm: np.ndarray) -> np.ndarray:
        """Real and imaginary parts of one block's residuals, (P, 2·lines)."""
        H = b.block.response[None, :]
        # σ is the standard deviation of the complex estimate: each real component has σ/√2
        if b.R is not None:  # time domain: the simulated response against the measured DFT
            d = Hm * b.R[None, :] - b.X[None, :]
            if self.weighting == "metric":
                d = d * (self._metric_scale * _SQRT2)  # one-sided DFT lines count twice
            else:
                d = d * (_SQRT2 / b.sigma_x)[None, :]
        elif self.weighting == "metric":
            d = (Hm / H - 1.0) * self._metric_scale
        elif self.weighting == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.log(Hm / H) * (_SQRT2 / b.block.random_error)[None, :]
            d = np.where(np.isfinite(d), d, 1e6)
        else:
            d = (Hm - H) * (_SQRT2 / b.block.sigma)[None, :]
        return np.concatenate([d.real, d.imag], axis=1)

    def response_on(self, theta: np.ndarray, run: int, f_hz: np.ndarray) -> np.ndarray:
        """The model's table-displacement FRF of run ``run`` at θ on the lines ``f_hz``."""
        lines = _Blk(
            run, FRF(np.asarray(f_hz, dtype=float), np.zeros(len(f_hz), complex)), slice(0, 0)
        )
        return self.responses(np.asarray(theta)[None, :], [lines])[0][0]

    # ---------------------------------------------------------------- statistics
    def statistics(self, r: np.ndarray) -> tuple[float, float]:
        """Normalized χ² (Σ r²/(c_σ·κ) over blocks) and effective observations (Σ n/κ)."""
        chi = 0.0
        neff = 0.0
        for b in self.fit_blocks:
            rb = r[b.sl]
            chi += float(rb @ rb) / (b.block.c_sigma * b.block.kappa)
            neff += rb.size / b.block.kappa
        return chi, neff

    def mean_kappa(self) -> float:
        w = np.array([b.sl.stop - b.sl.start for b in self.fit_blocks], float)
        return float(np.sum(w * [b.block.kappa for b in self.fit_blocks]) / w.sum())

    def mean_c(self) -> float:
        w = np.array([b.sl.stop - b.sl.start for b in self.fit_blocks], float)
        return float(np.sum(w * [b.block.c_sigma for b in self.fit_blocks]) / w.sum())


def _time_x(td) -> np.ndarray:
    """DFT of the mean-removed measured displacement (lines of ``td.f``)."""
    X = td.X.copy()
    X[0] = 0.0
    return X


def _time_block(i: int, run: Run) -> _Blk:
    """The time-domain residual of a run: the DFT lines of the zero-padded record in and
    near the excited band, whitened by the measured noise spectrum."""
    td = run.time
    lo, hi = run.band
    sel = td.excited & (td.f >= lo / 1.2) & (td.f <= min(hi * 1.2, 0.45 * td.fs)) & (td.f > 0)
    G = np.interp(td.f[sel], td.noise_f, td.noise_psd)
    sigma = np.sqrt(np.maximum(td.n * td.fs * G / 2.0, 1e-300))
    R, X = td.R[sel], td.X[sel]
    with np.errstate(divide="ignore", invalid="ignore"):
        etfe = FRF.from_sigma(
            "table_displacement", td.f[sel], X / R, sigma / np.abs(R), td.n_fft / td.n, run.frf.dof
        )
    return _Blk(i, etfe, slice(0, 0), R=R, X=X, sigma_x=sigma)


@dataclass
class FitResult:
    """Result of one fit.

    Attributes
    ----------
    theta : numpy.ndarray
        Fitted log-parameters.
    names, owner : list of str
        Parameter names and who owns them (``nominal`` or an effect name).
    values : dict
        SI values for the first run's configuration.
    std_log : numpy.ndarray
        Standard deviation of θ (≈ relative standard deviation of the value).
    corr : numpy.ndarray
        Correlation matrix of θ.
    flags : dict
        name -> list of identifiability notes.
    chi2 : float
        Σ r² of the whitened residual.
    chi2_norm : float
        χ² normalized by the expected mean square and line correlation (≈ n_eff for a
        correct model).
    n_eff : float
        Effective number of independent real observations.
    """

    theta: np.ndarray
    names: list[str]
    owner: list[str]
    values: dict[str, float]
    std_log: np.ndarray
    corr: np.ndarray
    flags: dict[str, list[str]]
    chi2: float
    chi2_norm: float
    n_eff: float
    nfev: int = 0
    success: bool = True
    singular_values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: local optima found (best first): ``chi2_norm`` and the frequency-like values
    optima: list[dict] = field(default_factory=list)
    #: full local solves run, and short (screening) ones
    n_local: int = 0
    n_screened: int = 0
    #: frequency-like parameter -> [lowest, highest] over optima as good as the best
    spread: dict[str, list[float]] = field(default_factory=dict)
    #: θ of each entry of :attr:`optima` (same order)
    optima_theta: list[np.ndarray] = field(default_factory=list)

    @property
    def multimodal(self) -> bool:
        """Equally good optima at frequencies more than 10 % apart."""
        return any(hi > 1.1 * lo for lo, hi in self.spread.values())

    @property
    def k(self) -> int:
        return len(self.names)

    @property
    def bic(self) -> float:
        """Bayesian information criterion on the normalized χ²."""
        return self.chi2_norm + self.k * math.log(max(self.n_eff, 2.0))

    @property
    def aic(self) -> float:
        return self.chi2_norm + 2 * self.k

    def identifiable(self, name: str) -> bool:
        return not any(f.startswith(("unidentifiable", "poorly")) for f in self.flags.get(name, []))


def _uncertainty(problem: Problem, theta: np.ndarray, r: np.ndarray, J: np.ndarray):
    n = theta.size
    if n == 0:
        return np.zeros(0), np.zeros((0, 0)), {}, np.zeros(0)
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    smax = S.max() if S.size else 0.0
    with np.errstate(over="ignore", divide="ignore"):
        inv = np.where(S > 1e-9 * smax, 1.0 / np.maximum(S, 1e-300) ** 2, np.inf)
    dof = max(problem.n_residuals - n, 1)
    s2 = max(problem.mean_c(), float(r @ r) / dof)
    with np.errstate(invalid="ignore"):
        cov = (Vt.T * np.where(np.isfinite(inv), inv, 0.0)) @ Vt
    cov *= problem.mean_kappa() * s2
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    # singular directions make every parameter they touch unidentifiable
    bad = ~np.isfinite(inv)
    for i in np.nonzero(bad)[0]:
        touched = np.abs(Vt[i]) > 0.1
        std[touched] = np.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    flags: dict[str, list[str]] = {}
    for j, name in enumerate(problem.names):
        fl = []
        if not np.isfinite(std[j]) or std[j] > 1.0:
            fl.append("unidentifiable: the data do not determine it")
        elif std[j] > 0.25:
            fl.append(f"poorly identified: ±{100 * std[j]:.0f} %")
        for i, other in enumerate(problem.names):
            if i != j and abs(corr[j, i]) > 0.98:
                fl.append(f"correlated with {other} (ρ = {corr[j, i]:+.3f})")
        if theta[j] - problem.lower[j] < 1e-3 or problem.upper[j] - theta[j] < 1e-3:
            fl.append("at a bound")
        flags[name] = fl
    return std, corr, flags, S


class _LeastSquares:
    """Residual (cached for the last θ), forward-difference Jacobian and local fits."""

    def __init__(self, problem: Problem, step: float):
        self.problem, self.step = problem, step
        self.lo, self.hi = problem.lower, problem.upper
        self.nfev = 0
        self._cache: dict = {}

    def fun(self, x: np.ndarray) -> np.ndarray:
        key = x.tobytes()
        if key not in self._cache:
            self._cache.clear()
            self._cache[key] = self.problem.residual(x[None, :])[0]
        return self._cache[key]

    def jac(self, x: np.ndarray) -> np.ndarray:
        X = np.repeat(x[None, :], x.size + 1, axis=0)
        h = np.where(x + self.step < self.hi, self.step, -self.step)
        X[1:] += np.diag(h)
        R = self.problem.residual(X)
        return ((R[1:] - R[0][None, :]) / h[:, None]).T

    def local(self, x0: np.ndarray, nfev: int):
        res = least_squares(
            self.fun,
            x0,
            jac=self.jac,
            bounds=(self.lo, self.hi),
            method="trf",
            x_scale="jac",
            max_nfev=nfev,
            # lsmr's bounded step solves in the 2-D subspace spanned by the gradient and
            # the lsmr step, which does not exist for one parameter: scipy then indexes
            # past its 1x1 matrix. One parameter takes the exact (dense) solver.
            tr_solver="lsmr" if x0.size > 1 else "exact",
            ftol=1e-10,
            xtol=1e-10,
            gtol=1e-10,
        )
        self.nfev += res.nfev
        return res

    def screened(self, starts, picks: Sequence[int]) -> list:
        """Four iterations from each start of ``picks``: the short fits, best first."""
        return sorted((self.local(starts[i], 4) for i in picks), key=lambda r: r.cost)


#: Optima whose normalized χ² is within this of the best count as equally good.
EQUAL_CHI2 = 10.0
#: Full local solves at most, when the screened landscape has that many distinct basins.
MAX_LOCAL = 6


def _picks(problem: Problem, starts, costs, order, groups, screen: int) -> list[int]:
    """Starts to screen: the best ``screen`` of each group, and the best start on every
    grid value of each frequency-like parameter (so each region of the band gets tried)."""
    bounds = np.cumsum([0, *groups]) if groups else np.array([0, len(starts)])
    ng = len(bounds) - 1
    per = max(2, -(-screen // ng))
    picks: list[int] = []
    for g in range(ng):
        picks.extend([i for i in order if bounds[g] <= i < bounds[g + 1]][:per])
    for j in problem.frequency_index:
        # one region per octave of the parameter's start values
        col = np.floor(starts[:, j] / math.log(2.0) + 1e-9)
        for v in np.unique(col):
            best = next((i for i in order if col[i] == v and np.isfinite(costs[i])), None)
            if best is not None:
                picks.append(best)
    return list(dict.fromkeys(picks))


def _basins(problem: Problem, results) -> list:
    """Short fits grouped by their frequency-like values (≥ 5 % apart = another basin):
    the best of each basin, best first."""
    idx = problem.frequency_index
    out: list = []
    for r in results:  # sorted by cost
        if not idx:
            return results[:1]
        if all(np.max(np.abs(r.x[idx] - o.x[idx])) > 0.05 for o in out):
            out.append(r)
    return out


def _start_costs(problem, starts: np.ndarray) -> np.ndarray:
    """The cost (sum of squared residuals) of every start, evaluated 64 at a time."""
    return np.concatenate(
        [
            np.sum(problem.residual(starts[i : i + 64]) ** 2, axis=1)
            for i in range(0, len(starts), 64)
        ]
    )


def _seeds(problem, ls, starts, costs, order, groups, screen, n_local, baseline_cost):
    """The starts that get a full local solve, and how many were screened first:
    ``(seeds, n_screened)``."""
    n_screened = 0
    # the nominal parameters were fitted without the effect and have absorbed part of it:
    # a few iterations from each of the best starts (of each group, and of each region of
    # the band) before ranking them; every basin about as good as the best gets a full
    # local solve (more of them where the landscape is multi-modal)
    if len(order) > n_local and screen > 0:
        picks = _picks(problem, starts, costs, order, groups, screen)
        short = ls.screened(starts, picks)
        n_screened = len(short)
        basins = _basins(problem, short)
        c0 = max(basins[0].cost, 1e-300)
        good = [b for b in basins if b.cost <= 1.05 * c0 + EQUAL_CHI2]
        seeds = [b.x for b in (good if len(good) > n_local else basins[:n_local])][:MAX_LOCAL]
        if baseline_cost is not None and c0 >= baseline_cost - EQUAL_CHI2:
            seeds = seeds[:1]  # nothing better than the model without it: one solve
    else:
        seeds = [starts[i] for i in order[: max(1, n_local)]]
    return seeds, n_screened


def _flag_beyond_start_grid(problem, theta: np.ndarray, flags: dict) -> None:
    """Flag each frequency parameter the fit left more than 0.1 (log) beyond its start
    grid: the optimum may lie outside what the starts covered."""
    for j in problem.frequency_index:
        lo_s, hi_s = problem.start_range(j)
        if theta[j] > hi_s + 0.1 or theta[j] < lo_s - 0.1:
            flags[problem.names[j]].append("beyond the start grid")


def solve(
    problem: Problem,
    starts: np.ndarray | None = None,
    *,
    n_local: int = 2,
    screen: int = 6,
    groups: Sequence[int] | None = None,
    max_nfev: int = 100,
    step: float = 1e-5,
    baseline_cost: float | None = None,
) -> FitResult:
    """Least-squares fit of ``problem`` from the best of ``starts``.

    Parameters
    ----------
    problem : Problem
    starts : numpy.ndarray, optional
        Start points (S, n) in θ; default the problem's own start grid.
    n_local : int
        Full local fits run from this many of the best starts.
    screen : int
        With more starts than ``n_local``, this many of the best (by cost) get a short
        local fit first and are ranked by its result.
    groups : sequence of int, optional
        Sizes of consecutive groups of ``starts`` (e.g. the same effect grid on two
        different nominal prefixes); the screening takes its best starts from each.
    max_nfev : int
        Function evaluations per local fit.
    step : float
        Forward-difference step in θ for the Jacobian.
    baseline_cost : float, optional
        ½Σr² of the model without the effects: when no screened start beats it, the
        landscape is flat in the effect and one local solve is enough.
    """
    lo, hi = problem.lower, problem.upper
    if starts is None:
        starts = problem.starts()
    starts = np.clip(np.atleast_2d(starts), lo + 1e-9, hi - 1e-9)
    n = problem.n_params
    if n == 0:
        r = problem.residual(np.zeros((1, 0)))[0]
        chi, neff = problem.statistics(r)
        return FitResult(
            np.zeros(0), [], [], {}, np.zeros(0), np.zeros((0, 0)), {}, float(r @ r), chi, neff
        )
    costs = _start_costs(problem, starts)
    order = np.argsort(np.where(np.isfinite(costs), costs, np.inf))
    ls = _LeastSquares(problem, step)
    seeds, n_screened = _seeds(
        problem, ls, starts, costs, order, groups, screen, n_local, baseline_cost
    )
    fulls = sorted((ls.local(x0, max_nfev) for x0 in seeds), key=lambda res: res.cost)
    best = fulls[0]
    fun, jac, total = ls.fun, ls.jac, ls.nfev
    theta = best.x
    r = fun(theta)
    J = jac(theta)
    std, corr, flags, S = _uncertainty(problem, theta, r, J)
    chi, neff = problem.statistics(r)
    optima, spread, optima_theta = _optima(problem, fulls, chi)
    _flag_beyond_start_grid(problem, theta, flags)
    return FitResult(
        theta=theta,
        names=list(problem.names),
        owner=list(problem.owner),
        values=problem.values(theta),
        std_log=std,
        corr=corr,
        flags=flags,
        chi2=float(r @ r),
        chi2_norm=chi,
        n_eff=neff,
        nfev=total,
        success=bool(best.success),
        singular_values=S,
        optima=optima,
        n_local=len(fulls),
        n_screened=n_screened,
        spread=spread,
        optima_theta=optima_theta,
    )


def _optima(problem: Problem, fulls, chi_best: float) -> tuple[list[dict], dict, list]:
    """The distinct local optima of the full solves (best first) and the spread of each
    frequency-like parameter over those as good as the best (normalized χ² within
    :data:`EQUAL_CHI2`)."""
    idx = problem.frequency_index
    seen: list[np.ndarray] = []
    optima, thetas = [], []
    c_best = max(fulls[0].cost, 1e-300)
    for res in fulls:
        if any(np.max(np.abs(res.x - x)) < 1e-3 for x in seen):
            continue
        seen.append(res.x)
        thetas.append(np.array(res.x))
        # the normalized χ² scales with the cost (Σ r² = 2·cost)
        chi = chi_best * res.cost / c_best
        optima.append(
            {
                "chi2_norm": float(chi),
                **{problem.names[j]: float(math.exp(res.x[j])) for j in idx},
            }
        )
    spread = {}
    for j in idx:
        name = problem.names[j]
        vals = [o[name] for o in optima if o["chi2_norm"] - chi_best <= EQUAL_CHI2]
        spread[name] = [min(vals), max(vals)]
    return optima, spread, thetas


# ------------------------------------------------------------------ degenerate directions


def jacobian(problem: Problem, theta: np.ndarray, step: float = 1e-5):
    """(whitened residual, its forward-difference Jacobian in θ) at ``theta``."""
    ls = _LeastSquares(problem, step)
    theta = np.asarray(theta, dtype=float)
    return ls.fun(theta), ls.jac(theta)


def _direction_std(problem: Problem, r: np.ndarray, J: np.ndarray):
    """SVD of J: (Vt, standard deviation in θ along each right singular vector)."""
    _U, S, Vt = np.linalg.svd(J, full_matrices=False)
    dof = max(problem.n_residuals - J.shape[1], 1)
    s2 = max(problem.mean_c(), float(r @ r) / dof)
    scale = math.sqrt(problem.mean_kappa() * s2)
    smax = S.max() if S.size else 0.0
    with np.errstate(divide="ignore"):
        std = np.where(S > 1e-9 * smax, scale / np.maximum(S, 1e-300), np.inf)
    return Vt, std


def degenerate_symbols(problem: Problem, theta: np.ndarray) -> list[str]:
    """Free nominal symbols that span the directions the data leave undetermined.

    For each direction of θ whose standard deviation exceeds 1 (an e-fold, the
    "unidentifiable" threshold of the flags) the symbol with the largest share of it (C_l
    and C_t on a bare table: only a combination of the two is seen). Holding these at
    their fitted values changes no prediction the data can tell: they are a gauge of the
    nominal model.
    """
    if problem.n_params == 0:
        return []
    r, J = jacobian(problem, theta)
    Vt, std = _direction_std(problem, r, J)
    out: list[int] = []
    for i in np.argsort(-std):
        if not std[i] > 1.0:
            break
        share = np.abs(Vt[i]).copy()
        share[out] = 0.0
        out.append(int(np.argmax(share)))
    return [problem.names[j] for j in out]


def _held(problem: Problem, theta: np.ndarray, hold: Sequence[str]) -> Problem:
    """A view of ``problem`` with the symbols ``hold`` pinned at their values in θ."""
    view = copy.copy(problem)
    view.lower, view.upper = problem.lower.copy(), problem.upper.copy()
    for n in hold:
        j = problem.names.index(n)
        view.lower[j], view.upper[j] = theta[j] - 1e-6, theta[j] + 1e-6
    return view


def held_flags(problem: Problem, theta: np.ndarray, hold: Sequence[str]) -> dict[str, list[str]]:
    """Identifiability flags of the parameters other than ``hold`` with those held at
    their values in θ (:func:`degenerate_symbols`): what the data determine beyond the
    nominal model's own undetermined combination."""
    keep = [j for j, n in enumerate(problem.names) if n not in hold]
    r, J = jacobian(problem, theta)
    view = copy.copy(problem)
    view.names = [problem.names[j] for j in keep]
    view.lower, view.upper = problem.lower[keep], problem.upper[keep]
    _std, _corr, flags, _S = _uncertainty(view, np.asarray(theta)[keep], r, J[:, keep])
    return flags


def solve_held(problem: Problem, fit: FitResult, hold: Sequence[str]) -> FitResult:
    """Re-solve from every optimum of ``fit`` as good as the best with the symbols
    ``hold`` pinned at the best fit's values: optima that were one model seen through the
    nominal model's undetermined combination (:func:`degenerate_symbols`) collapse onto
    one, distinct explanations stay apart (in the result's :attr:`FitResult.spread`)."""
    view = _held(problem, fit.theta, hold)
    idx = [problem.names.index(n) for n in hold]
    starts = []
    for o, th in zip(fit.optima, fit.optima_theta):
        if o["chi2_norm"] - fit.chi2_norm <= EQUAL_CHI2:
            x = np.array(th)
            x[idx] = fit.theta[idx]
            starts.append(x)
    starts = starts or [fit.theta]
    return solve(view, np.array(starts), n_local=len(starts), screen=0)


def solve_pinned(problem: Problem, theta: np.ndarray, hold: Sequence[str]) -> FitResult:
    """One local solve from ``theta`` with the parameters ``hold`` pinned at their values
    there (a parameter determined elsewhere, e.g. a spool stop fitted to the time
    history); the flags of the others are computed with those held
    (:func:`held_flags`), those of ``hold`` are left empty for the caller to state."""
    theta = np.clip(np.asarray(theta, dtype=float), problem.lower, problem.upper)
    view = _held(problem, theta, hold)
    fit = solve(view, theta[None, :], n_local=1, screen=0)
    flags = held_flags(problem, fit.theta, hold)
    for n in hold:
        flags[n] = []
    return replace(fit, flags=flags)
