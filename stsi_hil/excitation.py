"""The reference displacement a test asks for: one dispatcher from a signal kind to it.

A signal kind and its parameters come from a test profile's ``[signal]`` table
(``kind = "sine_dwell"``, SI values) or from a compact spec string of the CLI's ``--input``
(``sine:7Hz:10s:1mm``); both reach :func:`build`, the one place that knows the kinds and
their aliases (:data:`ALIASES`: ``sine_dwell`` is ``sine``, ``sine_sweep`` is ``sweep``,
``kanai-tajimi`` is an ``earthquake``…). :func:`load_excitation` reads what an ``--input``
value names: a record file, a shipped record, or a spec.

Spec grammar::

    SPEC  := KIND ( ":" FIELD )*
    FIELD := VALUE | NAME "=" VALUE        positional fields first, in the kind's order
    VALUE := NUMBER [UNIT] | NUMBER "-" NUMBER UNIT (a band) | WORD

Kinds and fields: :data:`SPEC_KINDS`. Units follow :mod:`stsi_physics.units`; a number
without a unit is SI.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stsi_hil import records, signals
from stsi_hil.errors import InputDataError
from stsi_hil.signals import Excitation, parse_quantity, parse_range

__all__ = [
    "KINDS",
    "ALIASES",
    "SPEC_KINDS",
    "canonical",
    "build",
    "parse_spec",
    "load_excitation",
]

#: The signal kinds :func:`build` makes.
KINDS = ("sine", "sweep", "random", "multisine", "ramp", "earthquake")
#: Other names of the kinds: test-profile kinds and spec-string words.
ALIASES = {
    "sine_dwell": "sine",
    "dwell": "sine",
    "sine_sweep": "sweep",
    "chirp": "sweep",
    "noise": "random",
    "kanai-tajimi": "earthquake",
    "kt": "earthquake",
}

#: spec kind -> (positional field names, keyword fields, one-line usage)
SPEC_KINDS: dict[str, tuple[tuple[str, ...], tuple[str, ...], str]] = {
    "sine": (
        ("frequency", "duration", "amplitude"),
        ("ramp", "phase"),
        "sine:7Hz:10s:1mm  (amplitude a length, or an acceleration like 0.2g)",
    ),
    "sweep": (
        ("band", "duration", "amplitude"),
        ("law", "ramp"),
        "sweep:0.5-40Hz:60s:2mm[:law=log|linear]  (amplitude length or acceleration)",
    ),
    "random": (
        ("band", "duration", "rms"),
        ("seed", "ramp"),
        "random:0.5-40Hz:30s:1mm[:seed=N]  (rms displacement)",
    ),
    "multisine": (
        ("band", "period", "rms"),
        ("periods", "seed"),
        "multisine:0.5-40Hz:2s:1mm[:periods=10][:seed=N]",
    ),
    "ramp": (("duration", "displacement"), ("hold",), "ramp:2s:10mm[:hold=1s]"),
    "kanai-tajimi": (
        ("duration",),
        ("seed", "pga", "fg", "zg", "dt", "ff", "zf", "rise", "strong"),
        "kanai-tajimi:20s[:seed=N][:pga=0.3g][:fg=2.5Hz][:zg=0.6][:dt=5ms]",
    ),
}

# how each spec field is read: dimension(s), "band" (a frequency range), "int" or "word"
_FIELDS: dict[str, str | tuple[str, ...]] = {
    "frequency": "frequency",
    "duration": "time",
    "amplitude": ("length", "acceleration"),
    "band": "band",
    "rms": "length",
    "period": "time",
    "ramp": "time",
    "phase": "dimensionless",
    "hold": "time",
    "displacement": "length",
    "seed": "int",
    "periods": "int",
    "law": "word",
    "pga": "acceleration",
    "fg": "frequency",
    "zg": "dimensionless",
    "dt": "time",
    "ff": "frequency",
    "zf": "dimensionless",
    "rise": "time",
    "strong": "time",
}
# what a spec's band is called by each kind
_BAND = {
    "sweep": ("f_start", "f_stop"),
    "random": ("f_low", "f_high"),
    "multisine": ("f_low", "f_high"),
}


def canonical(kind: str) -> str:
    """The kind of :data:`KINDS` a name stands for (the name itself if it is no alias)."""
    return ALIASES.get(kind.lower(), kind.lower())


# ------------------------------------------------------------------ the builders


def _sine(v: dict, fs: float):
    f = v["frequency"]
    amp = v["amplitude"]
    if v.get("constant") == "acceleration":
        amp = amp / (2 * np.pi * f) ** 2
    x = signals.sine(f, v["duration"], amp, fs=fs, ramp=v.get("ramp"), phase=v.get("phase", 0.0))
    return x, {"frequency_hz": f}


def _sweep(v: dict, fs: float):
    law = v.get("law", "log")
    x = signals.sweep(
        v["f_start"],
        v["f_stop"],
        v["duration"],
        v["amplitude"],
        fs=fs,
        law=law,
        ramp=v.get("ramp"),
        constant=v.get("constant", "displacement"),
    )
    return x, {"f_start_hz": v["f_start"], "f_stop_hz": v["f_stop"], "law": law}


def _random(v: dict, fs: float):
    seed = v.get("seed", 0)
    x = signals.band_limited_random(
        v["f_low"], v["f_high"], v["duration"], v["rms"], fs=fs, seed=seed, ramp=v.get("ramp")
    )
    return x, {"f_low_hz": v["f_low"], "f_high_hz": v["f_high"], "seed": seed}


def _multisine(v: dict, fs: float):
    seed = v.get("seed", 0)
    ms = signals.multisine(
        v["f_low"],
        v["f_high"],
        v["period"],
        v["rms"],
        fs=fs,
        periods=v.get("periods", 1),
        seed=seed,
    )
    x = ms.signal
    if v.get("fade_in"):
        # fade in over the first period only: whole periods stay periodic after it
        n = ms.period_samples
        x = x.copy()
        x[:n] *= 0.5 * (1 - np.cos(np.pi * np.arange(n) / n))
    meta = {
        "period_samples": ms.period_samples,
        "lines": ms.lines,
        "frequencies_hz": ms.frequencies,
    }
    return x, {**meta, "seed": seed}


def _ramp(v: dict, fs: float):
    return signals.smooth_ramp(v["duration"], v["displacement"], fs=fs, hold=v.get("hold", 0.0)), {}


def _earthquake(v: dict, fs: float):
    rec = v.get("record")
    pga, peak = v.get("pga"), v.get("peak_displacement")
    if pga is not None and peak is not None:
        raise InputDataError("give at most one of --pga and --peak-displacement")
    if rec is None:  # a synthetic record, made by the Kanai–Tajimi generator at its own PGA
        pos, kw, _ = SPEC_KINDS["kanai-tajimi"]
        rec = records.kanai_tajimi(**{k: v[k] for k in pos + kw if k in v})
        pga = None
    elif isinstance(rec, str):
        rec = _record(rec, units=v.get("units"), dt=v.get("dt"), column=v.get("column"))
    if pga is not None:
        if rec.quantity != "acceleration":
            raise InputDataError(
                f"{rec.source}: --pga needs an acceleration record, this is a {rec.quantity} record"
            )
        rec = rec.scaled(pga / rec.pga)
    highpass = v.get("highpass_hz", 0.1)
    x, _ = records.record_displacement(rec, fs=fs, highpass_hz=highpass)
    if peak is not None:
        x = x * (peak / np.max(np.abs(x)))
    meta = dict(
        record=rec.name,
        source=rec.source,
        record_dt=rec.dt,
        quantity=rec.quantity,
        highpass_hz=highpass,
        record_format=rec.meta.get("format", ""),
    )
    if rec.meta.get("overrides"):
        meta["record_overrides"] = dict(rec.meta["overrides"])
    if rec.quantity == "acceleration":
        meta["pga"] = rec.pga
    return x * v.get("scale", 1.0), meta


_BUILDERS = {
    "sine": _sine,
    "sweep": _sweep,
    "random": _random,
    "multisine": _multisine,
    "ramp": _ramp,
    "earthquake": _earthquake,
}


def build(kind: str, values: dict, fs: float) -> tuple[np.ndarray, dict]:
    """The reference displacement (m) of a signal kind at ``fs``, and facts about it.

    Parameters
    ----------
    kind : str
        A kind of :data:`KINDS` or an alias.
    values : dict
        SI parameters by name: ``sine`` frequency, duration, amplitude, ramp, phase,
        constant (``"acceleration"``: the amplitude is one); ``sweep`` f_start, f_stop,
        duration, amplitude, law, ramp, constant; ``random`` f_low, f_high, duration, rms,
        seed, ramp; ``multisine`` f_low, f_high, period, rms, periods, seed, fade_in (over
        the first period); ``ramp`` duration, displacement, hold; ``earthquake`` record (a
        file, a shipped record name, a ``kanai-tajimi:…`` spec, or a
        :class:`~stsi_hil.records.Record`; without it the Kanai–Tajimi generator's
        parameters), pga, peak_displacement, scale, highpass_hz, units, dt, column (a
        record file's declared units, sample interval and value column or channel).

    Returns
    -------
    (numpy.ndarray, dict)
        The displacement and ``meta`` (``kind`` and kind-specific facts).

    Raises
    ------
    InputDataError
        Unknown kind or a bad parameter.
    """
    k = canonical(kind)
    if k not in _BUILDERS:
        raise InputDataError(f"unknown signal kind {kind!r} (known: {', '.join(KINDS)})")
    x, meta = _BUILDERS[k](values, fs)
    return np.asarray(x, dtype=float), {"kind": k, **meta}


# ------------------------------------------------------------------ spec strings


def _fields(text, parts, pos_names, kw_names, usage) -> dict[str, str]:
    vals: dict[str, str] = {}
    i = 0
    for part in parts:
        if not part:
            raise InputDataError(f"--input {text!r}: empty field (usage: {usage})")
        if "=" in part:
            k, v = (s.strip() for s in part.split("=", 1))
            if k not in pos_names and k not in kw_names:
                raise InputDataError(
                    f"--input {text!r}: unknown field {k!r} (fields: {', '.join(pos_names + kw_names)})"
                )
            if k in vals:
                raise InputDataError(f"--input {text!r}: {k} given twice")
            vals[k] = v
        else:
            while i < len(pos_names) and pos_names[i] in vals:
                i += 1
            if i >= len(pos_names):
                raise InputDataError(f"--input {text!r}: too many fields (usage: {usage})")
            vals[pos_names[i]] = part
            i += 1
    return vals


def _field_value(kind: str, name: str, text: str, where: str, out: dict) -> None:
    how = _FIELDS[name]
    w = f"{where}{name} "
    if how == "int":
        try:
            out[name] = int(text)
        except ValueError:
            raise InputDataError(f"{w}{text!r} is not an integer") from None
    elif how == "word":
        out[name] = text
    elif how == "band":
        out.update(zip(_BAND[kind], parse_range(text, "frequency", w)))
    else:
        value, dim = parse_quantity(text, how, where=w)
        out[name] = value
        if name == "amplitude" and dim == "acceleration":
            out["constant"] = "acceleration"


def parse_spec(text: str, *, fs: float) -> Excitation:
    """Make the excitation a spec string describes (grammar in the module docstring).

    Raises
    ------
    InputDataError
        One line naming the field and the problem.
    """
    head, *parts = [s.strip() for s in text.split(":")]
    spec = head.lower()
    spec = "kanai-tajimi" if canonical(spec) == "earthquake" else canonical(spec)
    if spec not in SPEC_KINDS:
        raise InputDataError(
            f"--input {text!r}: unknown signal kind {head!r} (known: "
            f"{', '.join(SPEC_KINDS)}, or a record file path)"
        )
    pos_names, kw_names, usage = SPEC_KINDS[spec]
    fields = _fields(text, parts, pos_names, kw_names, usage)
    where = f"--input {text!r}: "
    values: dict = {}
    try:
        for name in pos_names:
            if name not in fields and spec != "kanai-tajimi":
                raise InputDataError(f"missing {name} (usage: {usage})")
        for name, raw in fields.items():
            _field_value(spec, name, raw, where, values)
        x, meta = build(spec, values, fs)
    except InputDataError as err:
        if str(err).startswith("--input"):
            raise
        raise InputDataError(f"{where}{err}") from None
    return Excitation(x, fs, text, meta)


# ------------------------------------------------------------------ --input values


def _is_synthetic(text: str) -> bool:
    return canonical(text.split(":")[0].strip()) == "earthquake"


def _record(
    text: str, *, units: str | None = None, dt: float | None = None, column=None
) -> records.Record:
    """The record a text names: a file, a ``kanai-tajimi:…`` spec, or a shipped record."""
    path = Path(text)
    if path.is_file():
        return records.read_record(path, units=units, dt=dt, column=column)
    if _is_synthetic(text):
        parts = [s.strip() for s in text.split(":")[1:]]
        pos_names, kw_names, usage = SPEC_KINDS["kanai-tajimi"]
        values: dict = {}
        where = f"--input {text!r}: "
        for name, raw in _fields(text, parts, pos_names, kw_names, usage).items():
            _field_value("kanai-tajimi", name, raw, where, values)
        try:
            return records.kanai_tajimi(**values)
        except InputDataError as err:
            raise InputDataError(f"{where}{err}") from None
    shipped = records.find_record(text)
    if shipped is not None:
        return records.read_record(shipped, units=units, dt=dt, column=column)
    raise InputDataError(f"{text}: no such record file")


# suffixes of record files (so a missing one is "no such record file", not a bad spec)
_RECORD_SUFFIXES = (".at2", ".vt2", ".dt2", ".csv", ".txt", ".dat", ".acc", ".asc", ".smc")
_RECORD_SUFFIXES += (".v1", ".v2", ".v1c", ".v2c", ".ns", ".ew", ".ud", ".ns1", ".ew1", ".ud1")
_RECORD_SUFFIXES += (".ns2", ".ew2", ".ud2")


def _names_a_record(text: str) -> bool:
    path = Path(text)
    return (
        path.is_file()
        or _is_synthetic(text)
        or records.find_record(text) is not None
        or path.suffix.lower() in _RECORD_SUFFIXES
        or "/" in text
    )


def load_excitation(
    text: str,
    *,
    fs: float,
    units: str | None = None,
    dt: float | None = None,
    column: int | str | None = None,
    pga: float | None = None,
    peak_displacement: float | None = None,
    highpass_hz: float = 0.1,
) -> Excitation:
    """The reference displacement an ``--input`` value names: a record file (path or the
    name of a shipped record), ``kanai-tajimi:...``, or a signal spec (:func:`parse_spec`).

    Parameters
    ----------
    fs : float
        Sample rate of the reference (Hz), the control rate.
    units, dt : optional
        Declared units / sample interval of a record file, any layout; they win over
        what the file states (``--record-units``, ``--record-dt``).
    column : int or str, optional
        Value column of a text record (1-based or its title) or channel of a COSMOS file
        (``--record-column``).
    pga, peak_displacement : float, optional
        Scale a record to this PGA (m/s²) or peak table displacement (m).
    highpass_hz : float
        High-pass corner of the record integration.
    """
    if pga is not None and peak_displacement is not None:
        raise InputDataError("give at most one of --pga and --peak-displacement")
    if not _names_a_record(text):
        ex = parse_spec(text, fs=fs)
        if pga is not None:
            raise InputDataError("--pga applies to earthquake records, not to a signal spec")
        if peak_displacement is not None:
            ex.displacement *= peak_displacement / np.max(np.abs(ex.displacement))
        return ex
    record = _record(text, units=units, dt=dt, column=column)
    values = {"record": record, "highpass_hz": highpass_hz}
    x, meta = build(
        "earthquake", {**values, "pga": pga, "peak_displacement": peak_displacement}, fs
    )
    return Excitation(x, fs, text, {**meta, "kind": "record"})
