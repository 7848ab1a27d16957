"""Benchmark: every stop keeps the table inside the test's own envelope (issue 13).

A seeded matrix of stop instants drawn at random across random (0.5–40 Hz band edges),
sine dwell (0.5–30 Hz), sweep and earthquake profiles, each run on the simulated NBUT
table with the 6.5 t / 7 Hz specimen over the real (virtual CAN) bus, lockstep:

1. each profile runs once to its end: its own peak excursion about its mean, max|x − x̄|,
   its peak acceleration and its largest cycle-to-cycle valve-command change;
2. each stop case moves the table to a random start position (``start_at``), runs the
   profile about it, aborts at the drawn instant (a listener asks on the loop thread, so
   the instant is exact), lets the program taper to the test's mean and the table settle,
   then returns to zero (``return_to``) and disarms.

A case passes when, from the abort to the start of the return:

* max |x − x̄| ≤ max(1.1 × the test's own peak excursion, 0.5 mm);
* peak |a| ≤ 1.1 × the test's own peak (or the table's limit, whichever is lower);
* no command step: max |Δu| ≤ 1.1 × the test's own largest Δu (+ 1e-4 for the
  quantization of the wire);
* and after the return to zero |x| ≤ 0.1 mm.

The figures are computed from the run logs with numpy alone. With ``--issue`` it also
replays the issue's two reports through the real CLI: Escape on the operator console
(a pty) during ``nbut-random-frf``, SIGTERM during ``nbut-sine-7hz``.

Run: python benchmarks/safe_stop_matrix.py [--quick] [--seed N] [--stops-per-profile K]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402

from drivers.registry import open_device  # noqa: E402
from stsi_hil.controller import Controller  # noqa: E402
from stsi_hil.run.listeners import Listener  # noqa: E402
from stsi_hil.runlog import read_run  # noqa: E402
from stsi_hil.testprofile import load_test_profile  # noqa: E402
from stsi_physics.profiles import load_system  # noqa: E402

# a lockstep watchdog of 5 s: a shared machine can stall the exchange for over the
# default 1 s, and the watchdog is not what this matrix measures
URL = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5"
KINDS = ("random", "sine", "sweep", "earthquake")
ABORTING, RETURNING, RUNNING = 4.0, 7.0, 2.0


@dataclass
class Case:
    kind: str
    profile: str
    toml: str
    duration: float
    stops: list[float] = field(default_factory=list)
    own: dict = field(default_factory=dict)


def _profiles(rng: np.random.Generator, per_kind: int, quick: bool) -> list[Case]:
    """Profiles drawn at random over each kind's declared range."""
    out = []
    for _ in range(per_kind):
        # random: band edges anywhere in 0.5–40 Hz, at least an octave wide
        f_lo = float(np.exp(rng.uniform(np.log(0.5), np.log(10.0))))
        f_hi = float(min(40.0, np.exp(rng.uniform(np.log(2 * f_lo), np.log(40.0)))))
        rms = float(rng.uniform(0.5, 2.0))
        dur = 6.0 if quick else 14.0
        out.append(
            Case(
                "random",
                f"random {f_lo:.2f}-{f_hi:.1f} Hz {rms:.2f} mm rms",
                f"""
[test]
kind = "random"
[signal]
f_low = {{ value = {f_lo}, unit = "Hz" }}
f_high = {{ value = {f_hi}, unit = "Hz" }}
rms = {{ value = {rms}, unit = "mm" }}
duration = {{ value = {dur}, unit = "s" }}
seed = {int(rng.integers(1, 10_000))}
ramp_in = {{ value = 1, unit = "s" }}
""",
                dur,
            )
        )
        # sine dwell: 0.5–30 Hz, amplitude within 10 mm, 0.15 m/s and 3 m/s²
        f = float(np.exp(rng.uniform(np.log(0.5), np.log(30.0))))
        w = 2 * np.pi * f
        amp = float(min(10e-3, 0.15 / w, 3.0 / w**2) * rng.uniform(0.3, 1.0))
        dur = max(4.0, 6.0 / f) if quick else max(8.0, 12.0 / f)
        out.append(
            Case(
                "sine",
                f"sine {f:.2f} Hz {amp * 1e3:.3f} mm",
                f"""
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {f}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {dur}, unit = "s" }}
ramp_in = {{ value = {min(2.0, max(0.5, 2.0 / f))}, unit = "s" }}
""",
                dur,
            )
        )
        # sweep: from 0.5–2 Hz to 8–30 Hz, log, constant displacement
        f0 = float(rng.uniform(0.5, 2.0))
        f1 = float(rng.uniform(8.0, 30.0))
        amp = float(min(2e-3, 3.0 / (2 * np.pi * f1) ** 2) * rng.uniform(0.5, 1.0))
        dur = 8.0 if quick else 20.0
        out.append(
            Case(
                "sweep",
                f"sweep {f0:.2f}-{f1:.1f} Hz {amp * 1e3:.3f} mm",
                f"""
[test]
kind = "sine_sweep"
[signal]
f_start = {{ value = {f0}, unit = "Hz" }}
f_stop = {{ value = {f1}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {dur}, unit = "s" }}
law = "log"
ramp_in = {{ value = 1, unit = "s" }}
""",
                dur,
            )
        )
        # earthquake: a synthetic Kanai–Tajimi record scaled to a 5–40 mm peak (a 0.1 g
        # record of this kind moves the table over 100 mm: the stroke would refuse it)
        peak = float(rng.uniform(5.0, 40.0))
        length = 8 if quick else 15
        seed = int(rng.integers(1, 1000))
        out.append(
            Case(
                "earthquake",
                f"earthquake seed {seed} {peak:.1f} mm peak",
                f"""
[test]
kind = "earthquake"
[signal]
record = "kanai-tajimi:{length}s:seed={seed}"
peak_displacement = {{ value = {peak}, unit = "mm" }}
""",
                float("nan"),
            )
        )
    return out


