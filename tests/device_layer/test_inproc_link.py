"""The in-process link of ``sim:`` devices (:class:`drivers.link.MemoryLink`).

The referee for "the same frames" is python-can itself: the same seeded lockstep run on
the ``virtual`` bus, recorded by python-can's own :class:`can.Logger` from a second bus on
the channel, read back with :class:`can.LogReader` and decoded by cantools from the DBC,
against the frames that crossed the in-process link. The driver-suite tests run over
both links too (``conftest.TRANSPORTS``): frame faults injected on the in-process link are
detected there as on the bus.
"""

from __future__ import annotations

import threading

import can
import numpy as np
import pytest

from device_layer.drivertools import run_p_loop
from drivers import open_device
from drivers.errors import DriverStateError
from drivers.link import MemoryLink
from drivers.protocol import LAYOUTS, load_database

#: deterministic frames only: the loop's commands and feedback (heartbeats and OWNER
#: frames come on the device's own timer, CONTROL frames carry a random nonce)
LOOP_FRAMES = {LAYOUTS[n].frame_id for n in ("COMMAND", "FEEDBACK_MOTION", "FEEDBACK_HYDRAULIC")}
URL = (
    "sim:nbut?specimen=nbut-sdof&effects=typical&seed={seed}&owner=4660"
    "&lockstep_timeout=60&retry=30&transport={transport}"
)


@pytest.fixture
def fixed_nonce(monkeypatch):
    """The ARM's nonce (and so the COMMAND's session tag) fixed, so two runs can send the
    same bytes."""
    monkeypatch.setattr("drivers.stsi_device._nonce", lambda: 0x2345)


