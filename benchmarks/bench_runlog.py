"""Benchmark: run-log size against a compact copy, and what a SIGKILL loses.

1. Size. A separate writer process (the real :class:`stsi_hil.runlog.RunLogWriter`)
   receives every channel of a realistic run at 1 kHz in real time — 60 s (``--quick``:
   4 s) of the NBUT table with the 6.5 t / 7 Hz specimen under a 0.5–30 Hz random reference,
   simulated by :func:`sim_backend.plant.simulate_closed_loop` with the typical sensor
   noise and quantization. The file's size is printed next to two compact copies of the
   same data: an ``h5py`` copy of ``/cycles/data`` with gzip level 9 (one chunk of up to
   65,536 rows, no shuffle) and ``numpy.savez_compressed``. Target: ≤ 1.5× the compact
   copy. Baseline, same run: the writer's previous dataset settings (gzip level 1, 1024-row
   chunks, SWMR, a flush per 25 rows) on the same rows.
2. Crash safety. The writer process is killed with SIGKILL at seeded random moments
   (≥ 10; ``--quick``: 2) 0.5–3 s into a run. The data lost is the time the writer had
   been handed (a counter the process keeps in a shared file mapping) minus the time the
   file holds; the file must open with
   :func:`stsi_hil.runlog.read_run` and hold exactly the rows handed over, in order.
   Target: ≤ 0.1 s lost, every file readable.

Run: python benchmarks/bench_runlog.py [--quick] [--kills N] [--seed S]
     python benchmarks/bench_runlog.py --log out/nbut-random-frf.h5   (a given log's size
     against compact copies of its data, e.g. ``make demo``'s; no kills)
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402

RATE = 1000.0  # Hz
BENCH = "bench_runlog"


def realistic_rows(seconds: float, seed: int = 1) -> np.ndarray:
    """Every run-log channel (:data:`stsi_hil.runlog.CHANNELS` order) of a simulated run."""
    from sim_backend.plant import PlantEffects, simulate_closed_loop
    from stsi_hil.runlog import CHANNELS
    from stsi_hil.safety import State
    from stsi_physics.profiles import load_system

    p = load_system("nbut", "nbut-sdof").with_(loop_rate=RATE)
    n = int(seconds * RATE)
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / RATE)
    spec[(f < 0.5) | (f > 30)] = 0
    ref = np.fft.irfft(spec, n)
    ref *= 1e-3 / np.std(ref)  # 1 mm rms
    res = simulate_closed_loop(p, ref, effects=PlantEffects.typical(p), seed=seed)
    res["state"] = np.full(n, float(State.RUNNING))
    res["time"] = np.arange(n) / RATE
    return np.column_stack([np.asarray(res[c], float)[:n] for c in CHANNELS])


def child(data_path: str, out: str, seconds: float) -> None:
    """The writer process: hand rows to a RunLogWriter at RATE in real time, counting the
    rows handed over in a shared file the parent reads after the kill."""
    from stsi_hil.runlog import RunLogWriter

    data = np.load(data_path)
    rows = [tuple(r) for r in data[: int(seconds * RATE)]]
    handed = np.memmap(out + ".count", dtype="<i8", mode="r+", shape=(1,))
    log = RunLogWriter(out, attrs={"table": "nbut", "loop_rate_hz": RATE})
    t0 = time.monotonic()
    print(f"{t0!r}", flush=True)  # CLOCK_MONOTONIC: the parent reads the same clock
    i = 0
    while i < len(rows):
        due = min(len(rows), int((time.monotonic() - t0) * RATE) + 1)
        while i < due:  # row i is handed over at t0 + i/RATE
            log.append(rows[i])
            i += 1
            handed[0] = i  # a store into the page cache: survives SIGKILL
        time.sleep(0.001)
    log.close(final_state="COMPLETE")


def start_writer(data_path: Path, out: Path, seconds: float) -> tuple[subprocess.Popen, float]:
    np.zeros(1, "<i8").tofile(f"{out}.count")
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", str(data_path), str(out), repr(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    t0 = float(proc.stdout.readline())
    return proc, t0


def old_writer_size(data: np.ndarray, path: Path, per_flush: int = 25) -> int:
    """The previous dataset settings (gzip 1, 1024-row chunks), SWMR, a flush per 25 rows."""
    with h5py.File(path, "w-", libver=("v110", "v110")) as f:
        ds = f.create_group("cycles").create_dataset(
            "data",
            shape=(0, data.shape[1]),
            maxshape=(None, data.shape[1]),
            dtype="f8",
            chunks=(1024, data.shape[1]),
            compression="gzip",
            compression_opts=1,
        )
        f.swmr_mode = True
        n = 0
        for i in range(0, len(data), per_flush):
            b = data[i : i + per_flush]
            ds.resize((n + len(b), data.shape[1]))
            ds[n : n + len(b)] = b
            ds.flush()
            f.flush()
            n += len(b)
    return path.stat().st_size


def compact_sizes(data: np.ndarray, folder: Path) -> dict[str, int]:
    h5 = folder / "compact.h5"
    with h5py.File(h5, "w") as f:
        rows = min(len(data), 65536)
        f.create_dataset(
            "data", data=data, chunks=(rows, data.shape[1]), compression="gzip", compression_opts=9
        )
    npz = folder / "compact.npz"
    np.savez_compressed(npz, data=data)
    return {"h5py gzip-9 copy": h5.stat().st_size, "npz compressed": npz.stat().st_size}


def measure_log(path: Path, *, quick: bool) -> int:
    """Size of a run log written by ``stsi run`` against compact copies of its data."""
    with h5py.File(path, "r") as f:
        data = f["cycles/data"][:]
        ds = f["cycles/data"]
        stored = ds.id.get_storage_size()
        events = f["events"].id.get_storage_size() if "events" in f else 0
        layout = f"chunks {ds.chunks}, {ds.compression}, shuffle {ds.shuffle}"
    size = path.stat().st_size
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-runlog-") as tmp:
        compact = compact_sizes(data, Path(tmp))
    note = f"{path.name}: {len(data)} rows × {data.shape[1]} channels, {layout}"
    print(f"run log {size / 1e6:.3f} MB ({note}); /cycles/data stores {stored / 1e6:.3f} MB, ")
    print(
        f"/events {events / 1e3:.1f} kB, the rest (attributes, metadata) {(size - stored - events) / 1e3:.1f} kB"
    )
    for k, v in compact.items():
        print(f"{k}: {v / 1e6:.3f} MB; run log / {k} = {size / v:.3f}")
        rows.append(
            Row(
                BENCH,
                f"given run-log size / {k}",
                "×",
                [size / v],
                target=1.5,
                note=note,
                quick=quick,
            )
        )
    emit(rows)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--kills", type=int, help="SIGKILL trials (default 12; --quick 2)")
    ap.add_argument("--seed", type=int, default=16, help="seed of the kill moments")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument(
        "--log",
        type=Path,
        help="measure this run log instead (e.g. make demo's out/nbut-random-frf.h5): its "
        "size against the compact copies of its /cycles/data; no kills",
    )
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], float(args.child[2]))
        return 0
    if args.log is not None:
        return measure_log(args.log, quick=args.quick)
    from stsi_hil.runlog import read_run

    seconds = 4.0 if args.quick else 60.0
    kills = args.kills or (2 if args.quick else 12)
    rng = np.random.default_rng(args.seed)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-runlog-") as tmp:
        folder = Path(tmp)
        data = realistic_rows(max(seconds, 4.0))
        data_path = folder / "rows.npy"
        np.save(data_path, data)

        # 1. size: a real-time run, complete
        out = folder / "run.h5"
        proc, _ = start_writer(data_path, out, seconds)
        if proc.wait() != 0:
            print("writer process failed", file=sys.stderr)
            return 1
        written = data[: int(seconds * RATE)]
        rec = read_run(out)
        assert len(rec) == len(written) and np.array_equal(
            rec.channels["table_displacement"], written[:, 3]
        ), "the complete run log does not hold the rows handed over"
        size = out.stat().st_size
        old = old_writer_size(written, folder / "old.h5")
        compact = compact_sizes(written, folder)
        note = f"{seconds:g} s at {RATE:g} Hz, {written.shape[1]} channels, {written.nbytes / 1e6:.2f} MB raw"
        print(f"run log {size / 1e6:.2f} MB ({note})")
        print(f"previous writer settings (gzip 1, SWMR): {old / 1e6:.2f} MB")
        for k, v in compact.items():
            print(f"{k}: {v / 1e6:.2f} MB; run log / {k} = {size / v:.2f}")
        for k, v in compact.items():
            rows.append(
                Row(
                    BENCH,
                    f"run-log size / {k}",
                    "×",
                    [size / v],
                    target=1.5,
                    baseline=[old / v],
                    baseline_name="previous gzip-1 writer",
                    note=note,
                    quick=args.quick,
                    extra={"run_log_bytes": size, "compact_bytes": v, "previous_bytes": old},
                )
            )

        # 2. SIGKILL at seeded random moments
        lost, opened = [], []
        for k in range(kills):
            out = folder / f"kill-{k}.h5"
            at = float(rng.uniform(0.5, 3.0))
            proc, t0 = start_writer(data_path, out, 4.0)
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            handed = int(np.fromfile(f"{out}.count", dtype="<i8")[0])
            late = (t_kill - t0) - handed / RATE  # how far the loop itself lagged
            try:
                rec = read_run(out)
            except Exception as err:  # the figure: a file that does not open
                print(f"kill {k} at {at:.3f} s: file does not open: {err}")
                opened.append(0.0)
                lost.append(handed / RATE)
                continue
            n = len(rec)
            ok = n <= handed and np.array_equal(rec.channels["time"], data[:n, 0])
            opened.append(1.0 if ok else 0.0)
            lost.append((handed - n) / RATE)
            print(
                f"kill {k} at {at:.3f} s: {handed} rows handed over, {n} in the file, "
                f"lost {lost[-1]:.3f} s, {'opens, rows in order' if ok else 'WRONG ROWS'} "
                f"(the loop ran {late:.3f} s behind real time)"
            )
        rows.append(
            Row(
                BENCH,
                f"data lost on SIGKILL, worst of {kills} kills",
                "s",
                [max(lost)],
                target=0.1,
                note="flush interval 0.025 s, < 32 ms held back short of a whole chunk; "
                + "per kill: "
                + ", ".join(f"{x:.3f}" for x in lost)
                + " s",
                extra={"lost_s": lost},
                quick=args.quick,
            )
        )
        rows.append(
            Row(
                BENCH,
                "killed run logs that open with their rows",
                "fraction",
                [sum(opened) / len(opened)],
                target=1.0,
                higher_is_better=True,
                quick=args.quick,
            )
        )
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
