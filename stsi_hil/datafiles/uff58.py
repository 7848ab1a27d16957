"""Measured FRFs as UFF58 (universal file format, dataset 58) records, via pyuff.

An FRF is function type 4 (complex), its coherence function type 6 (real). The project's
FRFs are responses **per metre of reference table displacement**, so a record is read
only when its records 8-10 say so: abscissa frequency (specific data type 18), ordinate
denominator displacement (type 8), ordinate numerator displacement (8), acceleration (12)
or pressure (15), or a general ordinate (0/1) whose ``output=`` word names the output.
The unit exponents of records 9 and 10 must be those of their data type (or all 0, which
the format allows for a typed, directional ordinate), the axis unit labels must fit, and
a units dataset (164) scales the values to SI. A force-referenced FRF (impact hammer,
shaker: denominator type 9 or 13) is refused with a line saying so.

A coherence record goes with the FRF of the same load case, response node and direction,
reference node and direction, abscissa and ``step=`` word. ``key=value`` words in the ID
lines carry the configuration (``table=``, ``specimen=``, ``loop_rate=``, ``Gp=``, ``CF=``,
``window=``, ``n_averages=``, ``output=``, ``step=``): the writer puts them there, so the
project reads its own exports with no flags. This is the project's one UFF58 reader and
writer; ``docs/data-formats.md`` documents the layout.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyuff

from stsi_hil.datafiles import csvtable
from stsi_hil.datafiles.csvtable import META_KEYS, data_config
from stsi_hil.errors import InputDataError, UnitError
from stsi_hil.frf import FRF, OUTPUTS
from stsi_hil.io import atomic_path
from stsi_hil.measure import line_correlation, random_error
from stsi_physics.units import parse_unit

__all__ = [
    "FUNCTION_TYPES",
    "DATA_TYPES",
    "read_uff58",
    "uff58_records",
    "write_uff58",
    "run_ids",
]

#: Function types of record 6 (the ones this module names in its messages).
FUNCTION_TYPES = {
    0: "general",
    1: "time response",
    2: "auto spectrum",
    3: "cross spectrum",
    4: "frequency response function",
    5: "transmissibility",
    6: "coherence",
    7: "auto correlation",
    8: "cross correlation",
    9: "power spectral density",
    10: "energy spectral density",
    12: "spectrum",
    18: "mode indicator function",
    24: "shock response spectrum",
    26: "multiple coherence",
}
#: Specific data types of records 8-11: name, (length, force) unit exponents, SI unit.
DATA_TYPES: dict[int, tuple[str, tuple[int, int] | None, str | None]] = {
    0: ("unknown", None, None),
    1: ("general", None, None),
    2: ("stress", (-2, 1), "Pa"),
    3: ("strain", (0, 0), "1"),
    5: ("temperature", None, None),
    6: ("heat flux", None, None),
    8: ("displacement", (1, 0), "m"),
    9: ("reaction force", (0, 1), "N"),
    11: ("velocity", (1, 0), "m/s"),
    12: ("acceleration", (1, 0), "m/s^2"),
    13: ("excitation force", (0, 1), "N"),
    15: ("pressure", (-2, 1), "Pa"),
    16: ("mass", (-1, 1), "kg"),
    17: ("time", (0, 0), "s"),
    18: ("frequency", (0, 0), "Hz"),
    19: ("rpm", (0, 0), None),
    20: ("order", (0, 0), None),
}
_FORCE_TYPES = (9, 13)
_DISPLACEMENT = 8
# numerator data type of each output the project writes (0 = general, named by output=)
_OUTPUT_TYPE = {
    "table_displacement": 8,
    "table_acceleration": 12,
    "load_pressure": 15,
    "specimen_relative": 8,
}
_TYPE_OUTPUT = {8: "table_displacement", 12: "table_acceleration", 15: "load_pressure"}
# the response node of each output (1 = the table, 2 = the specimen's top DOF)
_OUTPUT_NODE = {"specimen_relative": 2}
_NO_LABEL = ("", "none", "si", "unknown")


def _id_fields(rec: dict) -> dict[str, str]:
    out = {}
    for k in ("id1", "id2", "id3", "id4", "id5"):
        for tok in str(rec.get(k, "") or "").split():
            if "=" in tok:
                a, b = tok.split("=", 1)
                out[a] = b
    return out


def _dof(r: dict) -> str:
    return (
        f"response {r.get('rsp_node')}:{r.get('rsp_dir')}, "
        f"reference {r.get('ref_node')}:{r.get('ref_dir')}"
    )


def _type_name(code: int) -> str:
    return DATA_TYPES.get(code, (f"type {code}",))[0]


def _check_axis(where: str, rec: dict, axis: str, record: int, code: int) -> None:
    """Exponents and the unit label of one of records 8-10 against its data type."""
    exps = (int(rec.get(f"{axis}_len_unit_exp", 0)), int(rec.get(f"{axis}_force_unit_exp", 0)))
    temp = int(rec.get(f"{axis}_temp_unit_exp", 0))
    name, want, si_unit = DATA_TYPES.get(code, (f"type {code}", None, None))
    if want is not None and (exps, temp) != ((0, 0), 0) and (exps != want or temp):
        raise InputDataError(
            f"{where}: record {record}: unit exponents length {exps[0]}, force {exps[1]}, "
            f"temperature {temp} do not fit its data type {code} ({name}: length {want[0]}, "
            f"force {want[1]})"
        )
    label = str(rec.get(f"{axis}_axis_units_lab", "") or "").strip()
    if label.lower() in _NO_LABEL or si_unit is None:
        return
    try:
        u = parse_unit(label.replace("²", "^2").replace("³", "^3"))
    except UnitError:
        return  # a label for people (the format says so): only a readable one is checked
    ref = parse_unit(si_unit)
    if tuple(u.dim) != tuple(ref.dim) or abs(u.scale / ref.scale - 1) > 1e-9:
        raise InputDataError(
            f"{where}: record {record}: units label {label!r} does not fit its data type "
            f"{code} ({name}, in SI {si_unit}); this reader takes SI files (or a units "
            "dataset 164)"
        )


def _unit_factor(units: dict | None, exps: tuple[int, int]) -> float:
    """SI per file unit of a quantity with these (length, force) exponents (dataset 164
    gives file units per SI)."""
    if not units:
        return 1.0
    return float(units["length"]) ** -exps[0] * float(units["force"]) ** -exps[1]


def _output_of(where: str, r: dict, idf: dict) -> tuple[str, tuple[int, int]]:
    """The project output an FRF record holds and its numerator's (length, force)
    exponents, from records 9-10 and the ``output=`` word."""
    num = int(r.get("ordinate_spec_data_type", 0))
    den = int(r.get("orddenom_spec_data_type", 0))
    if den in _FORCE_TYPES:
        raise InputDataError(
            f"{where}: {_type_name(num)} per {_type_name(den)} (record 9 type {num}, record "
            f"10 type {den}): a force-referenced FRF (impact or shaker test); stsi fits the "
            "table's response per metre of reference table displacement (record 10 type 8)"
        )
    if den != _DISPLACEMENT:
        raise InputDataError(
            f"{where}: record 10 (ordinate denominator) is {_type_name(den)} (type {den}); "
            "stsi reads responses per metre of reference table displacement (type 8)"
        )
    word = idf.get("output")
    if word is not None and word not in OUTPUTS:
        raise InputDataError(
            f"{where}: output={word}: unknown output (known: {', '.join(OUTPUTS)})"
        )
    if num in (0, 1):
        if word is None:
            raise InputDataError(
                f"{where}: record 9 (ordinate) is {_type_name(num)} (type {num}): say what it "
                "is with its data type (8, 12, 15) or an 'output=NAME' word in an ID line"
            )
        return word, (0, 0)
    if num not in _TYPE_OUTPUT:
        raise InputDataError(
            f"{where}: record 9 (ordinate) is {_type_name(num)} (type {num}); stsi reads "
            "displacement (8), acceleration (12) or pressure (15) responses"
        )
    output = word or _TYPE_OUTPUT[num]
    if _OUTPUT_TYPE.get(output, num) != num:
        raise InputDataError(
            f"{where}: output={output} but record 9 says {_type_name(num)} (type {num})"
        )
    return output, DATA_TYPES[num][1]


def _coherence(where: str, r: dict, idf: dict, cohs: list[tuple[int, dict]], keep) -> tuple:
    """The coherence record of FRF record ``r``: same load case, response and reference
    node and direction, ``step=`` word and lines."""
    key = ("load_case_id", "rsp_node", "rsp_dir", "ref_node", "ref_dir")
    x = np.asarray(r["x"], dtype=float)
    found = []
    for i, c in cohs:
        cx = np.asarray(c["x"], dtype=float)
        if (
            all(c.get(k) == r.get(k) for k in key)
            and _id_fields(c).get("step") == idf.get("step")
            and cx.size == x.size
            and np.allclose(cx, x, rtol=1e-9, atol=1e-12)
        ):
            found.append(i)
    if len(found) > 1:
        raise InputDataError(
            f"{where}: datasets {', '.join(str(i) for i in found)} are all coherences of its "
            f"{_dof(r)}: which one is meant? (give each a load case or a step= word)"
        )
    if not found:
        return None, None
    c = dict(cohs)[found[0]]
    return np.clip(np.real(np.asarray(c["data"]))[keep], 0.0, 1.0), found[0]


def _record_frf(path: Path, where: str, r: dict, cohs: list, units: dict | None) -> FRF:
    idf = _id_fields(r)
    abscissa = int(r.get("abscissa_spec_data_type", 0))
    if abscissa not in (0, 18):
        raise InputDataError(
            f"{where}: record 8 (abscissa) is {_type_name(abscissa)} (type {abscissa}), "
            "expected frequency (type 18)"
        )
    output, num_exps = _output_of(where, r, idf)
    _check_axis(where, r, "abscissa", 8, 18)
    _check_axis(where, r, "ordinate", 9, int(r.get("ordinate_spec_data_type", 0)))
    _check_axis(where, r, "orddenom", 10, _DISPLACEMENT)
    f = np.asarray(r["x"], dtype=float)
    H = np.asarray(r["data"], dtype=complex)
    if f.size < 3 or f.size != H.size:
        raise InputDataError(f"{where}: needs at least 3 lines of frequency and response")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(H))):
        raise InputDataError(f"{where}: NaN or infinite value")
    if np.any(np.diff(f) <= 0) or f[0] < 0:
        raise InputDataError(f"{where}: frequencies must increase")
    H = H * (_unit_factor(units, num_exps) / _unit_factor(units, (1, 0)))
    keep = f > 0
    coh, _ = _coherence(where, r, idf, cohs, keep)
    n_avg = csvtable.integer(f"{where}: n_averages=", idf.get("n_averages", "0"))
    if coh is None or n_avg < 1:
        raise InputDataError(
            f"{where}: no noise information: add a coherence record (function type 6, "
            f"same {_dof(r)}) and 'n_averages=N' in an ID line"
        )
    sets = [idf[k] for k in sorted(idf) if k.startswith("set")]
    return FRF(
        f[keep],
        H[keep],
        output,
        coh,
        random_error(np.clip(coh, 1e-12, 1 - 1e-6), n_avg),
        n_avg,
        "uff58",
        kappa=line_correlation(idf.get("window", "hann").lower()),
        source=str(path),
        config=data_config(path, {k: v for k, v in idf.items() if k in META_KEYS}, sets),
        meta=dict(idf),
    )


def read_uff58(path: str | Path) -> list[FRF]:
    """Read measured FRFs (function type 4) and their coherences (type 6) from a UFF file.

    Every check of the module docstring applies; the configuration comes from the ID
    lines' ``key=value`` words; responses are SI.

    Raises
    ------
    InputDataError
        One line naming the file, the dataset (its position in the file) and the record
        or field that is wrong: unreadable file, no FRF, a force-referenced FRF, data types
        or exponents that do not fit, no noise information.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputDataError(f"{src}: no such file")
    try:
        # a value pyuff cannot combine (inf * 1j) warns there; the check below names it
        with np.errstate(invalid="ignore", over="ignore"):
            sets = pyuff.UFF(src).read_sets()
    except Exception as err:  # pyuff raises bare Exceptions of many kinds
        msg = " ".join(str(err).split())
        raise InputDataError(
            f"{src}: not a readable UFF file ({type(err).__name__}: {msg})"
        ) from None
    if isinstance(sets, dict):
        sets = [sets]
    units = next((s for s in sets if int(s.get("type", 0)) == 164), None)
    numbered = [(i, s) for i, s in enumerate(sets, start=1) if int(s.get("type", 0)) == 58]
    frfs = [(i, r) for i, r in numbered if int(r.get("func_type", 0)) == 4]
    cohs = [(i, r) for i, r in numbered if int(r.get("func_type", 0)) == 6]
    if not frfs:
        held = sorted({FUNCTION_TYPES.get(int(r.get("func_type", 0)), "?") for _, r in numbered})
        what = f"it holds {', '.join(held)}" if held else "it holds no dataset 58"
        raise InputDataError(f"{src}: no FRF record (dataset 58, function type 4): {what}")
    out = []
    for i, r in frfs:
        where = f"{src}: dataset {i} (FRF, {_dof(r)})"
        out.append(_record_frf(path, where, r, cohs, units))
    return out


