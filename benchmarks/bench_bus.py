"""Benchmark: the device layer's bus path, one process, two threads (controller and
simulated device).

1. Baseline, measured in the same run: raw python-can virtual bus — send + receive rate of
   8-byte frames in one thread, and a two-thread ping-pong (one frame each way: the
   smallest possible command -> feedback round trip).
2. Protocol cost per frame: the encoder (payload + rolling counter + CRC-8) against the
   per-signal loop it replaced (re-implemented below as the same-run baseline), CRC check
   + decode, and cantools' encode/decode beside them.
3. Lockstep loop, every frame encoded, CRC-checked, counted and decoded, over the
   in-process link of lockstep ``sim:`` devices (``transport=inproc``,
   :class:`drivers.link.DirectLink`: the device ticks inside the controller's send, one
   thread, no wake-up), over the threaded in-process link it replaced
   (:class:`drivers.link.MemoryLink`, controller thread <-> device thread) and over the
   python-can ``virtual`` bus (``transport=can``, two threads), interleaved repeat by
   repeat: cycles/s, round trip, and the controller's CPU time per cycle (send + receive +
   decode; the device's own CPU time inside the send, on the synchronous link, taken out
   and printed beside it) p50/p99. Targets: in-process >= 2.5x the virtual bus and >= 0.8x
   the raw ping-pong of step 1, in the same run; the virtual bus against the issue's 5,000
   cycles/s. Run with the real plant (NBUT + SDOF specimen, 10 kHz internal steps) and with
   a trivial plant, to separate the bus and protocol cost from the plant's. The serial
   driver over a pty is printed for comparison.
4. Bus load of a 1 kHz loop on a 1 Mbit/s classic CAN bus, counted bit by bit on the
   frames the loop actually sent (SOF to CRC with the real CRC-15 and bit stuffing, plus
   delimiter, ACK, EOF and intermission).
5. The same lockstep loop through the ``canopen`` stack (CiA 408: RPDO setpoint, SYNC,
   TPDOs) against the simulated valve node(s), next to the own protocol measured above:
   cycles/s (target >= 2,000), round trip and host work per cycle (the loop thread's CPU
   time) p99; the bus load of two valve nodes at 1 kHz computed (bits per frame with
   worst-case stuffing) and measured (frames counted on the virtual bus, stuffing exact),
   and the highest loop rate a 1 Mbit/s bus allows.

With ``--baseline-tree DIR`` (a source tree of the project as it was when issue 15 was
filed, e.g. ``git archive 8f96b20 | tar -x -C DIR``), each lockstep round also runs that
tree's own lockstep loop over the virtual bus in a child process (the real plant, the
loop timed inside the child): the issue's "lockstep >= 2.5x today", same run.

The figures go to one table (``benchmarks/_report.py``); none is asserted.

Run: python benchmarks/bench_bus.py [--cycles N] [--repeat R] [--quick] [--part P ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Row, add_quick, emit  # noqa: E402

BENCH = "bench_bus"
TARGET = 5000.0  # cycles/s through the virtual bus (issue 15)
CANOPEN_TARGET = 2000.0  # cycles/s through the canopen stack
INPROC_OVER_VIRTUAL = 2.5  # in-process link against the virtual bus, same run
INPROC_OVER_PING_PONG = 0.8  # in-process link against raw python-can ping-pong, same run
WORK_P99_TARGET = 50.0  # µs of controller work per cycle
PARTS = ("codec", "lockstep", "canopen")


def _channel() -> str:
    return f"bench-{uuid.uuid4().hex[:8]}"


# ---------------------------------------------------------------------------- baseline


def raw_send_recv(n: int) -> float:
    """Frames/s: send one frame and receive it, one thread, python-can only."""
    import can

    ch = _channel()
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    msg = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
    t = time.perf_counter()
    for _ in range(n):
        a.send(msg)
        b.recv(1.0)
    dt = time.perf_counter() - t
    a.shutdown()
    b.shutdown()
    return n / dt


def raw_ping_pong(n: int) -> tuple[float, np.ndarray]:
    """Round trips/s and round-trip times (s): one frame out, one frame back, two threads."""
    import can

    ch = _channel()
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()

    def echo():
        reply = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
        while not stop.is_set():
            if b.recv(0.05) is not None:
                b.send(reply)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    rtt = np.empty(n)
    t0 = time.perf_counter()
    for i in range(n):
        t = time.perf_counter()
        a.send(msg)
        a.recv(1.0)
        rtt[i] = time.perf_counter() - t
    total = time.perf_counter() - t0
    stop.set()
    th.join()
    a.shutdown()
    b.shutdown()
    return n / total, rtt


# ---------------------------------------------------------------------------- codec


def loop_pack(layout, values, counter: int, frame_id: int) -> bytes:
    """The encoder the generated one replaced, as it was: a loop over the signals, then
    the counter and a byte-by-byte CRC-8 (the same-run baseline of the encoder figure)."""
    from drivers.protocol import CRC8_TABLE

    word = 0
    for (start, mask, scale, offset, lo, hi), v in zip(layout._enc, values, strict=True):
        raw = round((v - offset) / scale)
        if raw < lo:
            raw = lo
        elif raw > hi:
            raw = hi
        word |= (raw & mask) << start
    word = (word & ~(0xFF << 56 | 0xF << 52)) | ((counter & 0xF) << 52)
    data = bytearray(word.to_bytes(8, "little"))
    crc = CRC8_TABLE[0xFF ^ ((frame_id >> 8) & 0xFF)]
    crc = CRC8_TABLE[crc ^ (frame_id & 0xFF)]
    for i in range(7):
        crc = CRC8_TABLE[crc ^ data[i]]
    data[7] = crc ^ 0xFF
    return bytes(data)


def encoder_cost(n: int) -> tuple[float, float]:
    """s per frame: the project's encoder, and the loop encoder it replaced (same frames:
    checked here on every message before timing)."""
    from drivers import protocol as P

    for lay in P.LAYOUTS.values():
        vals = tuple(0.37 * (i + 1) for i in range(len(lay.names)))
        assert lay.pack(vals, 9) == loop_pack(lay, vals, 9, lay.frame_id), lay.name
    layout = P.FEEDBACK_MOTION
    values = (17, 0.0123456, -3.25)
    fid = layout.frame_id
    t = time.perf_counter()
    for i in range(n):
        layout.pack(values, i & 15, fid)
    ours = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for i in range(n):
        loop_pack(layout, values, i & 15, fid)
    return ours, (time.perf_counter() - t) / n


def codec_cost(n: int) -> dict[str, float]:
    from drivers import protocol as P

    db = P.load_database()
    m = db.get_message_by_name("FEEDBACK_MOTION")
    layout = P.FEEDBACK_MOTION
    values = (17, 0.0123456, -3.25)
    data = layout.pack(values, 5)
    out = {}
    out["encode + counter + CRC-8 (ours)"], out["the loop encoder it replaced"] = encoder_cost(n)
    t = time.perf_counter()
    for _ in range(n):
        P.check_frame(layout.frame_id, data)
        layout.unpack(data)
    out["CRC-8 check + decode (ours)"] = (time.perf_counter() - t) / n
    sig = {
        "cycle": 17,
        "table_displacement": 0.0123456,
        "table_acceleration": -3.25,
        "counter": 5,
        "crc": 0,
    }
    k = max(n // 5, 1)
    t = time.perf_counter()
    for _ in range(k):
        m.encode(sig)
    out["encode (cantools, no CRC)"] = (time.perf_counter() - t) / k
    t = time.perf_counter()
    for _ in range(k):
        m.decode(data, decode_choices=False)
    out["decode (cantools, no CRC)"] = (time.perf_counter() - t) / k
    return out


# ---------------------------------------------------------------------------- lockstep


class TrivialPlant:
    """Costs nothing: a constant measurement (separates the bus cost from the plant's)."""

    supply_pressure = 21e6

    def __init__(self):
        from sim_backend.plant import Measurement

        self._m = Measurement(0.001, 0.0, 0.5, 1e5, 0.01, 0.0, False)

    def step(self, u: float):
        return self._m

    def measure(self):
        return self._m

    def reset(self) -> None:
        """Nothing to forget (the simulated device resets its plant before serving)."""


def lockstep(n: int, *, plant=None, transport: str = "can", keep_frames: bool = False):
    """Cycles/s, round-trip times (s), the frames on the link (with ``keep_frames``), the
    controller's CPU time per cycle (s) and the device's CPU time inside it (s; nonzero on
    the synchronous link only, where the device ticks in the controller's send).

    ``transport``: ``inproc`` (the synchronous in-process link of lockstep ``sim:``),
    ``inproc-threaded`` (the threaded in-process link), ``can`` (python-can ``virtual``)
    or ``serial`` (a pty)."""
    from drivers.can_driver import CanDevice, CanLink
    from drivers.link import DirectLink, MemoryLink
    from drivers.protocol import CONTROLLER_IDS
    from drivers.serial_driver import SerialDevice, SerialLink
    from drivers.stsi_device import LinkDevice
    from sim_backend.device import SimulatedServoController
    from stsi_physics.profiles import load_system

    params = load_system("nbut", "nbut-sdof")
    if transport in ("inproc", "inproc-threaded"):
        pair = DirectLink.pair if transport == "inproc" else MemoryLink.pair
        link, controller_end = pair("bench (device)", "bench (controller)")
        dev = LinkDevice("bench", lambda: controller_end)
    elif transport == "can":
        ch = _channel()
        link = CanLink("virtual", ch, receive=CONTROLLER_IDS)
        dev = CanDevice("virtual", ch)
    else:
        link = SerialLink("pty")
        dev = SerialDevice(link.pty_path)
    frames: list[tuple[int, bytes]] = []
    if keep_frames:
        send = link.send

        def recording_send(can_id, data):
            frames.append((can_id, data))
            return send(can_id, data)

        link.send = recording_send
    sim = SimulatedServoController(link, params, plant=plant).start()
    cpu = time.thread_time
    inside = [0.0]  # the device's CPU time in the controller's thread
    kc = params.CF * params.Gp / params.volts_per_full_opening
    try:
        dev.open()
        dev.arm()
        fb = dev.recv_feedback()
        for _ in range(200):  # warm up (compiled kernels, caches)
            dev.send_command(fb.cycle, kc * (0.001 - fb.table_displacement))
            fb = dev.recv_feedback(fb.cycle + 1)
        # pass 1, the rate: nothing but the loop and its round-trip clock (as the
        # ping-pong); pass 2, a quarter as long: the CPU split (thread_time is a system
        # call, and the device's share is timed around its handler)
        rtt = np.empty(n)
        sent = []
        clock = time.perf_counter
        t0 = clock()
        for i in range(n):
            t = clock()
            u = kc * (0.002 * np.sin(i * 0.01) - fb.table_displacement)
            dev.send_command(fb.cycle, u)
            if keep_frames:
                sent.append(dev._last_command)
            fb = dev.recv_feedback(fb.cycle + 1)
            rtt[i] = clock() - t
        total = clock() - t0
        if link.hands_over:
            handler = link.handler

            def timed(frame, _h=handler):
                c = cpu()
                _h(frame)
                inside[0] += cpu() - c

            link.attach(timed)
        m = max(n // 4, 100)
        work = np.empty(m)
        device = np.empty(m)
        for i in range(m):
            u = kc * (0.002 * np.sin(i * 0.01) - fb.table_displacement)
            d = inside[0]
            c = cpu()
            dev.send_command(fb.cycle, u)
            if keep_frames:
                sent.append(dev._last_command)
            fb = dev.recv_feedback(fb.cycle + 1)
            c = cpu() - c
            device[i] = inside[0] - d
            work[i] = c - device[i]
        stats = dev.stats
        assert stats.lost == stats.corrupted == stats.late == 0, stats
        dev.disarm()
    finally:
        dev.close()
        sim.close()
    if keep_frames:
        from drivers.protocol import COMMAND

        frames += [
            (COMMAND.frame_id, COMMAND.pack((c & 0xFFFF, u, 0), i & 15))
            for i, (c, u) in enumerate(sent)
        ]
    return n / total, rtt, frames, work, device


def plant_step_cost(n: int = 20000) -> float:
    """s per Plant.step of the benchmark's plant, timed alone."""
    from sim_backend.plant import Plant
    from stsi_physics.profiles import load_system

    plant = Plant(load_system("nbut", "nbut-sdof"))
    plant.step(0.0)
    t = time.perf_counter()
    for i in range(n):
        plant.step(0.001 * (i & 1))
    return (time.perf_counter() - t) / n


# ---------------------------------------------------------------------------- bus load


_TREE_LOOP = """
import json, sys
sys.path.insert(0, sys.argv[1] + "/benchmarks")
import bench_bus
print(json.dumps(bench_bus.lockstep(int(sys.argv[2]))[0]))
"""


def tree_lockstep(tree: Path, n: int) -> float:
    """Cycles/s of the lockstep loop (real plant, virtual bus) of another source tree of
    the project (its own ``benchmarks/bench_bus.py``), in a child process."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", _TREE_LOOP, str(tree), str(n)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        print(
            f"bench_bus: --baseline-tree {tree}: its lockstep loop failed: {tail}", file=sys.stderr
        )
        raise SystemExit(2)
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def _crc15(bits: list[int]) -> list[int]:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return [(crc >> i) & 1 for i in range(14, -1, -1)]


def can_frame_bits(can_id: int, data: bytes) -> int:
    """Bits on the wire of a classic standard data frame, stuffing counted exactly."""
    bits = [0]  # SOF
    bits += [(can_id >> i) & 1 for i in range(10, -1, -1)]
    bits += [0, 0, 0]  # RTR, IDE, r0
    bits += [(len(data) >> i) & 1 for i in range(3, -1, -1)]
    for byte in data:
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    bits += _crc15(bits)
    stuffed, run, last = 0, 0, None
    for b in bits:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            stuffed += 1
            run, last = 1, 1 - b  # the stuff bit starts the next run
    return len(bits) + stuffed + 1 + 2 + 7 + 3  # CRC delimiter, ACK + delimiter, EOF, IFS


# ---------------------------------------------------------------------------- canopen


def canopen_lockstep(n: int, *, nodes: str = "32", keep_frames: bool = False):
    """Cycles/s, round trips (s), host work per cycle (s of loop-thread CPU) and (with
    ``keep_frames``) every frame on the bus, through the canopen stack."""
    import can

    from drivers.registry import open_device

    frames = []
    with open_device(f"sim-canopen:nbut?specimen=nbut-sdof&node={nodes}") as dev:
        listener = can.Bus(interface="virtual", channel=dev.channel) if keep_frames else None
        kc = 17.6
        dev.arm()
        fb = dev.recv_feedback()
        for _ in range(200):  # warm up
            dev.send_command(fb.cycle, kc * (0.001 - fb.table_displacement))
            fb = dev.recv_feedback(fb.cycle + 1)
        if listener is not None:
            while listener.recv(0.0) is not None:
                pass
        rtt = np.empty(n)
        work = np.empty(n)
        t0 = time.perf_counter()
        for i in range(n):
            t = time.perf_counter()
            c = time.thread_time()
            u = kc * (0.002 * np.sin(i * 0.01) - fb.table_displacement)
            dev.send_command(fb.cycle, u)
            fb = dev.recv_feedback(fb.cycle + 1)
            work[i] = time.thread_time() - c
            rtt[i] = time.perf_counter() - t
        total = time.perf_counter() - t0
        st = dev.stats
        assert st.lost == st.stale == st.corrupted == 0, st
        if listener is not None:
            while (msg := listener.recv(0.05)) is not None:
                frames.append((msg.arbitration_id, bytes(msg.data)))
            listener.shutdown()
        dev.disarm()
    return n / total, rtt, work, frames


def worst_case_bits(n_bytes: int) -> int:
    """Bits of a classic standard data frame with the most stuff bits possible: 47 + 8n
    fixed and data bits, plus one stuff bit per 4 bits after the first of the 34 + 8n
    stuffed ones (SOF to CRC)."""
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


def canopen_bus_load(frames, n_cycles: int) -> None:
    """Print the two-node loop's bus load at 1 kHz, computed and measured."""
    kinds = {0x080: "SYNC"}
    for node in (32, 33):
        kinds[0x200 + node] = f"RPDO1 node {node}"
        kinds[0x180 + node] = f"TPDO1 node {node}"
        kinds[0x280 + node] = f"TPDO2 node {node}"
    per_kind: dict[str, list[int]] = {}
    counts: dict[str, int] = {}
    sizes: dict[str, int] = {}
    for can_id, data in frames:
        kind = kinds.get(can_id)
        if kind is None:
            continue
        per_kind.setdefault(kind, []).append(can_frame_bits(can_id, data))
        counts[kind] = counts.get(kind, 0) + 1
        sizes[kind] = len(data)
    computed = measured = 0.0
    print(
        f"{'frame':16s} {'bytes':>5s} {'per cycle':>9s} {'bits (stuffed, mean)':>21s} "
        f"{'worst case':>10s}"
    )
    for kind in sorted(per_kind):
        per_cycle = counts[kind] / n_cycles
        mean_bits = statistics.fmean(per_kind[kind])
        worst = worst_case_bits(sizes[kind])
        measured += per_cycle * mean_bits
        computed += round(per_cycle) * worst
        print(f"{kind:16s} {sizes[kind]:5d} {per_cycle:9.3f} {mean_bits:21.1f} {worst:10d}")
    hb = 2 * 10 * worst_case_bits(1)  # two heartbeats at 10 Hz (0x1017 = 100 ms)
    print(
        f"two nodes at 1 kHz: computed (worst-case stuffing) {computed:.0f} bits/cycle -> "
        f"{(computed * 1000 + hb) / 1e6 * 100:.1f} % of 1 Mbit/s; measured (frames counted "
        f"on the bus, exact stuffing) {measured:.1f} bits/cycle -> "
        f"{(measured * 1000 + hb) / 1e6 * 100:.1f} %"
    )
    print(
        f"highest loop rate on 1 Mbit/s: {(1e6 - hb) / computed:.0f} Hz at worst-case "
        f"stuffing ({(1e6 - hb) / measured:.0f} Hz with the stuffing measured), 100 % load"
    )


# ---------------------------------------------------------------------------- report


def _ms(x) -> str:
    return f"{x * 1e6:8.1f} us"


def _mmm(values) -> str:
    v = sorted(values)
    return f"{v[0]:.0f} / {statistics.median(v):.0f} / {v[-1]:.0f}"


def _us(values) -> list[float]:
    return [v * 1e6 for v in values]


LOCKSTEP_CONFIGS = (
    ("real plant, in-process link", "real", "inproc"),
    ("real plant, in-process, threaded", "real", "inproc-threaded"),
    ("real plant, CAN virtual", "real", "can"),
    ("trivial plant, in-process link", "trivial", "inproc"),
    ("trivial plant, CAN virtual", "trivial", "can"),
    ("real plant, serial pty", "real", "serial"),
)


def lockstep_part(
    n: int, repeat: int, quick: bool, baseline_tree: Path | None = None
) -> tuple[list[Row], dict]:
    """The lockstep loop on every link, interleaved with the raw ping-pong (and the loop of
    ``baseline_tree``), ``repeat`` rounds: rows and the runs (label -> list of runs)."""
    runs: dict[str, list] = {label: [] for label, _, _ in LOCKSTEP_CONFIGS}
    pp: list[float] = []
    day: list[float] = []
    loads: list[float] = []
    for _ in range(repeat):
        loads.append(os.getloadavg()[0])
        pp.append(raw_ping_pong(n)[0])
        if baseline_tree is not None:
            day.append(tree_lockstep(baseline_tree, n))
        for label, plant, transport in LOCKSTEP_CONFIGS:
            runs[label].append(
                lockstep(
                    n,
                    plant=TrivialPlant() if plant == "trivial" else None,
                    transport=transport,
                    keep_frames=label == "real plant, CAN virtual" and not runs[label],
                )
            )
    load = os.getloadavg()[0]
    print(
        f"\n== lockstep loop (command -> 2 feedback frames), {repeat} x {n} cycles, "
        f"load average {min(loads):.1f}-{max(loads[-1], load):.1f} =="
    )
    print(f"raw python-can ping-pong, same rounds: {_mmm(pp)} /s (min / median / max)")
    if day:
        print(f"the baseline tree's loop (virtual bus, real plant): {_mmm(day)} cycles/s")
    for label, _, _ in LOCKSTEP_CONFIGS:
        rates = [r[0] for r in runs[label]]
        rtt = np.concatenate([r[1] for r in runs[label]])
        work = np.concatenate([r[3] for r in runs[label]])
        device = np.concatenate([r[4] for r in runs[label]])
        inside = f"; device in the send p50 {_ms(np.median(device))}" if device.any() else ""
        print(
            f"{label:32s} {_mmm(rates):>22s} cycles/s  round trip median "
            f"{_ms(np.median(rtt))} p99 {_ms(np.percentile(rtt, 99))}; controller CPU per "
            f"cycle p50 {_ms(np.median(work))} p99 {_ms(np.percentile(work, 99))}{inside}"
        )
    pp_med = statistics.median(pp)
    for plant in ("real", "trivial"):
        ip = statistics.median(r[0] for r in runs[f"{plant} plant, in-process link"])
        vb = statistics.median(r[0] for r in runs[f"{plant} plant, CAN virtual"])
        print(
            f"{plant} plant: in-process / virtual bus {ip / vb:5.2f}x (target "
            f"{INPROC_OVER_VIRTUAL}x), in-process / raw ping-pong {ip / pp_med:5.2f}x (target "
            f"{INPROC_OVER_PING_PONG}x)"
        )
    print(f"plant step alone (NBUT + SDOF, 10 internal RK4 steps): {_ms(plant_step_cost())}")

    def rates(label):
        return [r[0] for r in runs[label]]

    def work(label, q):
        return [float(np.percentile(r[3], q)) * 1e6 for r in runs[label]]

    rows = []
    for plant in ("real", "trivial"):
        inproc, virtual = (
            rates(f"{plant} plant, in-process link"),
            rates(f"{plant} plant, CAN virtual"),
        )
        rows += [
            Row(
                BENCH,
                f"lockstep, in-process link, {plant} plant",
                "cycles/s",
                inproc,
                target=INPROC_OVER_VIRTUAL * statistics.median(virtual),
                higher_is_better=True,
                baseline=virtual,
                baseline_name="sim: over the python-can virtual bus",
                note=f"target {INPROC_OVER_VIRTUAL}x the same-run virtual-bus median",
            ),
            Row(
                BENCH,
                f"lockstep, in-process link, {plant} plant, against ping-pong",
                "cycles/s",
                inproc,
                target=INPROC_OVER_PING_PONG * statistics.median(pp),
                higher_is_better=True,
                baseline=pp,
                baseline_name="raw python-can ping-pong",
                note=f"target {INPROC_OVER_PING_PONG}x the same-run ping-pong median",
            ),
        ]
    if day:
        rows.append(
            Row(
                BENCH,
                "lockstep, in-process link, real plant, against the baseline tree's loop",
                "cycles/s",
                rates("real plant, in-process link"),
                target=INPROC_OVER_VIRTUAL * statistics.median(day),
                higher_is_better=True,
                baseline=day,
                baseline_name=f"{baseline_tree.name}: its own loop over the virtual bus",
                note=f"target {INPROC_OVER_VIRTUAL}x the baseline tree's same-run median",
            )
        )
    rows.append(
        Row(
            BENCH,
            "lockstep, in-process link, real plant, against the threaded in-process link",
            "cycles/s",
            rates("real plant, in-process link"),
            higher_is_better=True,
            baseline=rates("real plant, in-process, threaded"),
            baseline_name="the threaded in-process link (device thread, 2 wake-ups a cycle)",
        )
    )
    rows.append(
        Row(
            BENCH,
            "lockstep, python-can virtual bus, real plant",
            "cycles/s",
            rates("real plant, CAN virtual"),
            target=TARGET,
            higher_is_better=True,
            baseline=pp,
            baseline_name="raw python-can ping-pong",
        )
    )
    for q in (99, 50):
        rows.append(
            Row(
                BENCH,
                f"controller CPU per cycle p{q} (send + receive + decode), in-process, real plant",
                "µs",
                work("real plant, in-process link", q),
                target=WORK_P99_TARGET if q == 99 else None,
                baseline=work("real plant, CAN virtual", q),
                baseline_name="virtual bus",
            )
        )
    for r in rows:
        r.quick = quick
    return rows, runs


def codec_part(n: int, repeat: int, quick: bool) -> list[Row]:
    print("\n== protocol cost per frame ==")
    for name, cost in codec_cost(n).items():
        print(f"{name:34s} {_ms(cost)}")
    ours, loop = [], []
    for _ in range(max(repeat, 3)):
        a, b = encoder_cost(n)
        ours.append(a)
        loop.append(b)
    return [
        Row(
            BENCH,
            "frame encoder (payload + counter + CRC-8), FEEDBACK_MOTION",
            "µs",
            _us(ours),
            baseline=_us(loop),
            baseline_name="the per-signal loop encoder it replaced",
            quick=quick,
        )
    ]


def bus_load_part(frames) -> None:
    print("\n== bus load of a 1 kHz loop on 1 Mbit/s classic CAN ==")
    from drivers.protocol import COMMAND, FEEDBACK_HYDRAULIC, FEEDBACK_MOTION, HEARTBEAT

    by_id: dict[int, list[int]] = {}
    for can_id, data in frames:
        by_id.setdefault(can_id, []).append(can_frame_bits(can_id, data))
    per_cycle = 0.0
    for layout in (COMMAND, FEEDBACK_MOTION, FEEDBACK_HYDRAULIC):
        bits = by_id[layout.frame_id]
        per_cycle += statistics.fmean(bits)
        print(
            f"{layout.name:20s} {statistics.fmean(bits):6.1f} bits/frame mean, "
            f"{max(bits)} max ({len(bits)} frames)"
        )
    hb_bits = can_frame_bits(HEARTBEAT.frame_id, HEARTBEAT.pack((2, 1, 0, 0, 0, 0, 1e-3), 0))
    load = (per_cycle * 1000 + hb_bits * 10) / 1e6
    print(
        f"per cycle {per_cycle:.1f} bits + heartbeat {hb_bits} bits at 10 Hz: "
        f"bus load {load * 100:.1f} % at 1 kHz"
    )
    print(
        f"loop rate at 100 % bus load: {1e6 / per_cycle:.0f} Hz "
        f"(worst-case stuffing: {1e6 / (3 * 135):.0f} Hz)"
    )


def canopen_part(n: int, repeat: int, quick: bool, own_rate: float | None) -> list[Row]:
    print("\n== lockstep loop through the canopen stack (CiA 408 valve node) ==")
    co: dict[str, list] = {"1 node": [], "2 nodes": []}
    for _ in range(repeat):
        for label, nodes in (("1 node", "32"), ("2 nodes", "32,33")):
            co[label].append(canopen_lockstep(n, nodes=nodes, keep_frames=nodes == "32,33"))
    rows = []
    for label, runs in co.items():
        rates = [r[0] for r in runs]
        rtt = np.concatenate([r[1] for r in runs])
        work = np.concatenate([r[2] for r in runs])
        rate = statistics.median(rates)
        own = f"; {rate / own_rate:4.2f}x the own protocol (virtual bus)" if own_rate else ""
        print(
            f"canopen, {label:8s} {rate:8.0f} cycles/s{own}; round trip median "
            f"{_ms(np.median(rtt))} p99 {_ms(np.percentile(rtt, 99))}; host work per cycle "
            f"median {_ms(np.median(work))} p99 {_ms(np.percentile(work, 99))}"
        )
        rows.append(
            Row(
                BENCH,
                f"lockstep through the canopen stack, {label}",
                "cycles/s",
                rates,
                target=CANOPEN_TARGET,
                higher_is_better=True,
                quick=quick,
            )
        )
    print("\n== bus load of two CiA 408 valve nodes at 1 kHz on 1 Mbit/s ==")
    canopen_bus_load(co["2 nodes"][0][3], n)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(ap)
    ap.add_argument("--cycles", type=int, default=None, help="lockstep cycles per run")
    ap.add_argument("--repeat", type=int, default=None, help="interleaved rounds of each loop")
    ap.add_argument("--part", choices=PARTS, action="append", help="only these (repeatable)")
    ap.add_argument(
        "--baseline-tree",
        type=Path,
        default=None,
        metavar="DIR",
        help="a source tree of the project (e.g. as issue 15 found it: git archive 8f96b20): "
        "its lockstep loop over the virtual bus is run in each lockstep round",
    )
    args = ap.parse_args(argv)
    tree = args.baseline_tree
    if tree is not None and not (tree / "benchmarks" / "bench_bus.py").is_file():
        print(
            f"bench_bus: --baseline-tree {tree}: no benchmarks/bench_bus.py there", file=sys.stderr
        )
        return 2
    n = args.cycles or (2000 if args.quick else 20000)
    repeat = args.repeat or (1 if args.quick else 3)
    parts = args.part or PARTS

    print("== baseline: raw python-can virtual bus (same run) ==")
    raw_rate = raw_send_recv(n)
    pp_rate, pp_rtt = raw_ping_pong(n)
    print(f"send + recv, one thread      {raw_rate:10.0f} frames/s")
    print(
        f"ping-pong, two threads       {pp_rate:10.0f} round trips/s   "
        f"rtt median {_ms(np.median(pp_rtt))}  p99 {_ms(np.percentile(pp_rtt, 99))}"
    )
    rows: list[Row] = []
    own_rate = None
    if "codec" in parts:
        rows += codec_part(20_000 if args.quick else 100_000, repeat, args.quick)
    if "lockstep" in parts:
        part_rows, runs = lockstep_part(n, repeat, args.quick, tree)
        rows += part_rows
        bus_load_part(runs["real plant, CAN virtual"][0][2])
        own_rate = statistics.median(r[0] for r in runs["real plant, CAN virtual"])
    if "canopen" in parts:
        rows += canopen_part(n, repeat, args.quick, own_rate)
    emit(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
