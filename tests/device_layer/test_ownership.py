"""One owner per device (issue 14, "Safety gaps"): two real controllers' drivers on one
python-can ``virtual`` bus against one simulated device (the registered ``sim`` backend);
exactly one arms, the other is told who owns the device, and nothing the other sends moves
the table.

The referee of "the table did not move from the second" is the plant itself: the loser
(and a rogue that ignores the refusal and sends full-opening commands of its own session
straight onto the bus) would drive the table to its stroke within a few hundred cycles,
while the winner's P loop holds it at its own set-point.
"""

from __future__ import annotations

import random
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from drivers import DeviceState, open_device
from drivers.can_driver import CanLink
from drivers.errors import DriverError, DriverOwnedError
from drivers.protocol import COMMAND, SESSION_MASK, FaultCode

from clisupport import assert_one_line_error, run_cli

SIM = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=30&transport=can"
#: real time: a generous watchdog (this checks ownership, not the machine's scheduling)
SIM_REALTIME = "sim:nbut?specimen=nbut-sdof&clock=realtime&watchdog=3000&transport=can"
TRIALS = {"lockstep": 24, "realtime": 6}
#: the winner's set-point and how far the table may be from it at the end (m)
TARGET, TOLERANCE = 0.002, 3e-4
OWNED = re.compile(
    r"device node 1 is owned by controller 0x([0-9A-F]{4}) since "
    r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC \(\d+ s ago\); it refused ARM from this controller "
    r"\(0x([0-9A-F]{4})\)"
)


def _p_loop(dev, gain: float, n: int, peak: list, fb=None) -> object:
    """``n`` cycles of a P loop to :data:`TARGET` from ``fb`` (default the newest);
    returns the last feedback (not yet answered)."""
    fb = fb or dev.recv_feedback()
    for _ in range(n):
        peak[0] = max(peak[0], abs(fb.table_displacement))
        dev.send_command(fb.cycle, gain * (TARGET - fb.table_displacement))
        fb = dev.recv_feedback(fb.cycle + 1)
    return fb


