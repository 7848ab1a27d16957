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

Parts 1 and 2 run for both writers: the writer thread (:class:`stsi_hil.runlog.RunLogWriter`)
and the writer process (:class:`stsi_hil.runlog.RunLogProcess`, whose pid the killed process
leaves in the same shared file: the figure is taken once that writer has exited).

3. The writer process's start: from its creation to the new process having the file
   open, against ``python -c pass`` in the same run; and the wall time of a lockstep
   engine run (``nbut-sine-7hz`` on the simulated device) with each writer.
4. What the writer costs the thread that hands it rows: a busy Python thread hands a row
   every 1 ms and counts the gaps > 0.5 ms between its clock reads (the GIL held by
   h5py in the writer thread, or the OS), writer thread against writer process.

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


def child(data_path: str, out: str, seconds: float, writer: str = "thread") -> None:
    """The controller's process: hand rows to the run log (``writer``: a RunLogWriter
    thread, or a RunLogProcess) at RATE in real time, counting the rows handed over in a
    shared file the parent reads after the kill (and the writer process's pid)."""
    from stsi_hil.runlog import RunLogProcess, RunLogWriter

    data = np.load(data_path)
    rows = [tuple(r) for r in data[: int(seconds * RATE)]]
    handed = np.memmap(out + ".count", dtype="<i8", mode="r+", shape=(2,))
    cls = RunLogProcess if writer == "process" else RunLogWriter
    log = cls(out, attrs={"table": "nbut", "loop_rate_hz": RATE})
    handed[1] = getattr(log, "writer_pid", 0)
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


def start_writer(
    data_path: Path, out: Path, seconds: float, writer: str = "thread"
) -> tuple[subprocess.Popen, float]:
    np.zeros(2, "<i8").tofile(f"{out}.count")
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", str(data_path), str(out), repr(seconds), writer],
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


def size_and_kills(data, data_path, folder, seconds, kills, writer, args) -> list[Row]:
    """Parts 1 and 2 for one writer (``thread``: RunLogWriter, ``process``: RunLogProcess),
    killed at the same seeded moments."""
    from stsi_hil.runlog import read_run

    rows: list[Row] = []
    rng = np.random.default_rng(args.seed)
    # 1. size: a real-time run, complete
    out = folder / f"run-{writer}.h5"
    proc, _ = start_writer(data_path, out, seconds, writer)
    if proc.wait() != 0:
        print("writer process failed", file=sys.stderr)
        raise SystemExit(1)
    written = data[: int(seconds * RATE)]
    rec = read_run(out)
    assert len(rec) == len(written) and np.array_equal(
        rec.channels["table_displacement"], written[:, 3]
    ), "the complete run log does not hold the rows handed over"
    size = out.stat().st_size
    old = old_writer_size(written, folder / f"old-{writer}.h5")
    compact = compact_sizes(written, folder)
    note = f"{seconds:g} s at {RATE:g} Hz, {written.shape[1]} channels, {written.nbytes / 1e6:.2f} MB raw"
    print(f"writer {writer}: run log {size / 1e6:.2f} MB ({note})")
    print(f"previous writer settings (gzip 1, SWMR): {old / 1e6:.2f} MB")
    for k, v in compact.items():
        print(f"{k}: {v / 1e6:.2f} MB; run log / {k} = {size / v:.2f}")
    for k, v in compact.items():
        rows.append(
            Row(
                BENCH,
                f"run-log size / {k}, writer {writer}",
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
        out = folder / f"kill-{writer}-{k}.h5"
        at = float(rng.uniform(0.5, 3.0))
        proc, t0 = start_writer(data_path, out, 4.0, writer)
        time.sleep(max(0.0, t0 + at - time.monotonic()))
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        handed, pid = (int(x) for x in np.fromfile(f"{out}.count", dtype="<i8"))
        if pid:
            wait_gone(pid)  # the writer process writes what its ring holds, then exits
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
            f"data lost on SIGKILL, worst of {kills} kills, writer {writer}",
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
            f"killed run logs that open with their rows, writer {writer}",
            "fraction",
            [sum(opened) / len(opened)],
            target=1.0,
            higher_is_better=True,
            quick=args.quick,
        )
    )
    return rows


