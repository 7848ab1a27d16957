"""``stsi simulate``: an offline closed-loop run of the time-domain plant (no device, no
bus; ``stsi serve-sim`` is the simulated *device* another process talks to).

The thesis' digital P loop (v = CF·Gp·(r − x_t), applied one period later) drives the
plant of :mod:`sim_backend.plant` with a reference from ``--input``: a record file, the
name of a shipped record, ``kanai-tajimi:...`` or a signal spec (``sweep:0.5-40Hz:60s:2mm``).
It writes the time histories (HDF5 or CSV by extension) and prints a summary: peak table
and specimen response (also of the same specimen on rigid ground), tracking error, valve
saturation time (opening at its limit, pressure- or flow-limited flow), the supply
pressure used (and whether it is the default), and the table limits the run exceeds
(:mod:`stsi_hil.guards`: load pressure beyond supply, flow beyond rated, stroke beyond
limit). Exit status: 0 within the limits, 1 (:data:`~stsi_hil.guards.EXIT_LIMITS`) a
limit exceeded (the files are still written: they show how), 2 bad input.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path

import h5py
import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from sim_backend.plant import (
    PlantEffects,
    apply_effect,
    fixed_base_response,
    parse_effect,
    simulate_closed_loop,
)
from stsi_hil import __version__
from stsi_hil.commands import add_choice, add_command, add_table_arguments, show
from stsi_hil.commands._args import (
    alias,
    duration,
    frequency,
    nonnegative_integer,
    number,
    output_file,
    quantity,
    reference,
)
from stsi_hil.commands._output import progress, wrote
from stsi_hil.datafiles.timehistory import write_time_history_csv
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.excitation import load_excitation
from stsi_hil.guards import EXIT_LIMITS, check_run, supply_pressure
from stsi_hil.io import atomic_path
from stsi_hil.plots import pyplot, save
from stsi_hil.runlog import RunLogWriter
from stsi_hil.signals import parse_quantity
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.profiles import load_system
from stsi_physics.units import SI_UNITS

#: output columns: name -> (unit, description)
COLUMNS = {
    name: (unit, meaning)
    for name, unit, meaning in (
        line.split(None, 2)
        for line in """
            time                          s      time of the sample
            reference                     m      reference table displacement
            table_displacement            m      measured table displacement
            table_velocity                m/s    table velocity
            table_acceleration            m/s^2  measured absolute table acceleration
            load_pressure                 Pa     actuator load pressure
            spool                         1      spool opening, fraction of full opening
            valve_command                 V      controller output v = CF*Gp*e
            command                       1      valve command u, fraction of full opening
            saturated                     1      1 while the opening is at its limit or the flow is pressure- or flow-limited
            specimen_relative             m      top specimen DOF relative to the table
            specimen_relative_fixed_base  m      the same specimen on rigid ground, same reference
            foundation_displacement       m      reaction-mass displacement
        """.strip().splitlines()
    )
}

_PRESETS = ("none", "valve", "typical")
_TRUE = {"on", "true", "yes", "1"}
_FALSE = {"off", "false", "no", "0"}


def _add_reference_arguments(p) -> None:
    """``--input`` and how a record becomes the reference: scaling, units, sample interval,
    column, integration high-pass."""
    p.add_argument(
        "--input",
        type=reference,
        required=True,
        metavar="SIGNAL_OR_RECORD",
        help="record file (.AT2, .csv, .txt), a shipped record name, kanai-tajimi:seed=1:pga=0.3g:20s, "
        "or a signal spec: sine:7Hz:10s:1mm, sweep:0.5-40Hz:60s:2mm[:law=linear], "
        "random:0.5-40Hz:30s:1mm[:seed=N], multisine:0.5-40Hz:2s:1mm:periods=10, ramp:2s:10mm",
    )
    p.add_argument(
        "--scale",
        type=number(-1e6, 1e6),
        default=1.0,
        help="multiply the reference by X (after --pga; |X| <= 1e6)",
    )
    p.add_argument(
        "--pga",
        type=quantity("acceleration", "m/s^2", above=0),
        default=None,
        help="scale a record to this PGA (m/s^2), e.g. 0.3g",
    )
    p.add_argument(
        "--peak-displacement",
        type=quantity("length", "m", above=0),
        default=None,
        help="scale the reference to this peak (m), e.g. 50mm",
    )
    p.add_argument(
        "--record-units",
        default=None,
        help="units of the record, any layout; wins over the file's: e.g. 'g', 's,g' "
        "(time, values) or 's,g,g' (one per column)",
    )
    p.add_argument(
        "--record-dt",
        type=duration(above=0),
        default=None,
        help="sample interval of the record (s), any layout; wins over the file's, e.g. 5ms",
    )
    p.add_argument(
        "--record-column",
        default=None,
        metavar="N_OR_NAME",
        help="value column of a text record (1-based, counting the time column, or its "
        "title, e.g. FN) or channel of a COSMOS file",
    )
    p.add_argument(
        "--highpass",
        type=frequency(minimum=0),
        default="0.1Hz",
        help="high-pass corner of the record integration (Hz; default 0.1Hz)",
    )


def _add_plant_arguments(p) -> None:
    """The plant's effects (``--effects``, ``--effect``), its rates and noise seed."""
    add_choice(
        p,
        "--effects",
        _PRESETS,
        "effect preset before --set: none (thesis linear model, default), "
        "valve (saturation + flow law), typical (every effect, example magnitudes)",
    )
    p.add_argument(
        "--effect",
        action="append",
        default=[],
        metavar="NAME:PARAM=VALUE,...",
        help="switch on an effect by the name and parameters `stsi calibrate` reports, "
        "e.g. transport_delay:tau=3ms or specimen_mode:mode_mass=2t,mode_hz=20Hz,"
        "mode_zeta=0.02,attach=top (repeatable; after --effects and --set)",
    )
    rate = p.add_argument(
        "--loop-rate",
        type=frequency(above=0),
        default=None,
        help="control loop rate (Hz; default: the profile's loop_rate, or 1000), e.g. 2kHz",
    )
    alias(p, rate, "--rate")
    p.add_argument(
        "--internal-rate",
        type=frequency(above=0),
        default=10_000.0,
        help="minimum internal integration rate (Hz; default 10000), e.g. 20kHz",
    )
    p.add_argument("--seed", type=nonnegative_integer(), default=0, help="sensor-noise seed")


