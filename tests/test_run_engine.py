"""The run engine on the simulated device over the virtual CAN bus: phases, hold and
resume, level steps, return to zero, e-stop, the declared interlocks, each trip's message,
bad input refused before anything moves, and the one RunRecord every reader uses.

The figures are computed here from the run logs with numpy, not with the engine's code."""

import math
import time

import numpy as np
import pytest

from drivers.registry import open_device
from stsi_hil import model
from stsi_hil.controller import Controller
from stsi_hil.errors import InputDataError, ProfileError
from stsi_hil.run.listeners import Listener, LoopTiming, RecentCycles
from stsi_hil.runlog import RunLogWriter, read_run
from stsi_hil.safety import Limits, State
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error, run_cli

# a lockstep watchdog of 5 s: a loaded test machine can stall the exchange for over the
# default 1 s, and the watchdog is not what these tests are about
URL = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5"


def _profile(tmp_path, body: str, name="t.toml"):
    path = tmp_path / name
    path.write_text(body)
    return load_test_profile(path)


def _sine(freq_hz=2.0, amp_mm=3.0, duration_s=6.0, extra=""):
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
{extra}
"""


class Script(Listener):
    """Calls engine requests at program times (on the loop thread: exact instants)."""

    def __init__(self, engine, actions):
        self.engine = engine
        self.actions = sorted(actions, key=lambda a: a[0])
        self.t0 = None
        self.answers = []

    def on_cycle(self, row):
        if row[7] == State.RUNNING and self.t0 is None:
            self.t0 = row[0]
        if self.t0 is None:
            return
        while self.actions and row[0] - self.t0 >= self.actions[0][0]:
            _, name, *args = self.actions.pop(0)
            self.answers.append((name, getattr(self.engine, f"request_{name}")(*args)))


def _run(tmp_path, tp, url=URL, actions=(), **kw):
    p = load_system("nbut", "nbut-sdof")
    with open_device(url) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5", **kw)
        script = Script(c, list(actions))
        c.extra_listeners.append(script)
        res = c.run()
        dev_state = dev.heartbeat.state.name if dev.heartbeat else None
    return res, read_run(tmp_path / "run.h5"), dev_state, script.answers


def _amplitude(x, fs, f):
    """Amplitude of the f component of x (least squares; a referee of its own)."""
    t = np.arange(x.size) / fs
    A = np.column_stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t), np.ones_like(t)])
    c, *_ = np.linalg.lstsq(A, x, rcond=None)
    return float(np.hypot(c[0], c[1]))


# ------------------------------------------------------------------ phases and states
def test_a_run_goes_through_its_phases_and_states_in_order(tmp_path):
    res, rec, dev_state, _ = _run(tmp_path, _profile(tmp_path, _sine()))
    assert res.state == "COMPLETE" and dev_state == "DISARMED"
    st = rec.channels["state"].astype(int)
    changes = [int(s) for i, s in enumerate(st) if i == 0 or s != st[i - 1]]
    assert changes == [State.RUNNING, State.COMPLETE]  # unattended: no pre-hold cycles
    assert np.sum(st == State.RUNNING) == 6000  # exactly the program's samples
    kinds = [e["kind"] for e in rec.events]
    assert kinds[:2] == ["state", "state"] and kinds[-1] == "state"
    assert rec.events[-1]["message"].startswith("COMPLETE; the table stands at")
    assert rec.final_state == "COMPLETE"


def test_an_abort_tapers_to_the_mean_within_the_tests_envelope(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 5.0, 8.0))
    res, rec, dev_state, _ = _run(tmp_path, tp, actions=[(3.27, "abort", "test")])
    assert res.state == "ABORTED" and dev_state == "DISARMED"
    ch = rec.channels
    st, x, r, u = (ch[k] for k in ("state", "table_displacement", "reference", "command"))
    k = int(np.argmax(st == State.ABORTING))
    run = st == State.RUNNING
    own = np.max(np.abs(x[run]))
    assert np.max(np.abs(x[k:])) <= max(1.1 * own, 0.5e-3)
    assert np.max(np.abs(ch["table_acceleration"][k:])) <= 1.1 * np.max(
        np.abs(ch["table_acceleration"][run])
    )
    # the window is the test's: 3 periods of 2 Hz = 1.5 s, then at rest at the mean (0)
    assert res.stop["window_s"] == pytest.approx(1.5)
    mean = tp.reference(1000.0).displacement.mean()
    assert r[k + 1500] == pytest.approx(mean, abs=1e-12) and abs(x[-1]) < 0.1e-3
    du = np.abs(np.diff(u))
    assert du[k - 2 : k + 1600].max() <= 1.1 * du[run[1:]].max()  # no command step


def test_hold_freezes_the_program_and_resume_continues_it(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 3.0, 6.0))
    res, rec, _, answers = _run(
        tmp_path, tp, actions=[(2.1, "hold"), (4.6, "resume")]
    )  # the hold fade is 1.5 s: held from 3.6 s to 4.6 s
    assert res.state == "COMPLETE" and answers == [("hold", None), ("resume", None)]
    ch = rec.channels
    st, r, x = ch["state"].astype(int), ch["reference"], ch["table_displacement"]
    held = np.flatnonzero(st == State.HOLDING)
    assert held.size == pytest.approx(2500, abs=2)  # 1.5 s fade + 1 s held
    flat = r[held[-900:]]
    assert np.ptp(flat) == 0.0 and abs(flat[0]) < 0.2e-3  # at the running mean (~0)
    assert np.max(np.abs(x[held[-500:]])) < 0.2e-3
    # the program's samples all played: RUNNING + the hold fade = its length
    assert np.sum(st == State.RUNNING) + 1500 == pytest.approx(6000, abs=2)
    assert any(e["kind"] == "hold" for e in rec.events)
    assert any(e["kind"] == "resume" for e in rec.events)


def test_a_level_step_scales_the_amplitude_and_is_refused_beyond_the_range(tmp_path):
    tp = _profile(
        tmp_path, _sine(2.0, 3.0, 10.0, extra='[level]\nstep = { value = 20, unit = "%" }')
    )
    res, rec, _, answers = _run(
        tmp_path,
        tp,
        actions=[
            (1.5, "level", -1),
            (1.6, "level", -1),
            (6.0, "level", +1),
            (6.1, "level", +1),
            (6.2, "level", +1),
        ],
    )
    assert res.state == "COMPLETE"
    assert [a[1] is None for a in answers] == [True, True, True, True, False]
    assert "outside the profile's range 10 … 100 %" in answers[-1][1]
    ch, fs = rec.channels, rec.fs
    x = ch["table_displacement"]
    full = _amplitude(x[1000:1500], fs, 2.0)
    low = _amplitude(x[4000:5500], fs, 2.0)  # 60 % once the 1.5 s fade is over
    assert low / full == pytest.approx(0.6, rel=0.02)
    back = _amplitude(x[8000:9500], fs, 2.0)
    assert back / full == pytest.approx(1.0, rel=0.02)
    assert [e["message"].split()[1] for e in rec.events if e["kind"] == "level"] == [
        "80",
        "60",
        "80",
        "100",
    ]


def test_a_level_the_limits_do_not_allow_is_refused(tmp_path):
    # a 2 Hz, 3 mm sine: 38 mm/s; the test's velocity limit 60 mm/s allows 159 %: a step of
    # 75 % is refused, and the run goes on at its level
    body = _sine(
        2.0,
        3.0,
        4.0,
        extra='[limits]\nvelocity = { value = 60, unit = "mm/s" }\n'
        '[level]\nmax = { value = 200, unit = "%" }\nstep = { value = 75, unit = "%" }',
    )
    tp = _profile(tmp_path, body)
    res, _, _, answers = _run(tmp_path, tp, actions=[(1.0, "level", +1)])
    assert res.state == "COMPLETE"
    assert "would exceed the table's limits (at most 159 % here)" in answers[0][1]


def test_return_to_zero_is_refused_unless_armed_and_keeps_the_tables_limits(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 2.0, 3.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5", start_at=0.015, return_to="zero")
        assert "not armed: arm it first" in c.request_return("zero")
        assert "arm first" in c.request_start()
        res = c.run()
    rec = read_run(tmp_path / "run.h5")
    assert res.state == "COMPLETE"
    ch = rec.channels
    st, r, x = ch["state"].astype(int), ch["reference"], ch["table_displacement"]
    assert rec.origin == pytest.approx(0.015, abs=1e-12)  # the test ran about 15 mm
    assert abs(x[-1]) <= 0.1e-3 and res.final_position_m == pytest.approx(x[-1], abs=1e-6)
    moving = st == State.RETURNING
    v = np.diff(r) * rec.fs
    a = np.diff(v) * rec.fs
    assert np.max(np.abs(v[moving[1:]])) <= 0.010 * (1 + 1e-9)  # 10 mm/s default
    assert np.max(np.abs(a[moving[2:]])) <= 0.100 * (1 + 1e-6)
    # the table's own velocity over 10 ms (the wire quantizes x to 0.5 µm: 0.5 mm/s a cycle)
    xv = (x[10:] - x[:-10]) * rec.fs / 10
    assert np.max(np.abs(xv[moving[10:]])) <= 0.011
    returns = [e["message"] for e in rec.events if e["kind"] == "return"]
    assert returns[0].startswith("return to 15.00 mm") and "return to zero" in returns[2]


def test_an_estop_is_not_an_abort_and_says_what_it_did(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 3.0, 6.0))
    res, rec, dev_state, _ = _run(tmp_path, tp, actions=[(2.0, "estop", "test")])
    assert res.state == "ESTOPPED" and dev_state == "ESTOP"
    msg = res.trips[0]
    assert msg.startswith("estop at t =")
    for needle in (
        "EMERGENCY STOP",
        "valve was commanded closed",
        "device e-stopped",
        "the device confirmed",
        "not tapered",
        "reset the device",
    ):
        assert needle in msg, (needle, msg)
    st = rec.channels["state"].astype(int)
    assert np.sum(st == State.ESTOPPED) <= 2  # no taper: the run ends at once
    assert not any(e["kind"] == "abort" for e in rec.events)


# ------------------------------------------------------------------ each trip's message
_LIMIT_SINE = _sine(2.9, 10.0, 4.0)


@pytest.mark.parametrize(
    "name, extra, url_opts, needles",
    [
        (
            "stroke",
            'stroke = { value = 12, unit = "mm" }',
            "",
            [
                "the table would reach",
                "±12.000 mm stroke",
                "braked to rest",  # the stroke stop brakes: a taper would finish the swing
                "Lower the test level",
            ],
        ),
        (
            "velocity",
            'velocity = { value = 0.2, unit = "m/s" }',
            "",
            ["moved at", "200.0 mm/s velocity limit", "Lower the test level"],
        ),
        (
            "acceleration",
            'acceleration = { value = 4.0, unit = "m/s^2" }',
            "",
            ["accelerated at", "4.000 m/s²", "check for a loose specimen"],
        ),
        (
            "following_error",
            'following_error = { value = 3, unit = "mm" }',
            "",
            ["lagged the reference by", "3.000 mm limit", "check the gains"],
        ),
        (
            "device_state",
            "",
            "&supply_loss_at=1500",
            [
                "left ARMED and is now FAULT",
                "SUPPLY_PRESSURE",
                "hydraulic supply",
                "closed its valve itself",
                "reset the device and re-arm",
            ],
        ),
        (
            "sensor",
            "",
            "&stuck=table_displacement&stuck_at=2000",
            [
                "displacement feedback is not plausible",
                "(cycle 2000: displacement implies",  # the driver's own words
                "valve was commanded closed",
                "no taper",
                "Check that transducer",
            ],
        ),
    ],
)
def test_each_trip_says_what_happened_what_the_table_did_and_what_to_do(
    tmp_path, name, extra, url_opts, needles
):
    body = _LIMIT_SINE + (f"[limits]\n{extra}\n" if extra else "")
    res, rec, dev_state, _ = _run(tmp_path, _profile(tmp_path, body), url=URL + url_opts)
    assert res.state == "TRIPPED" and dev_state in ("DISARMED", "FAULT")
    msg = res.trips[0]
    assert msg.startswith(f"{name} at t = "), msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    trip = [e for e in rec.events if e["kind"] == "trip"][0]
    assert trip["message"] == msg and trip["check"] == name


def test_valve_saturation_and_feedback_timeout_messages(tmp_path):
    # no stroke check: at 1.1 m/s its brake (the actuator's 4.1 m/s²) needs 0.3 m, it would
    # trip first
    lim = Limits(saturation_time=0.05)
    res, _, _, _ = _run(tmp_path, _profile(tmp_path, _sine(2.9, 60.0, 4.0)), limits=lim)
    msg = res.trips[0]
    assert msg.startswith("valve_saturation at t =") and "fully open for" in msg
    assert "The valve cannot deliver this test" in msg


def test_a_link_fault_closes_the_valve_with_its_message(tmp_path):
    # every device frame corrupted from the start of the run: the driver latches a link
    # fault; the engine closes the valve at once and says why
    tp = _profile(tmp_path, _sine(2.0, 2.0, 4.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")

        class Corrupt(Listener):
            def on_cycle(self, row):
                if row[0] > 1.0:
                    dev.simulator.faults = type(dev.simulator.faults)(corrupt=1.0, seed=1)

        c.extra_listeners.append(Corrupt())
        res = c.run()
        link = dev.link_fault
    text = " | ".join(res.trips + res.errors)
    assert res.state == "TRIPPED"
    assert res.trips[0].startswith("link at t ="), text
    assert "valve was commanded closed" in res.trips[0]
    # the driver's own words: a count that is not 0, what it did, what to do; no API talk
    assert link is not None and "call reset()" not in link.message
    n = int(link.message.split("link fault: ")[1].split()[0])
    assert n >= 5, link.message  # the default run that latches it
    assert "the driver disarmed the device" in link.message
    assert "Check the cable and the bus termination, then reset the device" in link.message
    assert link.message.split(";")[0] in res.trips[0]


# ------------------------------------------------------------------ interlock declarations
def test_only_declared_limits_have_detectors(tmp_path):
    tp = _profile(tmp_path, _sine())
    p = load_system("nbut", "nbut-sdof")  # NBUT declares no acceleration limit
    with open_device(URL) as dev:
        names = [ch.name for ch in Controller(dev, p, tp, run_path=tmp_path / "a.h5").checks]
        assert "acceleration" not in names
        tp2 = _profile(
            tmp_path,
            _sine(extra='[limits]\nacceleration = { value = 3, unit = "m/s^2" }'),
            "b.toml",
        )
        c2 = Controller(dev, p, tp2, run_path=tmp_path / "b.h5")
        acc = [ch for ch in c2.checks if ch.name == "acceleration"]
        assert acc and acc[0].bound == 3.0 and acc[0].tier.name == "TAPER"
    assert {
        "stroke",
        "velocity",
        "following_error",
        "valve_saturation",
        "feedback_timeout",
        "device_state",
        "sensor",
        "link",
        "link_quality",
        "commands_held",
        "supply_low",
    } <= set(names)


# ------------------------------------------------------------------ end of a test that moves
def test_a_multisine_that_ends_mid_period_runs_out_without_a_command_step(tmp_path):
    tp = _profile(
        tmp_path,
        """
