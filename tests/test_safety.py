"""Limits, the stop taper and the return move (against closed forms), and pre-flight."""

import math

import numpy as np
import pytest

from stsi_hil.run.program import MOVE_RAMP, Move, Program
from stsi_hil.safety import LimitMonitor, Limits, PreflightError, level_ceiling, preflight
from stsi_physics.profiles import load_system


def test_table_limits_from_profile():
    p = load_system("nbut")
    lim = Limits.for_table(p)
    assert lim.stroke == pytest.approx(0.125)
    assert lim.velocity == pytest.approx((500e-3 / 60) / (10 * 0.0254**2))  # rated flow / A
    assert lim.following_error == pytest.approx(0.025)


@pytest.mark.parametrize(
    "limit, kwargs",
    [
        ("stroke", dict(x=0.2)),
        ("following_error", dict(r=0.05, x=0.0)),
        ("acceleration", dict(a=100.0)),
        ("velocity", dict(v=5.0)),
    ],
)
def test_each_limit_trips(limit, kwargs):
    mon = LimitMonitor(
        Limits(stroke=0.1, velocity=1.0, acceleration=50.0, following_error=0.01), 1e-3
    )
    args = dict(t=1.0, r=0.0, x=0.0, a=0.0, saturated=False, v=0.0)
    args.update(kwargs)
    if "r" in kwargs and "x" not in kwargs:
        args["x"] = 0.0
    if limit != "following_error":
        args["r"] = args["x"]
    trip = mon.check(**args)
    assert trip is not None and trip.limit == limit


def test_saturation_must_last_before_it_trips():
    mon = LimitMonitor(Limits(saturation_time=0.1), 1e-3)
    trips = [mon.check(t=k * 1e-3, r=0, x=0, a=0, saturated=True, v=0) for k in range(200)]
    first = next(i for i, t in enumerate(trips) if t)
    assert 100 <= first <= 102


def test_feedback_timeout_counts_missing_frames():
    mon = LimitMonitor(Limits(feedback_timeout_cycles=3), 1e-3)
    assert mon.feedback_missing(0.001) is None
    # checking the held sample must not reset the run of missing feedback
    assert mon.check(t=0.001, r=0, x=0, a=0, saturated=False) is None
    assert mon.feedback_missing(0.002) is None
    assert mon.feedback_missing(0.003).limit == "feedback_timeout"
    mon.feedback_ok()
    assert mon.feedback_missing(0.004) is None


def _sine(f, amp, seconds, fs):
    t = np.arange(int(seconds * fs)) / fs
    return amp * np.sin(2 * np.pi * f * t)


def test_a_stop_tapers_the_program_through_its_own_motion_to_its_mean():
    # referee: the raised-cosine taper of the sine, written out here
    fs, f, amp, D = 1000.0, 3.0, 0.004, 1.0
    p = _sine(f, amp, 4.0, fs)
    prog = Program(p, fs, x0=0.01, extension=int(D * fs) + 2)
    k_stop = 1234
    r = np.array([prog.step() for _ in range(k_stop)])
    prog.stop(D)
    r = np.concatenate([r, [prog.step() for _ in range(3000)]])
    k = np.arange(r.size)
    s = np.clip((k - (k_stop - 1)) / (D * fs), 0, 1)
    w = np.where(k < k_stop, 1.0, 0.5 * (1 + np.cos(np.pi * s)))
    ext = np.concatenate([p, 2 * p[-1] - p[::-1][1:]])[: r.size]
    np.testing.assert_allclose(r, 0.01 + w * ext, atol=1e-12)
    # continuous in position and velocity at the switch; at the test's mean after D
    v = np.diff(r) * fs
    assert abs(v[k_stop] - v[k_stop - 2]) < 2 * amp * (2 * np.pi * f) ** 2 / fs
    assert prog.stopped and r[-1] == pytest.approx(0.01 + p.mean(), abs=1e-12)
    # never outside the test's own envelope; the acceleration at most the test's peak times
    # 1 + ẅ/ω² at the start of the window, π²/(2(ωD)²): 1.4 % for three periods
    assert np.max(np.abs(r - 0.01)) <= amp + 1e-12
    a = np.diff(v) * fs
    w_ = 2 * np.pi * f
    bound = amp * w_**2 * (1 + np.pi**2 / (2 * (w_ * D) ** 2))
    assert np.max(np.abs(a[k_stop:])) <= bound * 1.001


