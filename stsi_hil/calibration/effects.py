"""The library of candidate effects the nominal model may lack.

Each :class:`Effect` is a documented physical augmentation of the linear loop of
:mod:`stsi_hil.model` with its own parameters (SI, fitted in log space within bounds).
Names, parameters and where each effect lives in the plant and the model are one table,
:data:`sim_backend.plant.DISCOVERABLE`: a named effect is switched on in ``stsi simulate
--effect`` and the ``sim:`` device's ``effect=`` option by the same name and parameters,
and the linear ones are applied to the model by that table too. ``docs/calibration.md``
describes each one; in short:

========================  ==============================================================
``transport_delay``       pure delay τ in the forward path (valve command), e^{−sτ}
``valve_dynamics``        second-order main spool ω²/(s² + 2ζωs + ω²) behind the first-order
                          T_d stage (a two-stage valve; ω → ∞ is the nominal valve)
``flow_nonlinearity``     orifice law Q = Q_r·sat(s)·√(1 − sgn(s)·P_L/P_s) with the spool
                          stopping at ``max_opening``; linearized per run (below)
``friction``              Coulomb friction F_c·sgn(ẋ) on the actuator; linearized per run
``foundation_compliance`` reaction mass M_f under the actuator on a spring K_f and damper
                          C_f to ground (given as M_f, f_f, ζ_f)
``specimen_mode``         one more specimen mode: modal mass m, frequency f, damping ζ, on
                          the table (a parallel oscillator) or carried by the specimen's top
                          DOF (two variants, the better one kept)
``sensor_filter``         second-order Butterworth F(s) at f_c on the measured channels;
                          in the feedback *and* the measurement (the controller feeds
                          back the measured displacement)
``leakage``               the leakage C_l refitted (only when C_l is not a free parameter)
``table_stiffness``       a table-to-ground spring K_t (only when K_t is not free)
========================  ==============================================================

Every frequency-like parameter is started on a grid across the whole measured band (three
points per octave) plus the frequencies the residual trace points at
(:mod:`stsi_hil.calibration.trace`); a delay starts at the trace's phase slope too.

**Nonlinear candidates** enter through equivalent linearization on each run's own
operating samples (table velocity v, spool s and load pressure P_L of that run, see
:mod:`stsi_hil.calibration.runs`): the least-squares equivalent gain
``c_eq = E[F(v)·v]/E[v²]``, which is the describing function for a sine
(4F_c/(π·ω·X) for Coulomb friction) and the statistical linearization for a Gaussian
random test (F_c·√(2/π)/σ_v). Friction adds c_eq to the table damping; the flow law is
regressed on (s, P_L): Q/Q_r ≈ k_s·s + k_p·P_L, which scales the flow gain by k_s and adds
−Q_r·k_p to the leakage. Both depend on the run's amplitude, so runs at several levels
separate them from the linear parameters (C_t, C_l, CF·G_p) they resemble at one level.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from sim_backend.plant import DISCOVERABLE, FLOW_LAW_OFF, SATURATION_OFF, PlantEffects
from stsi_hil.errors import ProfileError
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.mechanics import orifice_flow
from stsi_physics.parameters import SystemParameters

__all__ = ["EffectParameter", "Effect", "LIBRARY", "CANDIDATES", "get_effect"]

#: Start points per octave of the measured band for frequency-like parameters.
PER_OCTAVE = 3
_NO_EFFECTS = PlantEffects()


@dataclass(frozen=True)
class EffectParameter:
    """One parameter of an effect.

    Attributes
    ----------
    name : str
    unit : str
        SI unit of the value.
    lower, upper : float
        Bounds (SI, or factors for ``factor`` parameters).
    starts : tuple of float
        Start values tried before the local fit (a grid for frequency-like parameters).
    null : float or None
        A value at which the effect (nearly) vanishes: the candidate's start set always
        holds the all-null point, so its fit never ends worse than the model without it.
    factor : bool
        True: the value multiplies the nominal value of ``name``'s nominal symbol.
    meaning : str
    frequency : bool
        A frequency-like parameter (a frequency, a corner, a delay): started on a grid
        across the measured band, its optima compared for multi-modality.
    key : bool
        The effect is not identified unless this parameter is (see
        :meth:`Effect.identified`).
    """

    name: str
    unit: str
    lower: float
    upper: float
    starts: tuple[float, ...]
    null: float | None = None
    factor: bool = False
    meaning: str = ""
    frequency: bool = False
    key: bool = True


class Effect:
    """Base of the candidate effects.

    Subclasses set :attr:`name`, :attr:`nonlinear` and implement :meth:`parameters` (and
    :meth:`apply` when the table's own application is not the model's, i.e. nonlinear
    effects, which are linearized).
    """

    name = ""
    nonlinear = False
    #: nominal symbols that the effect makes meaningless (not fitted with it)
    replaces: tuple[str, ...] = ()
    #: (field, what): the nominal model has the effect already when ``field`` > 0
    present: tuple[str, str] | None = None
    #: a nominal symbol that, when it is free, already covers the effect
    covered_by: str | None = None
    #: groups of parameters of which one must be identified (default: the key ones)
    key_groups: tuple[tuple[str, ...], ...] | None = None
    #: the parameter that is a resonance frequency (Hz): it must lie within the coherent
    #: lines, below the lowest one only its quasi-static tail is seen, which a stiffness,
    #: a damping or a gain change mimics
    resonance: str | None = None
    #: parameters of a hard nonlinearity that the time history, not the FRF, determines:
    #: once the FRF fit proposes the first, they are fitted in turn to the time-domain
    #: error of the plant running the effect in its own form (:meth:`time_range` gives
    #: where to look)
    time_fitted: tuple[str, ...] = ()

    #: how far above the highest measured line a frequency of the effect is still seen
    #: (a resonance must lie in the band; a corner's phase lag reaches far below it)
    reach = 1.2

    def __init__(self, **variant):
        #: word options of the table's entry (``attach="top"``)
        self.variant = dict(variant)
        #: parameter -> (lower, upper) the user restricted it to (``--candidates``)
        self.bounds: dict[str, tuple[float, float]] = {}

    def restricted(self, bounds: dict[str, tuple[float, float]], runs) -> Effect:
        """A copy whose parameters are held within ``bounds`` (SI).

        Raises
        ------
        ProfileError
            An unknown parameter, a range outside the parameter's own bounds, or a
            frequency range the measured band does not reach.
        """
        own = {ep.name: ep for ep in self.parameters(runs)}
        lo_f, hi_f = _freqs(runs)
        for name, (lo, hi) in bounds.items():
            if name not in own:
                raise ProfileError(
                    f"--candidates {self.name}: unknown parameter {name!r} "
                    f"(known: {', '.join(own)})"
                )
            ep = own[name]
            if hi < ep.lower or lo > ep.upper:
                raise ProfileError(
                    f"--candidates {self.name}:{name}={lo:g}:{hi:g} lies outside its bounds "
                    f"{ep.lower:g}–{ep.upper:g} {ep.unit}"
                )
            if ep.unit == "Hz" and (hi < lo_f / 2 or lo > self.reach * hi_f):
                raise ProfileError(
                    f"--candidates {self.name}:{name}={lo:g}:{hi:g} Hz: the data do not reach "
                    f"it (lines {lo_f:.3g}–{hi_f:.3g} Hz; a {self.name} is seen up to "
                    f"{self.reach:g} x the highest line)"
                )
        out = copy.copy(self)
        out.bounds = dict(bounds)
        return out

    def bounded_parameters(self, runs, trace=None) -> list[EffectParameter]:
        """:meth:`parameters` within the user's :attr:`bounds` (starts inside them)."""
        out = []
        for ep in self.parameters(runs, trace):
            if ep.name in self.bounds:
                lo, hi = self.bounds[ep.name]
                lo, hi = max(lo, ep.lower), min(hi, ep.upper)
                starts = tuple(v for v in ep.starts if lo <= v <= hi) or (math.sqrt(lo * hi),)
                null = ep.null if ep.null is not None and lo <= ep.null <= hi else None
                ep = replace(ep, lower=lo, upper=hi, starts=starts, null=null)
            out.append(ep)
        return out

    @property
    def meaning(self) -> str:
        return DISCOVERABLE[self.name].meaning

    @property
    def label(self) -> str:
        """The name, with the variant when there is one (``specimen_mode (attach=top)``)."""
        if not self.variant:
            return self.name
        return f"{self.name} ({', '.join(f'{k}={v}' for k, v in self.variant.items())})"

    def parameters(self, runs, trace=None) -> list[EffectParameter]:  # pragma: no cover
        raise NotImplementedError

    def unavailable(self, runs, free: Sequence[str]) -> str | None:
        """Why the effect cannot be tried on these runs with these free symbols, or None.

        A nonlinear effect is linearized on each run's operating samples, so it needs them.
        """
        if self.nonlinear and any(r.samples is None for r in runs):
            return "needs time histories (operating samples) and the table's rated_flow"
        if self.present and getattr(runs[0].base, self.present[0]) > 0:
            return f"the model already has {self.present[1]}"
        if self.covered_by in free:
            return f"{self.covered_by} is already a free parameter"
        return None

    def time_range(self, runs, values: dict, name: str) -> tuple[float, float] | None:
        """Where to fit parameter ``name`` of :attr:`time_fitted` in the time domain, given
        the current ``values`` (SI); None when there is nothing to fit there."""
        return None

    def apply(self, p: SystemParameters, values: dict, run) -> tuple[SystemParameters, dict]:
        """Augmented parameters for one run, and extra loop blocks: ``sensor_filter_hz``
        (Butterworth cut-off, Hz) and ``pilot_lag_s`` (first-order valve stage, s).

        The linear effects go through the one table (:data:`sim_backend.plant.DISCOVERABLE`);
        what it switches on in :class:`~sim_backend.plant.PlantEffects` becomes a loop block.
        """
        q, e = DISCOVERABLE[self.name].apply(p, _NO_EFFECTS, values, **self.variant)
        extra = {}
        if e.sensor_filter_hz > 0:
            extra["sensor_filter_hz"] = e.sensor_filter_hz
        if e.valve_pilot and q.valve_fn > 0:
            extra["pilot_lag_s"] = p.Td
        return q, extra

    def identified(self, fit, params: Sequence[EffectParameter]) -> tuple[bool, str]:
        """Whether the fit determines the effect: every key parameter identified (or, with
        :attr:`key_groups`, every one of some group); secondary ones may stay open.

        Returns
        -------
        (bool, str)
            The verdict and, when False, why.
        """
        groups = self.key_groups or (tuple(ep.name for ep in params if ep.key),)
        # a secondary parameter (a damping ratio) may stay undetermined: it is flagged
        bad = [ep.name for ep in params if ep.key and not _ok(fit, ep.name, strict=False)]
        if bad and not self.key_groups:
            return False, f"{', '.join(bad)} not determined by the data"
        for g in groups:
            if all(_ok(fit, n, strict=True) for n in g):
                return True, ""
        return False, f"{' or '.join(', '.join(g) for g in groups)} not identified by the data"


