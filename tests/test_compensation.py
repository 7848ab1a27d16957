"""Command pre-amplification and drive iteration (stsi_hil.compensation, stsi compensate)."""

from __future__ import annotations

import csv
import json
import warnings

import numpy as np
import pytest

from stsi_hil import model
from stsi_hil.compensation import (
    CompensationFilter,
    DriveRefused,
    DriveWarning,
    band_limited,
    check_drive,
    device_runner,
    iterate,
    metrics,
    noise_floor,
    plant_runner,
    regularized_inverse,
    target_acceleration,
)
from stsi_hil.excitation import load_excitation
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system

from clisupport import assert_one_line_error

FS = 1000.0
URL = "sim:nbut?specimen=nbut-sdof"


@pytest.fixture(scope="module")
def nbut():
    return load_system("nbut", "nbut-sdof").with_(loop_rate=FS)


@pytest.fixture(scope="module")
def quake():
    """6 s synthetic earthquake, 10 mm peak table displacement."""
    return load_excitation("kanai-tajimi:6s:seed=3", fs=FS, peak_displacement=0.01).displacement


def test_regularized_inverse_of_a_known_frf_closed_form():
    # H = a·e^{jφ}: L = a·e^{−jφ}/(a² + λ) — written out per line, not via conj()
    a = np.array([1.0, 0.5, 0.2, 0.05, 0.01])
    phi = np.array([0.0, -0.3, -1.2, 2.5, -3.0])
    H = a * (np.cos(phi) + 1j * np.sin(phi))
    lam = 1e-3
    L = regularized_inverse(H, lam)
    expect = a / (a**2 + lam) * (np.cos(-phi) + 1j * np.sin(-phi))
    np.testing.assert_allclose(L, expect, rtol=1e-12)
    # gain limit: magnitude capped, phase kept (−φ)
    Lg = regularized_inverse(H, lam, gain_limit=4.0)
    np.testing.assert_allclose(np.abs(Lg), np.minimum(a / (a**2 + lam), 4.0), rtol=1e-12)
    np.testing.assert_allclose(np.angle(Lg[1:]), -phi[1:], atol=1e-12)
    # λ = 0, no limit: the exact inverse
    np.testing.assert_allclose(regularized_inverse(H, 0.0) * H, 1.0, rtol=1e-12)


def test_filter_applied_to_a_sine_undoes_gain_and_delay():
    # H = 0.5·e^{−jωτ}: inside the band L = 2·e^{+jωτ}, so a 3 Hz sine comes out doubled
    # and advanced by τ; a 60 Hz sine (above the band and its roll-off) is removed
    tau = 0.02
    f = np.linspace(0.01, 500, 5000)
    H = 0.5 * np.exp(-2j * np.pi * f * tau)
    filt = CompensationFilter(f, H, band=(0.0, 20.0), lam=0.0, gain_limit=4.0)
    t = np.arange(int(8 * FS)) / FS
    d = filt.apply(np.sin(2 * np.pi * 3 * t), FS)
    mid = slice(2000, 6000)  # away from the end tapers
    np.testing.assert_allclose(d[mid], 2 * np.sin(2 * np.pi * 3 * (t[mid] + tau)), atol=2e-3)
    hf = filt.apply(np.sin(2 * np.pi * 60 * t), FS)
    assert np.max(np.abs(hf[mid])) < 1e-3


def test_low_coherence_narrows_the_band():
    f = np.linspace(0.5, 50, 100)
    coh = np.where(f < 20, 0.99, 0.3)
    filt = CompensationFilter(f, np.ones_like(f), coherence=coh, band=(0.0, 40.0))
    assert filt.band[1] < 20.0
    assert abs(filt.gain(np.array([45.0]))[0]) == 0.0