# ------------------------------------------------------------------------------ writing


def run_ids(record) -> dict[str, str]:
    """The ID-line words that describe a run (a :func:`stsi_hil.runlog.read_run` record):
    ``table=``, ``specimen=``, ``loop_rate=``, ``Gp=``, ``CF=`` — what a reader needs to
    rebuild the nominal model with no flags."""
    attrs = getattr(record, "attrs", {}) or {}
    words = {}
    for key in ("table", "specimen"):
        v = attrs.get(key)
        if v not in (None, ""):
            words[key] = str(v).replace(" ", "_")
    fs = getattr(record, "fs", None) or attrs.get("loop_rate_hz")
    if fs:
        words["loop_rate"] = f"{float(fs):.10g}Hz"
    gains = attrs.get("gains", {})
    if isinstance(gains, str):
        try:
            gains = json.loads(gains)
        except ValueError:
            gains = {}
    if isinstance(gains, dict):
        if gains.get("Gp") is not None:
            words["Gp"] = f"{float(gains['Gp']):.10g}"
        if gains.get("CF") is not None:
            words["CF"] = f"{float(gains['CF']):.10g}V/m"
    return words


def _id_lines(text: str, where: str) -> tuple[str, str, str]:
    """``key=value`` words over ID lines 4, 5 and then 3 (80 characters each), whole."""
    lines, line = [], ""
    for word in text.split():
        if len(word) > 80:
            raise InputDataError(f"{where}: ID word {word[:30]!r}... is longer than an ID line")
        if line and len(line) + 1 + len(word) > 80:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    if line:
        lines.append(line)
    if len(lines) > 3:
        raise InputDataError(
            f"{where}: the configuration words need {len(lines)} ID lines; a record has 3 free"
        )
    lines += [""] * (3 - len(lines))
    return lines[0], lines[1], lines[2]