def _ok(fit, name: str, *, strict: bool) -> bool:
    fl = fit.flags.get(name, [])
    if any(f.startswith("unidentifiable") for f in fl):
        return False
    return not (strict and any(f.startswith("poorly") for f in fl))


# ------------------------------------------------------------------ start grids


def _freqs(runs) -> tuple[float, float]:
    lo = min(float(b.frequency_hz.min()) for r in runs for b in r.blocks)
    hi = max(float(b.frequency_hz.max()) for r in runs for b in r.blocks)
    return lo, hi


def _grid(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.geomspace(lo, hi, n))


def band_grid(lo: float, hi: float, *, per_octave: int = PER_OCTAVE) -> tuple[float, ...]:
    """Log-spaced start values from ``lo`` to ``hi``, ``per_octave`` per octave (≥ 3)."""
    n = max(3, int(math.ceil(per_octave * math.log2(max(hi / lo, 1.0 + 1e-9)))) + 1)
    return _grid(lo, hi, n)


def _with_seeds(grid, seeds, lo: float, hi: float) -> tuple[float, ...]:
    """The grid plus the trace's seeds inside [lo, hi], sorted, near-duplicates merged."""
    vals = sorted({*grid, *(float(s) for s in seeds if lo <= s <= hi)})
    out: list[float] = []
    for v in vals:
        if not out or v > out[-1] * 1.03:
            out.append(v)
    return tuple(out)


