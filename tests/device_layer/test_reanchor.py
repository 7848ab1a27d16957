"""The own-protocol driver re-anchors its cycle numbering on the device's heartbeat.

Real time: the driver unwraps the 8-bit feedback cycle around its reference (the newest
cycle plus the periods since, bounded at ``_MAX_LEAD_PERIODS``). A device whose cycle
counter goes back (it restarted its clock) sends feedback the driver numbers wrongly, by
a whole 8-bit wrap; the heartbeat's 16-bit cycle then lies more than
``_REANCHOR_PERIODS`` behind the feedback's number and the driver takes the device's
number. What a user relies on: after the re-anchor the device takes the loop's commands
again (it reads none as "not yet reached"), and it stays ARMED, its watchdog untripped.

The jump is real: the simulated device's own cycle counter is set back while it runs. The
referee is the device's command counters and state, which share no code with the
driver's cycle reference.
"""

from __future__ import annotations

import time
import uuid

import pytest

from drivers import open_device
from drivers.can_driver import CanLink
from drivers.protocol import CONTROLLER_IDS
from drivers.reports import DeviceState
from sim_backend.device import SimulatedServoController
from stsi_physics.profiles import load_system

RATE = 1000.0
#: loop cycles after the re-anchor before the device's counters are taken: the commands
#: sent in the old numbering before it may still be on their way
SETTLE = 20


@pytest.mark.parametrize("back", [300, 700, 1500])
def test_a_device_cycle_that_goes_back_is_re_anchored_and_commands_are_taken(back):
    params = load_system("nbut", "nbut-sdof")
    channel = f"reanchor-{uuid.uuid4().hex[:8]}"
    link = CanLink("virtual", channel, receive=CONTROLLER_IDS)
    # a heartbeat every 5 ms: the re-anchor comes within a few periods; the watchdog at 200
    # periods rides out a shared machine's stalls (without the re-anchor every command is
    # "not yet reached" and it fires anyway)
    sim = SimulatedServoController(
        link, params, clock="realtime", rate=RATE, heartbeat_interval=0.005, watchdog_periods=200
    ).start()
    try:
        with open_device(f"can:virtual:{channel}") as dev:
            dev.arm()
            fb = dev.recv_feedback()
            n, jumped, after, seen = 0, False, None, None
            deadline = time.monotonic() + 15.0
            resyncs0 = dev.stats.resyncs
            while time.monotonic() < deadline and n < 1500:
                dev.send_command(fb.cycle, 0.0)
                try:
                    fb = dev.recv_feedback(fb.cycle + 1, timeout=0.05)
                except Exception:  # feedback dropped as stale until the re-anchor
                    pass
                n += 1
                if n == 300 and not jumped:
                    sim.cycle -= back  # the device's clock restarts further back
                    jumped = True
                if jumped and seen is None and dev.stats.resyncs > resyncs0:
                    seen = n
                if seen is not None and after is None and n >= seen + SETTLE:
                    # the commands in flight when the driver re-anchored have arrived
                    after = (sim.stats.commands, sim.stats.commands_future, n)
            state = sim.state
            st = sim.stats
            resyncs = dev.stats.resyncs - resyncs0
            dev.disarm()
    finally:
        sim.close()
    assert resyncs >= 1, "the driver never re-anchored"
    assert after is not None
    taken = st.commands - after[0]
    loops = n - after[2]
    # the device took the loop's commands after the re-anchor (a soft real-time loop on
    # a shared machine misses some: late, not "future"), read none as not yet reached, and
    # never tripped its watchdog
    assert st.commands_future - after[1] == 0, st
    assert taken >= loops // 2, (taken, loops)
    assert state == DeviceState.ARMED, (state, sim.fault_code)