def register(sub) -> None:
    p = add_command(
        sub,
        "simulate",
        "An offline closed-loop run of the time-domain plant in this process (no device, "
        "no bus): the thesis' P loop, a reference from --input, time histories to --out, a "
        "summary on stdout. (stsi serve-sim is the simulated device for another process.)",
    )
    add_table_arguments(
        p,
        set_help="override a profile parameter (in its declared unit) or a plant effect "
        "(value with a unit, e.g. coulomb_force=2kN, flow_law=on); repeatable",
    )
    _add_reference_arguments(p)
    _add_plant_arguments(p)
    p.add_argument(
        "--out",
        type=output_file(".h5", ".hdf5", ".csv"),
        default=None,
        metavar="FILE",
        help="write the time histories: .h5/.hdf5 (the run-log layout) or .csv",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--plot",
        type=output_file(".png", ".svg", ".pdf"),
        default=None,
        metavar="FILE",
        help="write a plot of the run (PNG/SVG/PDF)",
    )
    p.set_defaults(func=cmd_simulate)


def split_overrides(items: list[str]) -> tuple[list[str], dict]:
    """Split ``--set`` items into profile overrides and plant-effect values (SI)."""

    names = {f.name: f for f in fields(PlantEffects)}
    profile, effects = [], {}
    for item in items:
        if "=" not in item:
            raise ProfileError(f"--set {item!r}: expected NAME=VALUE")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in names:
            profile.append(item)
            continue
        if k in ("spool_saturation", "flow_law"):
            if v.lower() not in _TRUE | _FALSE:
                raise ProfileError(f"--set {k}={v}: expected on or off")
            effects[k] = v.lower() in _TRUE
            continue
        dim = PlantEffects.DIMENSIONS[k]
        try:
            effects[k] = parse_quantity(v, dim, where=f"--set {k}: ")[0]
        except InputDataError as err:
            raise ProfileError(str(err)) from None
    return profile, effects


