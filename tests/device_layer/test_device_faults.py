"""The fault reports every backend hands the loop: ``Device.take_faults()`` gives each
report once, in order, with a marker when the history overflowed; a CANopen feedback
timeout names the EMCY that explains it (the SYNC-loss trip's cause)."""

from __future__ import annotations

import numpy as np
import pytest

from device_layer.drivertools import wait_for
from drivers import DeviceState, DriverTimeoutError, open_device
from drivers.device import FAULT_HISTORY

CANOPEN = "sim-canopen:nbut?specimen=nbut-sdof"
OWN = "sim:nbut?specimen=nbut-sdof"


def _loop_until_silent(dev, gain: float, n: int) -> DriverTimeoutError | None:
    """A P loop about rest for up to ``n`` cycles; the timeout that ended it, if any."""
    fb = dev.recv_feedback()
    for _ in range(n):
        dev.send_command(fb.cycle, -gain * fb.table_displacement)
        try:
            fb = dev.recv_feedback(fb.cycle + 1, timeout=0.6)
        except DriverTimeoutError as err:
            return err
    return None


def test_sync_loss_cause_reaches_take_faults_and_the_timeout_message(p_gain):
    with open_device(f"{CANOPEN}&sync_loss_at=60&sync_timeout=0.2") as dev:
        assert dev.take_faults() == ()  # a clean connection reports nothing
        dev.arm()
        err = _loop_until_silent(dev, p_gain, 200)
        # the loop stops on a missing feedback; the driver names the node's EMCY with it
        assert err is not None
        assert "node 32: EMCY 0x8100" in str(err), str(err)
        dev.disarm()
        new = dev.take_faults()
        codes = [f.code for f in new]
        assert "EMCY_8100" in codes, codes
        emcy = new[codes.index("EMCY_8100")]
        assert emcy.source == "device" and "node 32" in emcy.message
        # handed out once; the history still has it
        assert dev.take_faults() == ()
        assert emcy in dev.faults


def test_take_faults_gives_each_report_once_in_order(p_gain):
    # the own protocol: a supply collapse faults the device (FAULT frame + heartbeat)
    with open_device(f"{OWN}&supply_loss_at=100&supply_decay=0.005") as dev:
        dev.arm()
        seen = []
        fb = dev.recv_feedback()
        for _ in range(300):
            dev.send_command(fb.cycle, 0.0)
            fb = dev.recv_feedback(fb.cycle + 1)
            seen.extend(dev.take_faults())
            if fb.state != DeviceState.ARMED:
                break
        assert wait_for(lambda: len(dev.faults) >= 1, dev)
        seen.extend(dev.take_faults())
        assert [f.code for f in seen] == ["SUPPLY_PRESSURE"], seen
        assert tuple(seen) == dev.faults
        assert dev.take_faults() == ()


def test_more_faults_than_the_history_between_two_looks_are_counted():
    # a spike every other cycle: one IMPLAUSIBLE_FEEDBACK report per spike
    n_spikes = FAULT_HISTORY + 40
    with open_device(f"{OWN}&spike=table_displacement&spike_every=4&spike_size=0.002") as dev:
        dev.arm()
        fb = dev.recv_feedback()
        for _ in range(4 * n_spikes + 8):
            dev.send_command(fb.cycle, 0.0)
            fb = dev.recv_feedback(fb.cycle + 1)
        total = dev.stats.implausible
        assert total > FAULT_HISTORY
        new = dev.take_faults()
        assert new[0].code == "FAULTS_DROPPED" and new[0].detail == total - FAULT_HISTORY
        assert len(new) == FAULT_HISTORY + 1
        assert all(f.code == "IMPLAUSIBLE_FEEDBACK" for f in new[1:])
        cycles = np.array([f.cycle for f in new[1:]])
        assert np.all(np.diff(cycles) > 0)  # the newest ones, oldest first
        assert dev.take_faults() == ()


@pytest.mark.parametrize("url", [OWN, CANOPEN])
def test_faults_and_take_faults_agree_on_every_backend(url, p_gain):
    with open_device(url) as dev:
        dev.estop()
        assert wait_for(lambda: dev.state == DeviceState.ESTOP and dev.faults, dev)
        taken = dev.take_faults()
        assert taken and taken == dev.faults
        assert taken[-1].code == "ESTOP"
