"""PID against closed-form discrete transfer functions; anti-windup under saturation."""

import numpy as np
import pytest
from scipy import signal

from stsi_hil.pid import PID, PIDGains

T = 1e-3


def test_pid_matches_z_domain_transfer_functions():
    # Independent construction: the same discrete PID as z-domain filters run by lfilter.
    Gp, Ki, Kd, Tf, CF, Vfull = 1.7, 3.0, 0.004, 0.002, 39.37, 3.7
    pid = PID(
        PIDGains(Gp=Gp, CF=CF, Ki=Ki, Kd=Kd, Tf=Tf),
        period=T,
        volts_per_full_opening=Vfull,
        u_max=1e9,
    )
    rng = np.random.default_rng(0)
    r = rng.normal(0, 1e-3, 500)
    y = np.cumsum(rng.normal(0, 1e-5, 500))
    pid.reset(y[0])
    u = np.array([pid.update(ri, yi) for ri, yi in zip(r, y)])
    e = r - y
    # I: Ki·T/(1 − z⁻¹);  D on −y: Kd/(Tf+T)·(1 − z⁻¹)/(1 − a·z⁻¹), a = Tf/(Tf+T)
    a = Tf / (Tf + T)
    I = signal.lfilter([Ki * T], [1, -1], e)
    dy = np.concatenate([[0.0], np.diff(y)])  # first sample: no derivative kick
    D = signal.lfilter([-Kd / (Tf + T)], [1, -a], dy)
    expected = CF * (Gp * e + I + D) / Vfull
    np.testing.assert_allclose(u, expected, rtol=1e-10, atol=1e-15)


def test_p_only_is_the_thesis_loop():
    pid = PID(PIDGains(Gp=1.67, CF=1 / 0.0254), period=T, volts_per_full_opening=3.7)
    assert pid.update(0.001, 0.0) == pytest.approx(1.67 * 0.001 / 0.0254 / 3.7)


def test_feedforward_adds_reference_velocity_and_acceleration():
    pid = PID(
        PIDGains(Gp=0.0, CF=10.0, Kvf=0.2, Kaf=0.01),
        period=T,
        volts_per_full_opening=1.0,
        u_max=1e9,
    )
    assert pid.update(0.0, 0.0, r_dot=0.5, r_ddot=2.0) == pytest.approx(
        10.0 * (0.2 * 0.5 + 0.01 * 2.0)
    )


def test_output_is_clipped_to_full_opening():
    pid = PID(PIDGains(Gp=100.0, CF=100.0), period=T, volts_per_full_opening=1.0, u_max=1.0)
    assert pid.update(1.0, 0.0) == 1.0
    assert pid.update(-1.0, 0.0) == -1.0
    assert pid.saturated


def test_anti_windup_holds_the_integrator_while_saturated():
    g = PIDGains(Gp=1.0, CF=1.0, Ki=50.0)
    clamped = PID(g, period=T, volts_per_full_opening=1.0, u_max=0.2)
    # a plain integrator that keeps accumulating, for comparison
    naive_i = 0.0
    for _ in range(1000):  # 1 s with a large error: the valve saturates throughout
        clamped.update(1.0, 0.0)
        naive_i += g.Ki * T * 1.0
    assert clamped.integral < 0.05 * naive_i
    # release: error reverses sign; the clamped loop leaves saturation at once
    u = clamped.update(-0.1, 0.0)
    assert u < 0.0
    # a wound-up integrator of naive_i would still command full positive opening
    assert g.CF * (g.Gp * -0.1 + naive_i) > 0.2
