"""Captures are data (issue 17): a controller run recorded off the bus with python-can's
own writers (ASC, BLF, candump log behind a can.Notifier) and imported with ``stsi
import`` gives the run log the controller wrote itself — the same rows, the same
feedback bit for bit, the commands to the wire's quantization, the same FRF — on the own
protocol and on CANopen. Referees: the controller's own run log (written by the driver's
decoding, not the importer's), python-can's writers and readers for the file formats,
cantools with the project's DBC for the signal decoding."""

from __future__ import annotations

import json
import uuid

import can
import cantools
import numpy as np
import pytest
from capturetools import RANDOM, SPECIMEN, TABLE, drain, record

from drivers import open_device
from drivers.can_driver import CanLink
from drivers.errors import DriverOwnedError
from drivers.protocol import COMMAND, DBC_PATH, LAYOUTS, SESSION_MASK, ProtocolIds
from sim_backend.canopen_node import EDS_PATH, SimulatedValveNodes
from sim_backend.device import SimulatedServoController
from stsi_hil.capture import CaptureError, bus_setup, import_capture, read_capture
from stsi_hil.capture.frames import signal_values
from stsi_hil.measure import run_frf
from stsi_hil.runlog import read_run
from stsi_hil.safety import State
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

from clisupport import run_cli

# the lockstep watchdogs wide: a machine busy with other tests may stall the loop for
# seconds (the import, not the loop's timing, is under test)
OWN = f"sim:{TABLE}?specimen={SPECIMEN}&lockstep_timeout=60&transport=can"
CANOPEN = f"sim-canopen:{TABLE}?specimen={SPECIMEN}&sync_timeout=60"
FORMATS = ("asc", "blf", "log")
#: the wire's command increment: own protocol 1e-6, the simulated valve 1/16384
STEP = {"own": 1e-6, "canopen": 1 / 16384}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One run per protocol, each captured in the three formats at once."""
    out = {}
    for name, url in (("own", OWN), ("canopen", CANOPEN)):
        rec = record(tmp_path_factory.mktemp(name), url, formats=FORMATS)
        assert rec.result.state == "COMPLETE", rec.result
        out[name] = rec
    return out


def _import(rec, ext: str, device: str | None = None, **kw):
    cap = read_capture(rec.captures[ext])
    out = rec.captures[ext].with_name(f"imported-{ext}.h5")
    params = load_system(TABLE, SPECIMEN)
    summary = import_capture(
        cap, out, params, load_test_profile(rec.profile), bus_setup(device, cap), **kw
    )
    return summary, read_run(out)


def _assert_same_run(log, imp, step: float) -> None:
    """The imported log holds the controller's rows: the feedback identical (both decode
    the same bits), the command to half the wire's increment (the log keeps the value
    before the wire's rounding), the reference and state identical."""
    assert len(imp) == len(log)
    for ch in ("table_displacement", "table_acceleration", "load_pressure", "spool"):
        np.testing.assert_array_equal(imp.channels[ch], log.channels[ch], err_msg=ch)
    for ch in ("time", "reference", "state"):
        np.testing.assert_array_equal(imp.channels[ch], log.channels[ch], err_msg=ch)
    du = np.abs(imp.channels["command"] - log.channels["command"])
    assert du.max() <= 0.5 * step * (1 + 1e-9), du.max()