def test_the_feed_forward_derivatives_are_those_of_the_reference():
    fs = 1000.0
    prog = Program(_sine(2.0, 0.003, 6.0, fs), fs, extension=3002)
    rs, rds, rdds = [], [], []
    for k in range(5000):
        if k == 1500:
            prog.set_level(0.5, 0.8)
        if k == 2600:
            prog.hold(0.6)
        if k == 3500:
            prog.resume(0.6)
        if k == 4200:
            prog.stop(0.7)
        rs.append(prog.step())
        rds.append(prog.rd)
        rdds.append(prog.rdd)
    r, rd, rdd = map(np.asarray, (rs, rds, rdds))
    v = np.gradient(r, 1 / fs)
    assert np.max(np.abs(v - rd)[5:-5]) < 0.02 * np.max(np.abs(rd))
    a = np.gradient(v, 1 / fs)
    assert np.max(np.abs(a - rdd)[5:-5]) < 0.05 * np.max(np.abs(rdd))


def test_a_hold_freezes_at_the_running_mean_and_resume_continues():
    fs, f = 1000.0, 1.0
    p = _sine(f, 0.002, 10.0, fs) + 0.001  # a mean of 1 mm
    prog = Program(p, fs, running_mean_samples=int(fs / f))
    for _ in range(2000):
        prog.step()
    prog.hold(1.0)
    for _ in range(1200):
        prog.step()
    assert prog.held
    k_frozen = prog.k
    held = [prog.step() for _ in range(500)]
    assert prog.k == k_frozen and np.ptp(held) == 0.0
    assert held[0] == pytest.approx(0.001, abs=2e-5)  # a whole period's mean: the offset
    prog.resume(1.0)
    out = [prog.step() for _ in range(1500)]
    assert prog.k == k_frozen + 1500
    assert out[-1] == pytest.approx(p[k_frozen + 1499], abs=1e-12)  # back at full level


def test_a_test_that_ends_moving_is_continued_with_continuous_velocity():
    fs = 1000.0
    p = _sine(3.0, 0.002, 1.1, fs)  # ends mid-period, moving
    prog = Program(p, fs, extension=500)
    assert prog.ends_moving()
    r = np.array([prog.step() for _ in range(p.size + 100)])
    v = np.diff(r) * fs
    assert abs(v[p.size - 1] - v[p.size - 2]) < 1e-3
    periodic = Program(_sine(2.0, 0.001, 2.0, fs), fs, extension=400, period_samples=500)
    rp = np.array([periodic.step() for _ in range(2300)])
    np.testing.assert_allclose(rp[2000:2300], rp[1500:1800], atol=1e-15)


def test_a_return_move_keeps_its_velocity_and_acceleration_limits():
    # referee: the closed-form duration d/v + t_ramp of a move that reaches its speed,
    # with t_ramp = max(2v/a, MOVE_RAMP)
    T, vmax, amax = 1e-3, 0.01, 0.1
    m = Move(0.023, -0.004, velocity=vmax, acceleration=amax, period=T)
    r = [m.r]
    while not m.done:
        r.append(m.step())
    r = np.asarray(r)
    assert r[-1] == pytest.approx(-0.004, abs=1e-12)
    v = np.diff(r) / T
    a = np.diff(v) / T
    assert np.max(np.abs(v)) <= vmax * (1 + 1e-9)
    assert np.max(np.abs(a)) <= amax * (1 + 1e-6) + 1e-9
    ramp = max(2 * vmax / amax, MOVE_RAMP)
    assert m.duration == pytest.approx(0.027 / vmax + ramp, rel=1e-12)
    assert (r.size - 1) * T == pytest.approx(m.duration, abs=2 * T)
    # no jerk step: the acceleration starts and ends at zero
    assert abs(a[0]) < 1e-3 * amax and abs(a[-1]) < 1e-2 * amax
    # a short move never reaches the velocity limit: two ramps, 2·t_ramp
    short = Move(0.0, 0.0005, velocity=vmax, acceleration=amax, period=T)
    assert short.duration == pytest.approx(2 * ramp, rel=1e-12)
    # a fast table: the acceleration limit sets the ramp
    fast = Move(0.0, 1.5, velocity=0.5, acceleration=0.5, period=T)
    assert fast.duration == pytest.approx(1.5 / 0.5 + 2 * 0.5 / 0.5, rel=1e-12)