def _rate(v: float, what: str) -> float:
    if not (v > 0 and math.isfinite(v)):
        raise ProfileError(f"{what}: must be a positive number of Hz, got {v}")
    return float(v)


def _out_kind(path: Path | None, what: str, allowed: dict[str, str]) -> str | None:
    if path is None:
        return None
    kind = allowed.get(path.suffix.lower())
    if kind is None:
        raise ProfileError(f"{what} {path}: unknown extension (use {', '.join(allowed)})")
    return kind


def cmd_simulate(args) -> int:
    out_kind = _out_kind(args.out, "--out", {".h5": "hdf5", ".hdf5": "hdf5", ".csv": "csv"})
    _out_kind(args.plot, "--plot", {".png": "png", ".svg": "svg", ".pdf": "pdf"})
    if not math.isfinite(args.scale) or args.scale == 0:
        raise ProfileError(f"--scale: must be a finite non-zero number, got {args.scale}")
    prof_items, eff_items = split_overrides(args.overrides)
    p = load_system(args.table, args.specimen, prof_items)
    rate = (
        _rate(args.loop_rate, "--loop-rate")
        if args.loop_rate is not None
        else (p.loop_rate if p.loop_rate > 0 else 1000.0)
    )
    internal = _rate(args.internal_rate, "--internal-rate")
    p = p.with_(loop_rate=rate)
    if args.effects == "valve":
        eff = PlantEffects.valve_nonlinear()
    elif args.effects == "typical":
        eff = PlantEffects.typical(p)
    else:
        eff = PlantEffects()
    eff = eff.with_(**eff_items)
    for text in args.effect:
        name, values, options = parse_effect(text)
        p, eff = apply_effect(p, eff, name, values, **options)

    ex = load_excitation(
        args.input,
        fs=rate,
        units=args.record_units,
        dt=args.record_dt,
        column=args.record_column,
        pga=args.pga,
        peak_displacement=args.peak_displacement,
        highpass_hz=args.highpass,
    )
    ref = ex.displacement * args.scale
    with progress(args, f"simulating {ref.size / rate:.4g} s at {rate:g} Hz"):
        res = simulate_closed_loop(p, ref, effects=eff, seed=args.seed, internal_rate=internal)
    if p.n_dof:
        res["specimen_relative_fixed_base"] = fixed_base_response(p, ref, 1.0 / rate)
    else:
        res.pop("specimen_relative", None)
    if p.Mf <= 0:
        res.pop("foundation_displacement", None)
    summary = summarize(
        p,
        res,
        rate=rate,
        internal_rate=internal,
        effects=eff,
        description=ex.description,
        scale=args.scale,
        meta=ex.meta,
    )
    periodic = {k: ex.meta[k] for k in ("period_samples", "lines") if k in ex.meta}
    if out_kind == "hdf5":
        write_hdf5(args.out, res, summary, p, rate=rate, periodic=periodic)
    elif out_kind == "csv":
        write_csv(args.out, res, p, rate=rate, periodic=periodic)
    if args.plot:
        plot_run(args.plot, res, summary)
    wrote(args.out, args.plot)
    if args.effect:
        summary["effect"] = list(args.effect)  # switched on by name (--effect)
    summary["files"] = {k: str(v) for k, v in (("out", args.out), ("plot", args.plot)) if v}
    show(summary, args.json, _print_summary)
    return EXIT_LIMITS if summary["flags"] else 0


def _peak(x) -> float:
    return float(np.max(np.abs(x))) if len(x) else 0.0