def _frequency(name, runs, trace, lo_f, hi_f, meaning, *, null=1e5) -> EffectParameter:
    """A corner frequency (Hz) whose effect vanishes at ``null``: started on a band grid
    from ``lo_f`` to ``hi_f`` and at the trace's frequencies."""
    seeds = trace.seed_frequencies if trace is not None else ()
    return EffectParameter(
        name,
        "Hz",
        0.5,
        1e5,
        _with_seeds(band_grid(lo_f, hi_f), seeds, lo_f / 2, 2 * hi_f),
        null,
        meaning=meaning,
        frequency=True,
    )


def _moving_mass(runs) -> float:
    p = runs[0].base
    return p.Mt + p.specimen_mass


# ------------------------------------------------------------------ the effects


class TransportDelay(Effect):
    name = "transport_delay"

    def parameters(self, runs, trace=None):
        starts = _grid(1e-4, 2e-2, 10)
        if trace is not None and trace.tau != 0:
            t = abs(trace.tau)
            starts = _with_seeds(starts, (t, 0.5 * t, 2 * t), 1e-6, 0.1)
        return [
            EffectParameter("tau", "s", 1e-6, 0.1, starts, 1e-6, meaning="delay", frequency=True)
        ]


class ValveDynamics(Effect):
    name = "valve_dynamics"
    reach = 8.0

    #: the model has it already when this field is > 0 (and what it then has)
    present = ("valve_fn", "a second-order valve")

    def parameters(self, runs, trace=None):
        lo, hi = _freqs(runs)
        return [
            _frequency("valve_fn", runs, trace, max(lo, 1.0), 8 * hi, "spool natural frequency"),
            EffectParameter(
                "valve_zeta",
                "1",
                0.05,
                3.0,
                (0.4, 0.8),
                0.7,
                meaning="spool damping ratio",
                key=False,
            ),
        ]


