"""The real-time loop's deadline pacer (stsi_hil.run.pacing).

The referee for the grid is arithmetic on the clock done here (deadlines t0 + j·T, a
stall of a known length), not the pacer's own bookkeeping; no timing is asserted beyond
"never before the deadline" and skip counts whose margins are half a period.
"""

from __future__ import annotations

import math
import sys
import time

import pytest

from drivers.registry import open_device
from stsi_hil import rtcheck
from stsi_hil.controller import Controller
from stsi_hil.run.pacing import DEFAULT, LEGACY, DeadlinePacer
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system


def _sleep_until(t: float) -> None:
    while (dt := t - time.monotonic()) > 0:
        time.sleep(dt)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_wait_never_ends_before_its_deadline(compiled):
    T = 2e-3
    pacer = DeadlinePacer(T, DEFAULT.with_(compiled_wait=compiled))
    t0 = time.monotonic()
    pacer.start(t0)
    ends = []
    for _ in range(40):
        pacer.wait()
        ends.append(time.monotonic())
    # each wait j ends at or after its deadline, on the grid t0 + j·T of the skipped-to one
    j = 1
    for t in ends:
        d = t0 + j * T
        assert t >= d
        j = max(j + 1, math.floor((t - t0) / T) + 1)
    assert pacer.wakeups == 40
    assert pacer.stats()["deadlines"] == 40 + pacer.skipped


@pytest.mark.parametrize("options", [DEFAULT, DEFAULT.with_(compiled_wait=False)])
def test_a_stall_skips_the_deadlines_it_missed_and_counts_them_missed(options):
    T = 0.1
    pacer = DeadlinePacer(T, options)
    t0 = time.monotonic()
    pacer.start(t0)
    _sleep_until(t0 + 3.5 * T)  # a stall: deadlines t0+T … t0+3T have passed
    late = pacer.wait()
    assert 2.5 * T <= late < 3.0 * T
    # t0+2T and t0+3T were never served: skipped; the next cycle is at t0+4T
    assert pacer.skipped == 2
    pacer.wait()
    t = time.monotonic()
    assert t >= t0 + 4 * T
    assert t < t0 + 4.5 * T  # not at t0+5T: nothing more was skipped
    assert pacer.skipped == 2
    # 4 deadlines, one met (the second wait, unless this machine stalled it too)
    assert pacer.stats()["deadlines"] == 4
    assert pacer.fraction_within(0.2 * T) <= 0.25


def test_the_old_scheduler_runs_the_late_cycles_back_to_back():
    T = 0.1
    pacer = DeadlinePacer(T, LEGACY)
    t0 = time.monotonic()
    pacer.start(t0)
    _sleep_until(t0 + 3.5 * T)
    pacer.wait()
    late = pacer.wait()  # the deadline t0+2T: already 1.5 periods past, no sleep
    assert late >= 1.5 * T
    assert pacer.skipped == 0


def test_the_session_restores_the_switch_interval_and_timer_slack():
    before = sys.getswitchinterval()
    slack = rtcheck.timer_slack(None)
    pacer = DeadlinePacer(1e-3, DEFAULT.with_(switch_interval=2e-4, timer_slack_ns=1))
    with pacer.session():
        assert sys.getswitchinterval() == pytest.approx(2e-4)
        if slack is not None:  # Linux
            assert rtcheck.timer_slack(None) == 1
            assert pacer.granted["timer_slack_ns"] == 1
    assert sys.getswitchinterval() == before
    assert rtcheck.timer_slack(None) == slack


def test_a_host_paced_run_waits_once_per_cycle_and_reports_every_deadline(tmp_path):
    prof = tmp_path / "rt.toml"
    prof.write_text("""
[test]
kind = "sine_dwell"
[signal]
frequency = { value = 2, unit = "Hz" }
amplitude = { value = 1, unit = "mm" }
duration = { value = 1, unit = "s" }
ramp_in = { value = 0.2, unit = "s" }
[controller]
loop_rate = { value = 1000, unit = "Hz" }
""")
    p = load_system("nbut", "nbut-sdof")
    with open_device("sim:nbut?specimen=nbut-sdof") as dev:
        assert dev.lockstep
        c = Controller(dev, p, load_test_profile(prof), run_path=tmp_path / "r.h5", realtime=True)
        res = c.run()
    loop = res.loop
    assert res.state == "COMPLETE"
    # every cycle (one run-log row each) ended waiting for one deadline
    assert loop["wakeups"] == res.samples
    assert loop["deadlines"] == loop["skipped_deadlines"] + loop["wakeups"]
    assert 0.0 <= loop["within_100us"] <= loop["wakeups_within_100us"] <= 1.0
    assert loop["gc"] == "frozen and disabled during the run"
    assert "wait" in loop and "spin_cpu_share" in loop
