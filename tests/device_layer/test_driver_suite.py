"""The driver suite: every test runs over the in-process link of ``sim:`` devices, the CAN
driver (python-can ``virtual``) and the serial driver (a real pty pair), against the
simulated servo controller in lockstep."""

from __future__ import annotations

import gc
import math
import warnings

import numpy as np
import pytest

from device_layer.drivertools import run_p_loop, wait_for
from drivers import (
    DeviceState,
    DriverFaultError,
    DriverStateError,
    DriverTimeoutError,
    DriverValueError,
    FaultCode,
    open_device,
)
from sim_backend.device import FaultInjection
from sim_backend.plant import simulate_closed_loop


def _codes(dev, source=None):
    return [f.code for f in dev.faults if source is None or f.source == source]


def test_open_answers_with_the_device_clock(sim_device):
    dev = sim_device()
    hb = dev.heartbeat
    assert hb is not None and dev.online
    assert hb.state == DeviceState.DISARMED and hb.fault_code == FaultCode.NONE
    assert dev.lockstep and hb.lockstep
    assert dev.period == pytest.approx(1e-3)
    assert dev.ping().state == DeviceState.DISARMED


def test_closed_loop_through_the_bus_equals_the_offline_digital_loop(sim_device, params, p_gain):
    # independent construction: the plant module's own offline loop (sample x_k, command
    # u_k = Kc (r_k - x_k) held from t_{k+1}); the bus adds only the wire quantization
    n = 400
    t = np.arange(n) * 1e-3
    ref = 0.01 * np.sin(2 * np.pi * 3.0 * t) + 0.004 * (t > 0.1)
    dev = sim_device()
    dev.arm()
    fbs = run_p_loop(dev, p_gain, ref)
    offline = simulate_closed_loop(params, ref)
    x = np.array([f.table_displacement for f in fbs[:n]])
    a = np.array([f.table_acceleration for f in fbs[:n]])
    pl = np.array([f.load_pressure for f in fbs[:n]])
    assert [f.cycle for f in fbs] == list(range(n + 1))
    assert np.array([f.timestamp for f in fbs[:n]]) == pytest.approx(offline["time"])
    assert np.max(np.abs(x - offline["table_displacement"])) < 5e-6
    assert np.max(np.abs(a - offline["table_acceleration"])) < 0.05
    assert np.max(np.abs(pl - offline["load_pressure"])) < 5e4
    # a one-period timing error would be far outside these bounds
    shifted = offline["table_displacement"][1:] - x[:-1]
    assert np.max(np.abs(shifted)) > 50 * np.max(np.abs(x - offline["table_displacement"]))
    assert dev.stats.lost == dev.stats.corrupted == dev.stats.late == 0


def test_disarmed_device_refuses_to_move(sim_device):
    dev = sim_device()
    fb = dev.recv_feedback()
    for _ in range(50):
        dev.send_command(fb.cycle, 0.5)
        fb = dev.recv_feedback(fb.cycle + 1)
        assert fb.command_refused and fb.state == DeviceState.DISARMED
        assert fb.spool == 0.0 and fb.table_displacement == 0.0 and fb.load_pressure == 0.0
    assert dev.stats.commands_refused == 50
    assert dev.simulator.stats.commands_refused == 50


def test_arm_moves_the_table_and_disarm_closes_the_valve(sim_device):
    dev = sim_device()
    dev.arm()
    assert dev.state == DeviceState.ARMED
    fb = dev.recv_feedback()
    if fb.state != DeviceState.ARMED:  # sampled before the arm took effect: take the next one
        dev.send_command(fb.cycle, 0.0)
        fb = dev.recv_feedback(fb.cycle + 1)
    assert fb.state == DeviceState.ARMED
    for _ in range(30):
        dev.send_command(fb.cycle, 0.02)
        fb = dev.recv_feedback(fb.cycle + 1)
    assert fb.spool == pytest.approx(0.02, abs=2e-4)
    assert fb.table_displacement > 0
    dev.disarm()
    assert dev.state == DeviceState.DISARMED
    for _ in range(30):  # commands keep the lockstep clock going; the valve must close
        dev.send_command(fb.cycle, 0.02)
        fb = dev.recv_feedback(fb.cycle + 1)
    assert fb.spool == pytest.approx(0.0, abs=1e-4) and fb.command_refused


def test_estop_latches_until_reset(sim_device):
    dev = sim_device()
    dev.arm()
    assert dev.estop() is True
    assert dev.state == DeviceState.ESTOP
    assert "ESTOP" in _codes(dev, "device")
    with pytest.raises(DriverStateError, match="refused ARM"):
        dev.arm()
    dev.reset()
    assert dev.state == DeviceState.DISARMED
    dev.arm()
    assert dev.state == DeviceState.ARMED