class FlowNonlinearity(Effect):
    name = "flow_nonlinearity"
    nonlinear = True
    #: the orifice law, the spool stop, or both: one of the two must be identified
    key_groups = (("supply_pressure",), ("max_opening",))
    #: a stop clips the valve flow in time: its equivalent gain is a second-order statistic
    #: that G_p, T_d, C_t and the orifice law can trade against at two levels (referee case
    #: ref332: a stop at 2.2 σ of the spool changes the top level's gain by 3 %, and the
    #: FRF fit put it at 0.161 for a true 0.234), while the clipped samples show in the time
    #: history; the supply pressure is refitted there with it (they share the gain drop)
    time_fitted = ("max_opening", "supply_pressure")

    def time_range(self, runs, values, name):
        """The stop: from half its current value to the largest operating spool |s| (a
        stop beyond it clips nothing; None when it lies there already). The supply
        pressure: from just above the largest operating |P_L| (the orifice law needs
        P_s > |P_L|) to its null (no pressure drop)."""
        key = {"max_opening": "s", "supply_pressure": "P"}[name]
        reach = max(
            (float(np.max(np.abs(r.samples[key]))) for r in runs if r.samples is not None),
            default=0.0,
        )
        if name == "max_opening":
            stop = values[name]
            return (max(0.5 * stop, 1e-4), reach) if 0 < stop < reach else None
        lo = max(1.05 * reach, 5e5)
        return (lo, 10 * FLOW_LAW_OFF) if lo < 10 * FLOW_LAW_OFF else None

    def parameters(self, runs, trace=None):
        sig = max(
            (float(np.std(r.samples["s"])) for r in runs if r.samples is not None), default=0.0
        )
        stops = tuple(f * sig for f in (0.8, 1.5, 3.0) if sig > 0) + (2 * SATURATION_OFF,)
        return [
            EffectParameter(
                "supply_pressure",
                "Pa",
                5e5,
                10 * FLOW_LAW_OFF,
                (*_grid(3e6, 2e8, 6), 10 * FLOW_LAW_OFF),
                10 * FLOW_LAW_OFF,
                meaning="supply pressure P_s",
            ),
            EffectParameter(
                "max_opening",
                "1",
                1e-4,
                2 * SATURATION_OFF,
                stops,
                2 * SATURATION_OFF,
                meaning="spool stop, fraction of full opening",
            ),
        ]

    @staticmethod
    def gains(samples: dict, ps: float, smax: float) -> tuple[float, float]:
        """Equivalent (k_s, k_p): Q/Q_r ≈ k_s·s + k_p·P_L by least squares on the samples,
        Q the plant's own orifice law (:func:`stsi_physics.mechanics.orifice_flow`)."""
        s, P = samples["s"], samples["P"]
        q = orifice_flow(np.clip(s, -smax, smax), P, 1.0, ps)
        A = np.stack([s, P], axis=1)
        scale = np.array([np.std(s) or 1.0, np.std(P) or 1.0])
        coef, *_ = np.linalg.lstsq(A / scale, q, rcond=None)
        k = coef / scale
        return float(k[0]), float(k[1])

    def apply(self, p, values, run):
        ks, kp = self.gains(
            run.samples, values["supply_pressure"], min(values["max_opening"], p.max_opening)
        )
        ks = max(ks, 1e-3)
        qr = p.rated_flow
        # the flow per opening drops, the opening per volt does not: scale the flow gain
        # and the rated flow together (the spool command u = v·valve_gain·Kv/Q_r is kept)
        return (
            p.with_(
                Kv=p.Kv * ks,
                Cl=max(p.Cl - qr * kp, 0.0),
                limits={**p.limits, "rated_flow": qr * ks},
            ),
            {},
        )


