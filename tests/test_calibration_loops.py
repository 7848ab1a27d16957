"""The calibration's fast loop evaluator against independent constructions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from sim_backend.plant import PlantEffects, simulate_closed_loop
from stsi_hil import model
from stsi_hil.calibration.loops import _sampled, closed_loop, loop_batch
from stsi_hil.measure import welch_frf
from stsi_hil.signals import band_limited_random
from stsi_physics.profiles import load_system

F = np.geomspace(0.1, 400.0, 240)

CONFIGS = [
    ("eerc", None, {}),
    ("nbut", "nbut-sdof", {}),
    ("nbut", "nbut-2dof", {}),
    ("eerc-foundation", "eerc-sdof", dict(Mf=5e4, Kf=5e8, Cf=1e5)),
    ("nbut", "nbut-sdof", dict(valve_fn=40.0, valve_zeta=0.6, delay=0.002)),
    ("nbut", None, dict(Kt=1e7)),
]
OUTPUTS = ("table_displacement", "spool", "load_pressure", "table_acceleration", "valve_command")


@pytest.mark.parametrize("loop_rate", [0.0, 1000.0])
@pytest.mark.parametrize("table, specimen, extra", CONFIGS)
def test_every_output_matches_the_state_space_model(table, specimen, extra, loop_rate):
    """python-control's state space (and its ZOH discretization) is the reference."""
    p = load_system(table, specimen).with_(loop_rate=loop_rate, **extra)
    b = loop_batch([p])
    for out in OUTPUTS:
        ref = model.frf(p, F, out, method="ss").response
        got = closed_loop(b, F, out)[0]
        scale = np.abs(ref).max()
        assert np.max(np.abs(got - ref)) / scale < 1e-7, out


def test_batch_of_parallel_modes_matches_mdof_model():
    base = load_system("nbut", "nbut-sdof")
    ps = []
    for i in range(3):
        m, w = 1000.0 * (i + 1), 2 * np.pi * (10 + 3 * i)
        ps.append(
            base.with_(
                Ms=np.diag([base.Ms[0, 0], m]),
                Ks=np.diag([base.Ks[0, 0], m * w * w]),
                Cs=np.diag([base.Cs[0, 0], 0.05 * m * w]),
            )
        )
    got = closed_loop(loop_batch(ps), F)
    for i, q in enumerate(ps):
        ref = model.frf(q, F, method="ss").response
        assert np.max(np.abs(got[i] - ref)) < 1e-8


def test_sensor_filter_closes_the_loop_around_the_filter():
    """Measured x/r = F·L/(1 + F·L) with L the model's open loop, F an analog Butterworth."""
    p = load_system("eerc")
    fc = 25.0
    L = model.open_loop_frf(p, F)
    b, a = signal.butter(2, 2 * np.pi * fc, analog=True)
    _, Fw = signal.freqs(b, a, worN=2 * np.pi * F)
    want = Fw * L / (1 + Fw * L)
    got = closed_loop(loop_batch([p], sensor_filter_hz=fc), F)[0]
    assert np.max(np.abs(got - want)) < 1e-9


def test_fractional_delay_in_the_sampled_loop_matches_a_fine_simulation():
    """ZOH pulse response of the delayed plant, simulated on a grid 20× finer, sampled."""
    p = load_system("eerc").with_(Kt=1.0e8)  # a spring to ground: the pulse response decays
    T = 1e-3
    plant = model.state_space(p)
    A, B, C = np.asarray(plant.A), np.asarray(plant.B), np.asarray(plant.C)[:1]
    sub = 20
    h = T / sub
    Ad, Bd, *_ = signal.cont2discrete((A, B, C, np.zeros((1, 1))), h, method="zoh")
    tau = 2.4 * T  # m = 2 whole periods and α = 0.4
    n = 6000
    u = np.zeros(n * sub)
    start = int(round(tau / h))
    u[start : start + sub] = 1.0  # a unit pulse held over one period, delayed by τ
    x = np.zeros(A.shape[0])
    y = np.zeros(n)
    for k in range(n * sub):
        if k % sub == 0:
            y[k // sub] = (C @ x)[0]
        x = Ad @ x + Bd[:, 0] * u[k]
    f = np.array([0.5, 3.0, 11.0, 40.0, 150.0])
    z = np.exp(-2j * np.pi * f[:, None] * T * np.arange(n)[None, :])
    want = z @ y  # DTFT of the sampled pulse response: ZOH{e^{-sτ}·G}(e^{jωT})
    lb = loop_batch([p])
    num, den = lb.path("table_displacement")
    got = _sampled(num, den, f, np.array([tau]), T)[0] / (p.CF * p.Gp)
    assert np.max(np.abs(got - want) / np.abs(want)) < 1e-5


def test_fractional_delay_against_the_plant():
    """The plant (10 kHz internal, 1 kHz P loop) with a 0.5 ms transport delay: the
    sampled model with the 1.5-period delay fits its measured FRF to the noise; rounding
    the delay to whole periods does not."""
    p = load_system("nbut", "nbut-sdof").with_(loop_rate=1000.0, delay=5e-4)
    r = band_limited_random(0.2, 40.0, 60.0, 0.003, fs=1000.0, seed=2)
    lsb = 2 * 0.125 / 2**16
    out = simulate_closed_loop(p, r, effects=PlantEffects(displacement_noise=lsb), seed=2)
    m = welch_frf(
        out["reference"], out["table_displacement"], 1000.0, nperseg=4000, fmin=0.3, fmax=38.0
    )

    def msq(q):
        H = closed_loop(loop_batch([q]), m.frequency_hz)[0]
        return float(np.mean(np.abs((H - m.response) / m.sigma) ** 2))

    assert msq(p) < 1.5
    assert msq(p.with_(delay=0.0)) > 5 and msq(p.with_(delay=1e-3)) > 5
