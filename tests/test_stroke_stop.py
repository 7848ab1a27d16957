"""Every stroke stop ends inside the declared stroke (issue 14): a seeded randomized set of
sine dwells that approach or overrun a test's ``[limits] stroke`` — frequencies, amplitudes
and strokes drawn, on the EERC and NBUT tables with their SDOF specimens — run in lockstep
on the simulated device, with the failure rate reported.

The referee is the declared stroke itself and the run log's displacement (numpy only): a
run passes when max|x| over the whole run stays within the stroke. The profiles ask for
up to the whole stroke (preflight refuses more), and the loop's gain near the oil column
(up to 1.3 at 3 Hz on NBUT) carries the table beyond its reference, so most runs trip on
their stroke and stop by the brake; a run that trips first on its following error (20 %
of the stroke) tapers, and the brake takes over if that taper heads for the stroke."""

import numpy as np

from drivers.registry import open_device
from stsi_hil.controller import Controller
from stsi_hil.run.program import Brake
from stsi_hil.runlog import read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.errors import ProfileError
from stsi_physics.profiles import load_system

SPECIMEN = {"nbut": "nbut-sdof", "eerc": "eerc-sdof"}

PROFILE = """
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {f}, unit = "Hz" }}
amplitude = {{ value = {amp}, unit = "mm" }}
duration = {{ value = 2.5, unit = "s" }}
ramp_in = {{ value = {ramp}, unit = "s" }}
[limits]
stroke = {{ value = {stroke}, unit = "mm" }}
"""


def cases(n: int, seed: int = 1414):
    """``n`` seeded cases: table, frequency (Hz), amplitude and stroke (mm), ramp (s)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        table = ("nbut", "eerc")[i % 2]
        f = float(np.exp(rng.uniform(np.log(0.8), np.log(4.0))))
        stroke = float(rng.uniform(5.0, 20.0))
        amp = float(rng.uniform(0.75, 1.0)) * stroke
        out.append((table, f, amp, stroke, float(rng.uniform(0.5, 1.0))))
    return out


def run_case(tmp_path, i, table, f, amp, stroke, ramp):
    """max|x| / stroke of one case, and the checks that tripped."""
    path = tmp_path / f"p{i}.toml"
    path.write_text(PROFILE.format(f=f, amp=amp, stroke=stroke, ramp=ramp))
    tp = load_test_profile(path)
    log = tmp_path / f"r{i}.h5"
    params = load_system(table, SPECIMEN[table])
    with open_device(f"sim:{table}?specimen={SPECIMEN[table]}&lockstep_timeout=5") as dev:
        try:
            ctl = Controller(dev, params, tp, run_path=log)
        except ProfileError:  # beyond the table's level ceiling: refused, nothing moved
            return None, ["refused"]
        res = ctl.run()
    x = read_run(log).channels["table_displacement"]
    trips = [e.get("check") for e in res.events if e.get("kind") == "trip"]
    return float(np.max(np.abs(x))) / (stroke * 1e-3), trips


def test_every_stroke_stop_ends_inside_the_declared_stroke(tmp_path):
    fails, braked = [], 0
    for i, case in enumerate(cases(8)):
        ratio, trips = run_case(tmp_path, i, *case)
        if ratio is None:
            continue
        braked += "stroke" in trips
        print(
            f"{case[0]} {case[1]:.2f} Hz {case[2]:.2f}/{case[3]:.2f} mm: |x|/stroke "
            f"{ratio:.3f} {trips}"
        )
        if ratio > 1.0:
            fails.append((case, ratio))
    print(f"failure rate {len(fails)}/8; {braked} stroke stops")
    assert braked >= 4, "the set must exercise the stroke stop"
    assert not fails


def test_the_brake_rests_where_its_closed_form_says_within_its_deceleration():
    # referee: x0 + v0²/a (a sin² deceleration of peak a from rest of acceleration) and
    # the second difference of the reference, not the brake's own arithmetic
    rng = np.random.default_rng(5)
    for _ in range(20):
        x0, v0, a = rng.uniform(-0.02, 0.02), rng.uniform(-0.3, 0.3), rng.uniform(1.0, 10.0)
        T = 1e-4
        b = Brake(x0, v0, x0, acceleration=a, period=T)
        r = [x0]
        while not b.done:
            r.append(b.step())
        r = np.array(r)
        assert r[-1] == np.float64(b.end)
        assert abs(r[-1] - (x0 + np.sign(v0) * v0 * v0 / a)) <= 1e-9
        assert np.max(np.abs(np.diff(r, 2))) / T**2 <= 1.01 * a
        assert abs((r[1] - r[0]) / T - v0) <= 0.01 * abs(v0) + a * T
        assert np.all(np.diff(r) * np.sign(v0) >= -1e-12)  # never backs up
