"""The control loop on the simulated device over the virtual CAN bus: trips, ramp to rest,
pre-flight, feedback loss, and the FRF it measures against the analytical model."""

import math
import threading
import time

import numpy as np
import pytest

from drivers.registry import open_device
from stsi_hil import model
from stsi_hil.controller import Controller
from stsi_hil.measure import run_frf
from stsi_hil.runlog import read_run
from stsi_hil.safety import Limits, PreflightError, State
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, run_cli

URL = "sim:nbut?specimen=nbut-sdof"


def _profile(tmp_path, body: str, name="t.toml"):
    path = tmp_path / name
    path.write_text(body)
    return load_test_profile(path)


def _sine(freq_hz, amp_mm, duration_s=4.0, limits=""):
    return f"""
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {freq_hz}, unit = "Hz" }}
amplitude = {{ value = {amp_mm}, unit = "mm" }}
duration = {{ value = {duration_s}, unit = "s" }}
ramp_in = {{ value = 0.5, unit = "s" }}
[controller]
loop_rate = {{ value = 1000, unit = "Hz" }}
[limits]
{limits}
"""


def _run(tmp_path, tp, url=URL, **kw):
    p = load_system("nbut", "nbut-sdof")
    with open_device(url) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5", **kw)
        res = c.run()
        sim_state = dev.heartbeat.state.name if dev.heartbeat else None
    return res, read_run(tmp_path / "run.h5"), sim_state


def _assert_ramped_to_rest(rec, v_bound):
    ch = rec.channels
    r, x = ch["reference"], ch["table_displacement"]
    T = 1.0 / rec.fs
    # the reference never steps: no jump bigger than the fastest it moved while running
    assert np.max(np.abs(np.diff(r))) <= v_bound * T * 1.05
    # the table ends at rest, inside the stroke
    v_end = np.gradient(x[-100:], T)
    assert np.max(np.abs(v_end)) < 2e-3
    assert np.max(np.abs(x)) < 0.125


# At 2.9 Hz the NBUT loop with the 7 Hz specimen amplifies ~1.3x (its resonance peak), so a
# 10 mm reference drives the table to ~13 mm: pre-flight passes, the limit trips in the run.
@pytest.mark.parametrize(
    "limit, line",
    [
        ("stroke", 'stroke = { value = 12, unit = "mm" }'),
        ("velocity", 'velocity = { value = 0.2, unit = "m/s" }'),
        ("acceleration", 'acceleration = { value = 4.0, unit = "m/s^2" }'),
        ("following_error", 'following_error = { value = 3, unit = "mm" }'),
    ],
)
def test_each_limit_trips_and_ramps_to_rest(tmp_path, limit, line):
    tp = _profile(tmp_path, _sine(2.9, 10.0, limits=line))
    res, rec, dev_state = _run(tmp_path, tp)
    assert res.state == "TRIPPED"
    assert res.trips and res.trips[0].startswith(limit), res.trips
    assert any(e["kind"] == "trip" for e in rec.events)
    assert State.TRIPPED in set(rec.channels["state"].astype(int))
    v_max = 2 * np.pi * 2.9 * 0.010 * 1.5
    if limit == "stroke":
        # the stroke stop brakes: its reference leads the table through the loop's inverse
        # (continuous, but faster than the test's own); the table itself never moves
        # faster than the test did, and the reference no faster than the valve wide open
        p = load_system("nbut", "nbut-sdof")
        T = 1.0 / rec.fs
        assert np.max(np.abs(np.diff(rec.channels["table_displacement"]))) <= v_max * T
        _assert_ramped_to_rest(rec, p.limits["rated_flow"] / p.A)
    else:
        _assert_ramped_to_rest(rec, v_max)
    assert dev_state == "DISARMED"


def test_valve_saturation_trips(tmp_path):
    # With P only the valve saturates at ~57 mm of error, beyond the default following-error
    # limit; to isolate the saturation interlock this run sets its limits explicitly.
    p = load_system("nbut", "nbut-sdof")
    lim = Limits(
        # no stroke check: at 1.1 m/s the stroke check's brake (4.1 m/s², the actuator's
        # force) would need 0.3 m, and it trips first; the table must still stay inside
        stroke=math.inf,
        velocity=math.inf,
        acceleration=math.inf,
        following_error=math.inf,
        saturation_time=0.05,
    )
    res, rec, _ = _run(tmp_path, _profile(tmp_path, _sine(2.9, 60.0)), limits=lim)
    assert res.state == "TRIPPED" and res.trips[0].startswith("valve_saturation"), res.trips
    assert np.max(np.abs(rec.channels["command"])) == pytest.approx(1.0)
    assert np.max(np.abs(rec.channels["table_displacement"])) < p.limits["stroke"]