def _peaks(res: dict) -> dict:
    """Peak absolute values of the run's channels (SI; the acceleration also in g)."""
    return {
        "reference_displacement_m": _peak(res["reference"]),
        "table_displacement_m": _peak(res["table_displacement"]),
        "table_velocity_m_s": _peak(res["table_velocity"]),
        "table_acceleration_m_s2": _peak(res["table_acceleration"]),
        "table_acceleration_g": _peak(res["table_acceleration"]) / STANDARD_GRAVITY,
        "load_pressure_pa": _peak(res["load_pressure"]),
        "spool": _peak(res["spool"]),
        "valve_command_v": _peak(res["valve_command"]),
    }


def _valve_saturation(res: dict, T: float) -> dict:
    """Time (s) and fraction of the run the valve was saturated, and the fraction per cause
    the plant records; ``T`` the control period, s."""
    sat = res["saturated"]
    return {
        "time_s": float(np.count_nonzero(sat) * T),
        "fraction": float(np.count_nonzero(sat) / max(len(sat), 1)),
        **{
            f"{cause}_fraction": float(np.count_nonzero(res[cause]) / max(len(sat), 1))
            for cause in ("opening_saturated", "pressure_limited", "flow_limited")
            if cause in res
        },
    }


def _limits(p, peak_table_m: float, ps: float, flags) -> dict:
    """The table's limits (stroke, supply pressure, rated flow, no-load velocity; SI) and
    whether the run exceeded them (``flags`` of :func:`check_run`)."""
    limits = {}
    stroke = p.limits.get("stroke")
    if stroke:
        limits["stroke_m"] = float(stroke)
        limits["stroke_exceeded"] = bool(peak_table_m > stroke)
    limits["supply_pressure_pa"] = ps
    limits["load_pressure_exceeded"] = any(f.limit == "load_pressure" for f in flags)
    if p.limits.get("rated_flow"):
        limits["rated_flow_m3_s"] = float(p.limits["rated_flow"]) * p.max_opening
        limits["flow_exceeded"] = any(f.limit == "flow" for f in flags)
    limits["no_load_velocity_m_s"] = p.rated_flow * float(p.limits.get("max_opening", 1.0)) / p.A
    return limits


def summarize(
    p,
    res: dict,
    *,
    rate: float,
    internal_rate: float,
    effects,
    description: str,
    scale: float,
    meta: dict,
) -> dict:
    """The run's summary: peaks (SI), tracking error, saturation time, specimen response."""

    T = 1.0 / rate
    err = res["reference"] - res["table_displacement"]
    peaks = _peaks(res)
    out = {
        "table": p.table_name,
        "specimen": p.specimen_name,
        "input": description,
        "scale": scale,
        "duration_s": len(res["time"]) * T,
        "control_rate_hz": rate,
        "internal_rate_hz": internal_rate,
        "effects": {
            k: v
            for k, v in effects.as_dict().items()
            if v not in (False, 0.0, None)
            and not (k == "coulomb_velocity" and effects.coulomb_force == 0)
        },
        "peaks": peaks,
        "tracking_error": {"rms_m": float(np.sqrt(np.mean(err**2))), "peak_m": _peak(err)},
        "valve_saturation": _valve_saturation(res, T),
        "limits": {},
    }
    ps, ps_source = supply_pressure(p, effects)
    out["supply_pressure"] = {"pa": ps, "source": ps_source}
    flags = check_run(p, res, effects)
    out["flags"] = [f.as_dict() for f in flags]
    out["limits"] = _limits(p, peaks["table_displacement_m"], ps, flags)
    if "pga" in meta:
        out["record_pga_m_s2"] = float(meta["pga"]) * scale
    if meta.get("source") and meta.get("source") != "synthetic":
        out["record"] = {
            "source": meta["source"],
            "format": meta.get("record_format", ""),
            "dt_s": meta.get("record_dt"),
            "overrides": meta.get("record_overrides", {}),
        }
    if "specimen_relative_fixed_base" in res:
        on_table = _peak(res["specimen_relative"])
        ground = _peak(res["specimen_relative_fixed_base"])
        out["specimen_response"] = {
            "peak_relative_on_table_m": on_table,
            "peak_relative_on_rigid_ground_m": ground,
            "ratio_table_to_ground": on_table / ground if ground > 0 else None,
        }
    return out