def test_iteration_converges_with_30_percent_model_error(nbut, quake):
    # the table is the linear plant; the inverse is built with Ka 30 % off
    wrong = CompensationFilter.from_model(nbut.with_(Ka=1.3 * nbut.Ka))
    r = iterate(
        quake,
        wrong,
        plant_runner(nbut),
        params=nbut,
        fs=FS,
        iterations=5,
        alpha=0.5,
        target_error=0.005,
    )
    e = [h["nrms_displacement"] for h in r.history]
    # the uncompensated table: its own error, for scale
    plain = plant_runner(nbut)(quake)["table_displacement"]
    e_plain = np.sqrt(np.mean((plain - quake) ** 2) / np.mean(quake**2))
    assert e[0] < e_plain  # one shot with the wrong model already helps
    assert all(b < a for a, b in zip(e, e[1:]))  # every iteration improves
    assert e[-1] <= 0.005 or len(e) == 6
    assert e[-1] < 0.02 < e_plain
    assert r.stop_reason in ("target_error", "iterations")
    assert abs(r.history[-1]["delay_s"]) <= 0.002


def test_reidentification_recovers_the_true_frf(nbut, quake):
    # start from an inverse whose FRF is the model's halved (a 2× gain error); one run's
    # (drive, response) re-estimates H where the earthquake has energy
    f = np.linspace(0.01, 500, 4000)
    H_true = model.frf(nbut, f).response
    wrong = CompensationFilter(f, 0.5 * H_true)
    r = iterate(
        quake,
        wrong,
        plant_runner(nbut),
        params=nbut,
        fs=FS,
        iterations=1,
        target_error=0.0,
        reidentify=True,
    )
    band = (f > 0.5) & (f < 3.0)
    ratio = r.filter.frf_at(f[band]) / H_true[band]
    assert np.max(np.abs(ratio - 1)) < 0.1
    assert "re-identified" in r.filter.source


def test_drive_that_would_saturate_the_valve_is_refused(nbut):
    # a 2 Hz sine of 70 mm: the P loop's command u = CF·Gp·(r − x)/V_full has amplitude
    # |valve_command(2 Hz)|·X / V_full > 1 (from the model), while stroke and velocity of
    # the drive itself stay inside the table's limits
    t = np.arange(int(3 * FS)) / FS
    X = 0.07
    drive = X * np.sin(2 * np.pi * 2 * t) * np.minimum(1, t / 0.5)
    u_lin = abs(model.frf(nbut, [2.0], "valve_command").response[0]) * X
    assert u_lin / nbut.volts_per_full_opening > 1.1
    assert 2 * np.pi * 2 * X < nbut.rated_flow / nbut.A and X < nbut.limits["stroke"]
    with pytest.raises(DriveRefused, match=r"valve opening .* at t = \d+\.\d{3} s") as err:
        check_drive(drive, nbut, FS)
    assert err.value.limit == "opening" and err.value.value >= 1.0
    # asked to clip: it runs, with a warning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DriveWarning)
        _, chk = check_drive(drive, nbut, FS, clip=True)
    assert any("opening" in str(w.message) for w in caught)
    assert chk.saturation_s > 0
    # a quarter of the amplitude passes
    _, ok = check_drive(drive / 4, nbut, FS)
    assert ok.used["opening"] < 1 and ok.saturation_s == 0


def test_stop_rule_on_a_diverging_iteration(nbut, quake):
    # exact model: per line e_{k+1} = (1 − α·H·L)·e_k with H·L ≈ 1, so α = 3.5 multiplies
    # the error by ≈ 2.5 per iteration
    filt = CompensationFilter.from_model(nbut)
    r = iterate(
        quake,
        filt,
        plant_runner(nbut),
        params=nbut,
        fs=FS,
        iterations=6,
        alpha=3.5,
        target_error=0.0,
    )
    e = [h["nrms_displacement"] for h in r.history]
    assert r.stop_reason == "diverging"
    assert len(e) < 7 and e[-1] > 1.2 * min(e)
    assert r.best_iteration == int(np.argmin(e))
    np.testing.assert_array_equal(r.drive, r.drives[r.best_iteration])