def _window(frf: FRF) -> str:
    return "none" if frf.estimator == "multisine" or frf.kappa == 1.0 else "hann"


def _shared_fields(
    output: str, f: np.ndarray, id_lines: tuple, *, binary: bool, load_case: int
) -> dict:
    """The fields the FRF and coherence records share: ID lines (4, 5, 3), load case, DOFs,
    abscissa (frequency ``f``, Hz) and denominator (the table displacement, m)."""
    id4, id5, id3 = id_lines
    # even spacing (x0, dx in record 7) where the lines are and record 7's %13.5e holds
    # x0 and dx exactly; otherwise every line's frequency is written
    even = (
        f.size > 2
        and np.allclose(np.diff(f), f[1] - f[0], rtol=1e-9, atol=0)
        and all(float(f"{v:.5e}") == v for v in (f[0], f[1] - f[0]))
    )
    return dict(
        binary=1 if binary else 0,
        id1="stsi-hil measured FRF",
        id2=f"{OUTPUTS[output][2]}"[:80],
        id3=id3 or "NONE",
        id4=id4 or "NONE",
        id5=id5 or "NONE",
        load_case_id=int(load_case),
        rsp_ent_name="table",
        rsp_node=_OUTPUT_NODE.get(output, 1),
        rsp_dir=1,
        ref_ent_name="reference",
        ref_node=1,
        ref_dir=1,
        abscissa_spacing=1 if even else 0,
        abscissa_spec_data_type=18,
        abscissa_len_unit_exp=0,
        abscissa_force_unit_exp=0,
        abscissa_temp_unit_exp=0,
        abscissa_axis_units_lab="Hz",
        orddenom_spec_data_type=_DISPLACEMENT,
        orddenom_len_unit_exp=1,
        orddenom_force_unit_exp=0,
        orddenom_temp_unit_exp=0,
        orddenom_axis_units_lab="m",
        z_axis_spec_data_type=0,
        z_axis_len_unit_exp=0,
        z_axis_force_unit_exp=0,
        z_axis_temp_unit_exp=0,
        z_axis_value=0.0,
        x=f,
    )