def _loop_with(dev, gain, n=300):
    return run_p_loop(dev, gain, 0.005 * np.sin(2 * np.pi * 2.0 * np.arange(n) * 1e-3))


FRAME_FAULTS = {
    # injected option -> the driver counter that must report it
    "drop=0.03": "lost",
    "duplicate=0.05": "repeated",
    "corrupt=0.03": "corrupted",
    "delay=0.03": "late",
    "command_drop=0.03": "retransmissions",
}


@pytest.mark.parametrize("option", sorted(FRAME_FAULTS))
def test_frame_fault_injection_is_detected_and_survived(sim_device, p_gain, option):
    dev = sim_device(f"seed=7&{option}", retry_interval=0.01)
    dev.arm()
    fbs = _loop_with(dev, p_gain)
    injected = dev.simulator.stats.injected
    kind = option.split("=")[0]
    assert injected.get(kind, 0) > 0
    counter = FRAME_FAULTS[option]
    # the last injected frames may still be in flight: process what arrives before comparing
    need = injected[kind] * (0.5 if counter == "lost" else 1)
    assert wait_for(lambda: getattr(dev.stats, counter) >= need, dev, timeout=2.0), (
        getattr(dev.stats, counter),
        need,
    )
    # lockstep retries make the loop whole: every cycle arrives, in order
    assert [f.cycle for f in fbs] == list(range(len(fbs)))
    assert dev.link_fault is None


def test_sensor_faults_are_detected_by_the_driver(sim_device, p_gain):
    for query, counter, code in (
        ("stuck=table_displacement&stuck_at=100", "stuck", "STUCK_SENSOR"),
        ("spike=table_displacement&spike_every=70", "implausible", "IMPLAUSIBLE_FEEDBACK"),
        ("spike=table_acceleration&spike_every=70", "implausible", "IMPLAUSIBLE_FEEDBACK"),
    ):
        dev = sim_device(query)
        dev.arm()
        _loop_with(dev, p_gain)
        assert getattr(dev.stats, counter) >= 1, query
        assert code in _codes(dev, "driver"), query
        if "spike" in query:
            assert dev.stats.implausible == dev.simulator.stats.injected["spike"]
        dev.close()


def test_clean_run_raises_no_plausibility_alarm(sim_device, p_gain):
    dev = sim_device("effects=typical&seed=3")  # sensor noise, friction, valve law
    dev.arm()
    _loop_with(dev, p_gain, n=600)
    assert dev.stats.implausible == 0 and dev.stats.stuck == 0
    assert _codes(dev) == []


def test_supply_pressure_loss_faults_the_device_and_blocks_arming(sim_device, p_gain):
    dev = sim_device("supply_loss_at=100")
    dev.arm()
    fbs = _loop_with(dev, p_gain, n=250)
    assert "SUPPLY_PRESSURE" in _codes(dev, "device")
    assert fbs[-1].state == DeviceState.FAULT and fbs[-1].supply_low
    assert fbs[-1].spool == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(DriverStateError, match="FAULT"):
        dev.arm()
    with pytest.raises(DriverStateError, match="REFUSED_INTERLOCK"):
        dev.reset()


def test_a_run_of_bad_frames_latches_a_link_fault_and_disarms(sim_device, p_gain):
    dev = sim_device(max_bad_run=4)
    sim = dev.simulator
    dev.arm()
    fb = run_p_loop(dev, p_gain, [0.001] * 10)[-1]
    sim.faults = FaultInjection(corrupt=1.0, seed=1)
    with pytest.raises(DriverFaultError, match="link fault: 4 bad frames in a row"):
        for _ in range(20):
            dev.send_command(fb.cycle, 0.01)
            fb = dev.recv_feedback(fb.cycle + 1, timeout=2.0)
    assert dev.link_fault is not None and dev.link_fault.code == "LINK_ERRORS"
    assert dev.stats.corrupted >= 4
    with pytest.raises(DriverFaultError):
        dev.send_command(fb.cycle, 0.01)
    # the driver told the device to close the valve
    assert wait_for(lambda: sim.state == DeviceState.DISARMED, dev)
    sim.faults = FaultInjection()
    dev.reset()
    assert dev.link_fault is None
    dev.arm()