def test_a_halted_move_stops_within_its_braking_distance():
    T, vmax, amax = 1e-3, 0.01, 0.1
    m = Move(0.0, 0.05, velocity=vmax, acceleration=amax, period=T)
    for _ in range(2500):
        m.step()
    x_halt, v_halt = m.r, m.rd
    assert v_halt == pytest.approx(vmax)
    m.halt()
    r = [x_halt]
    while not m.done:
        r.append(m.step())
    tb = max(2 * vmax / amax, MOVE_RAMP)
    assert m.r == pytest.approx(x_halt + v_halt * tb / 2, abs=1e-9)
    a = np.diff(np.diff(r)) / T**2
    assert np.max(np.abs(a)) <= amax * (1 + 1e-6)


def test_preflight_refuses_over_stroke_naming_limit_time_value():
    fs = 1000.0
    t = np.arange(0, 2, 1 / fs)
    r = 0.2 * np.sin(2 * np.pi * 0.5 * t)  # 200 mm on a ±125 mm table
    with pytest.raises(PreflightError, match=r"stroke limit at t = 0\.500 s: 0\.2 m > 0\.125 m"):
        preflight(r, fs, Limits.for_table(load_system("nbut")))


def test_preflight_refuses_too_fast_and_reports_use():
    fs = 1000.0
    t = np.arange(0, 2, 1 / fs)
    lim = Limits(stroke=0.125, velocity=0.5, acceleration=math.inf)
    ok = preflight(0.001 * np.sin(2 * np.pi * 5 * t), fs, lim)
    assert ok["velocity_used"] == pytest.approx(0.001 * 2 * np.pi * 5 / 0.5, rel=1e-3)
    with pytest.raises(PreflightError, match="velocity limit"):
        preflight(0.02 * np.sin(2 * np.pi * 5 * t), fs, lim)


def test_a_test_profile_can_only_tighten_table_limits():
    p = load_system("nbut")
    lim = Limits.for_table(p, stroke=0.5, following_error=0.001, saturation_time=2.0)
    assert lim.stroke == pytest.approx(0.125)  # not loosened to 0.5 m
    assert lim.following_error == pytest.approx(0.001)
    assert lim.saturation_time == pytest.approx(0.5)


def test_level_ceiling_is_the_first_limit_the_scaled_test_meets():
    fs = 1000.0
    p = _sine(5.0, 0.002, 2.0, fs)  # 2 mm, 63 mm/s, 2 m/s² peaks
    lim = Limits(stroke=0.125, velocity=0.1, acceleration=5.0)
    # velocity binds: 0.1 / (0.002·2π·5)
    assert level_ceiling(p, fs, lim) == pytest.approx(0.1 / (0.002 * 2 * np.pi * 5), rel=2e-3)
    # about a table standing at 120 mm, the stroke binds: 5 mm of room for 2 mm
    roomy = Limits(stroke=0.125, velocity=1.0)
    assert level_ceiling(p, fs, roomy, x0=0.120) == pytest.approx(2.5, rel=1e-3)


def test_stroke_check_counts_the_braking_distance():
    mon = LimitMonitor(Limits(stroke=0.125, acceleration=10.0), 1e-3)
    # at 0.110 m moving outward at 1 m/s the table needs 0.05 m more to stop: trip now
    trip = mon.check(t=0.0, r=0.110, x=0.110, a=0.0, saturated=False, v=1.0)
    assert trip is not None and trip.limit == "stroke"
    # the same place moving inward is fine
    assert (
        LimitMonitor(Limits(stroke=0.125, acceleration=10.0), 1e-3).check(
            t=0.0, r=0.110, x=0.110, a=0.0, saturated=False, v=-1.0
        )
        is None
    )
