"""Benchmark: the analytical model — start-up of a small command, the batched closed-loop
FRF (time, memory, streaming) and the digital loop's FRF.

Parts (``--part``, repeatable; default all):

* ``startup``: ``stsi model frf --table nbut --specimen nbut-sdof --json``, whole process,
  wall time (target well under 1 s); baseline ``python -c pass`` in the same run; the
  subcommand's largest imports (``-X importtime``) are printed beside it.
* ``batch``: closed-loop FRF for 10,000 parameter sets x 1,000 lines on one core
  (target ≤ 0.3 s and ≥ 20x python-control). Baselines in the same run: python-control
  one set at a time (a transfer function per set, evaluated at the same lines; timed on a
  subset and scaled per set), python-control building each set's loop from its
  parameters (``model.frf(..., method="ss")``, CPU time on a smaller subset, scaled) and
  the plain numpy evaluation of the batch (powers of s and a matrix product, the
  project's previous path). Wall and CPU time; agreement with each is printed.
* ``memory``: peak traced memory (tracemalloc) of the batch over the size of its result
  (target ≤ 1.2); baseline the numpy evaluation.
* ``stream``: 1,000,000 sets x 1,000 lines streamed through ``frf_batch_chunks`` with a
  64 MiB buffer, the consumer keeping each set's peak |H|: time and peak traced memory
  (target ≤ 1.2 x the buffer), against the 16 GB the whole result would take.
* ``digital``: the digital loop's FRF at 4,000 lines (what compensation inverts):
  zero-order hold by ``expm`` and one batched solve, against python-control's ``c2d``
  construction (``method="ss"``).

``--quick``: seconds, smaller sizes (the figures then say so).

Run: python benchmarks/bench_model.py [--quick] [--part NAME] [--repeat N]
"""

from __future__ import annotations

import os

# one core: pin BLAS threads before numpy loads
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _report import Row, add_quick, emit  # noqa: E402

BENCH = "bench_model"
PARTS = ("startup", "batch", "memory", "stream", "digital")
COMMAND = ("model", "frf", "--table", "nbut", "--specimen", "nbut-sdof", "--json")
#: packages a small command should not need to load
HEAVY = ("control", "scipy", "numba", "drivers", "matplotlib", "h5py")


def _batch(n: int, seed: int = 0) -> dict:
    from stsi_physics.profiles import load_system

    base = load_system("nbut", "nbut-sdof")
    rng = np.random.default_rng(seed)
    u = lambda: rng.uniform(0.5, 2.0, n)  # noqa: E731
    return dict(
        Mt=base.Mt * u(),
        Ct=base.Ct * u(),
        A=np.full(n, base.A),
        Ka=base.Ka * u(),
        Cl=base.Cl * u(),
        K0=base.K0 * u(),
        Td=base.Td * u(),
        Mst=base.Ms[0, 0] * u(),
        Kst=base.Ks[0, 0] * u(),
        Cst=base.Cs[0, 0] * u(),
    )


def _system(batch: dict, i: int):
    """Set ``i`` of the batch as SystemParameters (the fields :func:`_batch` varies)."""
    from stsi_physics.profiles import load_system

    base = load_system("nbut", "nbut-sdof")
    one = {k: float(v[i]) for k, v in batch.items()}
    spec = {k: np.array([[one.pop(k + "t")]]) for k in ("Ms", "Ks", "Cs")}
    # the batch varies the forward gain K0 = valve_gain·CF·Gp·Kv: here through Gp
    gp = one.pop("K0") / (base.valve_gain * base.CF * base.Kv)
    return base.with_(**one, **spec, Gp=gp)


def _numpy_path(params: dict, f: np.ndarray) -> np.ndarray:
    """The batch evaluated with numpy only: powers of s, two real matrix products per
    polynomial and complex arithmetic on (P, F) temporaries (the previous fast path)."""
    from stsi_hil import model

    lp = model.loop_polynomials(params)
    num, den = lp.ol_num, lp.ol_den
    n = max(num.shape[1], den.shape[1])
    S = (2j * np.pi * f)[None, :] ** np.arange(n)[:, None]
    ev = lambda c: c @ S[: c.shape[1]].real + 1j * (c @ S[: c.shape[1]].imag)  # noqa: E731
    N, D = ev(num), ev(den)
    return N / (D + N)


def _stsi_command() -> list[str]:
    exe = Path(sys.executable).with_name("stsi")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "stsi_hil.cli"]