def _trial(seed: int, p_gain: float, clock: str = "lockstep") -> list[str]:
    """One race of two drivers to arm; returns what went wrong (empty: nothing)."""
    rng = random.Random(seed)
    problems: list[str] = []
    realtime = clock == "realtime"
    with open_device(SIM_REALTIME if realtime else SIM) as first:
        sim = first.simulator
        channel = first.link.channel
        with (
            open_device(f"can:virtual:{channel}?ack_timeout=2") as second,
            CanLink("virtual", channel) as rogue,
        ):
            devs = [first, second]
            rng.shuffle(devs)  # which driver (the sim's own or the plain can: one) goes first
            delays = [rng.uniform(0, 0.02), rng.uniform(0, 0.02)]
            outcome: dict = {}

            def arm(i: int) -> None:
                time.sleep(delays[i])
                try:
                    devs[i].arm()
                    outcome[i] = "armed"
                except DriverOwnedError as err:
                    outcome[i] = err

            threads = [threading.Thread(target=arm, args=(i,)) for i in range(2)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(10)
            won = [i for i in range(2) if outcome.get(i) == "armed"]
            if len(won) != 1:
                return [f"seed {seed}: {len(won)} armed ({outcome})"]
            winner, loser = devs[won[0]], devs[1 - won[0]]
            err = outcome[1 - won[0]]
            m = OWNED.search(str(err))
            if not m:
                problems.append(f"seed {seed}: message {err}")
            elif (int(m[1], 16), int(m[2], 16)) != (winner.owner_id, loser.owner_id):
                problems.append(f"seed {seed}: names 0x{m[1]} / 0x{m[2]}")
            # the loser's driver sends nothing and disarms nothing of the winner's
            try:
                loser.send_command(0, 1.0)
                problems.append(f"seed {seed}: the loser's driver sent a command")
            except DriverOwnedError:
                pass
            loser.disarm()
            # a rogue ignoring the refusal: full-opening commands for the device's current
            # cycle, of a session that is not the winner's
            session = (winner.ownership.nonce + rng.randrange(1, SESSION_MASK)) & SESSION_MASK
            sent = [0]
            stop = threading.Event()

            def flood() -> None:
                while not stop.is_set() and sent[0] < 400:
                    data = COMMAND.pack((sim.cycle & 0xFFFF, 1.0, session), sent[0] & 15)
                    rogue.send(COMMAND.frame_id, data)
                    sent[0] += 1
                    time.sleep(rng.uniform(0, 1e-3))

            flooder = threading.Thread(target=flood)
            peak = [0.0]
            flooder.start()
            try:
                fb = _p_loop(winner, p_gain, 600, peak)
            finally:
                stop.set()
                flooder.join(10)
            fb = _p_loop(winner, p_gain, 50, peak, fb)  # the rogue's last frames are in
            if fb.state != DeviceState.ARMED or sim.fault_code != FaultCode.NONE:
                problems.append(f"seed {seed}: winner's run ended {fb.state.name}")
            # real time: late commands are held on a loaded machine, the P loop overshoots
            # more (4.1 mm seen for a 2 mm step); the rogue's full opening would reach the
            # stroke (the lockstep trial without the session check ends in STROKE_LIMIT)
            tolerance = 3 * TOLERANCE if realtime else TOLERANCE
            bound = 4 * TARGET if realtime else 2 * TARGET
            if abs(fb.table_displacement - TARGET) > tolerance or peak[0] > bound:
                problems.append(
                    f"seed {seed}: table at {fb.table_displacement * 1e3:.3f} mm "
                    f"(peak {peak[0] * 1e3:.3f} mm)"
                )
            if sim.stats.commands_foreign != sent[0] or sim.stats.requests_refused_owned < 1:
                problems.append(
                    f"seed {seed}: {sim.stats.commands_foreign} foreign commands discarded "
                    f"of {sent[0]}, {sim.stats.requests_refused_owned} requests refused"
                )
            if sim.stats.lost or sim.stats.repeated:
                problems.append(f"seed {seed}: the device judged the link bad ({sim.stats})")
            time.sleep(0.25)  # a heartbeat (100 ms) carries the final count
            winner.poll()
            reports = [f for f in winner.take_faults() if f.code == "FOREIGN_COMMANDS"]
            if not reports or reports[-1].detail != min(sent[0], 255):
                problems.append(f"seed {seed}: foreign commands reported {reports}")
            winner.disarm()
            if sim.owner != 0:
                problems.append(f"seed {seed}: still owned after DISARM")
    return problems


@pytest.mark.parametrize("clock", list(TRIALS))
def test_two_controllers_race_to_arm_one_device(p_gain, clock):
    problems = []
    for seed in range(TRIALS[clock]):
        problems += _trial(seed, p_gain, clock)
    print(f"ownership race, {clock}: {TRIALS[clock]} trials, {len(problems)} failures")
    assert not problems, problems


def _second(first):
    return open_device(f"can:virtual:{first.link.channel}?ack_timeout=2")


def test_ownership_ends_on_disarm_estop_and_watchdog():
    with open_device(SIM.replace("=30", "=1")) as a, _second(a) as b:
        sim = a.simulator
        a.arm()
        assert a.owns and sim.owner == a.owner_id
        a.disarm()
        assert not a.owns and sim.owner == 0
        b.arm()  # the device is free again: the other one may have it
        assert b.owns and sim.owner == b.owner_id
        with pytest.raises(DriverOwnedError, match=f"0x{b.owner_id:04X}"):
            a.arm()
        with pytest.raises(DriverOwnedError):
            a.reset()
        # an e-stop is anybody's: the non-owner stops the table, the ownership ends
        assert a.estop(timeout=1.0)
        assert sim.state == DeviceState.ESTOP and sim.owner == 0
        b.poll(0.05)
        assert not b.owns
        a.reset()
        a.arm()
        # the watchdog (lockstep 1 s without a command) ends it too
        deadline = time.monotonic() + 5
        while sim.state == DeviceState.ARMED and time.monotonic() < deadline:
            a.poll(0.05)
        assert sim.fault_code == FaultCode.WATCHDOG and sim.owner == 0
        a.poll(0.2)
        assert not a.owns
        b.reset()
        b.arm()
        assert b.owns


def test_an_arm_without_an_owner_id_is_refused():
    # a controller of an older protocol version (no owner, no nonce) cannot arm
    with open_device(SIM) as a, CanLink("virtual", a.link.channel) as old:
        from drivers.protocol import CONTROL, Request

        old.send(CONTROL.frame_id, CONTROL.pack((int(Request.ARM), 7, 0, 0), 0))
        deadline = time.monotonic() + 2
        while a.heartbeat.ack_sequence != 7 and time.monotonic() < deadline:
            a.poll(0.05)
        assert a.heartbeat.ack_result.name == "UNKNOWN_REQUEST"
        assert a.simulator.state == DeviceState.DISARMED


def test_a_second_program_on_the_serial_port_is_told_it_is_in_use(tmp_path):
    # `stsi sim` on a pty in its own process; this process's driver has the port; a
    # second `stsi run` (another process) must hear "in use", not "closed by the other side"
    sim = subprocess.Popen(
        [sys.executable, "-m", "stsi_hil.cli", "sim", "--bus", "serial:pty", "--table", "nbut"]
        + ["--duration", "120"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first: list[str] = []
        reader = threading.Thread(target=lambda: first.append(sim.stdout.readline()), daemon=True)
        reader.start()
        reader.join(60)
        m = re.search(r" on serial:(\S+) ", first[0] if first else "")
        assert m, (first, sim.poll())
        url = f"serial:{m[1]}?open_timeout=20&ack_timeout=5"
        with open_device(url) as dev:
            out = tmp_path / "second.h5"
            proc = run_cli(
                "run",
                "nbut-sine-7hz",
                "--device",
                url,
                "--table",
                "nbut",
                "--yes",
                "--no-console",
                "--out",
                str(out),
            )
            assert_one_line_error(proc, f"port {m[1]} is in use", "another program")
            assert not out.exists()
            dev.arm()  # the first still has the device to itself
            assert dev.state == DeviceState.ARMED and dev.owns
            dev.disarm()
    finally:
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(20)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()


def test_stsi_run_on_a_device_another_controller_owns_is_one_line(tmp_path, capsys):
    from stsi_hil import cli

    with open_device(SIM) as owner:
        owner.arm()
        out = tmp_path / "second.h5"
        argv = ["run", "nbut-sine-7hz", "--device", f"can:virtual:{owner.link.channel}"]
        rc = cli.main(argv + ["--table", "nbut", "--yes", "--no-console", "--out", str(out)])
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1, lines
        assert f"is owned by controller 0x{owner.owner_id:04X} since " in lines[0], lines
        assert not out.exists()
        owner.poll()
        assert owner.owns and owner.simulator.state == DeviceState.ARMED
        assert owner.simulator.stats.commands_foreign == 0
        owner.disarm()


def test_owner_ids_from_the_url_name_the_controllers():
    with open_device(SIM + "&owner=4660") as a:
        with open_device(f"can:virtual:{a.link.channel}?owner=43981&ack_timeout=2") as b:
            a.arm()
            with pytest.raises(DriverOwnedError, match=r"controller 0x1234 since .*\(0xABCD\)"):
                b.arm()
    with pytest.raises(DriverError, match="option owner='0': must be >= 1"):
        open_device("sim:nbut?owner=0")
