"""Benchmark: the time-domain plant with every nonlinear effect on, one core.

Parts (``--part``, repeatable; default all):

* ``offline``: 60 s of earthquake in the closed P loop at a 1 kHz control rate with
  10 kHz internal steps, as multiples of real time (target ≥ 50x). Baseline in the same
  run: scipy ``solve_ivp`` (RK45) on the same equations — the same compiled right-hand
  side, the same zero-order-hold command, sensor filter, noise and quantization —
  restarted every control period because the command is piecewise constant, timed on the
  first ``--ivp-seconds`` and scaled to 60 s; the two solutions are compared there.
* ``step``: ``Plant.step(u)`` per control period, its 10 internal steps included, thread
  CPU time: the lockstep loop's plant (NBUT + nbut-sdof, no effects; target ≤ 4.5 µs) and
  the all-effects plant below (target ≤ 50 µs), each beside the compiled step called alone
  (what the Python around it costs); baseline the same periods through the batch
  ``Plant.run``.
* ``setup``: a fresh process that builds this plant (sensor filter included) and steps it
  once, compiled kernels cached: whole-process wall time; baseline ``python -c pass``,
  and beside it what importing ``scipy.signal`` alone costs (the set-up imported it for
  the sensor filter before the filter was written in closed form).
* ``compile``: the same process with an empty numba cache (``NUMBA_CACHE_DIR``): the
  one-time compile, wall and CPU time (not in ``--quick``).

Plant: NBUT table with the two-storey specimen on a compliant connection, a reaction mass,
table-to-ground stiffness, second-order servovalve, 1 ms transport delay, spool saturation,
square-root flow law, a flow limit, Coulomb + viscous friction, position-dependent oil
stiffness, sensor noise, quantization and a 300 Hz sensor filter.

Run: python benchmarks/bench_plant.py [--quick] [--part NAME] [--ivp-seconds S] [--repeat N]
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _report import Row, add_quick, emit  # noqa: E402

BENCH = "bench_plant"
PARTS = ("offline", "step", "setup", "compile")
#: a fresh process that builds the benchmark's plant and steps it once
SETUP_SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from bench_plant import build
from sim_backend.plant import Plant
p, eff = build()
Plant(p, effects=eff, seed=1).step(0.01)
"""


def build():
    from sim_backend.plant import PlantEffects
    from stsi_physics.profiles import load_system

    mf = 60e3
    wf = 2 * np.pi * 25.0
    p = load_system("nbut", "nbut-2dof").with_(
        loop_rate=1000.0,
        Mf=mf,
        Kf=mf * wf**2,
        Cf=2 * 0.1 * mf * wf,
        valve_fn=80.0,
        valve_zeta=0.7,
        delay=1e-3,
        Kt=1e5,
    )
    eff = PlantEffects.typical(
        p,
        connection_stiffness=2e8,
        connection_damping=2e5,
        connection_mass=1000.0,
        flow_limit=0.9 * p.rated_flow,
        viscous_friction=1e3,
    )
    return p, eff


def ivp_closed_loop(p, eff, ref, seed, *, rtol=1e-7):
    """The closed loop of ``simulate_closed_loop`` with solve_ivp as the integrator."""
    from scipy.integrate import solve_ivp

    from sim_backend import _kernels as K
    from sim_backend.plant import Plant

    pl = Plant(p, effects=eff, seed=seed)
    assert pl.delay_steps == pl.n_substeps, "baseline assumes a one-period transport delay"
    n = ref.size
    T, h, nsub = pl.control_period, pl.internal_step, pl.n_substeps
    noise = np.random.default_rng(seed).standard_normal((n, 4)) * pl._noise_std
    q = pl._qstep
    fb, fa = pl._fb, pl._fa
    fz = np.zeros((4, 2))
    args = (pl._fp, pl._ip, pl._MK, pl._MC, pl._mb)
    nm = len(pl.mechanical_dofs)
    atol = np.full(pl.n_states, 1e-10)
    atol[2 * nm] = 1e-1  # pressure state, Pa
    kc_u = p.CF * p.Gp / p.volts_per_full_opening
    x = np.zeros(pl.n_states)

    def meas(val, k):
        v = val + noise[k, 0]
        return q[0] * np.round(v / q[0]) if q[0] > 0 else v

    def filt(c, v):
        y = fb[0] * v + fz[c, 0]
        fz[c, 0] = fb[1] * v - fa[1] * y + fz[c, 1]
        fz[c, 1] = fb[2] * v - fa[2] * y
        return y

    xm = meas(0.0, 0)
    ucmd = np.zeros(n)
    out_x = np.zeros(n)
    out_x[0] = xm
    t_eval = np.arange(1, nsub + 1) * h
    dx = np.empty(pl.n_states)
    for k in range(n - 1):
        ucmd[k] = kc_u * (ref[k] - xm)
        u_valve = ucmd[k - 2] if k >= 2 else 0.0  # computation delay + transport delay

        def f(t, y, u=u_valve):
            K.rhs(y, u, *args, dx)
            return dx.copy()

        sol = solve_ivp(f, (0.0, T), x, t_eval=t_eval, rtol=rtol, atol=atol)
        x = sol.y[:, -1].copy()
        for j in range(nsub):
            y = sol.y[:, j]
            fx = filt(0, y[0])
            filt(1, y[nm])
            filt(2, K.table_acceleration(y, *args))
            filt(3, y[2 * nm])
        xm = meas(fx, k + 1)
        out_x[k + 1] = xm
    return out_x, x