[test]
kind = "multisine"
[signal]
f_low = { value = 0.5, unit = "Hz" }
f_high = { value = 20, unit = "Hz" }
period = { value = 2, unit = "s" }
periods = 3
rms = { value = 1, unit = "mm" }
[controller]
loop_rate = { value = 1000, unit = "Hz" }
[frf]
method = "multisine"
""",
    )
    res, rec, _, _ = _run(tmp_path, tp)
    assert res.state == "COMPLETE"
    ch = rec.channels
    st, u, x = ch["state"].astype(int), ch["command"], ch["table_displacement"]
    run = np.flatnonzero(st == State.RUNNING)
    assert run.size == 6000
    end = run[-1]
    du = np.abs(np.diff(u))
    assert du[end - 2 :].max() <= 1.1 * du[run[:-1]].max()
    assert np.max(np.abs(x[end:])) <= 1.1 * np.max(np.abs(x[run]))
    assert abs(x[-1]) < 0.1e-3


# ------------------------------------------------------------------ bad input: one line
def test_a_stop_window_longer_than_the_test_is_refused_in_one_line(tmp_path):
    prof = tmp_path / "long.toml"
    prof.write_text(_sine(2.0, 2.0, 4.0, extra='[stop]\nwindow = { value = 5, unit = "s" }'))
    out = tmp_path / "r.h5"
    proc = run_cli("run", str(prof), "--device", URL, "--yes", "--no-console", "--out", str(out))
    assert_one_line_error(proc, "long.toml", "[stop] window 5 s is longer than the test (4 s)")
    assert not out.exists()


def test_a_trip_window_longer_than_the_stop_window_is_refused(tmp_path):
    with pytest.raises(ProfileError, match=r"trip_window 2 s is longer than the stop window"):
        _profile(
            tmp_path,
            _sine(
                extra='[stop]\nwindow = { value = 1, unit = "s" }\n'
                'trip_window = { value = 2, unit = "s" }'
            ),
        )


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--return-to", "200mm"], ["return target 200 mm is outside the ±125 mm stroke"]),
        (["--start-at", "-130 mm"], ["-130 mm is outside the ±125 mm stroke"]),
        (["--return-to", "somewhere"], ["--return-to", "'somewhere'"]),
        (["--level", "150"], ["--level 150 %", "[level] range 10 … 100 %"]),
    ],
)
def test_bad_targets_and_levels_are_refused_before_anything_moves(tmp_path, args, needles):
    out = tmp_path / "r.h5"
    proc = run_cli(
        "run", "nbut-sine-7hz", "--device", URL, "--yes", "--no-console", "--out", str(out), *args
    )
    assert_one_line_error(proc, *needles)
    assert not out.exists()


def test_a_level_beyond_the_tables_limits_is_refused_before_anything_moves(tmp_path):
    prof = tmp_path / "big.toml"
    prof.write_text(
        _sine(
            2.0,
            3.0,
            4.0,
            extra='[limits]\nvelocity = { value = 60, unit = "mm/s" }\n'
            '[level]\nmax = { value = 200, unit = "%" }',
        )
    )
    out = tmp_path / "r.h5"
    proc = run_cli(
        "run",
        str(prof),
        "--device",
        URL,
        "--yes",
        "--no-console",
        "--out",
        str(out),
        "--level",
        "180",
    )
    assert_one_line_error(proc, "big.toml", "--level: level 180 % would exceed the table's limits")
    assert not out.exists()


@pytest.mark.parametrize(
    "section, needle",
    [
        ('[level]\nmin = { value = 120, unit = "%" }', "[level] needs 0 % < min <= 100 %"),
        ('[level]\nstep = { value = 0, unit = "%" }', "[level] step must be positive"),
        ('[stop]\nwindow = { value = 1, unit = "Hz" }', "[stop] window"),
        ("[stop]\nwhen = 3", "[stop] unknown key 'when'"),
    ],
)
def test_bad_stop_and_level_sections_name_file_and_key(tmp_path, section, needle):
    with pytest.raises(ProfileError) as err:
        _profile(tmp_path, _sine(extra=section), "bad.toml")
    text = str(err.value)
    assert "bad.toml" in text and needle in text and "\n" not in text


# ------------------------------------------------------------------ the one RunRecord
def test_run_record_running_part_is_what_compensation_and_certification_compare(tmp_path):
    tp = _profile(tmp_path, _sine(2.0, 2.0, 3.0))
    res, rec, _, _ = _run(tmp_path, tp, start_at=-0.01)
    assert res.state == "COMPLETE"
    drive = tp.reference(1000.0).displacement
    part = rec.running_part(drive.size)
    assert len(part) == drive.size and part.origin == pytest.approx(-0.01, abs=1e-12)
    np.testing.assert_allclose(part.reference, drive, atol=1e-12)  # the drive, sample by sample
    assert part.time[0] == 0.0 and part.time[-1] == pytest.approx((drive.size - 1) / 1000)
    # the table about the origin follows the drive with the loop's gain at 2 Hz (the
    # analytical model's, a referee of its own)
    gain = abs(
        model.frf(load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0), [2.0]).response[0]
    )
    sl = slice(600, 2400)  # between the ramps
    amp = _amplitude(part.table_displacement[sl], 1000.0, 2.0)
    assert amp / _amplitude(drive[sl], 1000.0, 2.0) == pytest.approx(gain, rel=0.03)
    assert rec.gains["Gp"] == pytest.approx(1.67) and rec.frf_settings == {}
    sl = rec.running()
    assert sl.stop - sl.start == drive.size
    with pytest.raises(InputDataError, match="not the 9999 of its drive"):
        rec.running_part(9999)


def test_run_record_of_a_log_without_states_is_all_running(tmp_path):
    path = tmp_path / "plain.h5"
    with RunLogWriter(
        path, attrs={"loop_rate_hz": 100.0}, channels=("time", "reference", "table_displacement")
    ) as log:
        for k in range(50):
            log.on_cycle((k / 100, 0.001 * k, 0.001 * k))
    rec = read_run(path)
    assert rec.running() == slice(0, 50) and rec.origin == 0.0
    with pytest.raises(InputDataError, match="50 running cycles; too few for an FRF"):
        rec.running(min_cycles=60, purpose="for an FRF")


# ------------------------------------------------------------------ listeners
def test_recent_cycles_and_loop_timing_against_numpy():
    rng = np.random.default_rng(4)
    ring = RecentCycles(100)
    rows = [tuple(rng.normal(size=8)) for _ in range(257)]
    for r in rows:
        ring.on_cycle(r)
    np.testing.assert_array_equal(ring.window(37), np.asarray(rows[-37:]))
    np.testing.assert_array_equal(ring.window(), np.asarray(rows[-100:]))
    tm = LoopTiming()
    s = rng.gamma(2.0, 20e-6, size=5000)
    dev = rng.gamma(3.0, 8e-6, size=5000) * (rng.random(5000) < 0.7)  # 0: no device tick
    for v, d in zip(s, dev):
        tm.work(v, d)
    for q in (50, 99):
        ref = np.percentile(s * 1e6, q, method="inverted_cdf")
        assert abs(tm.percentile("work", q) - ref) <= 1.0  # 1 µs bins
        ref = np.percentile(dev[dev > 0] * 1e6, q, method="inverted_cdf")
        assert abs(tm.percentile("device", q) - ref) <= 1.0
    assert tm.count("device") == np.count_nonzero(dev)
    assert tm.maximum("device") == pytest.approx(dev.max() * 1e6)
    assert tm.maximum("work") == pytest.approx(s.max() * 1e6)
    assert tm.fraction_below("work", 40.0) == pytest.approx(np.mean(s * 1e6 < 40.0), abs=2e-3)


def test_no_motion_unless_armed_and_abort_before_arming(tmp_path):
    tp = _profile(tmp_path, _sine())
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        c.request_estop("before arming")
        res = c.run()
        assert dev.heartbeat.state.name == "ESTOP"
    assert res.state == "ESTOPPED" and len(read_run(tmp_path / "run.h5")) == 0
    assert math.isfinite(res.stop["window_s"])


# ------------------------------------------------------------------ a device that holds commands
class Stall(Listener):
    """Stalls the loop thread once, ``seconds`` long, after ``after`` s of running."""

    def __init__(self, after: float, seconds: float):
        self.after, self.seconds, self.t0, self.done = after, seconds, None, False

    def on_cycle(self, row):
        if row[7] == State.RUNNING and self.t0 is None:
            self.t0 = row[0]
        if not self.done and self.t0 is not None and row[0] - self.t0 >= self.after:
            self.done = True
            time.sleep(self.seconds)


def test_a_device_that_holds_our_commands_trips_the_run(tmp_path):
    # a real-time device with a 1 s watchdog keeps ticking on its own clock and holds its
    # previous command whenever ours misses its tick (issue 14: 1,255 commands held and the
    # controller never noticed). The loop also stalls for 0.4 s after 1 s of the program,
    # so the device goes without our commands whatever the machine's timing. The device's
    # own counters are the referee for what happened on its side.
    tp = _profile(tmp_path, _sine(duration_s=6.0))
    p = load_system("nbut", "nbut-sdof")
    url = "sim:nbut?specimen=nbut-sdof&clock=realtime&watchdog=1000"
    with open_device(url) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5", realtime=True)
        c.extra_listeners.append(Stall(1.0, 0.4))
        res = c.run()
        ds = dev.simulator.stats
        # ticks the device held its previous command: ours missed it, or the device's own
        # tick came late (a loaded machine) and took none
        held = ds.commands_missed + ds.overruns
        device_faults = [f.code for f in dev.faults if f.source == "device"]
    assert held >= 100  # the device went without our commands for 0.1 s or more
    assert res.state == "TRIPPED", (res.state, res.trips)
    assert res.trips[0].startswith("commands_not_taken at t = ")
    assert "not taking our commands" in res.trips[0]
    assert "valve was commanded closed" in res.trips[0]
    assert "WATCHDOG" not in device_faults  # the run tripped before the device's watchdog
    rec = read_run(tmp_path / "run.h5")
    trip = [e for e in rec.events if e["kind"] == "trip"]
    assert trip and trip[0]["check"] == "commands_not_taken"
    assert trip[0]["tier"] == "CLOSE_VALVE"


def test_a_stall_of_the_loop_counts_as_held_commands_and_no_false_speed():
    # the loop stalled 0.4 s and the next feedback is 400 device cycles on: the device held
    # its command through all of them (no command of ours existed), and the table moved
    # 4 mm in 0.4 s — 10 mm/s, not the 4 m/s a one-period difference would claim (a false
    # stroke trip with a braking distance of metres, seen in a stalled real-time run)
    from stsi_hil.run.interlocks import InterlockBank, Tier, default_checks

    p = load_system("nbut", "nbut-sdof")
    limits = Limits.for_table(p)
    bank = InterlockBank(default_checks(limits, period=1e-3), 1e-3, brake_acceleration=10.0)
    for _ in range(10):
        bank.measure(0.0, 0.0, 0.0, False, True)
        assert bank.evaluate() == -1
    bank.measure(0.004, 0.004, 0.0, False, True, True, False, None, 399)
    hit = bank.evaluate()
    assert hit >= 0
    c = bank.checks[hit]
    assert c.name == "commands_not_taken" and c.tier == Tier.CLOSE_VALVE
    assert bank.signal("velocity") == pytest.approx(0.004 / 0.4)
    assert bank.signal("stroke") < 0.005  # 4 mm plus 5 µm of braking distance


@pytest.mark.parametrize("link", ["direct", "threaded"])
def test_an_estop_from_another_thread_while_the_loop_is_in_the_devices_tick(
    tmp_path, monkeypatch, link
):
    # the console's key E: request_estop from the operator's thread while the loop thread
    # is inside the lockstep device's tick (in the driver's send, holding its lock): it
    # must wait for that tick, not deadlock, and the device must end in ESTOP
    import threading

    import sim_backend.server as server
    from drivers.link import MemoryLink

    if link == "threaded":
        monkeypatch.setattr(server, "DirectLink", MemoryLink)
    tp = _profile(tmp_path, _sine(duration_s=20.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        plant = dev.simulator.plant
        step, in_tick, n = plant.step, threading.Event(), [0]

        def slow_step(u):  # the tick, long enough for the other thread to arrive in it
            n[0] += 1
            if n[0] == 500:
                in_tick.set()
                time.sleep(0.05)
            return step(u)

        plant.step = slow_step
        out = {}
        th = threading.Thread(target=lambda: out.update(res=c.run()), name="control-loop")
        th.start()
        assert in_tick.wait(30)
        t = time.monotonic()
        c.request_estop("operator e-stop (test)")
        took = time.monotonic() - t
        th.join(10)
        assert not th.is_alive(), "the loop thread hung"
        assert took < 2.0
        assert dev.simulator.state.name == "ESTOP"
    assert out["res"].state == "ESTOPPED"
    assert any("confirmed the e-stop" in e["message"] for e in out["res"].events)


def test_the_devices_tick_in_our_send_is_recorded_apart_from_the_loops_work(tmp_path):
    # a lockstep sim device ticks inside the loop's send: its CPU there (the referee: the
    # tick's own time.thread_time) goes to the device_* figures, not into work_*
    tp = _profile(tmp_path, _sine(duration_s=1.0))
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        plant = dev.simulator.plant
        step, spent = plant.step, []

        def busy_step(u):  # 1 ms of the device's own CPU per tick
            t = time.thread_time()
            while time.thread_time() - t < 1e-3:
                pass
            spent.append(time.thread_time() - t)
            return step(u)

        plant.step = busy_step
        res = c.run()
    loop = res.loop
    assert res.state == "COMPLETE"
    own = np.percentile(np.asarray(spent) * 1e6, 50)
    assert own <= loop["device_p50_us"] <= own + 500
    assert loop["device_p99_us"] >= loop["device_p50_us"]
    assert loop["work_p50_us"] < loop["device_p50_us"]  # the tick is not the loop's work


@pytest.mark.parametrize("when", ["idle", "armed"])
def test_a_deferred_estop_is_sent_by_the_loop_thread(tmp_path, when):
    # a signal handler only records the e-stop (no driver I/O there); the loop sends it at
    # its next step: before arming (idle) and while holding armed
    import threading

    tp = _profile(tmp_path, _sine())
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / "run.h5")
        out = {}
        th = threading.Thread(target=lambda: out.update(res=c.run(gated=True)))
        if when == "idle":
            c.request_estop("deferred", defer=True)
            assert dev.simulator.state.name == "DISARMED"  # nothing sent by the call
            th.start()
        else:
            th.start()
            c.request_arm()
            deadline = time.monotonic() + 10
            while c.status.state != State.ARMED and time.monotonic() < deadline:
                time.sleep(0.01)
            c.request_estop("deferred", defer=True)
        th.join(10)
        assert not th.is_alive()
        assert dev.simulator.state.name == "ESTOP"
    res = out["res"]
    assert res.state == "ESTOPPED"
    assert any("deferred" in t and "confirmed the e-stop" in t for t in res.trips), res.trips
