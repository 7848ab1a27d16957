"""CiA 408 has no ownership: a second CANopen master on the valve's bus is detected where
the bus shows it (docs/canopen.md, "One master"). python-can never hands a bus its own
frames back, so an NMT command, a SYNC, or an RPDO / SDO request for our node that arrives
came from another master."""

from __future__ import annotations

import random
import threading
import time

import can
import pytest

from drivers import DriverConnectionError, open_device
from drivers.canopen_device import CONTROL_WORDS
from drivers.errors import DriverFaultError, DriverOwnedError
from sim_backend.canopen_node import EDS_PATH

URL = "sim-canopen:nbut?specimen=nbut-sdof&sync_timeout=30"
TRIALS = 10


def _second_url(first) -> str:
    return f"canopen:virtual:{first.channel}?node=32&eds={EDS_PATH}&clock=lockstep"


def _hold(dev, stop: threading.Event, gain: float = 0.0) -> None:
    """The first controller's loop: one SYNC per command until ``stop``."""
    fb = dev.recv_feedback()
    while not stop.is_set():
        dev.send_command(fb.cycle, gain * -fb.table_displacement)
        fb = dev.recv_feedback(fb.cycle + 1)


def test_a_second_master_opening_while_the_first_runs_is_refused():
    rng = random.Random(3)
    refused = 0
    for _ in range(TRIALS):
        with open_device(URL) as first:
            first.arm()
            stop = threading.Event()
            loop = threading.Thread(target=_hold, args=(first, stop))
            loop.start()
            try:
                time.sleep(rng.uniform(0, 0.05))
                with pytest.raises(DriverConnectionError) as err:
                    open_device(_second_url(first))
                refused += 1
                msg = str(err.value)
                assert "another CANopen master is on the bus (SYNC 0x080" in msg, msg
                assert "CiA 408 has no ownership" in msg and "node 32" in msg, msg
            finally:
                stop.set()
                loop.join(10)
            # the second sent nothing: the first's run goes on untouched
            assert first.link_fault is None and first.stats.other_master == 0
            first.disarm()
    assert refused == TRIALS


def test_a_master_appearing_while_armed_trips_the_first_and_refuses_arming():
    with open_device(URL) as dev, can.Bus(interface="virtual", channel=dev.channel) as bus:
        dev.arm()
        fb = dev.recv_feedback()
        for _ in range(20):
            dev.send_command(fb.cycle, 0.0)
            fb = dev.recv_feedback(fb.cycle + 1)
        bus.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        with pytest.raises(DriverFaultError, match="another CANopen master is on the bus"):
            for _ in range(200):
                dev.send_command(fb.cycle, 0.0)
                fb = dev.recv_feedback(fb.cycle + 1)
        codes = [f.code for f in dev.take_faults()]
        assert "SECOND_MASTER" in codes, codes
        assert dev.stats.other_master == 1
        # an RPDO for our node from elsewhere is a master too; arming stays refused
        bus.send(can.Message(arbitration_id=0x220, data=bytes(8), is_extended_id=False))
        time.sleep(0.05)
        dev.reset()
        with pytest.raises(DriverOwnedError, match="node 32's RPDO 0x220"):
            dev.arm()


def test_a_node_going_active_without_us_is_a_second_master():
    # another master enables the valve by SDO after our disarm: its SDO request is seen,
    # and so is the node's status word saying ACTIVE, which this driver did not ask for
    with open_device(URL) as dev, can.Bus(interface="virtual", channel=dev.channel) as bus:
        dev.arm()
        dev.disarm()
        active = CONTROL_WORDS["ACTIVE"].to_bytes(2, "little")
        sdo = bytes((0x2B, 0x40, 0x60, 0x00)) + active + bytes(2)  # 0x6040:00 := ACTIVE
        bus.send(can.Message(arbitration_id=0x600 + 32, data=sdo, is_extended_id=False))
        fb = dev.recv_feedback()
        with pytest.raises(DriverFaultError, match="did not enable it: another master"):
            for _ in range(100):
                dev.send_command(fb.cycle, 0.0)
                fb = dev.recv_feedback(fb.cycle + 1)
        time.sleep(0.05)
        dev.poll()
        messages = [f.message for f in dev.take_faults() if f.code == "SECOND_MASTER"]
        assert any("node 32's SDO request 0x620" in m for m in messages), messages
        assert any(
            "node 32 is ACTIVE (status word 0x" in m and "did not enable it" in m for m in messages
        ), messages
