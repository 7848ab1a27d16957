"""The simulated servo controller: real-time clock, device-side interlocks, determinism,
and the driver over a named ``can:virtual`` channel."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from device_layer.drivertools import run_p_loop, wait_for
from drivers import DeviceState, FaultCode, open_device
from drivers.can_driver import CanLink
from drivers.link import DirectLink, MemoryLink
from drivers.protocol import COMMAND, CONTROL, CONTROLLER_IDS
from drivers.stsi_device import LinkDevice
from sim_backend.device import FaultInjection, SimulatedServoController
from stsi_hil.errors import ModelError


def _codes(dev):
    return [f.code for f in dev.faults if f.source == "device"]


def test_realtime_plant_runs_on_its_own_clock(sim_device):
    dev = sim_device("clock=realtime")
    assert not dev.lockstep
    first = dev.recv_feedback()
    later = dev.recv_feedback(first.cycle + 20, timeout=2.0)
    while later.cycle < first.cycle + 20:  # no command needed: the device ticks anyway
        later = dev.recv_feedback(later.cycle + 1, timeout=2.0)
    assert later.cycle >= first.cycle + 20
    assert later.timestamp == pytest.approx(later.cycle * 1e-3)


def test_realtime_watchdog_fires_when_the_controller_is_silent(sim_device):
    dev = sim_device("clock=realtime&watchdog=5")
    dev.arm()
    assert wait_for(lambda: "WATCHDOG" in _codes(dev), dev, timeout=5.0)
    assert wait_for(lambda: dev.state == DeviceState.FAULT, dev)
    fault = next(f for f in dev.faults if f.code == "WATCHDOG")
    assert fault.detail >= 5
    assert dev.simulator.stats.commands_missed >= 5
    assert dev.stats.commands_held >= 1  # the feedback status told the driver too


def test_realtime_loop_tracks_the_reference(sim_device, p_gain):
    # generous watchdog: this checks the loop, not the machine's scheduling
    dev = sim_device("clock=realtime&watchdog=500")
    dev.arm()
    fb = dev.recv_feedback()
    start = fb.cycle
    tail = []
    while fb.cycle < start + 600:
        dev.send_command(fb.cycle, p_gain * (0.005 - fb.table_displacement))
        fb = dev.recv_feedback(fb.cycle + 1, timeout=2.0)
        if fb.cycle >= start + 400:
            tail.append(fb.table_displacement)
    assert fb.state == DeviceState.ARMED
    # late commands are held, so the transient varies from run to run; the level does not
    assert np.mean(tail) == pytest.approx(0.005, rel=0.1)
    sim = dev.simulator.stats
    assert sim.commands > 0 and sim.ticks >= 600


def test_lockstep_is_deterministic(transport, p_gain):
    ref = 0.003 * np.sin(np.arange(200) * 0.05)
    runs = []
    for _ in range(2):
        with open_device(f"sim:nbut?specimen=nbut-sdof&transport={transport}") as dev:
            dev.arm()
            runs.append(
                [
                    (f.cycle, f.table_displacement, f.load_pressure)
                    for f in run_p_loop(dev, p_gain, ref)
                ]
            )
    assert runs[0] == runs[1]


def test_stroke_limit_faults_the_device(sim_device):
    dev = sim_device()
    dev.arm()
    fb = dev.recv_feedback()
    for _ in range(400):  # full opening: 1.3 m/s, past +/-125 mm in about 0.1 s
        dev.send_command(fb.cycle, 1.0)
        fb = dev.recv_feedback(fb.cycle + 1)
        if fb.state != DeviceState.ARMED:
            break
    assert fb.state == DeviceState.FAULT
    assert "STROKE_LIMIT" in _codes(dev)
    assert abs(fb.table_displacement) > 0.125


def test_device_faults_on_a_run_of_corrupted_commands():
    channel = f"t-{uuid.uuid4().hex[:8]}"
    from stsi_physics.profiles import load_system

    sim = SimulatedServoController(
        CanLink("virtual", channel, receive=CONTROLLER_IDS), load_system("nbut"), max_bad_run=3
    ).start()
    try:
        with open_device(f"can:virtual:{channel}") as dev, CanLink("virtual", channel) as noise:
            dev.arm()
            bad = bytearray(COMMAND.pack((0, 0.5, 0), 0))
            bad[7] ^= 0xFF
            for _ in range(3):
                noise.send(COMMAND.frame_id, bytes(bad))
            assert wait_for(lambda: dev.state == DeviceState.FAULT, dev)
            assert dev.heartbeat.fault_code == FaultCode.LINK
            assert sim.stats.corrupted == 3
    finally:
        sim.close()


def test_can_virtual_url_reaches_a_device_on_a_named_channel(p_gain):
    from stsi_physics.profiles import load_system

    channel = f"bench-{uuid.uuid4().hex[:8]}"
    link = CanLink("virtual", channel, receive=CONTROLLER_IDS)
    with SimulatedServoController(link, load_system("nbut", "nbut-sdof")).start() as sim:
        with open_device(f"can:virtual:{channel}?max_bad_run=3") as dev:
            dev.arm()
            fbs = run_p_loop(dev, p_gain, [0.002] * 400)
            assert fbs[-1].table_displacement == pytest.approx(0.002, abs=2e-4)
            assert sim.stats.commands == 400


def test_injection_options_are_validated():
    with pytest.raises(ModelError, match="probability"):
        FaultInjection(drop=1.5)
    with pytest.raises(ModelError, match="unknown channel"):
        FaultInjection(stuck="temperature")


def test_rate_outside_the_heartbeat_field_is_refused():
    from stsi_physics.profiles import load_system

    with CanLink("virtual", "rate-check") as link, pytest.raises(ModelError, match="245 Hz"):
        SimulatedServoController(link, load_system("nbut"), rate=100.0)


def test_pressure_and_spool_faults_reach_the_feedback(sim_device, p_gain):
    # the driver's own checks cover displacement and acceleration; these two are for the
    # controller's interlocks, so they must show on the wire as injected
    dev = sim_device("stuck=load_pressure&stuck_at=50")
    dev.arm()
    fbs = run_p_loop(dev, p_gain, 0.003 * np.sin(np.arange(200) * 0.05))
    after = {f.load_pressure for f in fbs if f.cycle >= 50}
    assert len(after) == 1 and len({f.load_pressure for f in fbs}) > 10
    dev.close()
    dev = sim_device("spike=spool&spike_every=40&spike_size=0.5")
    dev.arm()
    fbs = run_p_loop(dev, p_gain, [0.002] * 200)
    jumps = [f.cycle for a, f in zip(fbs, fbs[1:]) if f.spool - a.spool > 0.4]
    assert jumps == [40, 80, 120, 160, 200]


def _after_commands_stop(dev, u: float, n_cmd: int = 40, n_after: int = 320):
    """Arm, send ``u`` for ``n_cmd`` cycles, then nothing: the feedback of the cycles after
    the last command (cycle − last command's cycle, spool, displacement, held)."""
    dev.arm()
    fb = dev.recv_feedback(timeout=2.0)
    taken = 0  # feedbacks saying the device took our previous command
    while taken < n_cmd:
        dev.send_command(fb.cycle, u)
        fb = dev.recv_feedback(fb.cycle + 1, timeout=2.0)
        taken += fb.state == DeviceState.ARMED and not fb.command_held
    last = fb.cycle - 1
    out = []
    while fb.cycle < last + n_after:
        fb = dev.recv_feedback(fb.cycle + 1, timeout=2.0)
        out.append((fb.cycle - last, fb.spool, fb.table_displacement, fb.command_held))
    assert fb.state == DeviceState.ARMED  # the watchdog (500) has not acted
    return out


def _at(out, k):
    return next(row for row in out if row[0] >= k)


def _travel(out, k0):
    """m the table travelled from ``k0`` cycles after the last command to the end."""
    return abs(out[-1][2] - _at(out, k0)[2])


@pytest.mark.parametrize("hold,ramp", [(2, 10), (0, 5), (5, 20)])
def test_realtime_command_loss_holds_then_ramps_the_valve_to_centre(sim_device, hold, ramp):
    """docs/protocol.md §7: commands that stop arriving are held for ``command_hold``
    ticks, then the valve command ramps linearly to zero over ``command_ramp`` ticks, and
    the table stops where it is. Judged by kinematics against the same device with no
    ramp (``command_ramp=0``: held until the watchdog), whose table runs on at the
    commanded velocity."""
    u = 0.02
    held_on = _after_commands_stop(sim_device("clock=realtime&watchdog=500&command_ramp=0"), u)
    dev = sim_device(f"clock=realtime&watchdog=500&command_hold={hold}&command_ramp={ramp}")
    out = _after_commands_stop(dev, u)
    done = hold + ramp + 12  # the ramp, plus the valve's own lag (a few ms) settled
    _, s_done, _, held = _at(out, done)
    assert held  # the feedback says the device is not taking our commands
    assert abs(s_done) < 0.05 * u, out[:done]
    assert _at(held_on, done)[1] == pytest.approx(u, rel=0.1)  # no ramp: still open
    # over the next ~0.3 s: held open, the table runs on at ≈ 18 mm/s (≈ 5 mm); centred,
    # it only settles on the oil column and the specimen (a few tenths of a mm)
    on, stop = _travel(held_on, done), _travel(out, done)
    assert on > 2e-3, f"{on * 1e3:.2f} mm"
    assert stop < 0.15 * on, f"{stop * 1e3:.3f} mm vs {on * 1e3:.3f} mm held open"


@pytest.mark.parametrize("pair", [DirectLink.pair, MemoryLink.pair], ids=["handed", "threaded"])
def test_short_frames_to_an_owned_device_are_corrupted_frames_not_its_death(pair, params):
    """A COMMAND or CONTROL frame of fewer than 8 bytes, sent to a device that has an
    owner, counts as corrupted; the device answers the next good command as before (it
    used to read the session or owner bytes of the short frame and die of it)."""
    device_end, controller_end = pair("test (device)", "test (controller)")
    dev = LinkDevice("test", lambda: controller_end, max_bad_run=8)
    sim = SimulatedServoController(device_end, params).start()
    try:
        dev.open()
        dev.arm()
        fb = dev.recv_feedback()
        controller_end.send(COMMAND.frame_id, bytes(3))
        controller_end.send(CONTROL.frame_id, bytes(2))
        for _ in range(5):
            dev.send_command(fb.cycle, 0.0)
            fb = dev.recv_feedback(fb.cycle + 1, timeout=2.0)
        assert sim.error is None
        assert sim.stats.corrupted >= 2
    finally:
        dev.close()
        sim.close()
