"""Regenerate the example measured-data files of docs/data-formats.md.

The data come from the project's time-domain plant (``sim_backend.plant``) running the
thesis' P loop at 1 kHz with 16-bit displacement noise — with one effect the profiles do
not declare (a 4 ms transport delay on EERC), so that ``stsi calibrate`` has something to
find in them.

Run from the repository root: ``python docs/examples/make_examples.py``
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_backend.plant import PlantEffects, simulate_closed_loop
from stsi_hil.datafiles.frftable import write_frf_csv
from stsi_hil.datafiles.timehistory import write_time_history_csv
from stsi_hil.datafiles.uff58 import write_uff58
from stsi_hil.measure import welch_frf
from stsi_hil.runlog import RunLogWriter
from stsi_hil.safety import State
from stsi_hil.signals import band_limited_random, multisine
from stsi_physics.profiles import load_system

HERE = Path(__file__).resolve().parent


def _run(table, specimen, duration, rms, band, *, delay=0.0, seed=1):
    p = load_system(table, specimen).with_(loop_rate=1000.0, delay=delay)
    lsb = 2 * float(p.limits["stroke"]) / 2**16
    r = band_limited_random(band[0], band[1], duration, rms, fs=1000.0, seed=seed)
    out = simulate_closed_loop(
        p, r, effects=PlantEffects(displacement_noise=lsb, displacement_resolution=lsb), seed=seed
    )
    rng = np.random.default_rng(seed)
    out["spool"] = out["spool"] + rng.normal(0, 2e-4, out["spool"].size)
    return p, out


def main() -> None:
    # 1. CSV time history: EERC bare table, 20 s logged at 200 Hz from the 1 kHz loop
    p, out = _run("eerc", None, 20.0, 0.004, (0.3, 25.0), delay=0.004, seed=3)
    k = slice(None, None, 5)
    write_time_history_csv(
        HERE / "time-history.csv",
        {
            "time": out["time"][k],
            "reference": out["reference"][k],
            "table_displacement": out["table_displacement"][k],
            "spool": out["spool"][k],
        },
        units={"reference": "mm", "table_displacement": "mm", "spool": "%"},
        meta={
            "description": "EERC bare table, band-limited random 0.3-25 Hz, 4 mm rms",
            "table": "eerc",
            "specimen": "bare",
            "Gp": "1.67",
            "CF": "1 V/in",
            "loop_rate": "1000 Hz",
        },
        digits=6,
    )
    # 2. FRF tables (CSV, both layouts) and UFF58: NBUT with the 6.5 t specimen
    p, out = _run("nbut", "nbut-sdof", 60.0, 0.003, (0.2, 30.0), seed=4)
    m = welch_frf(
        out["reference"], out["table_displacement"], 1000.0, nperseg=4000, fmin=0.25, fmax=30.0
    )
    meta = {
        "description": "NBUT + 6.5 t / 7 Hz specimen, Welch H1, 4 s Hann segments, 50 % overlap",
        "table": "nbut",
        "specimen": "nbut-sdof",
        "loop_rate": "1000 Hz",
        "window": "hann",
    }
    write_frf_csv(HERE / "frf-table.csv", m, meta=meta, polar=True)
    sub = m.band(0.25, 30.0)
    write_frf_csv(HERE / "frf-table-complex.csv", sub, meta=meta, polar=False)
    write_uff58(
        HERE / "frf.uff",
        m,
        ids={
            "table": "nbut",
            "specimen": "nbut-sdof",
            "loop_rate": "1000Hz",
            "Gp": f"{p.Gp:g}",
            "CF": "1V/in",
            "window": "hann",
        },
    )
    # 3. HDF5 run log: NBUT bare, a random-phase multisine (1 s period, 1-30 Hz) for 6 s at
    #    1 kHz, written by the project's run-log writer
    p = load_system("nbut").with_(loop_rate=1000.0)
    lsb = 2 * float(p.limits["stroke"]) / 2**16
    ms = multisine(1.0, 30.0, 1.0, 0.002, fs=1000.0, periods=6, seed=5)
    r = ms.signal.copy()
    n = ms.period_samples
    r[:n] *= 0.5 * (1 - np.cos(np.pi * np.arange(n) / n))  # fade in over the first period
    out = simulate_closed_loop(
        p, r, effects=PlantEffects(displacement_noise=lsb, displacement_resolution=lsb), seed=5
    )
    out["spool"] = out["spool"] + np.random.default_rng(5).normal(0, 2e-4, out["spool"].size)
    path = HERE / "run-log.h5"
    path.unlink(missing_ok=True)
    attrs = {
        "table": "nbut",
        "specimen": "bare",
        "device": "sim:plant",
        "profile": "# example\n",
        "software_version": "example",
        "loop_rate_hz": 1000.0,
        "gains": {"Gp": p.Gp, "CF": p.CF, "Ki": 0.0, "Kd": 0.0, "Tf": 0.0, "Kvf": 0.0, "Kaf": 0.0},
        "frf": {"method": "multisine"},
        "reference_meta": {"period_samples": n, "lines": ms.lines.tolist()},
    }
    with RunLogWriter(path, attrs=attrs) as log:
        for i in range(out["time"].size):
            log.append(
                (
                    out["time"][i],
                    out["reference"][i],
                    out["command"][i],
                    out["table_displacement"][i],
                    out["table_acceleration"][i],
                    out["load_pressure"][i],
                    out["spool"][i],
                    float(State.RUNNING),
                )
            )


if __name__ == "__main__":
    main()