def test_stop_rule_when_the_next_drive_approaches_a_limit(nbut):
    # a target the table can follow, with its peak at 92 % of a 50 mm stroke limit: the
    # first drive passes the check (≤ 100 %), the update would use more than 90 % of the
    # stroke, so the iteration stops before running it
    from stsi_hil.safety import Limits

    t = np.arange(int(4 * FS)) / FS
    target = np.sin(2 * np.pi * 0.5 * t) * np.sin(np.pi * t / 4) ** 2
    target *= 0.046 / np.max(np.abs(target))
    r = iterate(
        target,
        CompensationFilter.from_model(nbut),
        plant_runner(nbut),
        params=nbut,
        fs=FS,
        iterations=3,
        target_error=0.0,
        limit_use=0.9,
        limits=Limits(stroke=0.05),
        initial="reference",
    )
    assert r.stop_reason == "limits" and "stroke" in r.stop_detail
    assert len(r.history) == 1


def test_device_runner_matches_the_offline_loop(nbut, tmp_path):
    # the same drive on the simulated device (bus, controller, run log) and offline
    from drivers.registry import open_device

    tp = load_test_profile("nbut-earthquake")
    drive = load_excitation("kanai-tajimi:2s:seed=4", fs=FS, peak_displacement=0.005).displacement
    with open_device(URL) as dev:
        dev_resp = device_runner(dev, nbut, tp, run_dir=tmp_path)(drive)
    off = plant_runner(nbut)(drive)
    err = dev_resp["table_displacement"] - off["table_displacement"]
    assert np.sqrt(np.mean(err**2)) < 0.02 * np.sqrt(np.mean(drive**2))


def _enveloped(A, w, t, L):
    """A·env·sin(w·t) with env = sin²(π·t/L) (at rest at both ends), and its second
    derivative written out (product rule)."""
    k = 2 * np.pi / L
    env, d1, d2 = (1 - np.cos(k * t)) / 2, k / 2 * np.sin(k * t), k**2 / 2 * np.cos(k * t)
    s, c = np.sin(w * t), np.cos(w * t)
    return A * env * s, A * (d2 * s + 2 * d1 * w * c - env * w**2 * s)


def test_in_band_nrms_of_two_sines_closed_form():
    # target: 2 Hz and 40 Hz lines under a sin² envelope; the response has the 40 Hz one
    # 10 % too large. Within 0–30 Hz both errors vanish; over the whole record the
    # acceleration error is 10 % of the 40 Hz line's acceleration against the rms of the
    # target's — every second derivative written out, not computed by the code under test
    L = 10.0
    t = np.arange(int(L * FS)) / FS
    x1, a1 = _enveloped(5e-3, 2 * np.pi * 2, t, L)
    x2, a2 = _enveloped(2e-5, 2 * np.pi * 40, t, L)
    x, a_target = x1 + x2, a1 + a2
    resp = {"table_displacement": x1 + 1.1 * x2, "table_acceleration": a1 + 1.1 * a2}
    rms = lambda v: np.sqrt(np.mean(v**2))  # noqa: E731
    np.testing.assert_allclose(target_acceleration(x, FS), a_target, atol=1e-5 * rms(a_target))
    m = metrics(x, resp, FS, band=(0.0, 30.0), quantity="acceleration")
    assert m["nrms_displacement"] < 1e-6 and m["nrms_acceleration"] < 1e-6
    assert m["nrms_acceleration_full"] == pytest.approx(0.1 * rms(a2) / rms(a_target), rel=1e-6)
    assert m["nrms_displacement_full"] == pytest.approx(0.1 * rms(x2) / rms(x), rel=1e-9)
    assert m["error"] == m["nrms_acceleration"]
    both = metrics(x, resp, FS, band=(0.0, 50.0), quantity="both", weight=0.25)
    assert both["nrms_acceleration"] == pytest.approx(m["nrms_acceleration_full"], rel=1e-6)
    assert both["error"] == pytest.approx(
        0.25 * both["nrms_acceleration"] + 0.75 * both["nrms_displacement"]
    )
    np.testing.assert_allclose(band_limited(x, FS, (0.0, 30.0)), x1, atol=1e-6 * rms(x1))


