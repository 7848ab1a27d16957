"""Sensor faults on every channel the loop or a limit uses, judged and tiered (issue 14).

The simulated device injects the fault (``stuck=CHANNEL``, ``spike=CHANNEL``) and counts
what it injected, on its own side of the bus: that count and the injection cycle are the
referee of "detected" and "time to detect". The tier a fault must take is the one the
issue asks for: a channel the loop does not close on (acceleration, pressure, spool) is
reported and the run tapers to the test's mean; one displacement sample off is rejected
and reported, the run goes on; a displacement out of use closes the valve. Every stop is
judged against the test's own envelope from the run log with numpy alone.

False alarms: a seeded matrix of clean runs over every profile kind (random, sine dwell,
sweep, earthquake) with random parameters and seeds, with and without the typical sensor
noise and valve law, must raise no plausibility report at all; and a closed-form motion
fed to the monitor directly (no plant, no controller) raises none either, while a spike
put on it at a random sample is found on the right channel, once.
"""

import math
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from drivers.monitor import CHANNELS, PERSISTENT, FeedbackMonitor, SensorModel
from drivers.registry import open_device
from drivers.reports import DeviceState, Feedback
from stsi_hil.controller import Controller
from stsi_hil.runlog import read_run
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.random_profile import random_profile_toml  # noqa: E402

URL = "sim:nbut?specimen=nbut-sdof&lockstep_timeout=5"
RUNNING, TRIPPED = 2.0, 5.0
FAULT_AT = 2500  # device cycle of the injection (the run is RUNNING by then)


def _profile(tmp_path, kind: str, rng, duration: float = 4.0, name="t.toml"):
    if kind == "random":
        body = random_profile_toml(rng, duration)
    elif kind == "sine":
        # up to 10 Hz: above it this loop's tuning barely moves the table (a stuck channel
        # on a table that does not move is neither detectable nor harmful)
        f = float(np.exp(rng.uniform(np.log(0.5), np.log(10.0))))
        w = 2 * np.pi * f
        amp = min(10e-3, 0.15 / w, 3.0 / w**2) * rng.uniform(0.3, 1.0)
        body = f"""
[test]
kind = "sine_dwell"
[signal]
frequency = {{ value = {f}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {max(duration, 3.0 / f)}, unit = "s" }}
ramp_in = {{ value = {min(1.0, max(0.3, 1.0 / f))}, unit = "s" }}
"""
    elif kind == "sweep":
        f1 = float(rng.uniform(5.0, 12.0))
        amp = min(2e-3, 3.0 / (2 * np.pi * f1) ** 2) * rng.uniform(0.5, 1.0)
        body = f"""
[test]
kind = "sine_sweep"
[signal]
f_start = {{ value = {rng.uniform(0.5, 2.0)}, unit = "Hz" }}
f_stop = {{ value = {f1}, unit = "Hz" }}
amplitude = {{ value = {amp * 1e3}, unit = "mm" }}
duration = {{ value = {duration}, unit = "s" }}
law = "log"
ramp_in = {{ value = 0.5, unit = "s" }}
"""
    else:
        body = f"""
[test]
kind = "earthquake"
[signal]
record = "kanai-tajimi:{int(duration)}s:seed={int(rng.integers(1, 1000))}"
peak_displacement = {{ value = {rng.uniform(5.0, 30.0)}, unit = "mm" }}
"""
    path = tmp_path / name
    path.write_text(body)
    return load_test_profile(path)


def _run(tmp_path, tp, query="", name="run.h5"):
    p = load_system("nbut", "nbut-sdof")
    with open_device(URL + query) as dev:
        c = Controller(dev, p, tp, run_path=tmp_path / name)
        res = c.run()
        injected = dict(dev.simulator.stats.injected)
        faults = [f for f in dev.faults if f.source == "driver"]
    return res, read_run(tmp_path / name), injected, faults


_OWN: dict = {}


def _own_excursion(tmp_path, kind: str, tp) -> float:
    """The test's own peak excursion about its mean: a clean run of the same profile."""
    if kind not in _OWN:
        _, rec, _, _ = _run(tmp_path, tp, name=f"own-{kind}.h5")
        ch = rec.channels
        run = np.flatnonzero(ch["state"] == RUNNING)
        x, r = ch["table_displacement"][run], ch["reference"][run]
        _OWN[kind] = float(np.max(np.abs(x - np.mean(r))))
    return _OWN[kind]