def test_watchdog_fires_on_command_loss(sim_device, p_gain):
    dev = sim_device("lockstep_timeout=0.2")
    dev.arm()
    fb = run_p_loop(dev, p_gain, [0.002] * 20)[-1]
    assert fb.spool != 0.0
    # the controller goes silent: the device must close the valve by itself
    # the FAULT frame and the next heartbeat arrive separately: wait for both
    assert wait_for(
        lambda: (
            "WATCHDOG" in _codes(dev, "device") and dev.heartbeat.fault_code == FaultCode.WATCHDOG
        ),
        dev,
        timeout=5.0,
    )
    assert dev.state == DeviceState.FAULT
    assert dev.simulator._u_held == 0.0
    dev.send_command(fb.cycle, 0.5)
    fb = dev.recv_feedback(fb.cycle + 1)
    assert fb.state == DeviceState.FAULT and fb.command_refused
    dev.reset()
    dev.arm()


def test_watchdog_fires_when_commands_are_lost_on_the_way(sim_device, p_gain):
    dev = sim_device("lockstep_timeout=0.2")
    dev.arm()
    fb = run_p_loop(dev, p_gain, [0.002] * 20)[-1]
    dev.simulator.faults = FaultInjection(command_drop=1.0)
    dev.send_command(fb.cycle, 0.01)
    with pytest.raises(DriverTimeoutError, match=f"feedback for cycle {fb.cycle + 1}"):
        dev.recv_feedback(fb.cycle + 1, timeout=0.5)
    assert dev.stats.retransmissions >= 1
    dev.simulator.faults = FaultInjection()
    assert wait_for(lambda: dev.state == DeviceState.FAULT, dev)
    assert "WATCHDOG" in _codes(dev, "device")


def test_command_values_are_checked_and_saturated(sim_device):
    dev = sim_device()
    dev.arm()
    fb = dev.recv_feedback()
    for bad in (math.nan, math.inf, "open"):
        with pytest.raises(DriverValueError, match=f"cycle {fb.cycle}"):
            dev.send_command(fb.cycle, bad)
    for _ in range(20):
        dev.send_command(fb.cycle, 3.0)
        fb = dev.recv_feedback(fb.cycle + 1)
    assert dev.stats.commands_clamped == 20
    assert fb.spool == pytest.approx(1.0, abs=1e-3)


def test_recv_feedback_times_out_with_a_clear_message(sim_device):
    dev = sim_device()
    fb = dev.recv_feedback()
    with pytest.raises(
        DriverTimeoutError,
        match=rf"no feedback for cycle {fb.cycle + 1} within 0.05 s \(device DISARMED",
    ):
        dev.recv_feedback(fb.cycle + 1, timeout=0.05)  # no command sent: no tick


def test_lifecycle_close_is_idempotent_and_closed_devices_refuse(sim_device):
    dev = sim_device()
    dev.arm()
    sim = dev.simulator
    dev.close()
    dev.close()
    assert dev.closed and sim._closed
    with pytest.raises(DriverStateError, match="closed"):
        dev.send_command(0, 0.0)
    with pytest.raises(DriverStateError, match="closed"):
        dev.recv_feedback()
    with pytest.raises(DriverStateError, match="closed"):
        dev.arm()


def test_a_device_left_open_warns_when_collected(transport):
    dev = open_device(f"sim:nbut?transport={transport}")
    sim = dev.simulator
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del dev
        gc.collect()
    assert any(issubclass(w.category, ResourceWarning) for w in caught)
    assert sim._closed


def test_with_block_opens_and_closes(transport):
    with open_device(f"sim:nbut?transport={transport}") as dev:
        assert dev.online
    assert dev.closed


def test_device_disarmed_on_close(sim_device):
    dev = sim_device()
    dev.arm()
    sim = dev.simulator
    sim_link_open = not sim.link.closed
    dev._owned.clear()  # keep the simulator running to see what it was told
    dev.close()
    try:
        assert sim_link_open
        assert _wait_state(sim, DeviceState.DISARMED)
    finally:
        sim.close()


def _wait_state(sim, state, timeout=3.0):
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sim.state == state:
            return True
        time.sleep(0.005)
    return False


def test_estop_from_another_thread_stops_a_running_loop(sim_device, p_gain):
    import threading

    dev = sim_device()
    dev.arm()
    fb = run_p_loop(dev, p_gain, [0.002] * 20)[-1]
    confirmed = []
    t = threading.Thread(target=lambda: confirmed.append(dev.estop(timeout=2.0)))
    t.start()
    states = []
    for _ in range(5000):  # the loop thread keeps running and processing frames
        dev.send_command(fb.cycle, 0.01)
        fb = dev.recv_feedback(fb.cycle + 1)
        states.append(fb.state)
        if fb.state == DeviceState.ESTOP and not t.is_alive():
            break
    t.join()
    assert confirmed == [True] and states[-1] == DeviceState.ESTOP
    for _ in range(20):
        dev.send_command(fb.cycle, 0.01)
        fb = dev.recv_feedback(fb.cycle + 1)
    assert fb.command_refused and fb.spool == pytest.approx(0.0, abs=1e-4)
