"""Acceptance criteria: declared measurements with a unit, limits, an uncertainty and a
decision rule.

Like a test executive's measurements, each :class:`Criterion` names what is measured, on
which step, in which unit, and its limits (``minimum``/``maximum``, either optional). Its
:meth:`Criterion.evaluate` turns a step's data into an :class:`Outcome` — ``PASS``,
``FAIL`` or ``NOT RUN`` (the step did not run or errored; the reason is kept) — made of one
or more :class:`Measurand` (value, unit, standard uncertainty, 95 % interval, numeric
limits, the acceptance limits the decision rule makes of them). A criterion whose
measurement cannot be made (e.g. no −180° crossing in the measured band when a range is
required) fails and says why.

Kinds (``kind`` in the profile; unit of the measured value):

=====================  ======  =============================================================
``bandwidth_3db``      Hz      last fall of |H| to −3 dB (:func:`~stsi_hil.indicators.bandwidth_3db_hz`)
``flatness``           dB      max |20·log10|H|| from the lowest line to ``f_max``
``phase_lag``          deg     −∠H at ``frequency`` (unwrapped)
``out_of_phase``       Hz      first −180° crossing of ∠H (must lie in [minimum, maximum])
``coherence``          1       lowest γ² in [``f_min``, ``f_max``]
``notch_depth``        dB      depth −20·log10|H| of the deepest notch in [``f_min``, ``f_max``]
``thd``                %       total harmonic distortion of a sine dwell (``channel``)
``replay_nrms``        %       rms(achieved − demanded)/rms(demanded) of an earthquake replay
``replay_peak``        %       |peak achieved − peak demanded|/peak demanded
``replay_delay``       ms      lag of the achieved behind the demanded (:func:`~stsi_hil.measure.delay`):
                               the displacement tracking delay or the acceleration replay delay
``spectrum_match``     %       lowest and highest TRS/RRS over the band (and, for SRP 3.7.1,
                               the longest run of points below the RRS)
=====================  ======  =============================================================

Uncertainty (docs/certification.md, "Uncertainty"): Monte Carlo propagation (JCGM 101) of

* the FRF's random error per line (Type A: ε = √((1 − γ²)/(2γ²n_d)), lines correlated as
  the Hann-windowed estimate's) for the FRF kinds, the coherence estimate's own random
  error for ``coherence``;
* noise with the spectrum of the achieved channel's part not coherent with the demand
  ((1 − γ²)·G_yy, Type A) for the replay and spectrum kinds, the residual of a harmonic fit
  for ``thd``;
* the transducer's calibration uncertainty (Type B, from the table profile) where it
  enters the value and the device is real hardware.

The standard uncertainty is the draws' standard deviation; the 95 % interval is the
measured value plus the 2.5 and 97.5 percentile deviations of the draws from their median.

Lines of an FRF whose coherence is below the profile's ``coherence_floor`` are masked:
they take no part in the FRF kinds' values (``coherence`` itself reads every line).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import signal

from stsi_hil import indicators as ind
from stsi_hil.certification import spectra as sp
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.frf import unwrapped_phase_deg
from stsi_hil.measure import delay, nrms
from stsi_physics.schema import declare, read_section, read_value

__all__ = [
    "Criterion",
    "Outcome",
    "Measurand",
    "Uncertainty",
    "Judgement",
    "StepData",
    "KINDS",
    "CRITERION_KEYS",
    "PARAMETERS",
    "DECISION_RULES",
    "read_criterion",
    "mask_frf",
    "PASS",
    "FAIL",
    "NOT_RUN",
    "RECORDED",
]

PASS, FAIL, NOT_RUN = "PASS", "FAIL", "NOT RUN"
#: a measurand without limits: measured and reported, not judged
RECORDED = "RECORDED"

#: kind -> (unit of the measured value, step data it needs, allowed parameters)
KINDS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "bandwidth_3db": ("Hz", "frf", ()),
    "flatness": ("dB", "frf", ("f_max", "f_min")),
    "phase_lag": ("deg", "frf", ("frequency",)),
    "out_of_phase": ("Hz", "frf", ()),
    "coherence": ("1", "frf", ("f_min", "f_max")),
    "notch_depth": ("dB", "frf", ("f_min", "f_max")),
    "thd": ("%", "sine", ("channel", "harmonics")),
    "replay_nrms": ("%", "replay", ("channel", "align")),
    "replay_peak": ("%", "replay", ("channel",)),
    "replay_delay": ("ms", "replay", ("channel",)),
    "spectrum_match": (
        "%",
        "replay",
        (
            "rule",
            "rrs",
            "damping",
            "f_min",
            "f_max",
            "lower",
            "upper",
            "sds",
            "z_over_h",
            "level",
            "edition",
        ),
    ),
}

#: decision rules a profile may declare: name -> (title, ILAC-G8:09/2019 clause)
DECISION_RULES = {
    "simple": (
        "simple acceptance (w = 0): PASS when the measured value is within the limits; a PASS "
        "whose 95 % interval reaches past a limit is marked as within the uncertainty",
        "ILAC-G8:09/2019 §4.2.1",
    ),
    "guard_band": (
        "guard-banded acceptance (w = U, the 95 % interval's half-width on that side): PASS "
        "only when the whole 95 % interval is within the limits",
        "ILAC-G8:09/2019 §4.2.2",
    ),
}

#: the keys every ``[[criterion]]`` has; ``minimum``/``maximum`` are in the kind's unit
CRITERION_KEYS = declare(f"""
    name         text              required  unique name in the profile
    kind         {"|".join(KINDS)}  required  what is measured
    step         text              required  the step whose data it reads
    minimum      in:1              optional  lower limit, in the kind's unit
    maximum      in:1              optional  upper limit, in the kind's unit
    description  text              optional  what it is for
    basis        text              optional  where the criterion and its limits come from