def _stop_inside_envelope(rec, own: float):
    """From the run log alone: after the trip, the table stays within the test's own
    excursion about its mean (1.1 × a clean run's, at least 0.5 mm: the safe-stop bound)
    and comes to rest."""
    ch = rec.channels
    st, x, r = ch["state"], ch["table_displacement"], ch["reference"]
    run = np.flatnonzero(st == RUNNING)
    k_stop = int(run[-1]) + 1
    mean = float(np.mean(r[run]))
    after = np.abs(x[k_stop:] - mean)
    v = np.diff(x[-60:]) * rec.fs
    return float(after.max()) <= max(1.1 * own, 0.5e-3), float(np.max(np.abs(v))) < 2e-3


# ---------------------------------------------------------------- detection and tiers
CASES = [
    # (query, trip check, tier the run must take)
    (f"&stuck=table_acceleration&stuck_at={FAULT_AT}", "sensor_acceleration", "TAPER"),
    (f"&spike=table_acceleration&spike_every={FAULT_AT}", "sensor_acceleration", "TAPER"),
    (f"&stuck=load_pressure&stuck_at={FAULT_AT}", "sensor_pressure", "TAPER"),
    (f"&spike=load_pressure&spike_every={FAULT_AT}", "sensor_pressure", "TAPER"),
    (f"&stuck=spool&stuck_at={FAULT_AT}", "sensor_spool", "TAPER"),
    (f"&spike=spool&spike_every={FAULT_AT}", "sensor_spool", "TAPER"),
    (f"&stuck=table_displacement&stuck_at={FAULT_AT}", "sensor", "CLOSE_VALVE"),
    ("&spike=table_displacement&spike_every=150", "sensor_intermittent", "TAPER"),
]


@pytest.mark.parametrize("kind", ["random", "sine", "sweep", "earthquake"])
@pytest.mark.parametrize(("query", "check", "tier"), CASES, ids=[c[1] + c[0] for c in CASES])
def test_each_sensor_fault_is_detected_reported_and_tiered(tmp_path, kind, query, check, tier):
    if kind != "sine" and check in ("sensor_intermittent",):
        pytest.skip("one profile kind is enough for the intermittent count")
    rng = np.random.default_rng(zlib.crc32(kind.encode()))  # one profile per kind
    tp = _profile(tmp_path, kind, rng, duration=6.0)
    own = _own_excursion(tmp_path, kind, tp)
    res, rec, injected, faults = _run(tmp_path, tp, query)
    assert res.state == "TRIPPED", (res.state, res.trips)
    assert res.trips[0].startswith(check), res.trips
    trip = [e for e in rec.events if e.get("kind") == "trip"][0]
    assert trip["check"] == check and trip["tier"] == tier, trip
    assert sum(injected.values()) >= 1
    channel = query.split("=")[1].split("&")[0]
    assert any(CHANNELS[f.detail & (PERSISTENT - 1)] == channel for f in faults), faults
    # a spike is found at once (its sample or the next); a stuck channel when the motion
    # makes it implausible (the benchmark reports how long that takes)
    if "spike_every" in query:
        t_fault = (FAULT_AT if "spike_every=150" not in query else 5 * 150) / rec.fs
        assert abs(trip["time"] - t_fault) <= 0.3, trip["time"] - t_fault
    # the run log says why it ended
    assert not rec.complete and rec.end_reason["check"] == check
    inside, rest = _stop_inside_envelope(rec, own)
    assert inside
    # a taper ends at rest in the log; a closed valve ends the log at the trip (the table
    # stops where the valve holds it)
    assert rest or tier != "TAPER"
    k_trip = int(np.argmax(rec.channels["state"] == TRIPPED))
    u_after = rec.channels["command"][k_trip : k_trip + 50]
    if tier == "TAPER":  # tapered, not closed at speed: the loop still drove the valve
        assert np.count_nonzero(u_after) >= 40, u_after
    else:  # closed at once
        assert np.all(u_after[1:] == 0.0), u_after


