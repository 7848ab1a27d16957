"""FrameAccounting.next_good + take_pair, the receive path's two-frames-at-once
accounting, against two frame-by-frame :meth:`FrameAccounting.accept` calls: a seeded
random matrix of frame pairs (in sequence, gaps, repeats, counters behind, swapped,
corrupted, transport errors, foreign identifiers), sealed with a catalogue CRC (crccheck), not the module's own."""

from __future__ import annotations

import random

import pytest
from crccheck.crc import Crc8Autosar

from drivers import protocol as P
from drivers.errors import DriverFaultError
from drivers.link import DirectLink, RawFrame
from drivers.stsi_device import LinkDevice
from sim_backend.device import SimulatedServoController
from stsi_physics.profiles import load_system

IDS = P.ProtocolIds(2)
MOTION, HYDRAULIC = IDS["FEEDBACK_MOTION"], IDS["FEEDBACK_HYDRAULIC"]


def _frame(rng: random.Random, can_id: int, counter: int) -> RawFrame:
    body = bytearray(rng.randbytes(7))
    body[6] = (body[6] & 0x0F) | (counter << 4)
    crc = Crc8Autosar.calc(can_id.to_bytes(2, "big") + bytes(body))
    data = bytes(body) + bytes([crc])
    ok = True
    roll = rng.random()
    if roll < 0.01:  # one bit flipped after sealing
        b = bytearray(data)
        b[rng.randrange(8)] ^= 1 << rng.randrange(8)
        data = bytes(b)
    elif roll < 0.02:
        ok = False  # the transport saw an error
    elif roll < 0.03:
        can_id = IDS["COMMAND"]  # not a device identifier
    elif roll < 0.04:
        data = data[:7]
    return RawFrame(can_id, data, 0.0, ok)


def accept_pair(acct: P.FrameAccounting, first, second, ids) -> bool:
    """The receive path's use of the pair accounting: both frames next and good, then
    both counted at once; otherwise nothing counted."""
    if first[0] == second[0]:
        return False
    c1 = acct.next_good(first, ids)
    c2 = acct.next_good(second, ids) if c1 >= 0 else -1
    if c2 < 0:
        return False
    acct.take_pair(first[0], c1, second[0], c2)
    return True


def test_accept_pair_counts_what_two_accepts_count():
    rng = random.Random(15)
    taken = fallback = 0
    for _ in range(200):
        pair, single = P.FrameAccounting(max_bad_run=4), P.FrameAccounting(max_bad_run=4)
        sent = {MOTION: rng.randrange(16), HYDRAULIC: rng.randrange(16)}
        for _ in range(40):
            frames = []
            for cid in (MOTION, HYDRAULIC) if rng.random() > 0.03 else (MOTION, MOTION):
                roll = rng.random()
                if roll < 0.94:
                    sent[cid] = (sent[cid] + 1) % 16  # next in sequence
                elif roll < 0.96:
                    sent[cid] = (sent[cid] + rng.randint(2, 7)) % 16  # a gap
                elif roll < 0.98:
                    pass  # the same counter again
                else:
                    sent[cid] = (sent[cid] - rng.randint(1, 7)) % 16  # behind
                frames.append(_frame(rng, cid, sent[cid]))
            if rng.random() < 0.03:
                frames.reverse()
            first, second = frames
            expect = (single.accept(first, IDS.device), single.accept(second, IDS.device))
            if accept_pair(pair, first, second, IDS.device):
                taken += 1
                assert expect == (True, True)
            else:
                fallback += 1
                got = (pair.accept(first, IDS.device), pair.accept(second, IDS.device))
                assert got == expect
            assert pair.stats == single.stats
            assert pair.fault == single.fault
    # both ways were exercised, the common one most
    assert taken > 1500 and fallback > 1500, (taken, fallback)


def test_a_frame_behind_one_that_latches_the_link_fault_is_not_lost():
    """Lockstep over the in-process link to the simulated device: a corrupted motion frame
    that completes the bad run (``max_bad_run=1``) latches the link fault; the device's
    FAULT frame queued right behind it must still reach the driver (its report, after the
    reset), not be taken from the link and dropped."""
    ids = P.ProtocolIds(1)
    device_end, controller_end = DirectLink.pair("test (device)", "test (controller)")
    dev = LinkDevice("test", lambda: controller_end, max_bad_run=1)
    sim = SimulatedServoController(device_end, load_system("nbut", "nbut-sdof")).start()
    try:
        dev.open()
        dev.arm()
        fb = dev.recv_feedback()
        dev.send_command(fb.cycle, 0.0)
        fb = dev.recv_feedback(fb.cycle + 1)
        bad = bytearray(
            P.FEEDBACK_MOTION.pack((fb.cycle + 1 & 0xFF, 0.0, 0.0), 0, ids["FEEDBACK_MOTION"])
        )
        bad[0] ^= 1  # the CRC no longer matches
        code = P.FaultCode.TRANSDUCER
        fault = P.FAULT.pack((int(code), 0, 7, 3), 0, ids["FAULT"])
        device_end.send(ids["FEEDBACK_MOTION"], bytes(bad))
        device_end.send(ids["FAULT"], fault)
        with pytest.raises(DriverFaultError):
            dev.recv_feedback(fb.cycle + 1, timeout=0.2)
        dev.poll()
        names = [f.code for f in dev.faults]
        assert "LINK_ERRORS" in names
        assert code.name in names, names
    finally:
        dev.close()
        sim.close()