""")
#: the parameters a kind may take (:data:`KINDS`), as the profile gives them
PARAMETERS = declare("""
    f_max      frequency                  optional  upper end of the band
    f_min      frequency                  optional  lower end of the band
    frequency  frequency                  optional  the frequency read
    damping    in:1                       optional  damping ratio of the response spectra
    lower      in:1                       optional  allowed shortfall of the TRS below the RRS
    upper      in:1                       optional  allowed excess of the TRS above the RRS
    sds        in:g                       optional  AC156 short-period spectral acceleration
    z_over_h   in:1                       optional  AC156 height ratio of the mounting
    harmonics  integer                    optional  harmonics counted by the THD
    channel    displacement|acceleration  optional  the channel measured
    rule       srp_371|envelope           optional  spectrum-match rule
    rrs        path                       optional  target, ac156, ieee693 or an RRS CSV file
    level      text                       optional  IEEE 693 qualification level
    edition    text                       optional  edition of the standard the RRS is taken from
    align      flag                       optional  remove the delay before the NRMS
""")
_RRS = ("target", "ac156", "ieee693")
#: Monte Carlo draws per kind family (FRF kinds are cheap; spectra are not)
DRAWS = {"frf": 400, "replay": 200, "spectrum": 100, "sine": 200}


def read_criterion(path: Path, index: int, raw, steps: list[str]) -> Criterion:
    """One ``[[criterion]]`` entry of a certification profile (``index`` from 0).

    Raises
    ------
    ProfileError
        One line naming the file, the criterion and the key.
    """
    where = f"[[criterion]] #{index + 1}"
    if not isinstance(raw, dict):
        raise ProfileError(f"{path}: {where} must be a table")
    kind = read_value(path, f"{where} kind", raw.get("kind"), CRITERION_KEYS["kind"][0])
    unit, _, allowed = KINDS[kind]
    name = read_value(path, f"{where} name", raw.get("name"), "text")
    where = f"[[criterion]] {name!r}"
    limit = (f"in:{unit}", False, f"limit in {unit}")
    keys = {**CRITERION_KEYS, "minimum": limit, "maximum": limit}
    keys.update({k: PARAMETERS[k] for k in allowed})
    v = read_section(path, where, raw, keys, context=f" for kind {kind!r}")
    if v["step"] not in steps:
        raise ProfileError(f"{path}: {where}: step {v['step']!r} is not one of {steps}")
    params = {k: v[k] for k in allowed if k in v}
    rrs = params.get("rrs")
    if rrs is not None and rrs not in _RRS:
        f = Path(rrs) if Path(rrs).is_absolute() else path.parent / rrs
        if not f.is_file():
            raise ProfileError(
                f"{path}: {where} rrs: {rrs!r} is neither target, ac156, ieee693 nor an RRS CSV file"
            )
        params["rrs"] = str(f)
    need = {"flatness": "f_max", "phase_lag": "frequency"}.get(kind)
    if need and need not in params:
        raise ProfileError(f"{path}: {where}: {kind} needs {need}")
    if kind == "spectrum_match" and rrs == "ac156" and "sds" not in params:
        raise ProfileError(f"{path}: {where}: rrs = ac156 needs sds")
    lo, hi = v.get("minimum"), v.get("maximum")
    if kind != "spectrum_match" and lo is None and hi is None:
        raise ProfileError(f"{path}: {where}: needs a minimum or a maximum")
    return Criterion(
        name, kind, v["step"], lo, hi, params, v.get("description", ""), v.get("basis", "")
    )


@dataclass
class StepData:
    """What a step measured, for the criteria (any field may be ``None``).

    Attributes
    ----------
    frf : stsi_hil.frf.FRF, optional
        Reference → table displacement.
    time, reference, displacement, acceleration : numpy.ndarray, optional
        The running part of the run log (s, m, m, m/s²).
    fs : float
        Sample rate (Hz).
    sine_frequency : float, optional
        Dwell frequency (Hz) of a sine step; ``steady`` the (start, stop) s of its steady part.
    """

    frf: object = None
    time: np.ndarray | None = None
    reference: np.ndarray | None = None
    displacement: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    fs: float = 0.0
    sine_frequency: float | None = None
    steady: tuple[float, float] | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Judgement:
    """How measurands are judged and which uncertainty components apply.

    Attributes
    ----------
    rule : str
        A key of :data:`DECISION_RULES`.
    coherence_floor : float
        FRF lines with γ² below it are masked from the FRF kinds.
    sensitivity : dict
        Channel (``table_displacement``, ``table_acceleration``) -> relative standard
        uncertainty of its transducer's sensitivity (Type B); empty on a simulated device.
    """

    rule: str = "simple"
    coherence_floor: float = 0.5
    sensitivity: dict = field(default_factory=dict)


@dataclass
class Uncertainty:
    """Standard uncertainty and 95 % interval of a measured value (in its unit)."""

    standard: float
    low: float
    high: float
    method: str
    components: list[str]

    def as_dict(self) -> dict:
        return {
            "standard": float(self.standard),
            "interval_95": [float(self.low), float(self.high)],
            "coverage": 0.95,
            "method": self.method,
            "components": list(self.components),
        }


@dataclass
class Measurand:
    """One measured quantity of a criterion, with its limits and how it was judged."""

    quantity: str
    value: float | None
    unit: str
    minimum: float | None = None
    maximum: float | None = None
    uncertainty: Uncertainty | None = None
    note: str = ""  # why there is no uncertainty, or what the value is
    outcome: str = ""
    conformity: str = ""
    accept_min: float | None = None
    accept_max: float | None = None

    @property
    def judged(self) -> bool:
        return self.minimum is not None or self.maximum is not None

    def judge(self, rule: str) -> None:
        """Set ``outcome``, ``conformity`` and the acceptance limits under ``rule``."""
        v, lo, hi = self.value, self.minimum, self.maximum
        self.accept_min, self.accept_max = lo, hi
        if not self.judged:
            self.outcome, self.conformity = RECORDED, "recorded (no limit)"
            return
        if v is None or not math.isfinite(v):
            self.outcome, self.conformity = FAIL, "fail: could not be measured"
            return
        u = self.uncertainty
        w_lo = (v - u.low) if u else 0.0  # the interval's half-widths below and above
        w_hi = (u.high - v) if u else 0.0
        if rule == "guard_band" and u is not None:
            self.accept_min = None if lo is None else lo + w_lo
            self.accept_max = None if hi is None else hi - w_hi
        inside = (lo is None or v >= lo) and (hi is None or v <= hi)
        accepted = (self.accept_min is None or v >= self.accept_min) and (
            self.accept_max is None or v <= self.accept_max
        )
        reaches = u is not None and (
            (lo is not None and u.low < lo <= u.high) or (hi is not None and u.low <= hi < u.high)
        )
        self.outcome = PASS if accepted else FAIL
        if accepted:
            self.conformity = "pass, within the uncertainty of the limit" if reaches else "pass"
        elif inside:
            self.conformity = "fail: inside the guard band"
        else:
            self.conformity = "fail, within the uncertainty of the limit" if reaches else "fail"

    def as_dict(self) -> dict:
        num = lambda x: None if x is None or not math.isfinite(x) else float(x)  # noqa: E731
        return {
            "quantity": self.quantity,
            "value": num(self.value),
            "unit": self.unit,
            "uncertainty": self.uncertainty.as_dict() if self.uncertainty else None,
            "uncertainty_note": self.note,
            "limit": {"min": num(self.minimum), "max": num(self.maximum), "unit": self.unit},
            "acceptance": {
                "min": num(self.accept_min),
                "max": num(self.accept_max),
                "unit": self.unit,
            },
            "outcome": self.outcome,
            "conformity": self.conformity,
        }


@dataclass
class Outcome:
    """One criterion's result: its measurands and the verdict they give."""

    name: str
    kind: str
    step: str
    outcome: str
    measurands: list[Measurand]
    unit: str
    limit: str
    detail: str = ""
    data: dict = field(default_factory=dict)  # curves for the report (not in the JSON)
    basis: str = ""
    description: str = ""
    rule: str = "simple"

    @property
    def decisive(self) -> Measurand | None:
        """The measurand in the criterion's unit that decides: the first one that fails,
        else the first judged one."""
        ms = [m for m in self.measurands if m.unit == self.unit] or self.measurands
        judged = [m for m in ms if m.judged] or ms
        return next((m for m in judged if m.outcome == FAIL), judged[0] if judged else None)

    @property
    def measured(self) -> float | None:
        """The decisive measurand's value (in :attr:`unit`)."""
        m = self.decisive
        return None if m is None else m.value

    @property
    def conformity(self) -> str:
        if self.outcome == NOT_RUN:
            return "not run"
        bad = next((m for m in self.measurands if m.outcome == FAIL), None)
        m = bad or next((m for m in self.measurands if "uncertainty" in m.conformity), None)
        return (m or self.decisive).conformity if self.measurands else ""

    @property
    def within_uncertainty(self) -> bool:
        """True when a limit lies inside the 95 % interval of a judged measurand."""
        return any(
            "uncertainty" in m.conformity or "guard" in m.conformity for m in self.measurands
        )

    def as_dict(self) -> dict:
        """The outcome for the JSON report (without the curves)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "step": self.step,
            "description": self.description,
            "basis": self.basis,
            "outcome": self.outcome,
            "conformity": self.conformity,
            "decision_rule": self.rule,
            "measurands": [m.as_dict() for m in self.measurands],
            "limit_text": self.limit,
            "detail": self.detail,
            "masked_lines_hz": [float(x) for x in self.data.get("masked_hz", [])],
        }


def mask_frf(F, floor: float):
    """(frequency, response, random error, masked frequencies) of an FRF without the lines
    whose coherence is below ``floor`` (all lines when it carries no coherence)."""
    f = np.asarray(F.frequency_hz, float)
    H = np.asarray(F.response)
    eps = None if F.random_error is None else np.asarray(F.random_error, float)
    if F.coherence is None:
        return f, H, eps, np.array([])
    keep = np.asarray(F.coherence) >= floor
    return f[keep], H[keep], None if eps is None else eps[keep], f[~keep]


def _hann_correlated(rng, shape) -> np.ndarray:
    """Complex unit-variance noise across lines correlated as Hann-windowed FFT lines
    (ρ₁ = −2/3, ρ₂ = 1/6: the spectral kernel [−¼, ½, −¼] of the periodic Hann window)."""
    n = shape[-1]
    w = rng.standard_normal((*shape[:-1], n + 2)) + 1j * rng.standard_normal((*shape[:-1], n + 2))
    z = 0.5 * w[..., 1:-1] - 0.25 * (w[..., :-2] + w[..., 2:])
    return z / math.sqrt(2 * 0.375)


def _spread(value: float, draws, method: str, components: list[str]) -> Uncertainty | None:
    d = np.asarray([x for x in draws if x is not None and math.isfinite(x)], float)
    if d.size < 10 or value is None or not math.isfinite(value):
        return None
    med = float(np.median(d))
    q_lo, q_hi = np.percentile(d, [2.5, 97.5])
    return Uncertainty(
        float(np.std(d, ddof=1)), value + (q_lo - med), value + (q_hi - med), method, components
    )


def _noncoherent_psd(x: np.ndarray, y: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD of the part of ``y`` not coherent with ``x``: (1 − γ²)·G_yy."""
    nper = int(min(x.size // 8, 2 * fs))
    kw = dict(fs=fs, nperseg=nper, noverlap=nper // 2, detrend="constant")
    f, Gxx = signal.welch(x, **kw)
    _, Gyy = signal.welch(y, **kw)
    _, Gxy = signal.csd(x, y, **kw)
    with np.errstate(divide="ignore", invalid="ignore"):
        coh = np.where(Gxx * Gyy > 0, np.abs(Gxy) ** 2 / (Gxx * Gyy), 0.0)
    return f, np.clip(1 - coh, 0, 1) * Gyy


def _noise(rng, f_psd: np.ndarray, G: np.ndarray, n: int, fs: float) -> np.ndarray:
    """A Gaussian noise realization of ``n`` samples with the one-sided PSD ``G``."""
    fk = np.fft.rfftfreq(n, 1 / fs)
    Gk = np.interp(fk, f_psd, G)
    X = np.sqrt(Gk * fs * n / 4) * (
        rng.standard_normal(fk.size) + 1j * rng.standard_normal(fk.size)
    )
    X[0] = 0.0
    return np.fft.irfft(X, n)


@dataclass
class Criterion:
    """A declared measurement with limits.

    Parameters
    ----------
    name : str
        Unique name in the profile.
    kind : str
        One of :data:`KINDS`.
    step : str
        The step whose data it reads.
    minimum, maximum : float, optional
        Limits in the kind's unit (SI frequencies in Hz, phases in degrees, levels in dB,
        ratios in %, delays in ms).
    params : dict
        Kind parameters (frequencies in Hz, SI otherwise).
    description, basis : str
        What it is for; where it and its limits come from (a citation, or "lab-defined").
    """

    name: str
    kind: str
    step: str
    minimum: float | None = None
    maximum: float | None = None
    params: dict = field(default_factory=dict)
    description: str = ""
    basis: str = ""

    @property
    def unit(self) -> str:
        return KINDS[self.kind][0]

    def limit_text(self) -> str:
        u = "" if self.unit == "1" else f" {self.unit}"
        if self.kind == "spectrum_match":
            return _match_limit_text(self.params)
        if self.minimum is not None and self.maximum is not None:
            return f"{self.minimum:g} … {self.maximum:g}{u}"
        if self.minimum is not None:
            return f"≥ {self.minimum:g}{u}"
        if self.maximum is not None:
            return f"≤ {self.maximum:g}{u}"
        return "(recorded, no limit)"

    def _outcome(self, verdict: str, measurands, detail: str, data=None, rule="simple"):
        return Outcome(
            self.name,
            self.kind,
            self.step,
            verdict,
            measurands,
            self.unit,
            self.limit_text(),
            detail,
            {**self.params, **(data or {})},
            self.basis,
            self.description,
            rule,
        )

    def not_run(self, reason: str, rule: str = "simple") -> Outcome:
        m = Measurand(self.quantity, None, self.unit, self.minimum, self.maximum)
        m.outcome, m.conformity = NOT_RUN, "not run"
        return self._outcome(NOT_RUN, [m], reason, rule=rule)

    @property
    def quantity(self) -> str:
        """The measurand's name, in the field's words."""
        ch = self.params.get("channel")
        return {
            "bandwidth_3db": "3 dB bandwidth",
            "flatness": "largest |gain| deviation",
            "phase_lag": "phase lag",
            "out_of_phase": "out-of-phase (−180°) frequency",
            "coherence": "lowest coherence γ²",
            "notch_depth": "notch depth",
            "thd": f"THD of the {ch or 'acceleration'}",
            "replay_nrms": f"NRMS error of the {ch or 'acceleration'}",
            "replay_peak": f"peak error of the {ch or 'acceleration'}",
            "replay_delay": _delay_name(ch or "displacement"),
            "spectrum_match": "lowest TRS/RRS",
        }[self.kind]

    def _finish(self, judge: Judgement, value, draws, components, detail="", data=None, note=""):
        """One judged measurand from a value and its Monte Carlo draws."""
        unc = _spread(value, draws, "Monte Carlo (JCGM 101)", components) if draws else None
        if unc is not None and self.kind != "phase_lag":  # the others cannot be negative
            unc.low = max(unc.low, 0.0)
        m = Measurand(self.quantity, value, self.unit, self.minimum, self.maximum, unc)
        if unc is None:
            m.note = note or "no uncertainty: the data carry no estimate of their noise"
        m.judge(judge.rule)
        return self._outcome(m.outcome, [m], detail, data, judge.rule)

    def evaluate(self, d: StepData, judge: Judgement | None = None) -> Outcome:
        """Measure on the step's data, with uncertainty, and judge by ``judge.rule``; NOT
        RUN if the data the kind needs is absent."""
        judge = judge or Judgement()
        need = KINDS[self.kind][1]
        if need == "frf" and d.frf is None:
            return self.not_run(f"step {self.step!r} measured no FRF", judge.rule)
        if need in ("sine", "replay") and d.reference is None:
            return self.not_run(f"step {self.step!r} has no time history", judge.rule)
        if need == "sine" and d.sine_frequency is None:
            return self.not_run(f"step {self.step!r} is not a sine dwell", judge.rule)
        try:
            return getattr(self, f"_m_{self.kind}")(d, judge)
        except InputDataError as err:
            return self._finish(judge, None, None, [], f"cannot measure: {err}")
        except (ArithmeticError, ValueError, IndexError, KeyError) as err:
            # a measurement that raises is a recorded failure, not a crashed certification
            return self._finish(
                judge, None, None, [], f"measurement raised {type(err).__name__}: {err}"
            )

    # ---------------------------------------------------------------- FRF kinds
    def _frf_kind(self, d: StepData, judge: Judgement, measure, *, sensitivity: bool = False):
        """Value of ``measure(f, H) -> (value, detail)`` on the unmasked lines, with Monte
        Carlo draws of H from its random error (and the displacement transducer's
        sensitivity where ``sensitivity``)."""
        F = d.frf
        f, H, eps, masked = mask_frf(F, judge.coherence_floor)
        if f.size < 2:
            raise InputDataError(
                f"fewer than 2 FRF lines above the coherence floor {judge.coherence_floor:g}"
            )
        value, detail = measure(f, H)
        if masked.size:
            detail = (detail + "; " if detail else "") + (
                f"{masked.size} line(s) below γ² = {judge.coherence_floor:g} masked"
            )
        data = {"masked_hz": masked}
        components, draws = [], None
        u_s = judge.sensitivity.get("table_displacement", 0.0) if sensitivity else 0.0
        if eps is not None and np.all(np.isfinite(eps)) and value is not None:
            rng = np.random.default_rng(zlib.crc32(self.name.encode()))
            n = DRAWS["frf"]
            shape = (n, f.size)
            z = (
                _hann_correlated(rng, shape)
                if F.kappa > 1.5
                else (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / math.sqrt(2)
            )
            # δH/H = ε·(z_r + i·z_i)·√2/√2: |H| and ∠H (rad) each with standard deviation ε
            Hd = H * (1 + eps * z * math.sqrt(2))
            if u_s:
                Hd = Hd * (1 + u_s * rng.standard_normal((n, 1)))
            draws = [measure(f, h)[0] for h in Hd]
            components.append(
                f"FRF random error per line (Type A, n_d = {F.n_averages}"
                + (", lines correlated as Hann-windowed" if F.kappa > 1.5 else "")
                + ")"
            )
            if u_s:
                components.append(
                    f"displacement transducer sensitivity (Type B, u = {100 * u_s:.2g} %)"
                )
        note = "" if draws else "no uncertainty: the FRF carries no random error"
        return self._finish(judge, value, draws, components, detail, data, note)

    def _m_bandwidth_3db(self, d: StepData, judge: Judgement) -> Outcome:
        def measure(f, H):
            bw = ind.bandwidth_3db_hz(f, H)
            if bw is None:  # still above −3 dB at the last line: at least that much
                return float(f[-1]), f"|H| above −3 dB up to the last line {f[-1]:g} Hz"
            return bw, ""

        return self._frf_kind(d, judge, measure)

    def _m_flatness(self, d: StepData, judge: Judgement) -> Outcome:
        lo0, hi = self.params.get("f_min"), self.params["f_max"]

        def measure(f, H):
            lo = f[0] if lo0 is None else lo0
            m = (f >= lo) & (f <= hi)
            if not m.any():
                raise InputDataError(f"no FRF lines in {lo:g}–{hi:g} Hz")
            db = 20 * np.log10(np.abs(H[m]))
            i = int(np.argmax(np.abs(db)))
            return float(abs(db[i])), f"{db[i]:+.2f} dB at {f[m][i]:.3g} Hz (band {lo:g}–{hi:g} Hz)"

        return self._frf_kind(d, judge, measure, sensitivity=True)

    def _m_phase_lag(self, d: StepData, judge: Judgement) -> Outcome:
        f0 = self.params["frequency"]

        def measure(f, H):
            if not f[0] <= f0 <= f[-1]:
                raise InputDataError(f"{f0:g} Hz is outside the measured {f[0]:g}–{f[-1]:g} Hz")
            return float(-np.interp(f0, f, unwrapped_phase_deg(H))), f"at {f0:g} Hz"

        return self._frf_kind(d, judge, measure)

    def _m_out_of_phase(self, d: StepData, judge: Judgement) -> Outcome:
        open_ended = self.maximum is None

        def measure(f, H):
            fc = ind.phase_crossover_hz(f, H)
            if fc is None:
                if open_ended:  # beyond the band is beyond any minimum inside it
                    return float(f[-1]), f"∠H stays above −180° up to {f[-1]:g} Hz"
                return None, f"∠H never reaches −180° up to {f[-1]:g} Hz"
            return fc, ""

        return self._frf_kind(d, judge, measure)

    def _m_coherence(self, d: StepData, judge: Judgement) -> Outcome:
        F = d.frf
        if F.coherence is None:
            raise InputDataError("the FRF has no coherence")
        f = np.asarray(F.frequency_hz)
        lo, hi = self.params.get("f_min", f[0]), self.params.get("f_max", f[-1])
        m = (f >= lo) & (f <= hi)
        if not m.any():
            raise InputDataError(f"no FRF lines in {lo:g}–{hi:g} Hz")
        c = np.asarray(F.coherence)[m]
        i = int(np.argmin(c))
        g2 = float(c[i])
        meas = Measurand(self.quantity, g2, self.unit, self.minimum, self.maximum)
        if F.n_averages > 1 and 0 < g2 < 1:
            # Bendat & Piersol: ε[γ̂²] = √2·(1 − γ²)/(|γ|·√n_d)
            s = math.sqrt(2) * (1 - g2) * math.sqrt(g2) / math.sqrt(F.n_averages)
            meas.uncertainty = Uncertainty(
                s,
                max(0.0, g2 - 1.96 * s),
                min(1.0, g2 + 1.96 * s),
                "first-order (Bendat & Piersol), normal, clipped to [0, 1]",
                [f"coherence estimate's random error (Type A, n_d = {F.n_averages})"],
            )
        else:
            meas.note = "no uncertainty: coherence of 0 or 1, or a single average"
        meas.judge(judge.rule)
        return self._outcome(
            meas.outcome,
            [meas],
            f"lowest at {f[m][i]:.3g} Hz (band {lo:g}–{hi:g} Hz)",
            rule=judge.rule,
        )

    def _m_notch_depth(self, d: StepData, judge: Judgement) -> Outcome:
        lo0, hi0 = self.params.get("f_min"), self.params.get("f_max")

        def measure(f, H):
            lo = f[0] if lo0 is None else lo0
            hi = f[-1] if hi0 is None else hi0
            m = (f >= lo) & (f <= hi)
            if m.sum() < 3:
                raise InputDataError(f"fewer than 3 FRF lines in {lo:g}–{hi:g} Hz")
            _, _, fn, mag = ind.peak_and_notch(f[m], H[m])
            if fn is None:
                return None, f"no notch in {lo:g}–{hi:g} Hz"
            return float(-20 * np.log10(mag)), f"notch at {fn:.3g} Hz"

        return self._frf_kind(d, judge, measure, sensitivity=True)

    # ---------------------------------------------------------------- sine dwell
    def _channel(self, d: StepData, default: str) -> tuple[str, np.ndarray, np.ndarray]:
        ch = self.params.get("channel", default)
        if ch == "displacement":
            return ch, d.reference, d.displacement
        if ch == "acceleration":
            demand = np.gradient(np.gradient(d.reference, 1 / d.fs), 1 / d.fs)
            return ch, demand, d.acceleration
        raise InputDataError(f"channel must be displacement or acceleration, got {ch!r}")

    def _m_thd(self, d: StepData, judge: Judgement) -> Outcome:
        _, _, y = self._channel(d, "acceleration")
        f0, fs = d.sine_frequency, d.fs
        t0, t1 = d.steady if d.steady else (d.time[0], d.time[-1])
        k0 = int(np.searchsorted(d.time, t0))
        n_per = fs / f0
        periods = int((min(t1, d.time[-1]) - d.time[k0]) * f0)
        if periods < 4:
            raise InputDataError(f"fewer than 4 steady periods at {f0:g} Hz")
        n = int(round(periods * n_per))
        seg = y[k0 : k0 + n] - np.mean(y[k0 : k0 + n])
        nh = int(self.params.get("harmonics", 10))
        df = fs / n
        win = np.hanning(n)

        def thd_of(x):
            Y = np.abs(np.fft.rfft(x * win))

            def amp(fh: float) -> float:  # window main lobe: sum ±2 bins (power)
                k = int(round(fh / df))
                return float(np.sqrt(np.sum(Y[max(k - 2, 0) : k + 3] ** 2)))

            harm = [amp(h * f0) for h in range(2, nh + 1) if h * f0 < fs / 2 - 3 * df]
            return 100 * math.sqrt(sum(a * a for a in harm)) / amp(f0), len(harm)

        thd, nharm = thd_of(seg)
        # noise: the residual of a least-squares fit of the fundamental and its harmonics
        t = np.arange(n) / fs
        hs = [h for h in range(1, nh + 1) if h * f0 < fs / 2]
        basis = np.column_stack(
            [np.ones(n)] + [g(2 * np.pi * h * f0 * t) for h in hs for g in (np.sin, np.cos)]
        )
        resid = seg - basis @ np.linalg.lstsq(basis, seg, rcond=None)[0]
        sigma = float(np.std(resid))
        rng = np.random.default_rng(zlib.crc32(self.name.encode()))
        draws = [thd_of(seg + sigma * rng.standard_normal(n))[0] for _ in range(DRAWS["sine"])]
        comp = [f"residual of the harmonic fit as white noise (Type A, σ = {sigma:.3g} m/s²)"]
        return self._finish(
            judge, thd, draws, comp, f"{nharm} harmonics of {f0:g} Hz over {periods} periods"
        )

    # ---------------------------------------------------------------- replay
    def _replay_draws(
        self, d: StepData, judge: Judgement, ch: str, r, y, fn, n: int, *, scale=True
    ):
        """Draws of ``fn(y')`` with y' = y·(1 + δ_s) + noise of the part of ``y`` not
        coherent with ``r``; returns (draws, components)."""
        f_psd, G = _noncoherent_psd(r, y, d.fs)
        rng = np.random.default_rng(zlib.crc32(self.name.encode()))
        u_s = judge.sensitivity.get(f"table_{ch}", 0.0) if scale else 0.0
        draws = []
        for _ in range(n):
            k = 1 + u_s * rng.standard_normal() if u_s else 1.0
            draws.append(fn(k * y + _noise(rng, f_psd, G, y.size, d.fs)))
        comps = [f"{ch} noise: the part not coherent with the demand, (1 − γ²)·G_yy (Type A)"]
        if u_s:
            comps.append(f"{ch} transducer sensitivity (Type B, u = {100 * u_s:.2g} %)")
        return draws, comps

    def _m_replay_nrms(self, d: StepData, judge: Judgement) -> Outcome:
        ch, r, y = self._channel(d, "acceleration")
        align = self.params.get("align", False)
        t = np.arange(r.size) / d.fs

        def value(yy):
            if align:
                yy = np.interp(t + delay(r, yy, d.fs), t, yy)
            return 100 * nrms(yy - r, r)

        v = value(y)
        detail = ch
        extra = []
        if align:
            lag = delay(r, y, d.fs)
            name = _delay_name(ch)
            detail += f", after removing the {name} of {lag * 1e3:.1f} ms (stsi_hil.measure.delay)"
            extra.append(Measurand(f"{name} (removed)", lag * 1e3, "ms", note="recorded"))
            extra[-1].judge(judge.rule)
        draws, comps = self._replay_draws(d, judge, ch, r, y, value, DRAWS["replay"])
        out = self._finish(judge, v, draws, comps, detail)
        out.measurands += extra
        return out

    def _m_replay_peak(self, d: StepData, judge: Judgement) -> Outcome:
        ch, r, y = self._channel(d, "acceleration")
        pr = np.max(np.abs(r))
        value = lambda yy: float(100 * abs(np.max(np.abs(yy)) - pr) / pr)  # noqa: E731
        py = np.max(np.abs(y))
        shown = (
            f"{py * 1e3:.4g} mm, demanded {pr * 1e3:.4g} mm"
            if ch == "displacement"
            else f"{py:.4g} m/s² ({py / sp.G:.3g} g), demanded {pr:.4g} m/s² ({pr / sp.G:.3g} g)"
        )
        draws, comps = self._replay_draws(d, judge, ch, r, y, value, DRAWS["replay"])
        return self._finish(judge, value(y), draws, comps, f"{ch}: peak achieved {shown}")

    def _m_replay_delay(self, d: StepData, judge: Judgement) -> Outcome:
        ch, r, y = self._channel(d, "displacement")
        value = lambda yy: delay(r, yy, d.fs) * 1e3  # noqa: E731
        draws, comps = self._replay_draws(d, judge, ch, r, y, value, DRAWS["replay"], scale=False)
        return self._finish(
            judge,
            value(y),
            draws,
            comps,
            f"{_delay_name(ch)}: lag at the cross-correlation peak (stsi_hil.measure.delay)",
        )

    def _m_spectrum_match(self, d: StepData, judge: Judgement) -> Outcome:
        p = self.params
        zeta = p.get("damping", 0.05)
        rule = p.get("rule", "srp_371")
        _, demand, achieved = self._channel(d, "acceleration")
        rrs_kind = p.get("rrs", "target")
        req = None
        if rrs_kind == "target":
            band = (p.get("f_min", 0.1), p.get("f_max", 50.0))
        else:
            if rrs_kind == "ac156":
                req = sp.ac156_rrs(sds=p["sds"], z_over_h=p.get("z_over_h", 0.0))
            elif rrs_kind == "ieee693":
                req = sp.ieee693_rrs(level=p.get("level", "high"), damping=zeta)
            else:  # a CSV table (path resolved by the profile loader)
                req = sp.read_rrs_csv(rrs_kind, damping=zeta)
            band = (p.get("f_min", req.band_hz[0]), p.get("f_max", req.band_hz[1]))
        f = sp.srp_frequencies(band[0], band[1], 100)
        dt = 1.0 / d.fs
        trs = sp.response_spectrum(achieved, dt, f, damping=zeta).psa
        rrs = sp.response_spectrum(demand, dt, f, damping=zeta).psa if req is None else req(f)
        lower = 0.10 if rule == "srp_371" else p.get("lower", 0.1)
        upper = 0.30 if rule == "srp_371" else p.get("upper")
        if rule == "srp_371":
            res = sp.srp_371_match(f, trs, rrs)
        else:
            res = sp.envelope_match(f, trs, rrs, lower=lower, upper=upper)
        ratio = 100 * trs / rrs
        draws_trs, comps = self._replay_draws(
            d,
            judge,
            "acceleration",
            demand,
            achieved,
            lambda yy: sp.response_spectrum(yy, dt, f, damping=zeta).psa,
            DRAWS["spectrum"],
        )
        dr = 100 * np.asarray(draws_trs) / rrs
        lo_m = Measurand("lowest TRS/RRS", float(ratio.min()), "%", 100 * (1 - lower))
        lo_m.uncertainty = _spread(lo_m.value, dr.min(axis=1), "Monte Carlo (JCGM 101)", comps)
        ms = [lo_m]
        hi_m = Measurand(
            "highest TRS/RRS",
            float(ratio.max()),
            "%",
            maximum=None if upper is None else 100 * (1 + upper),
        )
        hi_m.uncertainty = _spread(hi_m.value, dr.max(axis=1), "Monte Carlo (JCGM 101)", comps)
        ms.append(hi_m)
        if rule == "srp_371":
            run = Measurand(
                "adjacent points below the RRS",
                float(res.max_adjacent_below),
                "1",
                maximum=9.0,
                note="a count on the 100-points-a-decade grid: no uncertainty",
            )
            ms.append(run)
        for m in ms:
            m.judge(judge.rule)
        dense = rule != "srp_371" or not any("per decade" in r for r in res.reasons)
        verdict = PASS if all(m.outcome != FAIL for m in ms) and dense else FAIL
        detail = "; ".join(res.reasons or [f"{res.rule}: met over {band[0]:g}–{band[1]:g} Hz"])
        detail += f" (TRS/RRS {ratio.min():.0f}–{ratio.max():.0f} %, {f.size} points, ζ = {zeta:g})"
        data = {
            "frequency_hz": f,
            "trs": trs,
            "rrs": rrs,
            "trs_low": np.percentile(draws_trs, 2.5, axis=0) - np.median(draws_trs, axis=0) + trs,
            "trs_high": np.percentile(draws_trs, 97.5, axis=0) - np.median(draws_trs, axis=0) + trs,
            "lower": lower,
            "upper": upper,
            "damping": zeta,
            "rrs_source": "the demanded motion's own spectrum" if req is None else req.source,
            "match": res.as_dict(),
        }
        return self._outcome(verdict, ms, detail, data, judge.rule)


def _delay_name(channel: str) -> str:
    """The delay by what it is: how far the table lags the demand in that channel."""
    return (
        "displacement tracking delay" if channel == "displacement" else "acceleration replay delay"
    )


def _match_limit_text(p: dict) -> str:
    rule = p.get("rule", "srp_371")
    if rule == "srp_371":
        return "SRP 3.7.1-style: TRS/RRS ≥ 90 %, ≤ 130 %, ≤ 9 adjacent points below 100 %"
    lo, up = p.get("lower", 0.1), p.get("upper")
    return f"envelope: TRS/RRS ≥ {100 * (1 - lo):g} %" + (
        f", ≤ {100 * (1 + up):g} %" if up is not None else ""
    )