def test_one_displacement_spike_is_rejected_reported_and_the_run_goes_on(tmp_path):
    rng = np.random.default_rng(5)
    tp = _profile(tmp_path, "sine", rng, duration=4.0)
    res, rec, injected, faults = _run(tmp_path, tp, "&spike=table_displacement&spike_every=2999")
    assert res.state == "COMPLETE", res.trips
    assert injected["spike"] >= 1
    rejected = [f for f in faults if f.code == "IMPLAUSIBLE_FEEDBACK" and f.detail == 0]
    assert len(rejected) == injected["spike"]
    assert any(e.get("check") == "sensor_sample" for e in rec.events if e["kind"] == "indicate")
    # the loop closed on the prediction: the logged displacement has no 1 mm step
    x = rec.channels["table_displacement"]
    assert np.max(np.abs(np.diff(x))) < 0.2e-3


def test_a_channel_not_judged_is_said_so_in_the_summary(tmp_path):
    rng = np.random.default_rng(2)
    tp = _profile(tmp_path, "sine", rng, duration=2.0)
    res, rec, *_ = _run(tmp_path, tp)
    assert all(v.startswith("judged") for v in res.sensors.values()), res.sensors
    assert set(res.sensors) == set(CHANNELS)
    assert "sensors" in rec.attrs
    res, rec, *_ = _run(tmp_path, tp, "&monitor=0", name="off.h5")
    assert all(v.startswith("not judged") for v in res.sensors.values()), res.sensors


# ---------------------------------------------------------------- no false alarms
def test_clean_runs_of_every_profile_kind_raise_no_plausibility_report(tmp_path):
    rng = np.random.default_rng(20261216)
    kinds = ["random", "sine", "sweep", "earthquake"]
    n, alarms = 12, []
    for i in range(n):
        kind = kinds[i % 4]
        query = f"&effects=typical&seed={int(rng.integers(1, 1000))}" if i % 3 == 2 else ""
        tp = _profile(tmp_path, kind, rng, duration=float(rng.uniform(3.0, 5.0)), name=f"{i}.toml")
        res, rec, injected, faults = _run(tmp_path, tp, query, name=f"{i}.h5")
        if res.state != "COMPLETE" or faults or res.bus["implausible"] or res.bus["stuck"]:
            alarms.append((kind, query, res.state, res.trips, [f.message for f in faults]))
    print(f"{len(alarms)} of {n} clean runs raised a plausibility report")
    assert alarms == []


# ---------------------------------------------------------------- the monitor alone
def _closed_form(rng, n=3000, fs=1000.0):
    """A two-tone motion within the NBUT table's ratings with every channel in closed form
    and consistent with the table's equations (no plant, no controller): the pressure the
    table's inertia and damping need, p = (Mt·a + Ct·v)/A; the spool that feeds the oil
    column, rated·s = A·v + Ka·ṗ + Cl·p; the command that drives a first-order valve
    (Td = 1 ms) along it, u = s + Δs/α. Quantized as the wire does (0.5 µm, 1 mm/s²,
    500 Pa, 1e-4)."""
    t = np.arange(n + 1) / fs
    f = rng.uniform(0.5, 30.0, 2)
    w = 2 * np.pi * f
    amp = np.minimum(np.minimum(3e-3, 1.0 / w**2), 0.03 / w) * rng.uniform(0.2, 1.0, 2)
    ph = rng.uniform(0, 2 * np.pi, 2)

    def tone(order):  # the order-th time derivative of the motion
        return sum(
            a * wi**order * np.sin(wi * t + p + order * np.pi / 2) for a, wi, p in zip(amp, w, ph)
        )

    x, v, acc, jerk = tone(0), tone(1), tone(2), tone(3)
    mt, ct, area, ka, cl, rated = 15_500.0, 1.05e6, 0.0064516, 2.38e-12, 1.66e-11, 8.33e-3
    p = (mt * acc + ct * v) / area
    p_dot = (mt * jerk + ct * acc) / area
    s = (area * v + ka * p_dot + cl * p) / rated
    alpha = 1 - math.exp(-1 / (fs * 1e-3))
    u = s[:-1] + np.diff(s) / alpha
    q = lambda y, d: np.round(y[:n] / d) * d  # noqa: E731
    return q(x, 5e-7), q(acc, 1e-3), q(p, 500.0), q(s, 1e-4), u