def test_preflight_refuses_over_stroke_before_arming(tmp_path):
    tp = _profile(tmp_path, _sine(0.5, 200.0, duration_s=6.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        with pytest.raises(PreflightError, match=r"stroke limit at t = .* s: 0\.2 m > 0\.125 m"):
            Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        assert dev.heartbeat.state.name == "DISARMED"  # nothing was armed
    assert not (tmp_path / "run.h5").exists()


def test_cli_preflight_is_one_line_and_writes_no_log(tmp_path):
    prof = tmp_path / "big.toml"
    prof.write_text(_sine(0.5, 200.0, duration_s=6.0))
    out = tmp_path / "r.h5"
    proc = run_cli("run", str(prof), "--device", URL, "--yes", "--no-console", "--out", str(out))
    assert_one_line_error(proc, "stroke limit", "0.2 m > 0.125 m")
    assert not out.exists()


def test_feedback_loss_trips_within_the_configured_periods(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 2.0, duration_s=20.0, limits="feedback_timeout_cycles = 4"))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL, ack_timeout=0.2) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        killed_at = {}

        def kill_device():  # the device dies mid-run (cable pulled, controller crash)
            while c.status.cycle < 1500:
                time.sleep(0.001)
            killed_at["cycle"] = c.status.cycle
            dev.simulator.close()

        threading.Thread(target=kill_device, daemon=True).start()
        res = c.run()
    assert res.state == "TRIPPED"
    assert res.trips[0].startswith("feedback_timeout"), res.trips
    rec = read_run(tmp_path / "run.h5")
    # the rows logged on held feedback after the device's last answer: exactly the 4
    # allowed (the trip is on the 4th). A held row repeats the last fresh sample; the
    # table moves (2 Hz sine), so fresh rows never repeat. Counting from the loop's
    # status cycle when the kill began would add the cycles the device still answered
    # before close() took effect (a thread-scheduling race, not the trip count)
    ch = rec.channels
    x, a = ch["table_displacement"], ch["table_acceleration"]
    held = 0
    while held + 1 < len(x) and x[-1 - held] == x[-2 - held] and a[-1 - held] == a[-2 - held]:
        held += 1
    assert held == 4, (held, len(rec), killed_at)
    # and the device answered until the kill began
    assert len(rec) - held >= killed_at["cycle"], (len(rec), held, killed_at)


def test_measured_frf_over_the_bus_matches_the_digital_loop_model(tmp_path):
    # periodic multisine, 2 s period, 10 periods: no leakage, noise from period scatter
    tp = _profile(
        tmp_path,
        """
[test]
kind = "multisine"
[signal]
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 40, unit = "Hz" }
period = { value = 2, unit = "s" }
periods = 10
rms = { value = 1, unit = "mm" }
seed = 5
[controller]
loop_rate = { value = 1000, unit = "Hz" }
[frf]
method = "multisine"
""",
    )
    res, rec, _ = _run(tmp_path, tp)
    assert res.state == "COMPLETE"
    m = run_frf(rec)
    p = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0)
    H = model.frf(p, m.frequency_hz).response
    sel = (m.coherence > 0.95) & (m.frequency_hz >= 1) & (m.frequency_hz <= 30)
    assert sel.sum() > 40
    d_db = np.abs(20 * np.log10(np.abs(m.response[sel]) / np.abs(H[sel])))
    d_deg = np.abs(np.degrees(np.angle(m.response[sel] / H[sel])))
    assert d_db.max() < 0.5, d_db.max()
    assert d_deg.max() < 3.0, d_deg.max()


