"""Validation of command pre-amplification and drive iteration (figures printed, never
asserted).

Runs offline on the plant (``simulate_closed_loop`` with the typical nonlinear effects:
spool saturation, square-root flow law, friction, sensor noise and quantization):

1. acceleration replication — NBUT + 6.5 t / 7 Hz specimen under the earthquake of the
   ``nbut-earthquake`` profile, iterated on acceleration as its ``[compensation]`` asks:
   in-band acceleration NRMS per iteration (target ≤ 10 % within 5 iterations with the
   displacement NRMS ≤ 1 %), the sensor noise floor, the inverse from the exact model and
   from models with K_a 30 % off; against the uncompensated table, the same updates on
   the model's FRF throughout (no FRF update) and the same iteration judged on
   displacement (same run);
2. simulations per compensation: each drive simulated once (its drive check's prediction
   is the run) against a runner the iteration cannot recognise (simulated twice), and
   the wall time of both;
3. displacement replication (the default settings): per iteration, exact model and K_a
   ±30 %; gain limit 40; the structure on the table against the same structure on rigid
   ground;
4. the earthquake scaled up until the drive check refuses (valve saturation);
5. EERC (refitted) + 2.87 Hz specimen, where compensation is hardly needed.

``--quick`` runs 1 and 2 on an 8 s earthquake with 2 updates (seconds). Every figure goes
through ``benchmarks/_report.py`` (one table; ``STSI_BENCH_JSON`` collects it for
``make bench``).

Usage::

    python benchmarks/validate_compensation.py [--quick] [--figures docs/figures/compensation]
                                               [--json FILE] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from _report import Row, add_quick, emit

from sim_backend.plant import PlantEffects, fixed_base_response, simulate_closed_loop
from stsi_hil import model
from stsi_hil.compensation import (
    CompensationFilter,
    DriveRefused,
    band_limited,
    iterate,
    metrics,
    plant_runner,
    target_acceleration,
)
from stsi_hil.excitation import load_excitation
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

FS = 1000.0
EQ = "kanai-tajimi:seed=1:pga=0.3g:20s"
BENCH = "validate_compensation"


def structure_ratios(p, target, response) -> dict:
    """Structure on the table vs the same structure on rigid ground driven by the target."""
    fn = float(model.specimen_frequencies_hz(p)[0])
    table = np.asarray(response["specimen_relative"])
    ground = fixed_base_response(p, target, 1 / FS)
    f = np.fft.rfftfreq(table.size, 1 / FS)
    near = (f > 0.9 * fn) & (f < 1.1 * fn)
    At, Ag = np.abs(np.fft.rfft(table)), np.abs(np.fft.rfft(ground))
    return {
        "fn_hz": fn,
        "peak_ratio": float(np.max(np.abs(table)) / np.max(np.abs(ground))),
        "fft_ratio_at_fn": float(At[near].max() / Ag[near].max()),
        "peak_table_mm": float(np.max(np.abs(table)) * 1e3),
        "peak_ground_mm": float(np.max(np.abs(ground)) * 1e3),
        "_table": table,
        "_ground": ground,
    }


def case(p, target, eff, *, model_p=None, gain_limit=4.0, iterations=5, alpha=0.5, label=""):
    """Uncompensated, one-shot and iterated runs of one target (displacement replicated)."""
    run = plant_runner(p, effects=eff)
    filt = CompensationFilter.from_model(model_p or p, gain_limit=gain_limit)
    plain = run(target)
    res = iterate(
        target, filt, run, params=p, fs=FS, iterations=iterations, alpha=alpha, target_error=0.0
    )
    rows = {"uncompensated": (metrics(target, plain, FS, band=res.band), plain)}
    rows["one-shot (L·target)"] = (res.history[0], res.responses[0])
    k = res.best_iteration
    rows[f"iteration {k}"] = (res.history[k], res.responses[k])
    table = {}
    for name, (m, resp) in rows.items():
        s = structure_ratios(p, target, resp)
        table[name] = {
            **{k2: v for k2, v in m.items() if k2 != "check"},
            **{k2: v for k2, v in s.items() if not k2.startswith("_")},
        }
        table[name]["_resp"] = resp
        table[name]["_s"] = s
    return {
        "label": label,
        "band": res.band,
        "history": [{k2: v for k2, v in h.items() if k2 != "check"} for h in res.history],
        "stop": res.stop_reason,
        "table": table,
        "result": res,
    }


def acceleration_case(p, target, eff, settings, *, model_p=None, iterations=5, label=""):
    """The profile's acceleration replication: the iteration, and the uncompensated table
    and the displacement-judged iteration beside it (same filter, same run count)."""
    filt = CompensationFilter.from_model(
        model_p or p, gain_limit=settings["gain_limit"], lam=settings["lambda"]
    )
    kw = dict(params=p, fs=FS, iterations=iterations, alpha=settings["alpha"])
    res = iterate(
        target,
        filt,
        plant_runner(p, effects=eff),
        quantity="acceleration",
        target_error=0.0,  # every update, to show the whole convergence
        **kw,
    )
    # the same iteration on the model's FRF throughout (no FRF update): what the update is worth
    fixed = iterate(
        target,
        filt,
        plant_runner(p, effects=eff),
        quantity="acceleration",
        target_error=0.0,
        reidentify=False,
        **kw,
    )
    plain = simulate_closed_loop(p, target, effects=eff, seed=0)
    unc = metrics(target, plain, FS, band=res.band, quantity="acceleration")
    disp = iterate(
        target,
        filt,
        plant_runner(p, effects=eff),
        quantity="displacement",
        target_error=0.0,
        **{**kw, "iterations": len(res.history) - 1},
    )
    # the defaults before acceleration replication: displacement, gain limit 4, alpha 0.5
    before = iterate(
        target,
        CompensationFilter.from_model(model_p or p),
        plant_runner(p, effects=eff),
        params=p,
        fs=FS,
        iterations=len(res.history) - 1,
        alpha=0.5,
        target_error=0.0,
    )
    defaults = [
        metrics(target, r, FS, band=res.band, quantity="acceleration") for r in before.responses
    ]
    return {
        "label": label,
        "result": res,
        "uncompensated": unc,
        "plain": plain,
        "displacement_judged": disp,
        "model_frf": fixed,
        "defaults": defaults,
    }


def _print_history(c) -> None:
    lo, hi = c["band"] if "band" in c else c["result"].band
    print(
        f"\n{c['label']}  (stop: {c['stop'] if 'stop' in c else c['result'].stop_reason}; "
        f"NRMS in {lo:g}–{hi:.3g} Hz)"
    )
    print("iter  NRMS disp  NRMS acc  (full acc)  peak err mm  delay ms  spec ratio  sat s")
    hist = c["history"] if "history" in c else c["result"].history
    for h in hist:
        print(
            f"{h['iteration']:4d}  {100 * h['nrms_displacement']:8.2f}%  "
            f"{100 * h['nrms_acceleration']:7.1f}%  {100 * h['nrms_acceleration_full']:9.1f}%"
            f"  {1e3 * h['peak_error']:11.3f}  {1e3 * h['delay_s']:8.1f}  "
            f"{h['spectrum_ratio']:10.4f}  {h['saturation_s']:5.3f}"
        )


def _print_table(c) -> None:
    print(f"\n{c['label']}: one-shot vs iteration")
    print(
        "drive                NRMS disp  NRMS acc  peak err mm  delay ms  sat s  "
        "struct peak (table/ground)  FFT at f_n"
    )
    for name, r in c["table"].items():
        print(
            f"{name:20s} {100 * r['nrms_displacement']:8.2f}%  {100 * r['nrms_acceleration']:7.1f}%"
            f"  {1e3 * r['peak_error']:11.3f}  {1e3 * r['delay_s']:8.1f}  {r['saturation_s']:5.3f}"
            f"  {r['peak_table_mm']:6.2f}/{r['peak_ground_mm']:.2f} mm ({r['peak_ratio']:.2f})"
            f"  {r['fft_ratio_at_fn']:.3f}"
        )


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(path: Path, c, target) -> None:
    plt = _plt()
    t = np.arange(target.size) / FS
    fig, axes = plt.subplots(3, 1, figsize=(8, 8.5))
    names = list(c["table"])
    ax = axes[0]
    ax.plot(t, target * 1e3, "k", lw=1.2, label="target")
    for name, ls in zip(names, ("--", ":", "-")):
        ax.plot(t, c["table"][name]["_resp"]["table_displacement"] * 1e3, ls, lw=0.9, label=name)
    ax.set_ylabel("table displacement (mm)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1]
    s0 = c["table"][names[0]]["_s"]
    ax.plot(t, s0["_ground"] * 1e3, "k", lw=1.2, label="structure on rigid ground")
    # the small uncompensated response drawn last, on top
    for name, ls, col in reversed(list(zip(names, ("--", ":", "-"), ("C0", "C1", "C2")))):
        ax.plot(
            t,
            c["table"][name]["_s"]["_table"] * 1e3,
            ls,
            color=col,
            lw=0.9,
            label=f"on table, {name}",
        )
    ax.set_ylabel("structure relative displ. (mm)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[2]
    f = np.fft.rfftfreq(target.size, 1 / FS)
    ax.semilogy(
        f, np.abs(np.fft.rfft(s0["_ground"])) * 2 / target.size * 1e3, "k", label="rigid ground"
    )
    for name, ls in zip(names, ("--", ":", "-")):
        A = np.abs(np.fft.rfft(c["table"][name]["_s"]["_table"])) * 2 / target.size * 1e3
        ax.semilogy(f, A, ls, lw=0.9, label=name)
    ax.axvline(s0["fn_hz"], color="0.6", lw=0.8)
    ax.set_xlim(0, 15)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("FFT amplitude (mm)")
    ax.legend(fontsize=7)
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.suptitle(c["label"], fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _acceleration_figure(path: Path, c, target) -> None:
    """Target vs achieved acceleration in the band (a detail in time, then the whole
    record's spectra) for the uncompensated table, the first and the last drive, and the
    error spectra against the sensor-noise floor."""
    plt = _plt()
    res = c["result"]
    band = res.band
    at = target_acceleration(target, FS)
    t = np.arange(target.size) / FS
    runs = [("uncompensated", c["plain"]), ("one-shot", res.responses[0])]
    runs.append((f"iteration {res.history[-1]['iteration']}", res.responses[-1]))
    fig, axes = plt.subplots(3, 1, figsize=(8, 9))
    ax = axes[0]
    win = (t >= 8.0) & (t <= 11.0)
    ax.plot(t[win], band_limited(at, FS, band)[win], "k", lw=1.4, label="target")
    for (name, r), ls in zip(runs, (":", "--", "-")):
        a = band_limited(np.asarray(r["table_acceleration"]), FS, band)
        ax.plot(t[win], a[win], ls, lw=0.9, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"table acceleration, {band[0]:g}–{band[1]:.3g} Hz (m/s²)")
    ax.legend(fontsize=7, ncol=2)
    f = np.fft.rfftfreq(target.size, 1 / FS)
    amp = lambda x: np.abs(np.fft.rfft(x)) * 2 / target.size  # noqa: E731
    ax = axes[1]
    ax.semilogy(f, amp(at), "k", lw=1.2, label="target")
    for (name, r), ls in zip(runs, (":", "--", "-")):
        ax.semilogy(f, amp(np.asarray(r["table_acceleration"])), ls, lw=0.8, label=name)
    ax.set_ylabel("acceleration FFT amplitude (m/s²)")
    ax.set_ylim(1e-5, None)
    ax = axes[2]
    for (name, r), ls in zip(runs, (":", "--", "-")):
        ax.semilogy(f, amp(at - np.asarray(r["table_acceleration"])), ls, lw=0.8, label=name)
    floor = res.noise_floor["acceleration"] * np.sqrt(np.mean(band_limited(at, FS, band) ** 2))
    # white noise of that in-band rms: its FFT amplitude per line
    line = floor / np.sqrt((band[1] - band[0]) * target.size / FS) * np.sqrt(2)
    ax.axhline(line, color="C3", lw=1.0, label="sensor-noise floor (estimated)")
    ax.set_ylabel("acceleration error FFT amplitude (m/s²)")
    ax.set_ylim(1e-5, None)
    ax.set_xlabel("frequency (Hz)")
    for a in axes[1:]:
        a.axvspan(band[1], 60, color="0.9")
        a.set_xlim(0, 60)
        a.legend(fontsize=7)
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.suptitle(
        f"{c['label']}\nin-band acceleration NRMS "
        f"{100 * c['uncompensated']['nrms_acceleration']:.0f} % uncompensated, "
        f"{100 * res.history[-1]['nrms_acceleration']:.1f} % at iteration "
        f"{res.history[-1]['iteration']} (grey: beyond the band)",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _convergence_figure(path: Path, cases, accel) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    for c, m in zip(cases, "osd^v<>"):
        it = [h["iteration"] for h in c["history"]]
        ax.semilogy(
            it, [100 * h["nrms_displacement"] for h in c["history"]], "-" + m, label=c["label"]
        )
    ax.axhline(5, color="0.5", ls="--", lw=0.8)
    ax.set_title("displacement replicated", fontsize=9)
    ax.set_ylabel("displacement NRMS error in band (%)")
    ax = axes[1]
    for c, m in zip(accel, "osd"):
        h = c["result"].history
        it = [x["iteration"] for x in h]
        name = c["label"].split(", ")[1]
        ax.semilogy(it, [100 * x["nrms_acceleration"] for x in h], "-" + m, label=name)
        ax.semilogy(it, [100 * x["nrms_displacement"] for x in h], ":" + m, color="0.5", lw=0.8)
    d = accel[0]["defaults"]
    ax.semilogy(
        range(len(d)),
        [100 * x["nrms_acceleration"] for x in d],
        "--x",
        color="k",
        lw=0.9,
        label="exact model, default settings (displacement, gain 4)",
    )
    ax.axhline(10, color="0.5", ls="--", lw=0.8)
    ax.axhline(
        100 * accel[0]["result"].noise_floor["acceleration"],
        color="C3",
        lw=0.8,
        label="acceleration noise floor",
    )
    lo, hi = accel[0]["result"].band
    ax.set_title(
        f"acceleration replicated, NRMS in {lo:g}–{hi:.3g} Hz (dotted: displacement)", fontsize=9
    )
    ax.set_ylabel("NRMS error in band (%)")
    ax.set_ylim(0.08, 150)
    for a, where in zip(axes, ("upper right", "lower left")):
        a.set_xlabel("iteration")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7, loc=where)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _clean(c) -> dict:
    return {
        "label": c["label"],
        "stop": c["stop"],
        "band_hz": list(c["band"]),
        "history": c["history"],
        "table": {
            k: {k2: v for k2, v in r.items() if not k2.startswith("_")}
            for k, r in c["table"].items()
        },
    }


def _clean_accel(c) -> dict:
    res = c["result"]
    return {
        "label": c["label"],
        "stop": res.stop_reason,
        "band_hz": list(res.band),
        "crossover_hz": res.crossover_hz,
        "noise_floor": res.noise_floor,
        "uncompensated": c["uncompensated"],
        "history": [{k: v for k, v in h.items() if k != "check"} for h in res.history],
        "displacement_judged": [
            {k: v for k, v in h.items() if k != "check"} for h in c["displacement_judged"].history
        ],
        "defaults": c["defaults"],
    }


class _Unrecognised:
    """The same offline plant behind a plain callable: the iteration cannot tell it is the
    drive check's own simulation, so it simulates every drive twice (the old behaviour)."""

    def __init__(self, runner):
        self.runner = runner

    def __call__(self, drive):
        return self.runner(drive)


def simulations_rows(p, target, eff, settings, iterations, repeat, quick) -> list[Row]:
    """Plant simulations and wall time of one compensation (the uncompensated run plus
    ``iterations`` updates), recognised runner against an unrecognised one."""
    filt = CompensationFilter.from_model(
        p, gain_limit=settings["gain_limit"], lam=settings["lambda"]
    )
    kw = dict(
        params=p,
        fs=FS,
        iterations=iterations,
        alpha=settings["alpha"],
        target_error=0.0,
        quantity="acceleration",
        keep_responses=False,
    )
    sims, times = {}, {"once": [], "twice": []}
    makers = {
        "once": lambda: plant_runner(p, effects=eff),
        "twice": lambda: _Unrecognised(plant_runner(p, effects=eff)),
    }
    for _ in range(repeat):  # interleaved: both see the same load
        for name, make in makers.items():
            t0 = time.perf_counter()
            runner = make()
            runner(target)  # the uncompensated run
            r = iterate(target, filt, runner, **kw)
            times[name].append(time.perf_counter() - t0)
            # the iteration counts its own simulations; an unrecognised runner's runs are
            # not among them
            sims[name] = 1 + r.simulations + (len(r.history) if name == "twice" else 0)
            drives = len(r.history)
    note = (
        f"uncompensated run + {iterations} updates, 20 s earthquake"
        if not quick
        else (f"quick: uncompensated run + {iterations} updates, 8 s earthquake")
    )
    return [
        Row(
            BENCH,
            "plant simulations per compensation",
            "runs",
            [float(sims["once"])],
            target=float(1 + drives),
            baseline=[float(sims["twice"])],
            baseline_name="drive check's simulation not recognised",
            note=note,
            quick=quick,
        ),
        Row(
            BENCH,
            "wall time of one compensation",
            "s",
            times["once"],
            baseline=times["twice"],
            baseline_name="each drive simulated twice",
            note=note,
            quick=quick,
        ),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--figures", type=Path, help="write the figures here")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    ap.add_argument("--repeat", type=int, default=3, help="repeats of the timed figures")
    args = ap.parse_args(argv)
    quick = args.quick
    repeat = 1 if quick else args.repeat
    out = {}
    rows: list[Row] = []

    p = load_system("nbut", "nbut-sdof").with_(loop_rate=FS)
    eff = PlantEffects.typical(p)
    tp = load_test_profile("nbut-earthquake")
    settings = {"gain_limit": 4.0, "lambda": 1e-3, "alpha": 0.5, "target_error": 0.02}
    settings.update(tp.compensation)
    iters = 2 if quick else int(settings.get("iterations", 5))
    eq_target = tp.reference(FS).displacement
    if quick:  # an 8 s earthquake of the same kind and level
        eq_target = load_excitation("kanai-tajimi:seed=1:pga=0.1g:8s", fs=FS).displacement

    # 1. acceleration replication, as the profile asks
    accel = []
    for label, mp in (
        ("NBUT 7 Hz, exact model", p),
        ("NBUT 7 Hz, model Ka +30 %", p.with_(Ka=1.3 * p.Ka)),
        ("NBUT 7 Hz, model Ka -30 %", p.with_(Ka=0.7 * p.Ka)),
    )[: 1 if quick else 3]:
        c = acceleration_case(
            p,
            eq_target,
            eff,
            settings,
            model_p=mp,
            iterations=iters,
            label=f"{label}, acceleration replicated",
        )
        _print_history(c)
        res = c["result"]
        print(
            f"  uncompensated: in-band acceleration NRMS "
            f"{100 * c['uncompensated']['nrms_acceleration']:.1f} %, displacement "
            f"{100 * c['uncompensated']['nrms_displacement']:.2f} %; noise floor "
            f"{100 * res.noise_floor['acceleration']:.2f} % (acceleration), "
            f"{100 * res.noise_floor['displacement']:.3f} % (displacement); crossover "
            f"{res.crossover_hz:.3g} Hz; judged on displacement instead: acceleration "
            f"{100 * c['displacement_judged'].history[-1]['nrms_acceleration']:.1f} % after "
            f"{len(res.history) - 1} updates; on the model's FRF throughout (no FRF update): "
            f"{100 * c['model_frf'].history[-1]['nrms_acceleration']:.1f} %; "
            "the default settings (displacement, gain 4, "
            "alpha 0.5): "
            + ", ".join(f"{100 * m['nrms_acceleration']:.1f}" for m in c["defaults"])
            + " %"
        )
        accel.append(c)
    out["acceleration"] = [_clean_accel(c) for c in accel]
    a0 = accel[0]
    last = a0["result"].history[-1]
    band = a0["result"].band
    first = next(
        (
            h["iteration"]
            for h in a0["result"].history
            if h["nrms_acceleration"] <= settings["target_error"]
        ),
        None,
    )
    how = (
        f"NBUT + 7 Hz, typical effects, {tp.name}, band {band[0]:g}–{band[1]:.3g} Hz, "
        f"iteration {last['iteration']}; first ≤ {100 * settings['target_error']:g} %: "
        f"iteration {first}"
    )
    rows += [
        Row(
            BENCH,
            "in-band acceleration NRMS, acceleration replicated",
            "%",
            [100 * last["nrms_acceleration"]],
            target=10.0,
            baseline=[100 * a0["uncompensated"]["nrms_acceleration"]],
            baseline_name="uncompensated table",
            note=how,
            quick=quick,
        ),
        Row(
            BENCH,
            "displacement NRMS at that iteration",
            "%",
            [100 * last["nrms_displacement"]],
            target=1.0,
            baseline=[100 * a0["uncompensated"]["nrms_displacement"]],
            baseline_name="uncompensated table",
            note=how,
            quick=quick,
        ),
        Row(
            BENCH,
            "acceleration NRMS, same drives judged on displacement",
            "%",
            [100 * a0["displacement_judged"].history[-1]["nrms_acceleration"]],
            baseline=[100 * last["nrms_acceleration"]],
            baseline_name="acceleration replicated",
            note=how,
            quick=quick,
        ),
        Row(
            BENCH,
            "acceleration NRMS, same updates on the model's FRF (no FRF update)",
            "%",
            [100 * a0["model_frf"].history[-1]["nrms_acceleration"]],
            baseline=[100 * last["nrms_acceleration"]],
            baseline_name="FRF re-identified",
            note=how,
            quick=quick,
        ),
        Row(
            BENCH,
            "acceleration NRMS with the default settings",
            "%",
            [100 * a0["defaults"][-1]["nrms_acceleration"]],
            baseline=[100 * last["nrms_acceleration"]],
            baseline_name="acceleration replicated",
            note="displacement replicated, gain limit 4, alpha 0.5, same band and runs",
            quick=quick,
        ),
        Row(
            BENCH,
            "sensor-noise floor, in-band acceleration NRMS",
            "%",
            [100 * a0["result"].noise_floor["acceleration"]],
            note="accelerometer noise read above 100 Hz",
            quick=quick,
        ),
    ]
    for c in accel[1:]:
        h = c["result"].history[-1]
        rows.append(
            Row(
                BENCH,
                f"in-band acceleration NRMS, {c['label'].split(', ')[1]}",
                "%",
                [100 * h["nrms_acceleration"]],
                target=10.0,
                baseline=[100 * c["model_frf"].history[-1]["nrms_acceleration"]],
                baseline_name="same updates on the model's FRF",
                note=f"iteration {h['iteration']}; uncompensated "
                f"{100 * c['uncompensated']['nrms_acceleration']:.0f} %",
                quick=quick,
            )
        )

    # 2. simulations per compensation
    rows += simulations_rows(p, eq_target, eff, settings, iters, repeat, quick)

    if quick:
        emit(rows)
        return 0

    # 3. displacement replication with the default settings
    target = load_excitation(EQ, fs=FS, peak_displacement=0.025).displacement
    cases = []
    for label, mp in (
        ("NBUT 7 Hz, exact model", p),
        ("NBUT 7 Hz, model Ka +30 %", p.with_(Ka=1.3 * p.Ka)),
        ("NBUT 7 Hz, model Ka -30 %", p.with_(Ka=0.7 * p.Ka)),
    ):
        c = case(p, target, eff, model_p=mp, label=label)
        _print_history(c)
        cases.append(c)
    lin = iterate(
        target, CompensationFilter.from_model(p), plant_runner(p), params=p, fs=FS, iterations=0
    )
    print(
        "\none shot on the linear plant (no effects): displacement NRMS "
        f"{100 * lin.history[0]['nrms_displacement']:.2f} %"
    )
    out["nbut_linear_one_shot"] = lin.history[0]["nrms_displacement"]
    _print_table(cases[0])
    _print_table(cases[1])
    out["nbut"] = [_clean(c) for c in cases]

    # filling the 7 Hz dip: a larger gain limit and more iterations
    deep = case(
        p,
        target,
        eff,
        gain_limit=40.0,
        iterations=10,
        label="NBUT 7 Hz, gain limit 40, 10 iterations",
    )
    _print_history(deep)
    _print_table(deep)
    out["nbut_gain40"] = _clean(deep)

    # 4. scale the earthquake up until the drive check refuses; iterate at each level (the
    # plant is nonlinear, a drive iterated at one level does not serve another)
    print("\nearthquake scaled up (gain limit 40, 5 iterations at each level)")
    scaling = []
    for scale in (1, 2, 3, 4, 5):
        tg = scale * target
        row = {"scale": scale, "peak_target_mm": float(np.max(np.abs(tg)) * 1e3), "refused": None}
        filt = CompensationFilter.from_model(p, gain_limit=40.0)
        try:
            res = iterate(
                tg, filt, plant_runner(p, effects=eff), params=p, fs=FS, iterations=5,
                target_error=0.0,
            )  # fmt: skip
        except DriveRefused as err:
            row["refused"] = str(err)
            # what the table does when the user insists (--clip): the valve saturates
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = iterate(
                    tg, filt, plant_runner(p, effects=eff), params=p, fs=FS, iterations=5,
                    clip=True, target_error=0.0,
                )  # fmt: skip
        k = res.best_iteration
        h = res.history[k]
        s = structure_ratios(p, tg, res.responses[k])
        row.update(
            clipped=row["refused"] is not None,
            stop=res.stop_reason,
            stop_detail=res.stop_detail,
            best_iteration=k,
            nrms_displacement=h["nrms_displacement"],
            saturation_s=h["saturation_s"],
            peak_spool=float(np.max(np.abs(res.responses[k]["spool"]))),
            opening_used=h["check"]["used"]["opening"],
            fft_ratio_at_fn=s["fft_ratio_at_fn"],
            peak_ratio=s["peak_ratio"],
        )
        scaling.append(row)
        print(
            f"×{scale} ({row['peak_target_mm']:.0f} mm): "
            + ("REFUSED: " + row["refused"] + "; with --clip: " if row["refused"] else "")
            + f"iteration {k}, NRMS {100 * row['nrms_displacement']:.2f} %, peak spool "
            f"{row['peak_spool']:.2f}, saturated {row['saturation_s']:.3f} s, structure at f_n "
            f"{row['fft_ratio_at_fn']:.2f}, peak {row['peak_ratio']:.2f}; stop {row['stop']}"
            f" ({row['stop_detail']})"
        )
    out["scaling"] = scaling

    # 5. EERC (refitted set) with the 2.87 Hz specimen
    eerc = []
    for label, over in (
        ("EERC 2.87 Hz, refitted", ["Ka=0.30", "Cl=21.5", "Gp=4.7"]),
        ("EERC 2.87 Hz, Table 3.1 as printed", []),
    ):
        pe = load_system("eerc-foundation", "eerc-sdof", over).with_(loop_rate=FS)
        c = case(pe, target, PlantEffects.typical(pe), label=label)
        _print_history(c)
        _print_table(c)
        eerc.append(c)
    out["eerc"] = [_clean(c) for c in eerc]

    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        _acceleration_figure(args.figures / "nbut-7hz-eq-acceleration.png", a0, eq_target)
        _figure(args.figures / "nbut-7hz-eq.png", cases[0], target)
        _figure(args.figures / "nbut-7hz-eq-gain40.png", deep, target)
        _figure(args.figures / "eerc-2.87hz-eq.png", eerc[0], target)
        _figure(args.figures / "eerc-printed-2.87hz-eq.png", eerc[1], target)
        _convergence_figure(args.figures / "convergence.png", [*cases, deep, *eerc], accel)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=float))
    emit(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