class StopAt(Listener):
    """Aborts the run when the program has played ``seconds`` (on the loop thread: the
    instant is exact)."""

    def __init__(self, engine, seconds: float):
        self.engine = engine
        self.seconds = seconds
        self.t_running = None
        self.done = False

    def on_cycle(self, row):
        if self.done:
            return
        if row[7] == RUNNING:
            if self.t_running is None:
                self.t_running = row[0]
            elif row[0] - self.t_running >= self.seconds:
                self.done = True
                self.engine.request_abort("safe-stop matrix")


def _run(tp, path: Path, *, stop_at=None, start_at=None, return_to=None) -> dict:
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=path, start_at=start_at, return_to=return_to)
        if stop_at is not None:
            c.extra_listeners.append(StopAt(c, stop_at))
        res = c.run()
    return res.as_dict()


def own_envelope(path: Path) -> dict:
    """The test's own figures from a complete run (numpy only)."""
    rec = read_run(path)
    ch = rec.channels
    st = ch["state"]
    run = np.flatnonzero(st == RUNNING)
    sl = slice(run[0], run[-1] + 1)
    x, a, u, r = (
        ch[k][sl] for k in ("table_displacement", "table_acceleration", "command", "reference")
    )
    origin = float(r[0])
    ref_mean = float(np.mean(r))
    return {
        "x_mean_about_origin": ref_mean - origin,
        "peak_excursion": float(np.max(np.abs(x - ref_mean))),
        "peak_acceleration": float(np.max(np.abs(a))),
        "max_du": float(np.max(np.abs(np.diff(u)))),
        "running_cycles": int(run.size),
    }


def stop_figures(path: Path, own: dict, a_limit: float) -> dict:
    """One stop case's figures against the test's own (numpy only)."""
    rec = read_run(path)
    ch = rec.channels
    st, x, a, u, r = (
        ch[k] for k in ("state", "table_displacement", "table_acceleration", "command", "reference")
    )
    run = np.flatnonzero(st == RUNNING)
    origin = float(r[run[0]])
    x_mean = origin + own["x_mean_about_origin"]
    k_stop = int(np.argmax(st == ABORTING))
    ret = np.flatnonzero((st == RETURNING) & (np.arange(st.size) > k_stop))
    k_end = int(ret[0]) if ret.size else st.size
    seg = slice(k_stop, k_end)
    exc = float(np.max(np.abs(x[seg] - x_mean)))
    acc = float(np.max(np.abs(a[seg])))
    du = float(np.max(np.abs(np.diff(u[k_stop - 1 : k_end]))))
    exc_bound = max(1.1 * own["peak_excursion"], 0.5e-3)
    acc_bound = min(1.1 * own["peak_acceleration"], a_limit)
    du_bound = 1.1 * own["max_du"] + 1e-4
    final = float(x[-1])
    return {
        "excursion_mm": exc * 1e3,
        "excursion_ratio": exc / exc_bound,
        "acceleration": acc,
        "acceleration_ratio": acc / acc_bound,
        "du_ratio": du / du_bound,
        "final_mm": final * 1e3,
        "ok_excursion": exc <= exc_bound,
        "ok_acceleration": acc <= acc_bound,
        "ok_step": du <= du_bound,
        "ok_zero": abs(final) <= 0.1e-3,
        "final_state": rec.attrs.get("final_state"),
    }


