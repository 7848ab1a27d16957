"""The in-process links of ``sim:`` devices (:class:`drivers.link.MemoryLink`, and its
lockstep form :class:`drivers.link.DirectLink`, where the device steps in the
controller's send).

The referee for "the same frames" is python-can itself: the same seeded lockstep run on
the ``virtual`` bus, recorded by python-can's own :class:`can.Logger` from a second bus on
the channel, read back with :class:`can.LogReader` and decoded by cantools from the DBC,
against the frames that crossed the in-process link (the synchronous one of the default,
and the threaded one it replaced in lockstep). The driver-suite tests run over both links
too (``conftest.TRANSPORTS``): frame faults injected on the in-process link are detected
there as on the bus.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import can
import numpy as np
import pytest

from device_layer.drivertools import run_p_loop
from drivers import open_device
from drivers.errors import DriverStateError, DriverTimeoutError
from drivers.link import DirectLink, MemoryLink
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


def _by_id(frames) -> dict[int, list[bytes]]:
    """Each identifier's frames in their order. On the virtual bus the order *across*
    senders (the controller's commands, the device's feedback) is not defined: python-can's
    VirtualBus copies a frame into each listener's queue without a lock, so a logger may
    take the two senders' frames interleaved either way; each sender's own order holds."""
    out: dict[int, list[bytes]] = {}
    for cid, data in frames:
        out.setdefault(cid, []).append(data)
    return out


def _inproc_run(seed, gain, ref, *, expect=DirectLink):
    """The run on the in-process link; every frame either way recorded where the device
    end sends and receives (or, handed over, takes) it."""
    frames: list[tuple[int, bytes]] = []
    with open_device(URL.format(seed=seed, transport="inproc")) as dev:
        end = dev.link.peer  # the simulated device's end
        assert type(end) is expect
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
        if end.hands_over:
            handler = end.handler

            def rec_handler(f):
                frames.append((f.can_id, f.data))
                handler(f)

            end.attach(rec_handler)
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
    bus_ids, proc_ids = _by_id(on_bus), _by_id(in_proc)
    assert bus_ids.keys() == proc_ids.keys() == LOOP_FRAMES
    for cid, seq in bus_ids.items():  # byte for byte, in order, per identifier
        other = proc_ids[cid]
        mismatches = [i for i, (a, b) in enumerate(zip(seq, other, strict=True)) if a != b]
        assert not mismatches, (hex(cid), len(mismatches), seq[mismatches[0]])
    # cantools (not the project's decoder) reads the same values from both
    db = load_database()
    for cid, seq in bus_ids.items():
        for data, data2 in zip(seq[:20], proc_ids[cid][:20], strict=True):
            assert db.decode_message(cid, data) == db.decode_message(cid, data2)
    assert [(f.cycle, f.table_displacement) for f in fb_bus] == [
        (f.cycle, f.table_displacement) for f in fb_proc
    ]
    # the sensor noise is seeded: a different seed would send other bytes
    assert len({f.table_acceleration for f in fb_proc}) > 100


@pytest.mark.parametrize("seed", [5])
def test_synchronous_link_sends_the_bytes_of_the_threaded_link_and_the_bus(
    tmp_path, p_gain, fixed_nonce, seed, monkeypatch
):
    ref = _reference(200, seed)
    on_bus, _ = _virtual_run(tmp_path, seed, p_gain, ref)
    direct, fb_direct = _inproc_run(seed, p_gain, ref)
    with monkeypatch.context() as m:
        m.setattr("sim_backend.server.DirectLink", MemoryLink)
        threaded, fb_threaded = _inproc_run(seed, p_gain, ref, expect=MemoryLink)
    assert len(direct) >= 3 * 200
    assert direct == threaded  # both recorded at the device's end: one order
    assert _by_id(direct) == _by_id(on_bus)  # the bus: each sender's order (see _by_id)
    # every Feedback field but the host time of reception
    assert [replace(f, received=0.0) for f in fb_direct] == [
        replace(f, received=0.0) for f in fb_threaded
    ]


def test_a_lockstep_device_steps_inside_the_controllers_send(p_gain):
    # no thread hop: when send_command returns, the tick is done and its feedback waits
    with open_device("sim:nbut?specimen=nbut-sdof&seed=2") as dev:
        sim = dev.simulator
        assert isinstance(dev.link.peer, DirectLink) and sim.lockstep
        dev.arm()
        fb = dev.recv_feedback()
        for _ in range(50):
            ticks = sim.stats.ticks
            dev.send_command(fb.cycle, p_gain * (0.001 - fb.table_displacement))
            assert sim.stats.ticks == ticks + 1 and sim.cycle == fb.cycle + 1
            assert dev.poll(0.0) >= 2  # both feedback frames already received
            fb = dev.recv_feedback(fb.cycle + 1, timeout=0.0)
        assert dev.link.far_seconds > 0  # the device's time in the sends, counted apart
        # what Device.device_seconds says is the device's tick inside the send: its CPU
        # in this thread (time.thread_time, the referee), not a wait nor another thread's
        step = sim.plant.step
        spent = []

        def busy_step(u):  # 5 ms of the device's own CPU
            t = time.thread_time()
            while time.thread_time() - t < 0.005:
                pass
            spent.append(time.thread_time() - t)
            return step(u)

        def idle_step(u):  # 20 ms waiting (the CPU, the GIL, a sleep): not device work
            time.sleep(0.02)
            return step(u)

        sim.plant.step = busy_step
        before = dev.device_seconds
        dev.send_command(fb.cycle, 0.0)
        assert spent[0] <= dev.device_seconds - before <= spent[0] + 0.003
        fb = dev.recv_feedback(fb.cycle + 1, timeout=0.0)
        sim.plant.step = idle_step
        before = dev.device_seconds
        dev.send_command(fb.cycle, 0.0)
        assert dev.device_seconds - before < 0.01
        fb = dev.recv_feedback(fb.cycle + 1, timeout=0.0)
        sim.plant.step = busy_step
        before, total = dev.device_seconds, dev.link.far_seconds
        other = threading.Thread(target=dev.send_command, args=(fb.cycle, 0.0))
        other.start()
        other.join()
        assert dev.link.far_seconds - total >= 0.005  # the other thread's send ticked it
        assert dev.device_seconds == before  # but it is not this thread's
        sim.plant.step = step
    with open_device("sim:nbut?clock=realtime") as dev:  # real time keeps its thread
        assert type(dev.link.peer) is MemoryLink


@pytest.mark.parametrize(
    "fault, check",
    [
        ("drop=0.05", lambda dev, sim: dev.stats.lost >= 1 and sim.stats.injected["drop"] >= 1),
        (
            "corrupt=0.05",
            lambda dev, sim: dev.stats.corrupted >= sim.stats.injected["corrupt"] - 2 > 0,
        ),
        ("command_drop=0.05", lambda dev, sim: dev.stats.retransmissions >= 1),
    ],
)
def test_device_side_faults_are_detected_through_the_synchronous_link(p_gain, fault, check):
    url = f"sim:nbut?specimen=nbut-sdof&seed=9&{fault}&max_bad_run=0"
    with open_device(url, retry_interval=0.005) as dev:
        assert isinstance(dev.link.peer, DirectLink)
        dev.arm()
        fbs = run_p_loop(dev, p_gain, np.zeros(300))
        assert [f.cycle for f in fbs] == list(range(fbs[0].cycle, fbs[0].cycle + 301))
        assert check(dev, dev.simulator), (dev.stats, dev.simulator.stats)


def test_a_frozen_device_is_detected_through_the_synchronous_link(p_gain):
    with open_device(
        "sim:nbut?seed=1&freeze_at=40", retry_interval=0.005, feedback_timeout=0.2
    ) as dev:
        assert isinstance(dev.link.peer, DirectLink)
        dev.arm()
        fb = dev.recv_feedback()
        with pytest.raises(DriverTimeoutError, match="no feedback for cycle"):
            for _ in range(100):
                dev.send_command(fb.cycle, 0.0)
                fb = dev.recv_feedback(fb.cycle + 1)
        assert fb.cycle < 45 and dev.simulator.stats.injected["freeze"] == 1
        assert dev.stats.retransmissions >= 1


def test_a_frame_sent_from_inside_the_handler_is_handed_over_after_it():
    dev_end, ctl_end = DirectLink.pair("device", "controller")
    with dev_end, ctl_end:
        seen, depth = [], [0]

        def handler(f):
            depth[0] += 1
            seen.append((f.can_id, depth[0]))
            if f.can_id == 1:
                ctl_end.send(2, bytes(8))  # back into this end: no recursion
            dev_end.send(0x700 + f.can_id, f.data)  # to the controller: queued
            depth[0] -= 1

        ctl_end.send(9, bytes(8))  # before attach: queued, handed over at attach
        dev_end.attach(handler)
        assert ctl_end.send(1, b"a" * 8)
        assert seen == [(9, 1), (1, 1), (2, 1)]
        assert [ctl_end.recv(0.0).can_id for _ in range(3)] == [0x709, 0x701, 0x702]
        assert ctl_end.recv(0.0) is None and dev_end.recv(0.0) is None
    dev_end.close()  # idempotent
    assert dev_end.handler is None
    with pytest.raises(DriverStateError):
        dev_end.attach(handler)
    with pytest.raises(DriverStateError):
        ctl_end.attach(handler)  # a MemoryLink end cannot hand over


def test_a_failing_device_goes_silent_instead_of_raising_in_the_controller(p_gain):
    with open_device("sim:nbut?seed=4", feedback_timeout=0.1, retry_interval=0.02) as dev:
        dev.arm()
        fb = dev.recv_feedback()
        sim = dev.simulator

        def broken(u):
            raise RuntimeError("plant exploded")

        sim.plant.step = broken
        with pytest.warns(RuntimeWarning, match="plant exploded"):
            dev.send_command(fb.cycle, 0.0)  # the device's error is not the sender's
        with pytest.raises(DriverTimeoutError, match="simulated device stopped: plant exploded"):
            dev.recv_feedback(fb.cycle + 1)


def test_ctrl_c_inside_the_devices_tick_reaches_the_controller_not_the_device():
    with open_device("sim:nbut?seed=4", feedback_timeout=0.5, retry_interval=0.02) as dev:
        dev.arm()
        fb = dev.recv_feedback()
        sim = dev.simulator
        step = sim.plant.step

        def interrupted(u):
            sim.plant.step = step
            raise KeyboardInterrupt

        sim.plant.step = interrupted
        with pytest.raises(KeyboardInterrupt):
            dev.send_command(fb.cycle, 0.0)
        assert sim.error is None  # the device lives on: the retried command is answered
        fb = dev.recv_feedback(fb.cycle + 1)
        dev.send_command(fb.cycle, 0.0)
        assert dev.recv_feedback(fb.cycle + 1).cycle == fb.cycle + 1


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


def _twin_run(seed: int, torn_at: int | None):
    """A lockstep open loop of 30 cycles; at step ``torn_at`` a KeyboardInterrupt lands
    late inside the device's tick: after the plant stepped, in the sensor stage."""
    url = f"sim:nbut?specimen=nbut-sdof&seed={seed}&lockstep_timeout=60"
    out = []
    with open_device(url, retry_interval=0.02) as dev:
        sim = dev.simulator
        dev.arm()
        fb = dev.recv_feedback()
        sensors = sim._sensors
        for k in range(30):
            u = 0.3 if k < 15 else -0.3
            if k == torn_at:

                def torn(*a, **kw):
                    sim._sensors = sensors
                    raise KeyboardInterrupt

                sim._sensors = torn
                with pytest.raises(KeyboardInterrupt):
                    dev.send_command(fb.cycle, u)
                assert sim.error is None
                torn_state = (sim.state, sim.fault_code, sim.cycle)
            else:
                dev.send_command(fb.cycle, u)
            fb = dev.recv_feedback(fb.cycle + 1)
            out.append((fb.cycle, fb.table_displacement, fb.state))
        return out, sim.stats.repeats_answered, (torn_state if torn_at is not None else None)