MODEL = SensorModel(
    table_mass=15_500.0,
    table_damping=1.05e6,
    piston_area=0.0064516,
    compliance=2.38e-12,
    leakage=1.66e-11,
    rated_flow=8.33e-3,
    valve_lag=1e-3,
    supply_pressure=21e6,
)


def _feed(mon, x, a, p, s, u, fs=1000.0):
    out = []
    for k in range(len(x)):
        fb = Feedback(
            k, k / fs, x[k], a[k], p[k], s[k], DeviceState.ARMED, False, False, False, False, 0.0
        )
        for e in mon.check(fb, 1 / fs):
            out.append((k, *e))
        mon.command(float(u[k]))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_closed_form_motion_raises_nothing_and_one_spike_is_found_on_its_channel(seed):
    rng = np.random.default_rng(seed)
    x, a, p, s, u = _closed_form(rng)
    # the table's damping makes the oil column's rate bound loose for the pressure, so the
    # closed-form pressure passes; a stuck check must not fire on moving channels either
    assert _feed(FeedbackMonitor(resolution=5e-7, model=MODEL), x, a, p, s, u) == []
    ch = int(rng.integers(0, 4))
    k = int(rng.integers(200, 2800))
    size = {0: 1e-3, 1: 200.0, 2: 5e6, 3: 0.5}[ch]
    spiked = [x.copy(), a.copy(), p.copy(), s.copy()]
    spiked[ch][k] += size
    got = _feed(FeedbackMonitor(resolution=5e-7, model=MODEL), *spiked, u)
    assert len(got) == 1, got
    k_seen, code, _msg, detail = got[0]
    assert code == "IMPLAUSIBLE_FEEDBACK" and detail == ch
    assert k_seen in (k, k + 1)  # the sample itself, or (acceleration) its next neighbour


def test_a_rejected_displacement_is_replaced_by_a_prediction_close_to_the_truth():
    rng = np.random.default_rng(11)
    x, a, p, s, u = _closed_form(rng)
    mon = FeedbackMonitor(resolution=5e-7)
    k = 1234
    for j in range(len(x)):
        xj = x[j] + (2e-3 if j == k else 0.0)
        fb = Feedback(j, j / 1e3, xj, a[j], p[j], s[j], DeviceState.ARMED, *[False] * 4, 0.0)
        mon.check(fb, 1e-3)
        if j == k:
            assert abs(mon.accepted.table_displacement - x[k]) < 5e-6  # 5 µm of the truth


def test_three_rejected_samples_in_a_row_put_the_displacement_out_of_use():
    rng = np.random.default_rng(3)
    x, a, p, s, u = _closed_form(rng)
    x = x.copy()
    x[1500:] += 3e-3  # the transducer jumps and stays: a broken core, a loose magnet
    got = _feed(FeedbackMonitor(resolution=5e-7), x, a, p, s, u)
    assert [(g[0], g[3]) for g in got] == [(1500, 0), (1501, 0), (1502, PERSISTENT)], got