def uff58_records(
    frf: FRF,
    *,
    output: str | None = None,
    ids: dict[str, str] | None = None,
    binary: bool = False,
    load_case: int = 0,
) -> list[dict]:
    """A measured FRF and its coherence as UFF58 records (pyuff dictionaries).

    The FRF is function type 4, complex128; abscissa frequency (type 18, Hz); ordinate
    numerator the output's quantity with its unit exponents and SI label (displacement
    type 8 in m, acceleration 12 in m/s², pressure 15 in Pa, anything else general with
    ``output=``); denominator the reference table displacement (type 8, length exponent
    1, m). The coherence is function type 6 on the same DOFs and load case. ID line 1 says
    what the record is, line 2 the quantity, lines 4, 5 (then 3) the ``key=value`` words:
    ``ids``, then ``output=``, ``n_averages=``, ``window=``.
    """
    output = output or frf.output
    if output not in OUTPUTS:
        raise InputDataError(f"unknown output {output!r} (known: {', '.join(OUTPUTS)})")
    words = dict(ids or {})
    words.setdefault("output", output)
    if frf.n_averages:
        words.setdefault("n_averages", str(int(frf.n_averages)))
    words.setdefault("window", _window(frf))
    text = " ".join(f"{k}={str(v).replace(' ', '')}" for k, v in words.items())
    id4, id5, id3 = _id_lines(text, f"UFF58 export of {output}")
    dtype = _OUTPUT_TYPE.get(output, 1)
    exps = DATA_TYPES[dtype][1] or (0, 0)
    label = DATA_TYPES[dtype][2] if dtype != 1 else OUTPUTS[output][1]
    f = np.asarray(frf.frequency_hz, dtype=float)
    common = _shared_fields(output, f, (id4, id5, id3), binary=binary, load_case=load_case)
    recs = [
        pyuff.prepare_58(
            func_type=4,
            ordinate_spec_data_type=dtype,
            ordinate_len_unit_exp=exps[0],
            ordinate_force_unit_exp=exps[1],
            ordinate_temp_unit_exp=0,
            ordinate_axis_units_lab=label,
            data=np.asarray(frf.response, dtype=np.complex128),
            **common,
        )
    ]
    if frf.coherence is not None:
        recs.append(
            pyuff.prepare_58(
                func_type=6,
                ordinate_spec_data_type=0,
                ordinate_len_unit_exp=0,
                ordinate_force_unit_exp=0,
                ordinate_temp_unit_exp=0,
                ordinate_axis_units_lab="1",
                data=np.asarray(frf.coherence, dtype=float),
                **{**common, "id2": "ordinary coherence"},
            )
        )
    for rec in recs:  # the axis names (records 8-10, field 5) for people reading the file
        rec["abscissa_axis_lab"] = "frequency"
        rec["orddenom_axis_lab"] = "reference"  # the field holds 20 characters
        rec["ordinate_axis_lab"] = "coherence" if rec["func_type"] == 6 else output[:20]
    return recs