@pytest.mark.parametrize("seed", [7, 8])
def test_ctrl_c_late_in_the_tick_leaves_a_whole_cycle_and_a_closed_valve(seed):
    # the referee: an uninterrupted twin of the same seed. The torn tick's cycle is the
    # twin's (the plant stepped once, its sample stored with it, no repeat answered);
    # the device then latched INTERNAL (valve closed): it never ran on half-updated
    rng = np.random.default_rng(seed)
    at = int(rng.integers(3, 20))
    twin, _, _ = _twin_run(seed, None)
    torn, repeats, (state, code, cycle) = _twin_run(seed, at)
    assert state.name == "FAULT" and code.name == "INTERNAL"
    assert cycle == twin[at][0]  # the cycle advanced with the plant
    assert torn[:at] == twin[:at]
    assert torn[at][:2] == twin[at][:2]  # the torn tick's own sample, whole
    assert repeats == 0
    assert all(s.name == "FAULT" for _, _, s in torn[at:])


def test_an_exception_from_a_signal_handler_in_the_tick_reaches_the_controller():
    # SIGALRM's handler (a caller's timeout) runs in the main thread while the device
    # ticks there: its exception is the caller's, not a device failure to go silent on
    import signal

    def on_alarm(signum, frame):
        raise TimeoutError("caller's alarm")

    old = signal.signal(signal.SIGALRM, on_alarm)
    try:
        with open_device("sim:nbut?seed=4", feedback_timeout=0.5, retry_interval=0.02) as dev:
            dev.arm()
            fb = dev.recv_feedback()
            sim = dev.simulator
            step = sim.plant.step

            def alarmed(u):
                sim.plant.step = step
                m = step(u)
                signal.raise_signal(signal.SIGALRM)  # the handler runs here, in the tick
                return m

            sim.plant.step = alarmed
            with pytest.raises(TimeoutError, match="caller's alarm"):
                dev.send_command(fb.cycle, 0.2)
            assert sim.error is None  # alive, and not half-updated: INTERNAL, valve closed
            assert sim.state.name == "FAULT" and sim.fault_code.name == "INTERNAL"
            fb = dev.recv_feedback(fb.cycle + 1)
            assert fb.state.name == "FAULT"
    finally:
        signal.signal(signal.SIGALRM, old)


