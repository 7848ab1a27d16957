"""``stsi rt-check``: this host's wake-up latency on a deadline grid (cyclictest-like)."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

from stsi_hil.commands import add_command
from stsi_hil.commands._args import alias, duration, integer, positive_integer
from stsi_hil.rtcheck import RtHelperWarning, histogram, host_latency, without_samples


def _cpus(text: str) -> list[int]:
    """``1`` or ``0,2-3`` (the kernel's CPU list syntax)."""
    cpus: set[int] = set()
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            a, b = int(lo), int(hi) if hi else int(lo)
            if a < 0 or b < a:
                raise ValueError
            cpus.update(range(a, b + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a CPU list (e.g. 1 or 0,2-3)") from None
    return sorted(cpus)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return v


def register(sub) -> None:
    p = add_command(
        sub,
        "rt-check",
        "Sleep to each deadline of a grid on the monotonic clock, as cyclictest "
        "does, in compiled code without the GIL, and report how late the wake-ups came and "
        "what the OS granted. Measure the host before judging the controller's loop.",
    )
    p.add_argument(
        "--period-us",
        type=duration("us", above=0),
        default=1000.0,
        metavar="TIME",
        help="deadline period (µs; default 1000), e.g. 1ms or 500us",
    )
    p.add_argument(
        "--duration",
        type=duration(above=0),
        metavar="TIME",
        help="how long to measure (s; default 10, unless --loops alone is given), e.g. 2min",
    )
    p.add_argument(
        "--loops", type=_positive_int, help="stop after this many wake-ups (with --duration: first)"
    )
    p.add_argument(
        "--threshold-us",
        type=duration("us", above=0),
        default=100.0,
        metavar="TIME",
        help="lateness below which a wake-up is on time (µs; default 100), e.g. 50us",
    )
    prio = p.add_argument(
        "--rt-priority", type=integer(0, 99), help="ask SCHED_FIFO at this priority (1-99)"
    )
    alias(p, prio, "--priority")
    p.add_argument("--affinity", type=_cpus, metavar="CPUS", help="pin to CPUs, e.g. 1 or 0,2-3")
    p.add_argument("--mlockall", action="store_true", help="lock the process' memory")
    p.add_argument(
        "--cpu-dma-latency",
        type=integer(),
        metavar="US",
        help="hold idle CPUs within US microseconds (a whole number) of waking while "
        "measuring (0: poll; cyclictest's --latency); default: idle states left alone, as "
        "the controller does",
    )
    p.add_argument(
        "--keep-timer-slack",
        action="store_true",
        help="keep the inherited timer slack (default: 1 ns, as a real-time thread has)",
    )
    p.add_argument(
        "--histogram",
        type=positive_integer(1_000_000),
        metavar="MAX_US",
        help="also print the latency histogram, 1 µs bins up to MAX_US",
    )
    p.add_argument(
        "--stalls", type=int, default=5, metavar="N", help="list the N latest wake-ups (5)"
    )
    p.add_argument(
        "--baseline",
        action="store_true",
        help="also run a plain Python time.sleep loop at the same moments, for comparison",
    )
    p.add_argument(
        "--loop",
        choices=("c", "python"),
        default="c",
        help="measuring loop: compiled (default) or pure-Python time.sleep",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.set_defaults(func=cmd_rtcheck)


def cmd_rtcheck(args) -> int:

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RtHelperWarning)
        r = host_latency(
            args.period_us * 1e-6,
            args.duration if args.duration is not None else (None if args.loops else 10.0),
            loops=args.loops,
            threshold_s=args.threshold_us * 1e-6,
            priority=args.rt_priority,
            cpus=args.affinity,
            mlockall=args.mlockall,
            cpu_dma_latency_us=args.cpu_dma_latency,
            timer_slack_ns=None if args.keep_timer_slack else 1,
            stalls=max(args.stalls, 0),
            implementation=args.loop,
            baseline=args.baseline,
        )
    for w in caught:
        print(f"stsi rt-check: warning: {w.message}", file=sys.stderr)
    hist = histogram(r["samples"]["latency_ns"], args.histogram) if args.histogram else None
    if args.json:
        out = without_samples(r)
        if hist is not None:
            out["histogram"] = hist
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    _print_report(r)
    if hist is not None:
        print("# histogram: latency_us count (1 µs bins, lower edge)")
        for i, c in enumerate(hist["counts"]):
            print(f"{i:6d} {c:8d}")
        print(f"# overflow (≥ {args.histogram} µs): {hist['overflow']}")
    return 0


def _granted(g: dict) -> str:
    sched = f"{g['scheduler']}" + (f" priority {g['priority']}" if g["priority"] else "")
    if "scheduler_error" in g:
        sched += f" (SCHED_FIFO not granted: {g['scheduler_error']})"
    aff = f"CPUs {','.join(map(str, g['affinity']))}"
    if "affinity_error" in g:
        aff += f" (affinity not granted: {g['affinity_error']})"
    slack = g.get("timer_slack_ns")
    parts = [sched, aff, f"timer slack {slack} ns" if slack is not None else "timer slack ?"]
    if "mlockall" in g:
        parts.append(f"memory {g['mlockall']}")
    if "cpu_dma_latency" in g:
        parts.append(f"CPU DMA latency {g['cpu_dma_latency']}")
    return "; ".join(parts)


def _print_report(r: dict) -> None:
    h = r["host"]
    period_us = r["period_s"] * 1e6
    thr_us = r["threshold_s"] * 1e6
    kind = (
        "PREEMPT_RT" if h["preempt_rt"] else f"{h['preemption'] or 'no preemption'}, not PREEMPT_RT"
    )
    print(
        f"stsi rt-check: {r['elapsed_s']:.1f} s on a {period_us:g} µs grid, "
        f"{r['deadlines']:,} deadlines; {r['implementation']}"
    )
    print(
        f"host: kernel {h['kernel']} ({kind}); {h['cpu_count']} CPUs"
        f"{', virtualised' if h['hypervisor'] else ''}; isolated CPUs: {h['isolated_cpus'] or 'none'}; "
        f"nohz_full: {h['nohz_full'] or 'none'}"
    )
    print(f"granted: {_granted(r['granted'])}")
    ls, le = r["loadavg_start"], r["loadavg_end"]
    print(
        f"load average (1, 5, 15 min): {ls[0]:.2f} {ls[1]:.2f} {ls[2]:.2f} at start, "
        f"{le[0]:.2f} {le[1]:.2f} {le[2]:.2f} at end"
    )
    cols = [r] + ([r["baseline"]] if "baseline" in r else [])
    heads = ["compiled loop" if r["implementation"].startswith("C") else "Python loop"]
    if "baseline" in r:
        heads.append("time.sleep loop")
        print(
            f"baseline: {r['baseline']['implementation']}; granted {_granted(r['baseline']['granted'])}"
        )

    def pct(x):
        return "—" if x is None else f"{100 * x:.2f} %"

    def us(d, k):
        return "—" if d["latency_us"] is None else f"{d['latency_us'][k]:,.1f} µs"

    rows = [
        (f"wake-ups within {thr_us:g} µs", [pct(d["within_threshold"]) for d in cols]),
        (f"deadlines within {thr_us:g} µs", [pct(d["deadlines_within_threshold"]) for d in cols]),
        *(
            (f"latency {k}", [us(d, k) for d in cols])
            for k in ("min", "p50", "p99", "p99.9", "max")
        ),
        (f"overruns (> {period_us:g} µs)", [f"{d['overruns']:,}" for d in cols]),
        ("deadlines skipped", [f"{d['skipped_deadlines']:,}" for d in cols]),
        ("wake-ups", [f"{d['wakeups']:,}" for d in cols]),
    ]
    print(f"  {'':28s}" + "".join(f"{h:>18s}" for h in heads))
    for name, vals in rows:
        print(f"  {name:28s}" + "".join(f"{v:>18s}" for v in vals))
    if r["worst_stalls"]:
        worst = ", ".join(
            f"{s['latency_ms']:.3f} ms at {s['t_s']:.3f} s" for s in r["worst_stalls"]
        )
        print(f"worst stalls (latency at deadline time after the start): {worst}")