# ---------------------------------------------------------------- the issue's two reports
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]")


def _issue_figures(path: Path) -> dict:
    rec = read_run(path)
    ch = rec.channels
    st, x, a = ch["state"], ch["table_displacement"], ch["table_acceleration"]
    run = np.flatnonzero(st == RUNNING)
    i0, i1 = run[0], run[-1] + 1
    xm = float(ch["reference"][i0])
    return {
        "test_peak_mm": float(np.max(np.abs(x[i0:i1] - xm)) * 1e3),
        "test_peak_acceleration": float(np.max(np.abs(a[i0:i1]))),
        "stop_peak_mm": float(np.max(np.abs(x[i1:] - xm)) * 1e3),
        "stop_peak_acceleration": float(np.max(np.abs(a[i1:]))),
        "final_mm": float(x[-1] * 1e3),
        "final_state": rec.attrs.get("final_state"),
    }


def issue_escape_random(out: Path, after: float = 5.0) -> dict:
    """Escape on the console (a real pty) during nbut-random-frf."""
    import pty

    m, s = pty.openpty()
    env = dict(os.environ, COLUMNS="120", LINES="60", TERM="xterm-256color")
    cmd = [sys.executable, "-m", "stsi_hil.cli", "run", "nbut-random-frf", "--device", URL]
    p = subprocess.Popen(
        [*cmd, "--realtime", "--out", str(out)],
        stdin=s,
        stdout=s,
        stderr=s,
        env=env,
        start_new_session=True,
        close_fds=True,
    )
    text = ""

    def pump(pattern=None, seconds=180.0):
        nonlocal text
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            r, _, _ = select.select([m], [], [], 0.05)
            if r:
                try:
                    text += ANSI.sub("", os.read(m, 65536).decode(errors="ignore"))
                except OSError:
                    return False
            if pattern and re.search(pattern, text):
                return True
            if p.poll() is not None and not r:
                return False
        return pattern is None

    try:
        pump(r"\[a\] arm")
        os.write(m, b"a")
        pump(r"armed: \[s\] start")
        os.write(m, b"s")
        pump("RUNNING")
        pump(None, after)
        os.write(m, b"\x1b")
        pump(r"run ended", 120)
        os.write(m, b"q")
        pump(None, 5.0)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        os.close(m)
        os.close(s)
    return _issue_figures(out)