def _assert_same_frf(log, imp) -> None:
    m_log, m_imp = run_frf(log), run_frf(imp)
    np.testing.assert_array_equal(m_imp.frequency_hz, m_log.frequency_hz)
    # the FRF is reference -> displacement: both identical, so the estimates agree to
    # the last bits of the arithmetic
    np.testing.assert_allclose(m_imp.response, m_log.response, rtol=1e-12, atol=0)
    np.testing.assert_allclose(m_imp.coherence, m_log.coherence, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("ext", FORMATS)
@pytest.mark.parametrize("protocol", ["own", "canopen"])
def test_a_captured_run_imports_to_the_controllers_own_log(recorded, protocol, ext):
    rec = recorded[protocol]
    device = None if protocol == "own" else CANOPEN
    summary, imp = _import(rec, ext, device)
    log = read_run(rec.log)
    _assert_same_run(log, imp, STEP[protocol])
    _assert_same_frf(log, imp)
    assert summary["final_state"] == "COMPLETE" and imp.attrs["final_state"] == "COMPLETE"
    assert summary["commands_following_profile"] == len(log)
    assert imp.attrs["source"] == "bus capture" and imp.attrs["capture_file"] == f"run.{ext}"
    assert json.loads(imp.attrs["gains"]) == json.loads(log.attrs["gains"])
    assert json.loads(imp.attrs["frf"]) == json.loads(log.attrs["frf"])


def test_stsi_frf_and_calibrate_read_an_imported_capture(recorded, tmp_path):
    rec = recorded["canopen"]
    out = tmp_path / "imported.h5"
    proc = run_cli(
        "import",
        str(rec.captures["blf"]),
        "--device",
        CANOPEN,
        "--test",
        str(rec.profile),
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["cycles"] == len(read_run(rec.log)) and summary["run_log"] == str(out)
    frf = [json.loads(run_cli("frf", str(p), "--json").stdout) for p in (rec.log, out)]
    assert frf[0]["indicators"] == frf[1]["indicators"]
    cal = []
    for p in (rec.log, out):
        proc = run_cli("calibrate", str(p), "--json", timeout=300)
        assert proc.returncode == 0, proc.stderr
        cal.append(json.loads(proc.stdout)["parameters"])
    # the calibration sees the coarser setpoint increments (1/16384) of the bus, not the
    # controller's float command: each fitted value agrees within its own uncertainty
    for name, fit in cal[0].items():
        got = cal[1][name]
        assert abs(got["value"] - fit["value"]) <= 2 * fit["std"], (name, fit, got)


def test_two_valves_with_a_split_import_their_mean(tmp_path):
    url = f"{CANOPEN}&node=32,33&split=1.2,0.8"
    rec = record(tmp_path, url, duration=2.0)
    assert rec.result.state == "COMPLETE", rec.result
    summary, imp = _import(rec, "blf", url)
    assert summary["protocol"] == "CANopen nodes 32, 33"
    # the first node's setpoint carries u·1.2 in 1/16384 increments
    _assert_same_run(read_run(rec.log), imp, STEP["canopen"] / 1.2)


def test_a_real_time_run_imports(tmp_path):
    # real time: the loop may skip cycles or run a cycle on its last sample (two commands
    # for one cycle); the device's watchdog is wide so that a machine busy with other
    # tests does not trip the run (the import, not the timing, is under test)
    rec = record(tmp_path, f"{OWN}&clock=realtime&watchdog=5000", duration=3.0)
    assert rec.result.state == "COMPLETE", rec.result
    summary, imp = _import(rec, "blf")
    assert not imp.attrs["capture_lockstep"]
    _assert_same_run(read_run(rec.log), imp, STEP["own"])


def test_a_console_run_holds_then_starts_where_the_commands_follow_the_profile(tmp_path):
    rec = record(tmp_path, OWN, duration=2.0, hold=0.3, formats=("log",))
    assert rec.result.state == "COMPLETE", rec.result
    log = read_run(rec.log)
    held = int(np.sum(log.channels["state"] == float(State.ARMED)))
    assert held > 20  # the hold is in the log: ARMED rows, reference = held position
    summary, imp = _import(rec, "log")
    assert summary["start_row"] == held
    _assert_same_run(log, imp, STEP["own"])


def test_a_device_trip_is_in_the_imported_states_and_events(tmp_path):
    rec = record(tmp_path, f"{OWN}&supply_loss_at=1500&supply_decay=0.01", duration=3.0)
    assert rec.result.state == "TRIPPED"
    log = read_run(rec.log)
    summary, imp = _import(rec, "blf")
    assert summary["final_state"] == "TRIPPED" == imp.attrs["final_state"]
    np.testing.assert_array_equal(imp.channels["state"], log.channels["state"])
    np.testing.assert_array_equal(
        imp.channels["table_displacement"], log.channels["table_displacement"]
    )
    faults = [e for e in imp.events if e["kind"] == "device_fault"]
    assert faults and "SUPPLY_PRESSURE" in faults[0]["message"], imp.events
    # while tripped the controller ramps to rest: the P loop's reference is recovered
    # from its commands, to their increment times V/(CF·Gp)
    p = load_system(TABLE, SPECIMEN)
    tripped = log.channels["state"] == float(State.TRIPPED)
    tol = 1e-6 * p.volts_per_full_opening / (p.CF * p.Gp)
    dr = np.abs(imp.channels["reference"] - log.channels["reference"])[tripped]
    assert dr.max() <= tol, (dr.max(), tol)


def test_the_vectorized_decoding_is_cantools_bit_for_bit():
    # referee: cantools reads the project's DBC itself and decodes random payloads
    db = cantools.database.load_file(str(DBC_PATH))
    rng = np.random.default_rng(17)
    words = rng.integers(0, 2**63, size=2000, dtype=np.int64).astype(np.uint64) * np.uint64(2)
    words |= rng.integers(0, 2, size=words.size).astype(np.uint64)
    for name, layout in LAYOUTS.items():
        msg = db.get_message_by_name(name)
        got = {s: signal_values(words, sig) for s, sig in layout.signals.items()}
        for k in range(0, words.size, 97):
            want = msg.decode(int(words[k]).to_bytes(8, "little"), decode_choices=False)
            for s, v in want.items():
                assert got[s][k] == pytest.approx(v, rel=1e-12, abs=1e-12), (name, s, k)


def test_without_a_test_profile_the_p_loops_reference_comes_from_the_commands(recorded):
    rec = recorded["own"]
    cap = read_capture(rec.captures["blf"])
    out = rec.captures["blf"].with_name("no-profile.h5")
    p = load_system(TABLE, SPECIMEN)
    import_capture(cap, out, p, None, bus_setup(None, cap))
    imp, log = read_run(out), read_run(rec.log)
    tol = 0.5e-6 * p.volts_per_full_opening / (p.CF * p.Gp) * (1 + 1e-6)
    dr = np.abs(imp.channels["reference"] - log.channels["reference"])
    assert dr.max() <= tol, (dr.max(), tol)
    assert "recovered from the commands" in imp.attrs["reference_source"]


def test_another_profile_is_refused_naming_the_first_command(recorded, tmp_path):
    rec = recorded["own"]
    other = tmp_path / "other.toml"
    other.write_text(RANDOM.replace("DURATION", "8").replace("seed = 11", "seed = 12"))
    cap = read_capture(rec.captures["blf"])
    with pytest.raises(CaptureError) as info:
        import_capture(
            cap,
            tmp_path / "x.h5",
            load_system(TABLE, SPECIMEN),
            load_test_profile(other),
            bus_setup(None, cap),
        )
    msg = str(info.value)
    assert "run.blf: frame" in msg and "do not follow this test profile" in msg
    assert not (tmp_path / "x.h5").exists()


# ---------------------------------------------------------------------------- bad input


def _cli_import(capture, tmp_path, *extra):
    out = tmp_path / "out.h5"
    proc = run_cli("import", str(capture), "--table", TABLE, "--out", str(out), *extra)
    return proc, out


def _refused(proc, out, *needles) -> str:
    """Exit 2, one line naming the problem, and nothing written (no run log, no partial
    file left beside it)."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if ".partial" in p.name]
    return lines[0]


def _log_lines(rec) -> list[str]:
    return rec.captures["log"].read_text().splitlines(keepends=True)


def _write_lines(path, lines) -> None:
    path.write_text("".join(lines))


def _nth(lines, needle: str, n: int) -> int:
    hits = [i for i, ln in enumerate(lines) if needle in ln]
    return hits[n]


def _edit_frame(line: str, edit) -> str:
    """A candump log line ``(time) channel ID#DATA [flags]`` with DATA replaced by
    ``edit(DATA)``."""
    words = line.split()
    cid, data = words[2].split("#")
    words[2] = f"{cid}#{edit(data)}"
    return " ".join(words) + "\n"


def test_an_unknown_format_is_refused(recorded, tmp_path):
    bad = tmp_path / "run.pcap"
    bad.write_bytes(recorded["own"].captures["blf"].read_bytes())
    proc, out = _cli_import(bad, tmp_path)
    _refused(proc, out, "run.pcap", "unknown capture format '.pcap'", ".asc, .blf, .log")


@pytest.mark.parametrize("ext", FORMATS)
def test_a_truncated_capture_is_refused(recorded, tmp_path, ext):
    data = recorded["own"].captures[ext].read_bytes()
    bad = tmp_path / f"cut.{ext}"
    bad.write_bytes(data[: int(len(data) * 0.6) + 3])  # mid-line, mid-object
    proc, out = _cli_import(bad, tmp_path)
    line = _refused(proc, out, f"cut.{ext}")
    assert "truncated" in line or "damaged" in line, line


def test_an_asc_file_cut_at_a_line_end_lacks_its_end_marker(recorded, tmp_path):
    lines = recorded["own"].captures["asc"].read_text().splitlines(keepends=True)
    bad = tmp_path / "cut.asc"
    _write_lines(bad, lines[: len(lines) // 2])
    proc, out = _cli_import(bad, tmp_path)
    _refused(proc, out, "cut.asc", "truncated", "End TriggerBlock")


def test_binary_garbage_in_a_text_capture_names_the_frame(recorded, tmp_path):
    data = recorded["own"].captures["asc"].read_bytes()
    bad = tmp_path / "garbage.asc"
    bad.write_bytes(data[:5000] + b"\xff\xfe\x00garbage\n" + data[5000:])
    proc, out = _cli_import(bad, tmp_path)
    _refused(proc, out, "garbage.asc", "damaged Vector ASC file at frame")


def test_a_damaged_frame_fails_its_crc_naming_index_time_and_id(recorded, tmp_path):
    lines = _log_lines(recorded["own"])
    k = _nth(lines, " 683#", 500)
    lines[k] = _edit_frame(lines[k], lambda d: d[:2] + f"{int(d[2], 16) ^ 0x4:X}" + d[3:])
    bad = tmp_path / "flipped.log"
    _write_lines(bad, lines)
    proc, out = _cli_import(bad, tmp_path)
    _refused(proc, out, "flipped.log", f"frame {k} (t = ", "id 0x683", "CRC-8", "damaged frame")


def test_a_frame_missing_from_the_capture_breaks_its_counter(recorded, tmp_path):
    lines = _log_lines(recorded["own"])
    k = _nth(lines, " 684#", 700)
    del lines[k]
    k = next(i for i in range(k, len(lines)) if " 684#" in lines[i])  # the next one notices
    bad = tmp_path / "gap.log"
    _write_lines(bad, lines)
    proc, out = _cli_import(bad, tmp_path)
    _refused(
        proc,
        out,
        "gap.log",
        f"frame {k} (t = ",
        "id 0x684",
        "rolling counter",
        "1 frame(s) missing",
    )


def test_a_frame_held_twice_is_a_repeated_counter(recorded, tmp_path):
    lines = _log_lines(recorded["own"])
    k = _nth(lines, " 682#", 300)
    lines.insert(k + 1, lines[k])
    bad = tmp_path / "twice.log"
    _write_lines(bad, lines)
    proc, out = _cli_import(bad, tmp_path)
    _refused(proc, out, "twice.log", f"frame {k + 1} ", "id 0x682", "a frame held twice")


def test_frames_of_another_node_are_named(recorded, tmp_path):
    proc, out = _cli_import(
        recorded["own"].captures["blf"], tmp_path, "--device", "can:virtual:bench?node=2"
    )
    _refused(
        proc, out, "no feedback frames of own-protocol node 2", "is node 1's FEEDBACK", "node=1"
    )


def test_a_capture_without_own_protocol_feedback_is_named(recorded, tmp_path):
    cap = recorded["canopen"].captures["blf"]
    proc, out = _cli_import(cap, tmp_path)
    _refused(proc, out, "run.blf", "a CANopen capture", "--device")
    proc, out = _cli_import(cap, tmp_path, "--device", "can:virtual:bench")
    _refused(proc, out, "no feedback frames of own-protocol node 1", "is a CANopen SYNC")
    empty = tmp_path / "empty.log"
    empty.write_text("")
    proc, out = _cli_import(empty, tmp_path)
    _refused(proc, out, "empty.log", "no own-protocol feedback and no CANopen SYNC")


def test_a_sync_missing_from_a_canopen_capture_is_named(recorded, tmp_path):
    lines = _log_lines(recorded["canopen"])
    k = _nth(lines, " 080#", 400)
    del lines[k]
    bad = tmp_path / "nosync.log"
    _write_lines(bad, lines)
    proc, out = _cli_import(
        bad, tmp_path, "--device", CANOPEN, "--test", str(recorded["canopen"].profile)
    )
    _refused(proc, out, "nosync.log", "id 0x080", "SYNC counter", "a SYNC is missing")


def test_a_canopen_pdo_of_another_mapping_is_named(recorded, tmp_path):
    lines = _log_lines(recorded["canopen"])
    k = _nth(lines, " 1A0#", 300)
    lines[k] = _edit_frame(lines[k], lambda d: d[:-2])  # one data byte short
    bad = tmp_path / "short.log"
    _write_lines(bad, lines)
    proc, out = _cli_import(
        bad, tmp_path, "--device", CANOPEN, "--test", str(recorded["canopen"].profile)
    )
    _refused(proc, out, "short.log", f"frame {k} ", "id 0x1A0", "TPDO1", "another PDO mapping")


def test_an_existing_run_log_is_never_overwritten(recorded, tmp_path):
    out = tmp_path / "out.h5"
    out.write_bytes(b"precious")
    proc = run_cli(
        "import", str(recorded["own"].captures["blf"]), "--table", TABLE, "--out", str(out)
    )
    assert proc.returncode == 2 and "exists" in proc.stderr
    assert out.read_bytes() == b"precious"


def test_the_wrong_profile_is_refused_on_the_command_line(recorded, tmp_path):
    proc, out = _cli_import(recorded["own"].captures["log"], tmp_path, "--test", "nbut-sine-7hz")
    _refused(proc, out, "run.log: frame", "id 0x682")


def test_one_capture_of_a_shared_bus_imports_either_protocol(tmp_path):
    # an own-protocol device (node 2) and a CANopen valve (node 32) on one bus, each in a
    # P loop of its own; the capture holds both, and each imports to what its driver
    # delivered (referee: the drivers' own Feedback objects); no test profile: the P
    # loop's reference is recovered from the commands
    ch = f"mixed-{uuid.uuid4().hex[:8]}-bus"
    p = load_system(TABLE, SPECIMEN)
    gain = p.CF * p.Gp / p.volts_per_full_opening
    ids = ProtocolIds(2)
    own = SimulatedServoController(
        CanLink("virtual", ch, receive=ids.controller), p, ids=ids
    ).start()
    valves = SimulatedValveNodes("virtual", ch, p, nodes=[32])
    logger_bus = can.Bus(interface="virtual", channel=ch)
    path = tmp_path / "bus.blf"
    notifier = can.Notifier(logger_bus, [can.Logger(str(path))])
    co_url = f"canopen:virtual:{ch}?node=32&eds={EDS_PATH}&clock=lockstep"
    loops = {"own": [], "canopen": []}
    try:
        with (
            open_device(f"can:virtual:{ch}?node=2") as a,
            open_device(co_url) as b,
        ):
            a.arm()
            b.arm()
            fa, fb = a.recv_feedback(), b.recv_feedback()
            for k in range(400):
                r = 0.003 * np.sin(k * 0.02)
                ua = gain * (r - fa.table_displacement)
                ub = gain * (r - fb.table_displacement)
                loops["own"].append((fa, ua, r))
                loops["canopen"].append((fb, ub, r))
                a.send_command(fa.cycle, ua)
                b.send_command(fb.cycle, ub)
                fa, fb = a.recv_feedback(fa.cycle + 1), b.recv_feedback(fb.cycle + 1)
    finally:
        drain(logger_bus)
        notifier.stop()
        logger_bus.shutdown()
        valves.close()
        own.close()
    cap = read_capture(path)
    for name, url, step in (
        ("own", f"can:virtual:{ch}?node=2", STEP["own"]),
        ("canopen", co_url, STEP["canopen"]),
    ):
        out = tmp_path / f"{name}.h5"
        summary = import_capture(cap, out, p, None, bus_setup(url, cap))
        imp = read_run(out)
        fbs = loops[name]
        assert len(imp) == len(fbs), (name, summary)
        x = np.array([f.table_displacement for f, _, _ in fbs])
        np.testing.assert_array_equal(imp.channels["table_displacement"], x)
        u = np.clip([v for _, v, _ in fbs], -1, 1)
        assert np.max(np.abs(imp.channels["command"] - u)) <= 0.5 * step * (1 + 1e-9), name
        r = np.array([v for _, _, v in fbs])
        tol = 0.5 * step / gain * (1 + 1e-6)
        assert np.max(np.abs(imp.channels["reference"] - r)) <= tol, name


def test_a_capture_of_two_controllers_imports_the_owners_run(tmp_path):
    # two drivers on one device: the second's ARM is refused, then a rogue on its behalf
    # sends commands of its own session (and counters) during the first's run; the
    # capture imports to what the owner's driver delivered (referee: its Feedback objects)
    p = load_system(TABLE, SPECIMEN)
    gain = p.CF * p.Gp / p.volts_per_full_opening
    path = tmp_path / "two.blf"
    loop = []
    with open_device(OWN) as owner:
        ch = owner.link.channel
        logger_bus = can.Bus(interface="virtual", channel=ch)
        notifier = can.Notifier(logger_bus, [can.Logger(str(path))])
        try:
            with (
                open_device(f"can:virtual:{ch}") as other,
                CanLink("virtual", ch) as rogue,
            ):
                owner.arm()
                with pytest.raises(DriverOwnedError):
                    other.arm()
                session = (owner.ownership.nonce + 7) & SESSION_MASK
                fb = owner.recv_feedback()
                for k in range(300):
                    u = gain * (0.002 - fb.table_displacement)
                    loop.append((fb, u))
                    owner.send_command(fb.cycle, u)
                    if k % 3 == 0:
                        data = COMMAND.pack((fb.cycle + 1, 1.0, session), (k // 3) & 15)
                        rogue.send(COMMAND.frame_id, data)
                    fb = owner.recv_feedback(fb.cycle + 1)
                owner.disarm()
            assert owner.simulator.stats.commands_foreign == 100
        finally:
            drain(logger_bus)
            notifier.stop()
            logger_bus.shutdown()
    cap = read_capture(path)
    out = tmp_path / "two.h5"
    import_capture(cap, out, p, None, bus_setup(OWN, cap))
    imp = read_run(out)
    assert len(imp) == len(loop)
    x = np.array([f.table_displacement for f, _ in loop])
    np.testing.assert_array_equal(imp.channels["table_displacement"], x)
    u = np.array([v for _, v in loop])
    assert np.max(np.abs(imp.channels["command"] - u)) <= 0.5 * STEP["own"] * (1 + 1e-9)