def _reference(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return 0.004 * np.sin(np.arange(n) * 0.03) + 0.0005 * rng.standard_normal(n)


def _virtual_run(tmp_path, seed, gain, ref):
    """The run on the virtual bus, as python-can's Logger wrote it (ASC), read back."""
    path = tmp_path / f"virtual-{seed}.asc"
    with open_device(URL.format(seed=seed, transport="can")) as dev:
        bus = can.Bus(interface="virtual", channel=dev.link.channel)
        logger = can.Logger(str(path))
        try:
            dev.arm()
            fbs = run_p_loop(dev, gain, ref)
            dev.disarm()
            # the virtual bus queued every frame for this listener as it was sent
            while (msg := bus.recv(0.0)) is not None:
                logger(msg)
        finally:
            logger.stop()
            bus.shutdown()
    frames = [
        (m.arbitration_id, bytes(m.data))
        for m in can.LogReader(str(path))
        if not m.is_error_frame and m.arbitration_id in LOOP_FRAMES
    ]
    return frames, fbs


def _inproc_run(seed, gain, ref):
    """The run on the in-process link; every frame either way recorded where the device
    end sends and receives it."""
    frames: list[tuple[int, bytes]] = []
    with open_device(URL.format(seed=seed, transport="inproc")) as dev:
        end = dev.link.peer  # the simulated device's end
        send, send_many, recv = end.send, end.send_many, end.recv

        def rec_send(can_id, data):
            frames.append((can_id, data))
            return send(can_id, data)

        def rec_send_many(batch):
            frames.extend(batch)
            return send_many(batch)

        def rec_recv(timeout):
            f = recv(timeout)
            if f is not None:
                frames.append((f.can_id, f.data))
            return f

        end.send, end.send_many, end.recv = rec_send, rec_send_many, rec_recv
        dev.arm()
        fbs = run_p_loop(dev, gain, ref)
        dev.disarm()
    return [f for f in frames if f[0] in LOOP_FRAMES], fbs


@pytest.mark.parametrize("seed", [3, 11])
def test_both_links_carry_the_same_frames_byte_for_byte(tmp_path, p_gain, fixed_nonce, seed):
    ref = _reference(300, seed)
    on_bus, fb_bus = _virtual_run(tmp_path, seed, p_gain, ref)
    in_proc, fb_proc = _inproc_run(seed, p_gain, ref)
    # the loop itself: 300 commands, and each answered by two feedback frames
    assert sum(1 for cid, _ in on_bus if cid == LAYOUTS["COMMAND"].frame_id) >= 300
    assert len(on_bus) == len(in_proc)
    mismatches = [i for i, (a, b) in enumerate(zip(on_bus, in_proc, strict=True)) if a != b]
    assert not mismatches, (len(mismatches), on_bus[mismatches[0]], in_proc[mismatches[0]])
    # cantools (not the project's decoder) reads the same values from both
    db = load_database()
    for (cid, data), (cid2, data2) in zip(on_bus[:60], in_proc[:60], strict=True):
        assert db.decode_message(cid, data) == db.decode_message(cid2, data2)
    assert [(f.cycle, f.table_displacement) for f in fb_bus] == [
        (f.cycle, f.table_displacement) for f in fb_proc
    ]
    # the sensor noise is seeded: a different seed would send other bytes
    assert len({f.table_acceleration for f in fb_proc}) > 100


def test_frames_are_checked_on_the_far_side_of_the_in_process_link(p_gain):
    # a corrupted bit is caught by the driver's CRC check, not by the link
    with open_device("sim:nbut?specimen=nbut-sdof&seed=5&corrupt=0.05", retry_interval=0.01) as dev:
        dev.arm()
        fbs = run_p_loop(dev, p_gain, np.zeros(400))
        injected = dev.simulator.stats.injected.get("corrupt", 0)
        assert injected > 0 and dev.stats.corrupted >= injected - 2
        assert [f.cycle for f in fbs] == list(range(len(fbs)))


def test_memory_link_moves_frames_both_ways_and_drops_when_full():
    a, b = MemoryLink.pair("a", "b", capacity=3)
    with a, b:
        assert a.peer is b and b.peer is a
        assert b.recv(0.0) is None and b.recv(0.01) is None
        for i in range(5):
            assert a.send(0x680 + i, bytes([i]) * 8) is (i < 3)
        assert a.tx_dropped == 2
        got = [b.recv(0.0) for _ in range(4)]
        assert [(f.can_id, f.data) for f in got[:3]] == [
            (0x680 + i, bytes([i]) * 8) for i in range(3)
        ]
        assert got[3] is None and all(f.ok for f in got[:3])
        assert a.send_many([(0x690, b"x" * 8), (0x691, b"y" * 8)]) == 2
        assert b.send(0x700, b"z" * 8) and a.recv(0.0).can_id == 0x700
        assert [b.recv(0.0).can_id, b.recv(0.0).can_id] == [0x690, 0x691]
        assert a.send_many([(1, b"1" * 8)] * 5) == 3 and a.tx_dropped == 4


def test_a_waiting_receiver_is_woken_by_a_frame_from_another_thread():
    a, b = MemoryLink.pair("a", "b")
    with a, b:
        got = []
        done = threading.Event()

        def wait():
            for _ in range(100):
                got.append(b.recv(10.0))
            done.set()

        t = threading.Thread(target=wait, daemon=True)
        t.start()
        for i in range(100):
            if i % 2:
                a.send(i, bytes(8))
            else:
                a.send_many([(i, bytes(8))])
        assert done.wait(30.0)
        t.join()
        assert [f.can_id for f in got] == list(range(100))


def test_a_closed_end_refuses_and_frames_to_it_are_lost():
    a, b = MemoryLink.pair("a", "b")
    b.close()
    b.close()  # idempotent
    assert a.send(0x680, bytes(8))  # nobody listening: lost, as on an empty bus
    with pytest.raises(DriverStateError):
        b.recv(0.0)
    a.close()
    with pytest.raises(DriverStateError):
        a.send(0x680, bytes(8))


def test_closing_an_end_wakes_its_waiting_receiver():
    a, b = MemoryLink.pair("a", "b")
    out = []

    def wait():
        try:
            out.append(b.recv(None))  # no timeout: only the close can end it
        except DriverStateError as err:  # closed before the receive began
            out.append(err)

    t = threading.Thread(target=wait, daemon=True)
    t.start()
    threading.Event().wait(0.2)  # most likely waiting by now; either way it must return
    b.close()
    t.join(10.0)
    assert not t.is_alive() and len(out) == 1
    assert out[0] is None or isinstance(out[0], DriverStateError)
    a.close()


def test_transport_option_chooses_the_link():
    with open_device("sim:nbut") as dev:
        assert isinstance(dev.link, MemoryLink)
    with open_device("sim:nbut?transport=can") as dev:
        assert dev.link.channel and not isinstance(dev.link, MemoryLink)