def _wall(cmd: list[str]) -> tuple[float, float]:
    """Wall and CPU time (s) of a child process (CPU: what it costs on a shared machine,
    wall: what a user waits)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def part_startup(repeat: int, quick: bool) -> list[Row]:
    cmd = _stsi_command() + list(COMMAND)
    _wall(cmd)  # bytecode and the OS file cache, as a user's second call
    meas, base, meas_cpu, base_cpu = [], [], [], []
    for _ in range(repeat):  # interleaved: both see the same load
        w, c = _wall([sys.executable, "-c", "pass"])
        base.append(w)
        base_cpu.append(c)
        w, c = _wall(cmd)
        meas.append(w)
        meas_cpu.append(c)
    imp = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "stsi_hil.cli", *COMMAND],
        capture_output=True,
        text=True,
        check=True,
    ).stderr
    top = []
    for line in imp.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and parts[1].strip().isdigit() and not parts[2].startswith("  "):
            top.append((int(parts[1]), parts[2].strip()))
    top.sort(reverse=True)
    print("largest top-level imports of the command (cumulative, -X importtime):")
    for us, name in top[:6]:
        print(f"  {us / 1e3:7.1f} ms  {name}")
    probe = (
        "import sys\nfrom stsi_hil import cli\ncli.main(sys.argv[1:])\n"
        f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", probe, *COMMAND], capture_output=True, text=True, check=True
    ).stderr.strip()
    print(f"heavy packages the command loads: {loaded or 'none'}")
    return [
        Row(
            BENCH,
            "stsi model frf --json, whole process",
            "s",
            meas,
            target=0.5,
            baseline=base,
            baseline_name="python -c pass",
            note=f"{repeat} interleaved runs; loads: {loaded or 'numpy only'}",
            quick=quick,
        ),
        Row(
            BENCH,
            "stsi model frf --json, whole process, CPU time",
            "s CPU",
            meas_cpu,
            baseline=base_cpu,
            baseline_name="python -c pass",
            note="user + system time of the process",
            quick=quick,
        ),
    ]


def part_batch(n: int, nf: int, nb: int, repeat: int, quick: bool) -> list[Row]:
    import control

    from stsi_hil import model

    batch = _batch(n)
    f = np.geomspace(0.1, 50.0, nf)
    t0 = time.perf_counter()
    model.frf_batch({k: v[:10] for k, v in batch.items()}, f)  # compile or load the cache
    warm = time.perf_counter() - t0
    fast, npy, ctl, fast_cpu, ctl_cpu, built = [], [], [], [], [], []
    H = Hn = None
    nss = max(5, nb // 10)
    sets = [_system(batch, i) for i in range(nss)]
    Hs = np.empty((nss, nf), dtype=complex)
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        H = model.frf_batch(batch, f)
        fast.append(time.perf_counter() - t0)
        fast_cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        Hn = _numpy_path(batch, f)
        npy.append(time.perf_counter() - t0)
        # python-control, one transfer function per set, on a subset scaled per set
        lp = model.loop_polynomials({k: v[:nb] for k, v in batch.items()})
        num, den = lp.ol_num, lp.cl_den
        s = 2j * np.pi * f
        Hb = np.empty((nb, nf), dtype=complex)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(nb):
            Hb[i] = control.tf(num[i][::-1], den[i][::-1])(s)
        ctl.append((time.perf_counter() - t0) / nb * n)
        ctl_cpu.append((time.process_time() - c0) / nb * n)
        # python-control building each set's loop from its parameters (method="ss")
        c0 = time.process_time()
        for i, q in enumerate(sets):
            Hs[i] = model.frf(q, f, method="ss").response
        built.append((time.process_time() - c0) / nss * n)
    agree_ctl = float(np.max(np.abs(H[:nb] / Hb - 1)))
    agree_np = float(np.max(np.abs(H / Hn - 1)))
    agree_ss = float(np.max(np.abs(H[:nss] / Hs - 1)))
    print(
        f"batched FRF {n} x {nf}: first call (compile or cache load) {warm:.2f} s; max "
        f"relative difference {agree_ctl:.1e} from python-control, {agree_np:.1e} from numpy"
    )
    size = f"{n // 1000}k sets x {nf} lines"
    return [
        Row(
            BENCH,
            f"closed-loop FRF, {size}",
            "s",
            fast,
            target=0.3,
            baseline=ctl,
            baseline_name=f"python-control one at a time (timed on {nb}, scaled)",
            note=f"ratio target ≥ 20x; agreement {agree_ctl:.0e}",
            quick=quick,
        ),
        Row(
            BENCH,
            f"closed-loop FRF, {size}",
            "s",
            fast,
            target=0.3,
            baseline=npy,
            baseline_name="numpy powers + matrix product (previous path)",
            note=f"agreement {agree_np:.0e}",
            quick=quick,
        ),
        Row(
            BENCH,
            f"closed-loop FRF, {size}, CPU time",
            "s CPU",
            fast_cpu,
            target=0.3,
            baseline=ctl_cpu,
            baseline_name="python-control one at a time, CPU time",
            note="process CPU time (one thread): what the machine's load changes least",
            quick=quick,
        ),
        Row(
            BENCH,
            f"closed-loop FRF, {size}, CPU time",
            "s CPU",
            fast_cpu,
            target=0.3,
            baseline=built,
            baseline_name=f"python-control building each loop, method='ss' (timed on {nss})",
            note=f"agreement {agree_ss:.0e}",
            quick=quick,
        ),
    ]


def _peak_traced(fn) -> tuple[int, object]:
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, out


def part_memory(n: int, nf: int, quick: bool) -> list[Row]:
    from stsi_hil import model

    batch = _batch(n)
    f = np.geomspace(0.1, 50.0, nf)
    model.frf_batch({k: v[:10] for k, v in batch.items()}, f)
    peak, H = _peak_traced(lambda: model.frf_batch(batch, f))
    size = H.nbytes
    del H
    peak_np, Hn = _peak_traced(lambda: _numpy_path(batch, f))
    del Hn
    return [
        Row(
            BENCH,
            f"batched FRF peak memory / result ({n // 1000}k x {nf})",
            "x",
            [peak / size],
            target=1.2,
            baseline=[peak_np / size],
            baseline_name="numpy powers + matrix product",
            note=f"result {size / 2**20:.0f} MiB; tracemalloc peak",
            quick=quick,
        ),
    ]


def part_stream(n: int, nf: int, quick: bool) -> list[Row]:
    from stsi_hil import model

    batch = _batch(n, seed=3)
    f = np.geomspace(0.1, 50.0, nf)
    budget = 64 << 20
    model.frf_batch({k: v[:10] for k, v in batch.items()}, f)
    peaks = np.empty(n)

    def consume():
        for i, H in model.frf_batch_chunks(batch, f, max_bytes=budget):
            for j in range(0, len(H), 1024):  # the consumer's own temporaries stay small
                block = H[j : j + 1024]
                peaks[i + j : i + j + len(block)] = np.abs(block).max(axis=1)

    t0 = time.perf_counter()
    peak, _ = _peak_traced(consume)
    dt = time.perf_counter() - t0
    whole = n * nf * 16
    print(
        f"streamed {n} sets x {nf} lines in {dt:.1f} s ({n / dt:,.0f} sets/s, traced); peak "
        f"{peak / 2**20:.1f} MiB for a {budget >> 20} MiB buffer; the whole result would be "
        f"{whole / 2**30:.1f} GiB; median peak |H| {statistics.median(peaks):.3f}"
    )
    label = f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n // 1000}k"
    return [
        Row(
            BENCH,
            f"{label} sets x {nf} lines streamed: peak memory",
            "MiB",
            [peak / 2**20],
            target=1.2 * (budget >> 20),
            note=f"{budget >> 20} MiB buffer; whole result {whole / 2**30:.1f} GiB; {dt:.1f} s",
            quick=quick,
        ),
    ]


def part_digital(nf: int, repeat: int, quick: bool) -> list[Row]:
    from stsi_hil import model
    from stsi_physics.profiles import load_system

    p = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0)
    f = np.linspace(1e-3, 500.0, nf)
    model.frf(p, f[:10], method="ss")  # python-control imported before timing
    mine, ctl = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        a = model.frf(p, f).response
        mine.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        b = model.frf(p, f, method="ss").response
        ctl.append(time.perf_counter() - t0)
    agree = float(np.max(np.abs(a / b - 1)))
    return [
        Row(
            BENCH,
            f"digital-loop FRF, {nf} lines",
            "s",
            mine,
            baseline=ctl,
            baseline_name="python-control c2d (method='ss')",
            note=f"agreement {agree:.0e}",
            quick=quick,
        ),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--part", action="append", choices=PARTS, help="run only these parts")
    ap.add_argument("--sets", type=int, help="parameter sets of the batch (default 10000)")
    ap.add_argument("--freqs", type=int, default=1000, help="lines per set")
    ap.add_argument("--baseline-sets", type=int, help="python-control subset (default 200)")
    ap.add_argument("--stream-sets", type=int, help="sets streamed (default 1000000)")
    ap.add_argument("--repeat", type=int, help="repeats of each timing (default 5)")
    args = ap.parse_args()
    q = args.quick
    n = args.sets or (1000 if q else 10_000)
    nb = args.baseline_sets or (20 if q else 200)
    ns = args.stream_sets or (20_000 if q else 1_000_000)
    repeat = args.repeat or (3 if q else 5)
    nf = args.freqs if not q else min(args.freqs, 200)
    parts = args.part or PARTS
    rows: list[Row] = []
    if "startup" in parts:
        rows += part_startup(repeat if q else max(repeat, 7), q)
    if "batch" in parts:
        rows += part_batch(n, nf, nb, repeat, q)
    if "memory" in parts:
        rows += part_memory(n, nf, q)
    if "stream" in parts:
        rows += part_stream(ns, nf, q)
    if "digital" in parts:
        rows += part_digital(400 if q else 4000, repeat, q)
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
