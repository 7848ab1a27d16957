"""Every stop keeps the table inside the test's own envelope (issue 13): a seeded subset of
``benchmarks/safe_stop_matrix.py`` on the simulated device over the virtual CAN bus, and
the issue's SIGTERM report replayed through the real CLI.

The referee is this file's own arithmetic on the run logs (numpy only): the test's peak
excursion about its mean and its peak acceleration come from a complete run of the same
profile; a stop passes when max|x − x̄| ≤ max(1.1 × that, 0.5 mm), peak |a| ≤ 1.1 × the
test's, the valve command never steps (|Δu| ≤ 1.1 × the test's own largest), and after the
return to zero |x| ≤ 0.1 mm."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.registry import open_device
from stsi_hil.controller import Controller
from stsi_hil.run.listeners import Listener
from stsi_hil.runlog import read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

URL = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5"
RUNNING, ABORTING, RETURNING = 2, 4, 7

PROFILES = {
    "random": """
[test]
kind = "random"
[signal]
f_low = {{ value = {a}, unit = "Hz" }}
f_high = {{ value = {b}, unit = "Hz" }}
rms = {{ value = 1.2, unit = "mm" }}
duration = {{ value = 8, unit = "s" }}
seed = {seed}
ramp_in = {{ value = 1, unit = "s" }}
""",
    "sine": """
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {a}, unit = "Hz" }}
amplitude = {{ value = {amp}, unit = "mm" }}
duration = {{ value = {dur}, unit = "s" }}
ramp_in = {{ value = {ramp}, unit = "s" }}
""",
    "sweep": """
[test]
kind = "sine_sweep"
[signal]
f_start = {{ value = {a}, unit = "Hz" }}
f_stop = {{ value = {b}, unit = "Hz" }}
amplitude = {{ value = 0.8, unit = "mm" }}
duration = {{ value = 10, unit = "s" }}
ramp_in = {{ value = 1, unit = "s" }}
""",
    "earthquake": """