def test_noise_floor_reads_the_sensors_white_noise():
    # a quiet target and white noise of known σ on both channels: the floor is
    # σ·√(2·width/fs) / rms(target in band); the crossover is where σ_x·ω² = σ_a
    rng = np.random.default_rng(4)
    t = np.arange(int(20 * FS)) / FS
    x = 5e-3 * np.sin(2 * np.pi * 1.5 * t) * np.sin(np.pi * t / 20) ** 2
    sx, sa = 4e-6, 0.02
    resp = {
        "table_displacement": x + sx * rng.standard_normal(t.size),
        "table_acceleration": target_acceleration(x, FS) + sa * rng.standard_normal(t.size),
    }
    band = (0.0, 20.0)
    fl = noise_floor(x, resp, FS, band)
    ref_x = np.sqrt(np.mean(band_limited(x, FS, band) ** 2))
    ref_a = np.sqrt(np.mean(band_limited(target_acceleration(x, FS), FS, band) ** 2))
    assert fl["displacement"] == pytest.approx(sx * np.sqrt(2 * 20 / FS) / ref_x, rel=0.1)
    assert fl["acceleration"] == pytest.approx(sa * np.sqrt(2 * 20 / FS) / ref_a, rel=0.1)
    assert fl["crossover_hz"] == pytest.approx(np.sqrt(sa / sx) / (2 * np.pi), rel=0.05)


def test_an_offline_drive_is_simulated_once(nbut, quake):
    # the drive check predicts each drive with the nonlinear plant; an offline runner of
    # that very plant gets the prediction as its run: one simulation per drive (7 for 5
    # updates and the uncompensated run, not 13), and the response is what running the
    # drive gives
    from sim_backend.plant import PlantEffects, simulate_closed_loop

    eff = PlantEffects.typical(nbut)
    filt = CompensationFilter.from_model(nbut)
    runner = plant_runner(nbut, effects=eff)
    r = iterate(quake, filt, runner, params=nbut, fs=FS, iterations=3, target_error=0.0)
    assert len(r.history) == 4 and r.simulations == 4
    for d, resp in zip(r.drives, r.responses):
        again = runner(d)
        np.testing.assert_array_equal(resp["table_displacement"], again["table_displacement"])
    # and each drive meets new sensor noise (a table's noise does not repeat: an
    # iteration that met the same noise twice would learn to cancel it)
    same = simulate_closed_loop(nbut, r.drives[1], effects=eff, seed=0)
    other = simulate_closed_loop(nbut, r.drives[1], effects=eff, seed=1)
    n1 = r.responses[1]["table_acceleration"] - same["table_acceleration"]
    assert np.std(n1) > 0.5 * np.std(other["table_acceleration"] - same["table_acceleration"])
    # a runner that is another plant (here the linear one) is run besides the check
    lin = iterate(
        quake, filt, plant_runner(nbut), params=nbut, fs=FS, iterations=3, target_error=0.0
    )
    assert lin.simulations == 2 * len(lin.history)


def test_acceleration_replication_stops_on_in_band_acceleration(nbut, quake):
    # the quantity the profile names is what is iterated and judged: with the accelerometer
    # above the crossover, a 100x gain limit and alpha 1, the nonlinear, noisy table
    # reaches 10 % in-band acceleration NRMS, and stops there — while the displacement
    # stays within 1 %
    from sim_backend.plant import PlantEffects

    eff = PlantEffects.typical(nbut)
    filt = CompensationFilter.from_model(nbut, gain_limit=100.0, lam=1e-6)
    kw = dict(params=nbut, fs=FS, iterations=5, alpha=1.0, target_error=0.10)
    r = iterate(quake, filt, plant_runner(nbut, effects=eff), quantity="acceleration", **kw)
    acc = [h["nrms_acceleration"] for h in r.history]
    assert r.quantity == "acceleration" and r.band == filt.reproducible_band()
    assert 15.0 < r.band[1] < 25.0  # where |H| ≥ 1/100 ends
    assert r.stop_reason == "target_error" and acc[-1] <= 0.10 < acc[0]
    assert all(b < a for a, b in zip(acc, acc[1:]))
    assert r.history[-1]["nrms_displacement"] <= 0.01
    assert r.history[-1]["error"] == acc[-1]
    assert 0 < r.noise_floor["acceleration"] < acc[0]
    assert 0.1 * r.band[1] <= r.crossover_hz <= 0.5 * r.band[1]
    # iterated on displacement with the same filter, the acceleration lags behind
    rd = iterate(
        quake,
        filt,
        plant_runner(nbut, effects=eff),
        quantity="displacement",
        **{**kw, "iterations": len(acc) - 1, "target_error": 0.0},
    )
    assert rd.history[-1]["nrms_acceleration"] > acc[-1]