class Friction(Effect):
    name = "friction"
    nonlinear = True

    def parameters(self, runs, trace=None):
        w = _moving_mass(runs) * STANDARD_GRAVITY
        return [
            EffectParameter(
                "coulomb_force",
                "N",
                1e-6 * w,
                2.0 * w,
                _grid(1e-3 * w, 0.3 * w, 6),
                1e-6 * w,
                meaning="Coulomb force F_c",
            ),
        ]

    @staticmethod
    def equivalent_damping(samples: dict, fc: float) -> float:
        """c_eq = F_c·E|v|/E[v²] (N·s/m)."""
        v = samples["v"]
        return float(fc * np.mean(np.abs(v)) / max(np.mean(v * v), 1e-300))

    def apply(self, p, values, run):
        return p.with_(Ct=p.Ct + self.equivalent_damping(run.samples, values["coulomb_force"])), {}


class FoundationCompliance(Effect):
    name = "foundation_compliance"
    reach = 3.0
    resonance = "foundation_hz"

    present = ("Mf", "a reaction mass")

    def parameters(self, runs, trace=None):
        m = _moving_mass(runs)
        lo, hi = _freqs(runs)
        f = _frequency("foundation_hz", runs, trace, max(lo, 0.5), 3 * hi, "sqrt(Kf/Mf)/2π")
        return [
            EffectParameter(
                "Mf", "kg", 0.02 * m, 100 * m, (0.3 * m, 1.5 * m, 6 * m), m, meaning="reaction mass"
            ),
            EffectParameter(
                f.name, "Hz", 0.3, 1e5, f.starts, 1e5, meaning=f.meaning, frequency=True
            ),
            EffectParameter(
                "foundation_zeta",
                "1",
                0.002,
                2.0,
                (0.05,),
                0.05,
                meaning="Cf/(2·sqrt(Kf·Mf))",
                key=False,
            ),
        ]