def _child(cmd: list[str], env: dict | None = None) -> tuple[float, float]:
    """Wall and CPU time (s) of a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def part_offline(p, eff, ref, seed, repeat, ivp_seconds, quick) -> list[Row]:
    from sim_backend.plant import Plant, simulate_closed_loop

    t0 = time.perf_counter()
    simulate_closed_loop(p, ref[:100], effects=eff, seed=seed)  # compile or load the cache
    warm = time.perf_counter() - t0
    sim_s = ref.size / 1000.0
    speed, speed_cpu, res = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate_closed_loop(p, ref, effects=eff, seed=seed)
        speed.append(sim_s / (time.perf_counter() - t0))
        speed_cpu.append(sim_s / (time.process_time() - c0))
    nb = int(round(ivp_seconds * 1000))
    t0, c0 = time.perf_counter(), time.process_time()
    xb, state_b = ivp_closed_loop(p, eff, ref[:nb], seed)
    slow_seg = time.perf_counter() - t0
    slow_cpu = time.process_time() - c0
    lsb = eff.displacement_resolution
    diff = np.max(np.abs(xb - res["table_displacement"][:nb]))
    seg = Plant(p, effects=eff, seed=seed)
    seg._run_closed(np.ascontiguousarray(ref[:nb]), p.CF * p.Gp / p.volts_per_full_opening, 1)
    nm = len(seg.mechanical_dofs)
    dstate = np.abs(seg.state - state_b)
    rel_x = dstate[:nm].max() / max(np.abs(res["table_displacement"][:nb]).max(), 1e-12)
    rel_p = dstate[2 * nm] / max(np.abs(res["load_pressure"][:nb]).max(), 1e-12)
    print(
        f"plant: {p.table_name} + {p.specimen_name}, {seg.n_states} states "
        f"({', '.join(seg.mechanical_dofs)}), internal step {seg.internal_step * 1e6:.0f} us; "
        f"first call (compile or cache load) {warm:.2f} s"
    )
    print(
        f"solve_ivp over the first {nb / 1000:g} s: max table-displacement difference "
        f"{diff * 1e6:.2f} um ({diff / lsb:.1f} LSB of the 16-bit sensor); final states differ "
        f"by {rel_x:.1e} (displacements) and {rel_p:.1e} (pressure) of their peaks"
    )
    return [
        Row(
            BENCH,
            f"offline closed loop, {sim_s:.0f} s earthquake, all effects",
            "x real time",
            speed,
            target=50.0,
            higher_is_better=True,
            baseline=[nb / 1000.0 / slow_seg],
            baseline_name=f"solve_ivp RK45, restarted per period (timed on {nb / 1000:g} s)",
            note="1 kHz loop, 10 kHz internal steps",
            quick=quick,
        ),
        Row(
            BENCH,
            f"the same per CPU second ({sim_s:.0f} s earthquake)",
            "x real time",
            speed_cpu,
            target=50.0,
            higher_is_better=True,
            baseline=[nb / 1000.0 / slow_cpu],
            baseline_name="solve_ivp, per CPU second",
            note="process CPU time: what the machine's load changes least",
            quick=quick,
        ),
    ]


def part_step(p, eff, seed, repeat, steps, quick) -> list[Row]:
    from sim_backend.plant import Plant
    from stsi_physics.profiles import load_system

    u = (0.2 * np.sin(2 * np.pi * 2.0 * np.arange(steps) * 1e-3)).tolist()
    rows = []
    for label, pl, target in (
        # the plant of the simulated device in the lockstep loop (benchmarks/bench_bus.py)
        ("NBUT + nbut-sdof, no effects", Plant(load_system("nbut", "nbut-sdof")), 4.5),
        ("all effects", Plant(p, effects=eff, seed=seed), 50.0),
    ):
        for x in u[:1000]:
            pl.step(x)
        step_us, kernel_us, run_us = [], [], []
        kernel, F, I = pl._step_kernel, pl._F, pl._I
        for _ in range(repeat):  # interleaved: all three see the same load
            pl.reset()
            t0 = time.thread_time()
            for x in u:
                pl.step(x)
            step_us.append((time.thread_time() - t0) / steps * 1e6)
            pl.reset()
            t0 = time.thread_time()
            for x in u:
                kernel(F, I, x)
            kernel_us.append((time.thread_time() - t0) / steps * 1e6)
            pl.reset()
            t0 = time.thread_time()
            pl.run(u)
            run_us.append((time.thread_time() - t0) / steps * 1e6)
        rows += [
            Row(
                BENCH,
                f"Plant.step(), one 1 ms period (10 internal steps), {label}",
                "µs CPU",
                step_us,
                target=target,
                baseline=run_us,
                baseline_name="the same periods through Plant.run",
                note=f"{steps} steps, thread CPU time",
                quick=quick,
            ),
            Row(
                BENCH,
                f"the compiled step alone (no noise draw, no Measurement), {label}",
                "µs CPU",
                kernel_us,
                baseline=run_us,
                baseline_name="the same periods through Plant.run",
                note="the call from Python included",
                quick=quick,
            ),
        ]
    return rows


def part_setup(repeat, quick) -> list[Row]:
    here = os.path.dirname(os.path.abspath(__file__))
    script = [sys.executable, "-c", SETUP_SCRIPT.format(here=here)]
    _child(script)  # the compiled kernels cached, bytecode written
    walls, base, scipy_signal, cpu, base_cpu, scipy_cpu = [], [], [], [], [], []
    for _ in range(repeat):  # interleaved: all see the same load
        for wl, cl, cmd in (
            (base, base_cpu, [sys.executable, "-c", "pass"]),
            (walls, cpu, script),
            (scipy_signal, scipy_cpu, [sys.executable, "-c", "import scipy.signal"]),
        ):
            w, c = _child(cmd)
            wl.append(w)
            cl.append(c)
    return [
        Row(
            BENCH,
            "fresh process: build the all-effects plant, one step, CPU time",
            "s CPU",
            cpu,
            baseline=base_cpu,
            baseline_name="python -c pass",
            note="numba cache warm",
            quick=quick,
        ),
        Row(
            BENCH,
            "import scipy.signal, CPU time",
            "s CPU",
            scipy_cpu,
            baseline=base_cpu,
            baseline_name="python -c pass",
            quick=quick,
        ),
        Row(
            BENCH,
            "fresh process: build the all-effects plant, one step",
            "s",
            walls,
            baseline=base,
            baseline_name="python -c pass",
            note="numba cache warm",
            quick=quick,
        ),
        Row(
            BENCH,
            "import scipy.signal (no longer in the plant's set-up)",
            "s",
            scipy_signal,
            baseline=base,
            baseline_name="python -c pass",
            quick=quick,
        ),
    ]


def part_compile(repeat, quick) -> list[Row]:
    here = os.path.dirname(os.path.abspath(__file__))
    script = [sys.executable, "-c", SETUP_SCRIPT.format(here=here)]
    _child(script)
    cold_wall, cold_cpu, warm_wall, warm_cpu = [], [], [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache}
            w, c = _child(script, env)
            cold_wall.append(w)
            cold_cpu.append(c)
        w, c = _child(script)
        warm_wall.append(w)
        warm_cpu.append(c)
    return [
        Row(
            BENCH,
            "fresh process, empty numba cache: compile + build + step",
            "s CPU",
            cold_cpu,
            baseline=warm_cpu,
            baseline_name="the same with the cache warm",
            note=f"wall {min(cold_wall):.1f}-{max(cold_wall):.1f} s",
            quick=quick,
        ),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--part", action="append", choices=PARTS, help="run only these parts")
    ap.add_argument("--ivp-seconds", type=float, help="solve_ivp baseline segment (default 3 s)")
    ap.add_argument("--repeat", type=int, help="repeats of each timing (default 3)")
    ap.add_argument("--steps", type=int, help="step() calls timed (default 20000)")
    args = ap.parse_args()
    q = args.quick
    repeat = args.repeat or 3
    parts = args.part or [x for x in PARTS if not (q and x == "compile")]

    from stsi_hil.excitation import load_excitation

    p, eff = build()
    seconds = 10 if q else 60
    ref = load_excitation(
        f"kanai-tajimi:seed=1:pga=0.3g:{seconds}s", fs=1000.0, peak_displacement=0.05
    ).displacement[: seconds * 1000]
    seed = 5
    rows: list[Row] = []
    if "offline" in parts:
        ivp = args.ivp_seconds or (0.3 if q else 3.0)
        rows += part_offline(p, eff, ref, seed, repeat, ivp, q)
    if "step" in parts:
        rows += part_step(p, eff, seed, repeat, args.steps or (2000 if q else 20_000), q)
    if "setup" in parts:
        rows += part_setup(repeat if q else max(repeat, 5), q)
    if "compile" in parts:
        rows += part_compile(1 if q else 2, q)
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