def write_uff58(
    path: str | Path,
    frfs,
    *,
    output: str | None = None,
    ids: dict[str, str] | None = None,
    step_ids: dict[str, dict[str, str]] | None = None,
    binary: bool = False,
) -> Path:
    """Write measured FRFs and their coherence as UFF58 records to one file (atomically).

    ``frfs`` is one :class:`~stsi_hil.frf.FRF` or a ``{name: FRF}`` dict: each then gets
    ``step=name`` and its own load case (1, 2, …), and the words of ``step_ids[name]``
    (e.g. :func:`run_ids` of its run log) after ``ids``.
    """
    items = list(frfs.items()) if isinstance(frfs, dict) else [(None, frfs)]
    recs = []
    for case, (name, frf) in enumerate(items, start=1 if len(items) > 1 else 0):
        words = dict(ids or {})
        if name is not None:
            words.update((step_ids or {}).get(name, {}))
            words["step"] = str(name).replace(" ", "_")
        recs += uff58_records(frf, output=output, ids=words, binary=binary, load_case=case)
    if not recs:
        raise InputDataError(f"{path}: no measured FRF to export")
    with atomic_path(path) as tmp:
        tmp.unlink(missing_ok=True)  # pyuff appends to an existing file
        pyuff.UFF(str(tmp)).write_sets(recs, mode="add")
    return Path(path)