def wait_gone(pid: int, timeout: float = 60.0) -> None:
    """Until process ``pid`` (not a child of ours) has exited."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.01)


def start_costs(folder: Path, n: int, quick: bool) -> list[Row]:
    """3. The writer process's start (created to file open in the new process), against
    ``python -c pass`` and a lockstep engine run's wall time with each writer."""
    from drivers.registry import open_device
    from stsi_hil.controller import Controller
    from stsi_hil.runlog import RunLogProcess
    from stsi_hil.testprofile import load_test_profile
    from stsi_physics.profiles import load_system

    starts, bare = [], []
    for k in range(n):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        bare.append(time.perf_counter() - t0)
        log = RunLogProcess(folder / f"start-{k}.h5", attrs={"loop_rate_hz": RATE})
        while log.start_cost_s is None:
            time.sleep(0.002)
        starts.append(log.start_cost_s)
        log.close()
    p = load_system("nbut", "nbut-sdof")
    walls: dict[str, list[float]] = {"thread": [], "process": []}
    for k in range(max(1, n // 3)):
        for writer in walls:
            with open_device("sim:nbut?specimen=nbut-sdof") as dev:
                c = Controller(
                    dev,
                    p,
                    load_test_profile("nbut-sine-7hz"),
                    run_path=folder / f"lockstep-{writer}-{k}.h5",
                )
                c.log_writer = writer
                t0 = time.perf_counter()
                c.run()
                walls[writer].append(time.perf_counter() - t0)
    load = f"load average {os.getloadavg()[0]:.1f}"
    print(
        f"writer process start: median {1e3 * np.median(starts):.0f} ms "
        f"(python -c pass {1e3 * np.median(bare):.0f} ms); lockstep nbut-sine-7hz run "
        f"(10 s of cycles): thread {np.median(walls['thread']):.2f} s, process "
        f"{np.median(walls['process']):.2f} s; {load}"
    )
    return [
        Row(
            BENCH,
            "writer process start (to its file open)",
            "s",
            starts,
            baseline=bare,
            baseline_name="python -c pass",
            note=load,
            quick=quick,
        ),
        Row(
            BENCH,
            "lockstep run wall time, writer process (nbut-sine-7hz)",
            "s",
            walls["process"],
            baseline=walls["thread"],
            baseline_name="writer thread",
            note=load,
            quick=quick,
        ),
    ]


def gil_stalls(folder: Path, data: np.ndarray, seconds: float, quick: bool) -> list[Row]:
    """4. What a writer costs the thread that hands it rows: a busy Python thread (the
    loop's stand-in) hands a row every 1 ms and reads the clock in between; a gap between
    two reads longer than 0.5 ms is a stall (the GIL held elsewhere, or the OS). The
    writer thread, then the writer process, on the same rows."""
    from stsi_hil.runlog import RunLogProcess, RunLogWriter

    rows = [tuple(r) for r in data[: int(seconds * RATE)]]
    out = {}
    kinds = [(n, c, None) for n, c in (("thread", RunLogWriter), ("process", RunLogProcess))]
    kinds += [(f"{n}, handing thread at SCHED_FIFO 80", c, 80) for n, c, _ in kinds]
    for name, cls, prio in kinds:
        log = cls(folder / f"gil-{len(out)}.h5", attrs={"loop_rate_hz": RATE})
        if prio is not None:  # the writer thread (made before) stays at SCHED_OTHER
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (AttributeError, OSError) as err:
                print(f"SCHED_FIFO refused ({err}): {name} skipped")
                log.close()
                continue
        gaps = []
        t0 = last = time.perf_counter()
        i = 0
        while i < len(rows):
            now = time.perf_counter()
            if now - last > 5e-4:
                gaps.append(now - last)
            last = now
            if now - t0 >= i / RATE:
                log.append(rows[i])
                i += 1
        if prio is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        log.close()
        out[name] = gaps
    load = f"load average {os.getloadavg()[0]:.1f}"
    for name, gaps in out.items():
        worst = 1e3 * max(gaps, default=0.0)
        print(
            f"writer {name}: {len(gaps)} stalls > 0.5 ms of the handing thread in "
            f"{seconds:g} s, worst {worst:.1f} ms ({load})"
        )
    fifo = "process, handing thread at SCHED_FIFO 80"
    extra = []
    if fifo in out:  # the OS out of the way: what is left is the GIL (or the hypervisor)
        t_fifo = "thread, handing thread at SCHED_FIFO 80"
        extra = [
            Row(
                BENCH,
                f"stalls > 0.5 ms of the handing thread at SCHED_FIFO, {seconds:g} s, "
                "writer process",
                "stalls",
                [float(len(out[fifo]))],
                baseline=[float(len(out[t_fifo]))],
                baseline_name="writer thread",
                note=load,
                quick=quick,
            ),
            Row(
                BENCH,
                "worst stall of the handing thread at SCHED_FIFO, writer process",
                "ms",
                [1e3 * max(out[fifo], default=0.0)],
                baseline=[1e3 * max(out[t_fifo], default=0.0)],
                baseline_name="writer thread",
                note=load,
                quick=quick,
            ),
        ]
    return extra + [
        Row(
            BENCH,
            f"stalls > 0.5 ms of the thread handing rows, {seconds:g} s, writer process",
            "stalls",
            [float(len(out["process"]))],
            baseline=[float(len(out["thread"]))],
            baseline_name="writer thread",
            note=load,
            quick=quick,
        ),
        Row(
            BENCH,
            "worst stall of the thread handing rows, writer process",
            "ms",
            [1e3 * max(out["process"], default=0.0)],
            baseline=[1e3 * max(out["thread"], default=0.0)],
            baseline_name="writer thread",
            note=load,
            quick=quick,
        ),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--kills", type=int, help="SIGKILL trials (default 12; --quick 2)")
    ap.add_argument("--seed", type=int, default=16, help="seed of the kill moments")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument(
        "--log",
        type=Path,
        help="measure this run log instead (e.g. make demo's out/nbut-random-frf.h5): its "
        "size against the compact copies of its /cycles/data; no kills",
    )
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], float(args.child[2]), args.child[3])
        return 0
    if args.log is not None:
        return measure_log(args.log, quick=args.quick)

    seconds = 4.0 if args.quick else 60.0
    kills = args.kills or (2 if args.quick else 12)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-runlog-") as tmp:
        folder = Path(tmp)
        data = realistic_rows(max(seconds, 4.0))
        data_path = folder / "rows.npy"
        np.save(data_path, data)

        for writer in ("thread", "process"):
            rows += size_and_kills(data, data_path, folder, seconds, kills, writer, args)
        rows += start_costs(folder, 3 if args.quick else 10, args.quick)
        rows += gil_stalls(folder, data, 3.0 if args.quick else 10.0, args.quick)
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