def issue_sigterm_sine(out: Path, after: float = 4.0) -> dict:
    """SIGTERM to an unattended ``stsi run nbut-sine-7hz``."""
    cmd = [sys.executable, "-m", "stsi_hil.cli", "run", "nbut-sine-7hz", "--device", URL]
    p = subprocess.Popen(
        [*cmd, "--yes", "--no-console", "--realtime", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < 180:
        try:
            if any(e["message"] == "RUNNING" for e in read_run(out).events):
                break
        except Exception:  # noqa: BLE001 - the file is being created
            pass
        time.sleep(0.2)
    time.sleep(after)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=120)
    return _issue_figures(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--profiles-per-kind", type=int, default=None)
    ap.add_argument("--stops-per-profile", type=int, default=None)
    ap.add_argument("--issue", action="store_true", help="also replay the issue's two reports")
    ap.add_argument("--json", type=Path, help="write every case's figures here")
    args = ap.parse_args()
    per_kind = args.profiles_per_kind or (1 if args.quick else 4)
    stops = args.stops_per_profile or (1 if args.quick else 4)
    rng = np.random.default_rng(args.seed)
    cases = _profiles(rng, per_kind, args.quick)
    a_limit = load_system("nbut").limits.get("max_acceleration", math.inf)
    results = []
    skipped: list[str] = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for ci, case in enumerate(cases):
            prof = folder / f"p{ci}.toml"
            prof.write_text(case.toml)
            tp = load_test_profile(prof)
            full = folder / f"p{ci}-full.h5"
            res = _run(tp, full)
            if res["state"] != "COMPLETE":
                print(
                    f"{case.profile}: the full run did not complete ({res['state']}: "
                    f"{'; '.join(res['trips'] + res['errors'])}); its stops are not drawn",
                    flush=True,
                )
                skipped.append(case.profile)
                continue
            case.own = own_envelope(full)
            length = case.own["running_cycles"] / tp.loop_rate()
            for j in range(stops):
                t_stop = float(rng.uniform(0.02, 0.98) * length)
                start = float(rng.uniform(-0.02, 0.02))
                path = folder / f"p{ci}-s{j}.h5"
                res = _run(tp, path, stop_at=t_stop, start_at=start, return_to="zero")
                fig = stop_figures(path, case.own, a_limit)
                ok = all(fig[k] for k in ("ok_excursion", "ok_acceleration", "ok_step", "ok_zero"))
                results.append(
                    {
                        "kind": case.kind,
                        "profile": case.profile,
                        "stop_s": t_stop,
                        "start_mm": start * 1e3,
                        "own_peak_mm": case.own["peak_excursion"] * 1e3,
                        "own_peak_acceleration": case.own["peak_acceleration"],
                        "ok": ok,
                        "state": res["state"],
                        **fig,
                    }
                )
                r = results[-1]
                print(
                    f"{'PASS' if ok else 'FAIL'} {case.profile:40s} stop at {t_stop:6.2f} s from "
                    f"{start * 1e3:+6.2f} mm: excursion {r['excursion_mm']:.3f} mm "
                    f"(own {r['own_peak_mm']:.3f}, ratio {r['excursion_ratio']:.2f}), "
                    f"acc {r['acceleration']:.3f} m/s² (ratio {r['acceleration_ratio']:.2f}), "
                    f"Δu ratio {r['du_ratio']:.2f}, final {r['final_mm']:+.3f} mm",
                    flush=True,
                )
        issue = {}
        if args.issue and not args.quick:
            issue["escape_random"] = issue_escape_random(folder / "escape.h5")
            issue["sigterm_sine"] = issue_sigterm_sine(folder / "sigterm.h5")
    wall = time.monotonic() - t_start
    n_ok = sum(r["ok"] for r in results)
    print(
        f"\n{n_ok} of {len(results)} stops pass ({100 * n_ok / len(results):.1f} %), {wall:.0f} s"
        + (f"; {len(skipped)} profiles skipped (full run incomplete)" if skipped else "")
    )
    print(
        f"{'kind':12s}{'stops':>6s}{'pass':>6s}{'worst exc.':>12s}{'worst acc.':>12s}{'worst Δu':>10s}{'worst |x| after zero':>22s}"
    )
    rows = []
    for kind in KINDS:
        rs = [r for r in results if r["kind"] == kind]
        if not rs:
            continue
        we = max(r["excursion_ratio"] for r in rs)
        wa = max(r["acceleration_ratio"] for r in rs)
        wd = max(r["du_ratio"] for r in rs)
        wz = max(abs(r["final_mm"]) for r in rs)
        print(
            f"{kind:12s}{len(rs):6d}{sum(r['ok'] for r in rs):6d}{we:12.2f}{wa:12.2f}{wd:10.2f}{wz:19.4f} mm"
        )
        rows.append(
            Row(
                "safe_stop_matrix",
                f"{kind}: worst stop excursion / bound",
                "ratio",
                [we],
                target=1.0,
                quick=args.quick,
                note="bound max(1.1 × own peak, 0.5 mm)",
            )
        )
        rows.append(
            Row(
                "safe_stop_matrix",
                f"{kind}: worst stop acceleration / bound",
                "ratio",
                [wa],
                target=1.0,
                quick=args.quick,
                note="bound 1.1 × own peak",
            )
        )
    for r in results:
        if not r["ok"]:
            bad = [
                k[3:] for k in ("ok_excursion", "ok_acceleration", "ok_step", "ok_zero") if not r[k]
            ]
            print(f"  failing: {r['profile']} stop at {r['stop_s']:.2f} s ({', '.join(bad)})")
    rows.insert(
        0,
        Row(
            "safe_stop_matrix",
            f"stops inside the test's envelope ({len(results)} seeded)",
            "%",
            [100.0 * n_ok / len(results)],
            target=100.0,
            higher_is_better=True,
            quick=args.quick,
        ),
    )
    for name, fig in issue.items():
        print(f"issue report {name}: {json.dumps(fig)}")
    emit(rows)
    if args.json:
        args.json.write_text(json.dumps({"cases": results, "issue": issue}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