def test_abort_before_the_run_never_arms(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 2.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        c.request_abort("changed my mind")
        res = c.run()
        assert dev.heartbeat.state.name == "DISARMED"
    assert res.state == "ABORTED"
    rec = read_run(tmp_path / "run.h5")
    assert not any(e["message"] == "ARMED" for e in rec.events)
    assert len(rec) == 0


def test_stuck_displacement_sensor_trips_and_closes_the_valve(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 5.0, duration_s=8.0))
    res, rec, dev_state = _run(tmp_path, tp, url=URL + "&stuck=table_displacement&stuck_at=3000")
    assert res.state == "TRIPPED" and res.trips[0].startswith("sensor"), res.trips
    assert len(rec) < 6000  # stopped soon after the sensor froze at cycle 3000
    assert dev_state == "DISARMED"


def test_preflight_refuses_a_reference_that_does_not_start_at_rest(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 2.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        with pytest.raises(PreflightError, match="starts at 0.02 m, not at rest"):
            Controller(dev, p, tp, run_path=tmp_path / "run.h5", reference=np.full(2000, 0.02))


def test_trip_ramp_does_not_step_the_valve_command(tmp_path):
    tp = _profile(tmp_path, _sine(2.9, 10.0, limits='following_error = { value = 3, unit = "mm" }'))
    res, rec, _ = _run(tmp_path, tp)
    assert res.state == "TRIPPED"
    u, st = rec.channels["command"], rec.channels["state"].astype(int)
    k_trip = int(np.argmax(st == State.TRIPPED))
    du = np.abs(np.diff(u))
    # the switch to the ramp is no bigger a change than the run's own cycle-to-cycle steps
    assert du[k_trip - 1 : k_trip + 2].max() <= 1.5 * du[k_trip - 200 : k_trip - 1].max()


def test_two_runs_in_a_row_on_one_lockstep_device(tmp_path):
    """A lockstep device ticks only when commanded: a second run on the same open device
    (as compensation does for every drive) starts from where the first left it and
    completes, its table following the second sine."""
    p = load_system("nbut", "nbut-sdof")
    tp = _profile(tmp_path, _sine(2.0, 0.5, duration_s=1.5))
    with open_device(URL) as dev:
        results = []
        for i in range(2):
            c = Controller(dev, p, tp, run_path=tmp_path / f"run{i}.h5")
            results.append(c.run())
    assert [r.state for r in results] == ["COMPLETE", "COMPLETE"], [r.trips for r in results]
    rec = read_run(tmp_path / "run1.h5")
    x = rec.channels["table_displacement"]
    assert np.ptp(x) > 0.5e-3, np.ptp(x)  # it moved (a 0.5 mm sine, peak to peak 1 mm)


# ------------------------------------------------------------------ the second Ctrl-C
_TWO_SIGINTS = """
import sys
import sim_backend.server as server
from drivers.link import MemoryLink
if sys.argv[1] == "threaded":  # the device's own thread behind a queue, not in our send
    server.DirectLink = MemoryLink
sys.argv = ["stsi", "run", "nbut-sweep", "--device", "sim:nbut?specimen=nbut-sdof",
            "--yes", "--no-console", "--quiet", "--out", sys.argv[2]]
from stsi_hil.cli import main
sys.exit(main())
"""


@pytest.mark.parametrize("link", ["direct", "threaded"])
def test_a_second_sigint_estops_the_lockstep_device_and_the_run_ends(tmp_path, link):
    # the second signal's handler ran in the main thread while that thread was inside the
    # lockstep device's tick (in the driver's send, under its lock): an e-stop sent from
    # the handler deadlocked on that lock and left the device ARMED (7 of 10 CLI runs hung
    # with the in-process link, 2 of 10 with the threaded one). Gaps of 20-70 ms between
    # the two signals land them at different points of the cycle.
    import signal
    import subprocess
    import sys

    for trial, gap in enumerate((0.02, 0.07)):
        out = tmp_path / f"run-{trial}.h5"
        p = subprocess.Popen(
            [sys.executable, "-c", _TWO_SIGINTS, link, str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 60
            while not out.exists() and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.3)  # armed and running
            p.send_signal(signal.SIGINT)
            time.sleep(gap)
            p.send_signal(signal.SIGINT)
            so, se = p.communicate(timeout=10)  # hung: TimeoutExpired
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        assert p.returncode == 1, (link, trial, so, se)
        rec = read_run(out)
        estop = [e["message"] for e in rec.events if e["kind"] == "estop"]
        assert len(estop) == 1 and "second signal SIGINT" in estop[0], rec.events
        assert "the device confirmed the e-stop" in estop[0]  # its heartbeat said ESTOP
        assert rec.events[-1]["message"].startswith("ESTOPPED")
