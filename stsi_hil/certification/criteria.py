"""Acceptance criteria: declared measurements with a unit and limits, and their outcomes.

Like a test executive's measurements, each :class:`Criterion` names what is measured, on
which step, in which unit, and its limits (``minimum``/``maximum``, either optional). Its
:meth:`Criterion.evaluate` turns a step's data into an :class:`Outcome` — ``PASS``,
``FAIL`` or ``NOT RUN`` (the step did not run or errored; the reason is kept) — with the
measured value and the limit as text. A criterion whose measurement cannot be made (e.g. no
−180° crossing in the measured band when a range is required) fails and says why.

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
``replay_delay``       ms      lag of the achieved behind the demanded (:func:`~stsi_hil.measure.delay`)
``spectrum_match``     %       TRS/RRS at the decisive point (the worst violation, else the
                               lowest ratio); pass by the rule
=====================  ======  =============================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from stsi_hil import indicators as ind
from stsi_hil.certification import spectra as sp
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.frf import unwrapped_phase_deg
from stsi_hil.measure import delay, nrms
from stsi_physics.schema import declare, read_section, read_value

__all__ = [
    "Criterion",
    "Outcome",
    "StepData",
    "KINDS",
    "CRITERION_KEYS",
    "PARAMETERS",
    "read_criterion",
    "PASS",
    "FAIL",
    "NOT_RUN",
]

PASS, FAIL, NOT_RUN = "PASS", "FAIL", "NOT RUN"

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
        ("rule", "rrs", "damping", "f_min", "f_max", "lower", "upper", "sds", "z_over_h", "level"),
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
    align      flag                       optional  remove the delay before the NRMS
""")
_RRS = ("target", "ac156", "ieee693")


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
    return Criterion(name, kind, v["step"], lo, hi, params, v.get("description", ""))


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
class Outcome:
    """One criterion's result."""

    name: str
    kind: str
    step: str
    outcome: str
    measured: float | None
    unit: str
    limit: str
    detail: str = ""
    data: dict = field(default_factory=dict)  # curves for the report (not in the JSON)

    def as_dict(self) -> dict:
        """The outcome for the JSON report (without the curves)."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "data"}
        return {**d, "measured": None if self.measured is None else float(self.measured)}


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
    """

    name: str
    kind: str
    step: str
    minimum: float | None = None
    maximum: float | None = None
    params: dict = field(default_factory=dict)
    description: str = ""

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

    def not_run(self, reason: str) -> Outcome:
        return Outcome(
            self.name, self.kind, self.step, NOT_RUN, None, self.unit, self.limit_text(), reason
        )

    def _judge(self, value: float | None, detail: str = "", data: dict | None = None) -> Outcome:
        if value is None or not math.isfinite(value):
            verdict = FAIL
        else:
            ok = (self.minimum is None or value >= self.minimum) and (
                self.maximum is None or value <= self.maximum
            )
            verdict = PASS if ok else FAIL
        return Outcome(
            self.name,
            self.kind,
            self.step,
            verdict,
            value,
            self.unit,
            self.limit_text(),
            detail,
            data or {},
        )

    def evaluate(self, d: StepData) -> Outcome:
        """Measure on the step's data and judge; NOT RUN if the data the kind needs is absent."""
        need = KINDS[self.kind][1]
        if need == "frf" and d.frf is None:
            return self.not_run(f"step {self.step!r} measured no FRF")
        if need in ("sine", "replay") and d.reference is None:
            return self.not_run(f"step {self.step!r} has no time history")
        if need == "sine" and d.sine_frequency is None:
            return self.not_run(f"step {self.step!r} is not a sine dwell")
        try:
            return getattr(self, f"_m_{self.kind}")(d)
        except InputDataError as err:
            return self._judge(None, f"cannot measure: {err}")
        except (ArithmeticError, ValueError, IndexError, KeyError) as err:
            # a measurement that raises is a recorded failure, not a crashed certification
            return self._judge(None, f"measurement raised {type(err).__name__}: {err}")

    # ---------------------------------------------------------------- FRF kinds
    def _frf(self, d: StepData):
        F = d.frf
        return np.asarray(F.frequency_hz, float), np.asarray(F.response)

    def _m_bandwidth_3db(self, d: StepData) -> Outcome:
        f, H = self._frf(d)
        bw = ind.bandwidth_3db_hz(f, H)
        if bw is None:  # still above −3 dB at the last line: at least that much
            return self._judge(float(f[-1]), f"|H| above −3 dB up to the last line {f[-1]:g} Hz")
        return self._judge(bw)

    def _m_flatness(self, d: StepData) -> Outcome:
        f, H = self._frf(d)
        lo, hi = self.params.get("f_min", f[0]), self.params["f_max"]
        m = (f >= lo) & (f <= hi)
        if not m.any():
            raise InputDataError(f"no FRF lines in {lo:g}–{hi:g} Hz")
        db = 20 * np.log10(np.abs(H[m]))
        i = int(np.argmax(np.abs(db)))
        return self._judge(
            float(abs(db[i])), f"{db[i]:+.2f} dB at {f[m][i]:.3g} Hz (band {lo:g}–{hi:g} Hz)"
        )

    def _m_phase_lag(self, d: StepData) -> Outcome:
        f, H = self._frf(d)
        f0 = self.params["frequency"]
        if not f[0] <= f0 <= f[-1]:
            raise InputDataError(f"{f0:g} Hz is outside the measured {f[0]:g}–{f[-1]:g} Hz")
        ph = unwrapped_phase_deg(H)
        return self._judge(float(-np.interp(f0, f, ph)), f"at {f0:g} Hz")

    def _m_out_of_phase(self, d: StepData) -> Outcome:
        f, H = self._frf(d)
        fc = ind.phase_crossover_hz(f, H)
        if fc is None:
            if self.maximum is None:  # beyond the band is beyond any minimum inside it
                return self._judge(float(f[-1]), f"∠H stays above −180° up to {f[-1]:g} Hz")
            return self._judge(None, f"∠H never reaches −180° up to {f[-1]:g} Hz")
        return self._judge(fc)

    def _m_coherence(self, d: StepData) -> Outcome:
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
        return self._judge(float(c[i]), f"lowest at {f[m][i]:.3g} Hz (band {lo:g}–{hi:g} Hz)")

    def _m_notch_depth(self, d: StepData) -> Outcome:
        f, H = self._frf(d)
        lo, hi = self.params.get("f_min", f[0]), self.params.get("f_max", f[-1])
        m = (f >= lo) & (f <= hi)
        if m.sum() < 3:
            raise InputDataError(f"fewer than 3 FRF lines in {lo:g}–{hi:g} Hz")
        _, _, fn, mag = ind.peak_and_notch(f[m], H[m])
        if fn is None:
            return self._judge(None, f"no notch in {lo:g}–{hi:g} Hz")
        return self._judge(float(-20 * np.log10(mag)), f"notch at {fn:.3g} Hz")

    # ---------------------------------------------------------------- sine dwell
    def _channel(self, d: StepData, default: str) -> tuple[str, np.ndarray, np.ndarray]:
        ch = self.params.get("channel", default)
        if ch == "displacement":
            return ch, d.reference, d.displacement
        if ch == "acceleration":
            demand = np.gradient(np.gradient(d.reference, 1 / d.fs), 1 / d.fs)
            return ch, demand, d.acceleration
        raise InputDataError(f"channel must be displacement or acceleration, got {ch!r}")

    def _m_thd(self, d: StepData) -> Outcome:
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
        Y = np.abs(np.fft.rfft(seg * np.hanning(n)))
        df = fs / n
        nh = int(self.params.get("harmonics", 10))

        def amp(fh: float) -> float:  # window main lobe: sum ±2 bins (power)
            k = int(round(fh / df))
            return float(np.sqrt(np.sum(Y[max(k - 2, 0) : k + 3] ** 2)))

        a1 = amp(f0)
        harm = [amp(h * f0) for h in range(2, nh + 1) if h * f0 < fs / 2 - 3 * df]
        thd = 100 * math.sqrt(sum(a * a for a in harm)) / a1
        return self._judge(thd, f"{len(harm)} harmonics of {f0:g} Hz over {periods} periods")

    # ---------------------------------------------------------------- replay
    def _m_replay_nrms(self, d: StepData) -> Outcome:
        ch, r, y = self._channel(d, "acceleration")
        detail = ch
        if self.params.get("align", False):
            lag = delay(r, y, d.fs)
            t = np.arange(r.size) / d.fs
            y = np.interp(t + lag, t, y)
            detail += f", after removing the {lag * 1e3:.1f} ms delay"
        return self._judge(100 * nrms(y - r, r), detail)

    def _m_replay_peak(self, d: StepData) -> Outcome:
        ch, r, y = self._channel(d, "acceleration")
        pr, py = np.max(np.abs(r)), np.max(np.abs(y))
        return self._judge(
            float(100 * abs(py - pr) / pr), f"{ch}: achieved {py:.4g}, demanded {pr:.4g} (SI)"
        )

    def _m_replay_delay(self, d: StepData) -> Outcome:
        ch, r, y = self._channel(d, "displacement")
        return self._judge(delay(r, y, d.fs) * 1e3, ch)

    def _m_spectrum_match(self, d: StepData) -> Outcome:
        p = self.params
        zeta = p.get("damping", 0.05)
        rule = p.get("rule", "srp_371")
        _, demand, achieved = self._channel(d, "acceleration")
        rrs_kind = p.get("rrs", "target")
        if rrs_kind == "target":
            band = (p.get("f_min", 0.1), p.get("f_max", 50.0))
        elif rrs_kind == "ac156":
            req = sp.ac156_rrs(sds=p["sds"], z_over_h=p.get("z_over_h", 0.0))
            band = (p.get("f_min", req.band_hz[0]), p.get("f_max", req.band_hz[1]))
        elif rrs_kind == "ieee693":
            req = sp.ieee693_rrs(level=p.get("level", "high"), damping=zeta)
            band = (p.get("f_min", req.band_hz[0]), p.get("f_max", req.band_hz[1]))
        else:  # a CSV table (path resolved by the profile loader)
            req = sp.read_rrs_csv(rrs_kind, damping=zeta)
            band = (p.get("f_min", req.band_hz[0]), p.get("f_max", req.band_hz[1]))
        f = sp.srp_frequencies(band[0], band[1], 100)
        dt = 1.0 / d.fs
        trs = sp.response_spectrum(achieved, dt, f, damping=zeta).psa
        if rrs_kind == "target":
            rrs = sp.response_spectrum(demand, dt, f, damping=zeta).psa
        else:
            rrs = req(f)
        if rule == "srp_371":
            res = sp.srp_371_match(f, trs, rrs)
        else:
            res = sp.envelope_match(f, trs, rrs, lower=p.get("lower", 0.1), upper=p.get("upper"))
        out = Outcome(
            self.name,
            self.kind,
            self.step,
            PASS if res.passed else FAIL,
            _decisive_ratio(res, rule, p),
            "%",
            self.limit_text(),
            "; ".join(res.reasons or [f"{res.rule}: met over {band[0]:g}–{band[1]:g} Hz"])
            + f" (TRS/RRS {100 * np.min(trs / rrs):.0f}–{100 * np.max(trs / rrs):.0f} %,"
            f" {f.size} points)",
            {"frequency_hz": f, "trs": trs, "rrs": rrs, "damping": zeta, "match": res.as_dict()},
        )
        return out


def _match_limit_text(p: dict) -> str:
    rule = p.get("rule", "srp_371")
    if rule == "srp_371":
        return "SRP 3.7.1: ≤ 10 % below, ≤ 9 adjacent points below, ≤ 30 % above"
    lo, up = p.get("lower", 0.1), p.get("upper")
    return f"envelope: ≥ {100 * (1 - lo):g} % of RRS" + (
        f", ≤ {100 * (1 + up):g} %" if up is not None else ""
    )


def _decisive_ratio(res, rule: str, p: dict) -> float:
    """TRS/RRS (%) at the point that decides: the worst violation relative to its tolerance."""
    lower = 0.10 if rule == "srp_371" else p.get("lower", 0.1)
    upper = 0.30 if rule == "srp_371" else p.get("upper")
    over = res.worst_above - upper if upper is not None else -math.inf
    ratio = res.trs / res.rrs
    if over > 0 and over >= res.worst_below - lower:
        return float(100 * ratio.max())
    return float(100 * ratio.min())