def _held_commands_run(rng, n: int = 3000, fs: float = 1000.0, td: float = 1e-3):
    """A real-time device that holds late commands, written from docs/protocol.md §5 alone
    and §7 (no code of the monitor or the simulator): at tick k it steps a first-order
    valve of lag ``td`` with the command it applies, samples feedback k (spool quantized
    to 1e-4) and takes command k−1 if it came in time; else it sets ``command_held`` and
    holds the last command it took for ``hold`` ticks, then ramps it to zero over
    ``ramp`` ticks (both drawn per seed, the monitor is not told; ramp 0: held). The loop is late in random streaks of 1–80 cycles (its commands
    come after the tick) and misses a few feedbacks outright (it sends nothing for them).
    Commands: two random tones up to 20 Hz, up to 0.4 of full opening.

    Returns per cycle the feedback fields (spool, held, seen by the loop) and the
    commands; the table moves at a constant 1 mm/s with a steady pressure (consistent
    with themselves: only the spool is judged)."""
    t = np.arange(n) / fs
    f = rng.uniform(1.0, 20.0, 2)
    amp = rng.uniform(0.05, 0.2, 2)
    u = sum(a * np.sin(2 * np.pi * fi * t + rng.uniform(0, 2 * np.pi)) for a, fi in zip(amp, f))
    late = np.zeros(n, bool)
    k = 50
    while k < n:
        k += int(rng.integers(20, 300))
        late[k : k + int(rng.integers(1, 81))] = True
    seen = rng.random(n) > 0.01
    seen[:3] = True
    alpha = 1.0 - math.exp(-1.0 / (fs * td))
    hold, ramp = int(rng.integers(0, 6)), int(rng.choice([0, 1, 5, 10, 30]))
    applied = taken_u = s_true = 0.0
    lost = 0
    spool, held = np.zeros(n), np.zeros(n, bool)
    for k in range(1, n):
        s_true += alpha * (applied - s_true)
        spool[k] = round(s_true / 1e-4) * 1e-4
        taken = seen[k - 1] and not late[k - 1]
        held[k] = not taken
        if taken:
            applied = taken_u = float(u[k - 1])
            lost = 0
        else:
            lost += 1
            past = lost - hold
            applied = taken_u * (1.0 if ramp == 0 or past <= 0 else max(0.0, 1 - past / ramp))
    return spool, held, seen, u


def _feed_held(mon, spool, held, seen, u, fs=1000.0):
    out = []
    for k in range(1, len(spool)):
        if not seen[k]:
            continue  # the loop never saw this feedback, and sent nothing for it
        fb = Feedback(
            k, k / fs, k * 1e-6, 0.0, 1e6, spool[k], DeviceState.ARMED, False, False,
            bool(held[k]), False, 0.0,
        )  # fmt: skip
        out += [(k, *e) for e in mon.check(fb, 1 / fs)]
        mon.command(float(u[k]), k)
    return out


def _spool_monitor():
    # the displacement and accelerometer checks off: only the spool (and the steady
    # pressure) is judged here
    return FeedbackMonitor(spike_threshold=0.0, resolution=5e-7, model=MODEL)


SEEDS_HELD = range(40)


def test_held_late_commands_raise_no_spool_alarm_and_a_bad_spool_is_still_caught():
    """Seeded matrix: a device that held late commands (and ramped them to zero) applied
    other ones than the last sent; the spool checks judge against the applied one
    (``command_held``, cycles), so a healthy spool raises nothing, while a spool stuck from a random cycle and a one-sample
    spike (0.3 of full opening) at a random sample are reported on the spool channel."""
    false_alarms, missed_stuck, missed_spike = [], [], []
    for seed in SEEDS_HELD:
        rng = np.random.default_rng(seed)
        spool, held, seen, u = _held_commands_run(rng)
        got = _feed_held(_spool_monitor(), spool, held, seen, u)
        if got:
            false_alarms.append((seed, got[0]))
        k0 = int(rng.integers(500, 2000))
        stuck = spool.copy()
        stuck[k0:] = stuck[k0]
        got = _feed_held(_spool_monitor(), stuck, held, seen, u)
        if not any(g[1] == "STUCK_SENSOR" and g[3] == 3 | PERSISTENT for g in got):
            missed_stuck.append(seed)
        # a sample whose applied command is known (no feedback missed just before it)
        k1 = int(rng.integers(500, 2800))
        while not seen[k1 - 3 : k1 + 1].all():
            k1 += 1
        spiked = spool.copy()
        spiked[k1] += 0.3 * (1 if rng.random() < 0.5 else -1)
        got = _feed_held(_spool_monitor(), spiked, held, seen, u)
        if [(g[0], g[1], g[3]) for g in got] != [(k1, "IMPLAUSIBLE_FEEDBACK", 3)]:
            missed_spike.append((seed, got[:3]))
    n = len(SEEDS_HELD)
    rates = (
        f"false alarms {len(false_alarms)}/{n}, stuck missed {len(missed_stuck)}/{n}, "
        f"spike missed {len(missed_spike)}/{n}"
    )
    print(rates)
    assert not false_alarms and not missed_stuck and not missed_spike, (
        rates,
        false_alarms[:3],
        missed_stuck[:5],
        missed_spike[:3],
    )