@pytest.mark.parametrize("link", ["direct", "threaded"])
def test_frames_a_delay_fault_held_go_out_after_the_faults_are_cleared(monkeypatch, link):
    # the plain feedback path (no frame faults) skipped the release of frames a delay
    # fault still held: replaced while serving, they were stranded for good. The
    # referee is the driver's own count of the late frames it received.
    import sim_backend.server as server
    from drivers.errors import DriverError
    from sim_backend.device import FaultInjection

    if link == "threaded":
        monkeypatch.setattr(server, "DirectLink", MemoryLink)
    url = "sim:nbut?seed=2&lockstep_timeout=60&heartbeat_interval=1000"
    with open_device(url, retry_interval=1.0) as dev:
        sim = dev.simulator
        dev.arm()
        fb = dev.recv_feedback()
        sim.faults = FaultInjection(delay=1.0, delay_frames=3)
        dev.send_command(fb.cycle, 0.0)  # both feedback frames held back
        with pytest.raises(DriverError):
            dev.recv_feedback(fb.cycle + 1, timeout=0.1)
        held = sim.stats.injected.get("delay", 0)
        assert held == 2
        sim.faults = FaultInjection()  # cleared while serving
        dev.send_command(fb.cycle, 0.0)  # the retry is answered
        fb = dev.recv_feedback(fb.cycle + 1, timeout=1.0)
        for _ in range(20):
            dev.send_command(fb.cycle, 0.0)
            fb = dev.recv_feedback(fb.cycle + 1, timeout=1.0)
        assert dev.stats.late == held  # the held frames arrived, late