SHORT = """
[test]
name = "short-quake"
kind = "earthquake"

[signal]
record = "kanai-tajimi:3s:seed=2"
pga = { value = 0.1, unit = "g" }

[controller]
loop_rate = { value = 1000, unit = "Hz" }
"""


def test_cli_compensate_end_to_end(cli, tmp_path):
    prof = tmp_path / "short.toml"
    prof.write_text(SHORT)
    out = tmp_path / "drive.csv"
    proc = cli(
        "compensate", str(prof), "--device", URL, "--iterations", "1",
        "--target-error", "0", "--json", "--out", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    assert [r["iteration"] for r in rows] == [0, 1]
    assert all(r["error"] == r["nrms_displacement"] for r in rows)  # the default quantity
    for key in ("nrms_displacement", "nrms_acceleration", "peak_error", "delay_s", "saturation_s"):
        assert all(np.isfinite(r[key]) for r in rows)
    assert rows[-1]["nrms_displacement"] < 0.05 and rows[-1]["saturation_s"] == 0
    lines = out.read_text().splitlines()
    header = next(ln for ln in lines if not ln.startswith("#"))
    assert header == "time [s],drive [m],target [m]"
    data = np.array(
        [[float(v) for v in row] for row in csv.reader(lines[lines.index(header) + 1 :])]
    )
    target = load_test_profile(prof).reference(FS).displacement
    np.testing.assert_allclose(data[:, 2], target, atol=1e-9)
    assert data[:, 0][1] == pytest.approx(1e-3)
    plots = tmp_path / "drive-plots"
    assert (plots / "iteration-00.png").exists() and (plots / "iteration-01.png").exists()
    # bad input: one line, exit 2, nothing written
    bad = tmp_path / "bad.csv"
    for args, needle in (
        (("--alpha", "-1"), "--alpha"),
        (("--out", str(tmp_path / "drive.txt")), "--out"),
        (("--gain-limit", "0.5"), "--gain-limit"),
        (("--weight", "2"), "--weight"),
        (("--crossover", "0"), "--crossover"),
        (("--quantity", "jerk"), "--quantity"),
    ):
        p = cli("compensate", str(prof), "--device", URL, "--out", str(bad), *args)
        assert_one_line_error(p, needle)
    assert not bad.exists()
    assert_one_line_error(cli("compensate", "no-such-profile", "--device", URL), "no-such-profile")


def test_cli_replicates_the_quantity_the_profile_names(cli, tmp_path):
    # [compensation] names acceleration; a flag overrides the profile, the profile the
    # built-in defaults
    prof = tmp_path / "short.toml"
    prof.write_text(
        SHORT + '\n[compensation]\nquantity = "acceleration"\ngain_limit = 100\n'
        'lambda = 1e-6\nalpha = 1.0\ntarget_error = { value = 0, unit = "%" }\n'
    )
    args = ("compensate", str(prof), "--device", URL, "--iterations", "1")
    proc = cli(*args, "--json", "--out", str(tmp_path / "a.csv"))
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    assert all(r["error"] == r["nrms_acceleration"] for r in rows)
    assert rows[-1]["nrms_acceleration"] < rows[-1]["nrms_acceleration_full"]
    text = cli(*args, "--quantity", "displacement", "--out", str(tmp_path / "b.csv"))
    assert text.returncode == 0, text.stderr
    assert "replicating displacement; NRMS errors in 0–" in text.stdout
    assert "sensor noise floor in the band" in text.stdout
    meta = (tmp_path / "a.csv").read_text()
    assert "quantity: acceleration" in meta and "band_hz: 0-" in meta