[test]
kind = "earthquake"
[signal]
record = "kanai-tajimi:8s:seed={seed}"
peak_displacement = {{ value = {amp}, unit = "mm" }}
""",
}


def _cases(seed=2024):
    rng = np.random.default_rng(seed)
    out = []
    a = float(np.exp(rng.uniform(np.log(0.5), np.log(5))))
    out.append(("random", dict(a=a, b=float(rng.uniform(max(2 * a, 10), 40)), seed=3)))
    for f in (7.0, float(np.exp(rng.uniform(np.log(0.5), np.log(30))))):  # the notch, and any
        w = 2 * np.pi * f
        amp = min(10e-3, 0.15 / w, 3.0 / w**2) * 1e3
        out.append(("sine", dict(a=f, amp=amp, dur=max(6.0, 8 / f), ramp=min(2, max(0.5, 2 / f)))))
    out.append(("sweep", dict(a=float(rng.uniform(0.5, 2)), b=float(rng.uniform(8, 30)))))
    out.append(("earthquake", dict(seed=int(rng.integers(1, 999)), amp=float(rng.uniform(5, 30)))))
    return [
        (k, PROFILES[k].format(**v), rng.uniform(0.05, 0.95), rng.uniform(-0.02, 0.02))
        for k, v in out
    ]


class AbortAt(Listener):
    def __init__(self, engine, seconds):
        self.engine, self.seconds, self.t0 = engine, seconds, None

    def on_cycle(self, row):
        if row[7] == RUNNING and self.t0 is None:
            self.t0 = row[0]
        if self.t0 is not None and self.seconds is not None and row[0] - self.t0 >= self.seconds:
            self.seconds = None
            self.engine.request_abort("seeded stop")


def _run(tp, path, **kw):
    stop = kw.pop("stop", None)
    with open_device(URL) as dev:
        c = Controller(dev, load_system("nbut", "nbut-sdof"), tp, run_path=path, **kw)
        c.extra_listeners.append(AbortAt(c, stop))
        return c.run()


@pytest.mark.parametrize("kind, body, where, start", _cases(), ids=lambda v: str(v)[:10])
def test_a_seeded_stop_stays_inside_the_tests_own_envelope(tmp_path, kind, body, where, start):
    (tmp_path / "p.toml").write_text(body)
    tp = load_test_profile(tmp_path / "p.toml")
    full = _run(tp, tmp_path / "full.h5")
    assert full.state == "COMPLETE", full.trips
    ch = read_run(tmp_path / "full.h5").channels
    run = ch["state"] == RUNNING
    mean = ch["reference"][run].mean()  # the test ran about 0: its mean, on the table
    own_exc = np.max(np.abs(ch["table_displacement"][run] - mean))
    own_acc = np.max(np.abs(ch["table_acceleration"][run]))
    own_du = np.max(np.abs(np.diff(ch["command"][run])))
    t_stop = where * run.sum() / 1000.0
    res = _run(tp, tmp_path / "stop.h5", stop=t_stop, start_at=start, return_to="zero")
    assert res.state == "ABORTED", res.trips
    ch = read_run(tmp_path / "stop.h5").channels
    st, x, a, u = (ch[k] for k in ("state", "table_displacement", "table_acceleration", "command"))
    origin = ch["reference"][np.argmax(st == RUNNING)]
    assert origin == pytest.approx(start, abs=1e-12)
    k0 = int(np.argmax(st == ABORTING))
    k1 = k0 + int(np.argmax(st[k0:] == RETURNING))
    seg = slice(k0, k1)
    exc = np.max(np.abs(x[seg] - (origin + mean)))
    print(
        f"{kind}: stop at {t_stop:.2f} s: excursion {exc * 1e3:.3f} mm (own {own_exc * 1e3:.3f}),"
        f" acc {np.max(np.abs(a[seg])):.3f} (own {own_acc:.3f}), final {x[-1] * 1e3:.4f} mm"
    )
    assert exc <= max(1.1 * own_exc, 0.5e-3)
    assert np.max(np.abs(a[seg])) <= 1.1 * own_acc
    assert np.max(np.abs(np.diff(u[k0 - 1 : k1]))) <= 1.1 * own_du + 1e-4
    assert abs(x[-1]) <= 0.1e-3


def test_sigterm_during_the_7hz_sine_stays_inside_its_envelope(tmp_path):
    # the report: SIGTERM during nbut-sine-7hz drove the table to 10.6 mm (the test
    # moves it 0.11 mm) and left it at -9.0 mm, at 1.25 m/s² against the test's 0.22
    out = tmp_path / "r.h5"
    cmd = [sys.executable, "-m", "stsi_hil.cli", "run", "nbut-sine-7hz", "--device", URL]
    p = subprocess.Popen(
        [*cmd, "--yes", "--no-console", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                rec = read_run(out)
                if np.sum(rec.channels["state"] == RUNNING) > 3000:
                    break
            except Exception:  # noqa: BLE001 - the file is being created
                pass
            time.sleep(0.05)
        p.send_signal(signal.SIGTERM)
        so, se = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, se
    assert so.startswith("ABORTED:") and "the table stands at" in so
    rec = read_run(out)
    ch = rec.channels
    st, x, a = ch["state"], ch["table_displacement"], ch["table_acceleration"]
    run = st == RUNNING
    k0 = int(np.argmax(st == ABORTING))
    own_exc, own_acc = np.max(np.abs(x[run])), np.max(np.abs(a[run]))
    assert np.max(np.abs(x[k0:])) <= max(1.1 * own_exc, 0.5e-3)
    assert np.max(np.abs(a[k0:])) <= 1.1 * own_acc
    assert abs(x[-1]) <= 0.1e-3
    abort = [e for e in rec.events if e["kind"] == "abort"]
    assert abort and "signal SIGTERM" in abort[0]["message"]
    assert "tapers to the test's mean over 1 s" in abort[0]["message"]