class SpecimenMode(Effect):
    name = "specimen_mode"
    resonance = "mode_hz"

    def unavailable(self, runs, free):
        if self.variant.get("attach") == "top" and runs[0].base.n_dof == 0:
            return "no specimen DOF to carry it (the table variant applies)"
        return super().unavailable(runs, free)

    def parameters(self, runs, trace=None):
        m = _moving_mass(runs)
        lo, hi = _freqs(runs)
        f = _frequency("mode_hz", runs, trace, max(lo, 0.3), 1.2 * hi, "fixed-base frequency")
        return [
            EffectParameter(
                "mode_mass",
                "kg",
                1e-6 * m,
                5 * m,
                (0.03 * m, 0.2 * m),
                1e-6 * m,
                meaning="modal mass",
            ),
            EffectParameter(
                f.name, "Hz", 0.2, 1000.0, f.starts, hi, meaning=f.meaning, frequency=True
            ),
            EffectParameter(
                "mode_zeta", "1", 1e-3, 0.7, (0.03,), 0.03, meaning="damping ratio", key=False
            ),
        ]


class SensorFilter(Effect):
    name = "sensor_filter"
    reach = 10.0

    def parameters(self, runs, trace=None):
        lo, hi = _freqs(runs)
        return [_frequency("sensor_filter_hz", runs, trace, max(lo, 1.0), 10 * hi, "cut-off")]


class Leakage(Effect):
    name = "leakage"

    covered_by = "Cl"

    def parameters(self, runs, trace=None):
        return [
            EffectParameter(
                "Cl_factor",
                "1",
                0.01,
                100.0,
                (0.1, 0.3, 3.0, 10.0, 30.0),
                1.0,
                factor=True,
                meaning="Cl / nominal Cl",
            )
        ]


class TableStiffness(Effect):
    name = "table_stiffness"
    reach = 1.0

    covered_by = "Kt"

    def parameters(self, runs, trace=None):
        m = _moving_mass(runs)
        lo, hi = _freqs(runs)
        seeds = trace.seed_frequencies if trace is not None else ()
        fs = _with_seeds(band_grid(max(lo, 0.2), hi), seeds, lo / 2, hi)
        return [
            EffectParameter(
                "Kt",
                "N/m",
                m * (2 * math.pi * 0.002) ** 2,
                m * (2 * math.pi * 500) ** 2,
                tuple(m * (2 * math.pi * f) ** 2 for f in fs),
                m * (2 * math.pi * 0.002) ** 2,
                meaning="stiffness to ground",
                frequency=True,
            )
        ]


#: Every candidate tried, in order; a name may come in variants (the better one is kept).
CANDIDATES: tuple[Effect, ...] = (
    TransportDelay(),
    ValveDynamics(),
    FlowNonlinearity(),
    Friction(),
    FoundationCompliance(),
    SpecimenMode(attach="table"),
    SpecimenMode(attach="top"),
    SensorFilter(),
    Leakage(),
    TableStiffness(),
)

#: The candidate library by name (the first variant of each).
LIBRARY: dict[str, Effect] = {}
for _e in CANDIDATES:
    LIBRARY.setdefault(_e.name, _e)
assert set(LIBRARY) == set(DISCOVERABLE), "the calibration library and the plant's table differ"


def get_effect(name: str) -> Effect:
    """An effect of the library by name.

    Raises
    ------
    KeyError
        With the known names.
    """
    try:
        return LIBRARY[name]
    except KeyError:
        raise KeyError(f"unknown effect {name!r} (known: {', '.join(LIBRARY)})") from None


def variants(name: str) -> list[Effect]:
    """Every variant of the candidate ``name``."""
    return [e for e in CANDIDATES if e.name == name]