def _print_summary(s: dict) -> None:
    c = Console()
    t = Table(
        title=f"{s['table']} + {s['specimen']}: {s['input']} x {s['scale']:g}, {s['duration_s']:.3g} s"
    )
    t.add_column("quantity")
    t.add_column("peak", justify="right")
    pk = s["peaks"]
    rows = [
        ("reference displacement", f"{pk['reference_displacement_m'] * 1e3:.4g} mm"),
        ("table displacement", f"{pk['table_displacement_m'] * 1e3:.4g} mm"),
        ("table velocity", f"{pk['table_velocity_m_s']:.4g} m/s"),
        ("table acceleration", f"{pk['table_acceleration_g']:.4g} g"),
        ("load pressure", f"{pk['load_pressure_pa'] / 1e6:.4g} MPa"),
        ("spool opening", f"{pk['spool'] * 100:.4g} %"),
        ("valve command", f"{pk['valve_command_v']:.4g} V"),
        (
            "tracking error (peak / rms)",
            f"{s['tracking_error']['peak_m'] * 1e3:.4g} / {s['tracking_error']['rms_m'] * 1e3:.4g} mm",
        ),
        (
            "valve saturation time",
            f"{s['valve_saturation']['time_s']:.4g} s ({s['valve_saturation']['fraction'] * 100:.3g} %)",
        ),
    ]
    vs = s["valve_saturation"]
    if vs.get("pressure_limited_fraction") or vs.get("flow_limited_fraction"):
        rows.append(
            (
                "  of it: opening / pressure- / flow-limited",
                " / ".join(
                    f"{vs.get(k, 0.0) * 100:.3g} %"
                    for k in (
                        "opening_saturated_fraction",
                        "pressure_limited_fraction",
                        "flow_limited_fraction",
                    )
                ),
            )
        )
    if "specimen_response" in s:
        sr = s["specimen_response"]
        rows += [
            ("specimen relative, on the table", f"{sr['peak_relative_on_table_m'] * 1e3:.4g} mm"),
            (
                "specimen relative, rigid ground",
                f"{sr['peak_relative_on_rigid_ground_m'] * 1e3:.4g} mm",
            ),
            (
                "ratio table / ground",
                f"{sr['ratio_table_to_ground']:.3g}" if sr["ratio_table_to_ground"] else "—",
            ),
        ]
    for r in rows:
        t.add_row(*r)
    c.print(t)
    sp = s["supply_pressure"]
    c.print(f"supply pressure: {sp['pa'] / 1e6:.4g} MPa ({sp['source']})", markup=False)
    for f in s["flags"]:
        c.print(f"[bold red]LIMIT[/bold red] {escape(f['message'])}", highlight=False)
    if s["flags"]:
        c.print(
            f"the run exceeds {len(s['flags'])} table limit{'s' if len(s['flags']) > 1 else ''}"
            f": not possible on this table as simulated (exit status {EXIT_LIMITS})"
        )
    c.print(
        "effects: "
        + (
            ", ".join(
                f"{k}={v:g}" if not isinstance(v, bool) else k for k, v in s["effects"].items()
            )
            or "none (thesis linear model)"
        )
    )
    for k, v in s.get("files", {}).items():
        c.print(f"{k}: {v}")


def write_hdf5(
    path: Path, res: dict, summary: dict, p, *, rate: float, periodic: dict | None = None
) -> None:
    """Time histories as a run log (:class:`~stsi_hil.runlog.RunLogWriter`, the layout
    ``stsi run`` writes, so ``stsi frf`` and ``stsi calibrate`` read it), the summary as a
    JSON attribute; written to a temporary name and renamed on success. ``periodic``
    (``period_samples``, ``lines`` of a multisine reference) asks for the multisine
    FRF estimate, as a test profile's ``[frf]`` does."""

    cols = [k for k in COLUMNS if k in res]
    data = np.column_stack([np.asarray(res[k], dtype=float) for k in cols])
    attrs = {
        "source": "stsi simulate",
        "table": p.table_name,
        "specimen": p.specimen_name,
        "software_version": __version__,
        "loop_rate_hz": float(rate),
        "gains": {"Gp": float(p.Gp), "CF": float(p.CF)},
        "volts_per_full_opening": float(p.volts_per_full_opening),
        "input": summary["input"],
        "summary": summary,
    }
    if periodic and "period_samples" in periodic:
        attrs["frf"] = {"method": "multisine"}
        attrs["reference_meta"] = {
            k: (np.asarray(v).tolist() if k == "lines" else int(v)) for k, v in periodic.items()
        }
    with atomic_path(path) as tmp:
        tmp.unlink()  # the writer creates its file and refuses an existing one
        log = RunLogWriter(tmp, attrs=attrs, channels=tuple(cols))
        try:
            for row in data.tolist():
                log.append(row)
        finally:
            log.close(final_state="COMPLETE")
        with h5py.File(tmp, "r+", libver=("v110", "v110")) as f:
            # the writer knows the controller's channels; these are the simulator's
            f["cycles/data"].attrs["units"] = json.dumps([COLUMNS[k][0] for k in cols])


def write_csv(path: Path, res: dict, p, *, rate: float, periodic: dict | None = None) -> None:
    """Time histories as a CSV time history (``name [unit]`` columns and ``# table:``,
    ``# loop_rate:``, ``# Gp:`` lines, ``# period:`` for a multisine reference: the layout
    :func:`~stsi_hil.datafiles.timehistory.read_time_history_csv` reads), atomically."""

    cols = [k for k in COLUMNS if k in res]
    meta = {"source": "stsi simulate", "table": p.table_name}
    if p.n_dof:
        meta["specimen"] = p.specimen_name
    meta |= {
        "loop_rate": f"{rate!r} Hz",
        "Gp": repr(float(p.Gp)),
        "CF": f"{float(p.CF)!r} {SI_UNITS['conversion']}",
    }
    if periodic and "period_samples" in periodic:
        meta["period"] = f"{int(periodic['period_samples']) / rate!r} s"
    write_time_history_csv(
        path,
        {k: np.asarray(res[k], dtype=float) for k in cols},
        units={k: COLUMNS[k][0] for k in cols},
        meta=meta,
    )


def plot_run(path: Path, res: dict, summary: dict) -> None:
    """Reference and table displacement, table acceleration, specimen response, spool."""
    plt = pyplot()
    t = res["time"]
    n = 4 if "specimen_relative" in res else 3
    fig, ax = plt.subplots(n, 1, figsize=(9, 2.2 * n + 0.6), sharex=True)
    ax[0].plot(t, res["reference"] * 1e3, lw=0.8, label="reference")
    ax[0].plot(t, res["table_displacement"] * 1e3, lw=0.8, label="table")
    ax[0].set_ylabel("displacement (mm)")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, res["table_acceleration"] / STANDARD_GRAVITY, lw=0.6)
    ax[1].set_ylabel("table acc. (g)")
    i = 2
    if "specimen_relative" in res:
        ax[i].plot(t, res["specimen_relative_fixed_base"] * 1e3, lw=0.8, label="on rigid ground")
        ax[i].plot(t, res["specimen_relative"] * 1e3, lw=0.8, label="on the table")
        ax[i].set_ylabel("specimen rel. (mm)")
        ax[i].legend(loc="upper right", fontsize=8)
        i += 1
    ax[i].plot(t, res["spool"] * 100, lw=0.6)
    ax[i].set_ylabel("spool (%)")
    ax[i].set_xlabel("time (s)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"{summary['table']} + {summary['specimen']}: {summary['input']}", fontsize=10)
    fig.tight_layout()
    save(fig, path)
