"""Compiled kernels of :mod:`sim_backend.plant`: right-hand side, fixed-step RK4, one
control period, batch loops (open and closed loop).

Everything here works on flat arrays that :class:`sim_backend.plant.Plant` builds once:

* ``fp`` float parameters, indices ``F_*`` below (SI);
* ``ip`` integer flags and sizes, indices ``I_*``;
* ``MK``, ``MC`` (nm x nm) = M⁻¹K, M⁻¹C and ``mb`` (nm) = M⁻¹·b_F of the mechanical DOFs;
* state ``x`` = [q (nm), q̇ (nm), P_L, spool, (spool rate)];
* ``dbuf``/``istate``: ring buffer of the transport delay (in internal steps) and its index;
* ``fb``/``fa``/``fz``: sensor-filter biquad coefficients and states (4 channels x 2).

Compiled with ``cache=True`` so the compile cost (a few seconds) is paid once per machine.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# float parameters
F_A = 0  # piston area, m²
F_KA = 1  # compressibility V/(4β), m³/Pa
F_CL = 2  # leakage, m³/(s·Pa)
F_QR = 3  # no-load flow at full opening, m³/s
F_SMAX = 4  # spool/command limit, fraction of full opening
F_PS = 5  # supply pressure, Pa
F_TD = 6  # first-order valve time constant, s
F_WV = 7  # second-order valve natural frequency, rad/s
F_ZV = 8  # second-order valve damping ratio
F_FC = 9  # Coulomb friction force, N
F_VS = 10  # Coulomb regularization velocity, m/s
F_CV = 11  # extra viscous friction, N·s/m
F_QLIM = 12  # flow limit, m³/s
F_LH = 13  # chamber half length for position-dependent oil stiffness, m
N_FP = 14

# integer flags
I_NM = 0  # mechanical DOFs
I_IFOUND = 1  # index of the foundation DOF, -1 = rigid ground
I_VORDER = 2  # 1 = first-order lag, 2 = second-order spool
I_SAT = 3  # spool/command saturation on
I_FLOWLAW = 4  # square-root pressure-drop flow law on
I_FRIC = 5  # friction on
I_QLIM = 6  # flow limit on
I_CHAMBER = 7  # position-dependent oil stiffness on
I_ITOP = 8  # index of the top specimen DOF, -1 = none
I_ND = 9  # transport delay in internal steps
I_FILT = 10  # sensor filter on
N_IP = 11

# outputs of one period
O_X, O_V, O_A, O_P, O_S, O_REL, O_SAT, O_XF = range(8)
N_OUT = 8


@njit(cache=True)
def _forces(x, fp, ip):
    """Net actuator force (N) after friction, and piston position/velocity relative to the
    cylinder (m, m/s)."""
    nm = ip[I_NM]
    ifd = ip[I_IFOUND]
    xr = x[0]
    vr = x[nm]
    if ifd >= 0:
        xr -= x[ifd]
        vr -= x[nm + ifd]
    F = fp[F_A] * x[2 * nm]
    if ip[I_FRIC]:
        F -= fp[F_FC] * math.tanh(vr / fp[F_VS]) + fp[F_CV] * vr
    return F, xr, vr


@njit(cache=True)
def rhs(x, u, fp, ip, MK, MC, mb, dx):
    """dx/dt for valve command ``u`` (fraction of full opening), written into ``dx``."""
    nm = ip[I_NM]
    F, xr, vr = _forces(x, fp, ip)
    for i in range(nm):
        dx[i] = x[nm + i]
        acc = mb[i] * F
        for j in range(nm):
            acc -= MK[i, j] * x[j] + MC[i, j] * x[nm + j]
        dx[nm + i] = acc
    iP = 2 * nm
    P = x[iP]
    s = x[iP + 1]
    smax = fp[F_SMAX]
    if ip[I_SAT]:
        # the spool's end stops limit the opening the flow sees
        if s > smax:
            s = smax
        elif s < -smax:
            s = -smax
        if u > smax:
            u = smax
        elif u < -smax:
            u = -smax
    Q = fp[F_QR] * s
    if ip[I_FLOWLAW]:
        # Q = Q_nl·s·√(1 − sgn(s)·P_L/P_s); a negative drop reverses the flow
        d = 1.0 - P / fp[F_PS] if s >= 0.0 else 1.0 + P / fp[F_PS]
        if d >= 0.0:
            Q *= math.sqrt(d)
        else:
            Q *= -math.sqrt(-d)
    if ip[I_QLIM]:
        ql = fp[F_QLIM]
        if Q > ql:
            Q = ql
        elif Q < -ql:
            Q = -ql
    ka = fp[F_KA]
    if ip[I_CHAMBER]:
        # V1,2 = V0 ± A·x: the oil stiffens towards the ends, Ka_eff = Ka·(1 − (x/L)²)
        r = xr / fp[F_LH]
        f = 1.0 - r * r
        ka *= f if f > 0.05 else 0.05
    dx[iP] = (Q - fp[F_A] * vr - fp[F_CL] * P) / ka
    if ip[I_VORDER] == 1:
        dx[iP + 1] = (u - x[iP + 1]) / fp[F_TD]
    else:
        w = fp[F_WV]
        dx[iP + 1] = x[iP + 2]
        dx[iP + 2] = w * w * (u - x[iP + 1]) - 2.0 * fp[F_ZV] * w * x[iP + 2]


@njit(cache=True)
def table_acceleration(x, fp, ip, MK, MC, mb):
    """Absolute table acceleration (m/s²) of state ``x``."""
    nm = ip[I_NM]
    F, _, _ = _forces(x, fp, ip)
    acc = mb[0] * F
    for j in range(nm):
        acc -= MK[0, j] * x[j] + MC[0, j] * x[nm + j]
    return acc


@njit(cache=True)
def rk4_step(x, u, h, fp, ip, MK, MC, mb, work):
    """One classical Runge–Kutta step of length ``h`` in place; ``work`` is (5, nx)."""
    n = x.size
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    rhs(x, u, fp, ip, MK, MC, mb, k1)
    for i in range(n):
        xt[i] = x[i] + 0.5 * h * k1[i]
    rhs(xt, u, fp, ip, MK, MC, mb, k2)
    for i in range(n):
        xt[i] = x[i] + 0.5 * h * k2[i]
    rhs(xt, u, fp, ip, MK, MC, mb, k3)
    for i in range(n):
        xt[i] = x[i] + h * k3[i]
    rhs(xt, u, fp, ip, MK, MC, mb, k4)
    c = h / 6.0
    for i in range(n):
        x[i] += c * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def _filter(fb, fa, fz, c, v):
    # biquad, transposed direct form II
    y = fb[0] * v + fz[c, 0]
    fz[c, 0] = fb[1] * v - fa[1] * y + fz[c, 1]
    fz[c, 1] = fb[2] * v - fa[2] * y
    return y


@njit(cache=True)
def _sample(x, sat, fp, ip, MK, MC, mb, fz, out):
    """Fill ``out`` with the signals of state ``x`` (filtered channels from ``fz``)."""
    nm = ip[I_NM]
    iP = 2 * nm
    if not ip[I_FILT]:  # with the filter on, advance() has written the filtered channels
        out[O_X] = x[0]
        out[O_V] = x[nm]
        out[O_A] = table_acceleration(x, fp, ip, MK, MC, mb)
        out[O_P] = x[iP]
    s = x[iP + 1]
    if ip[I_SAT]:
        smax = fp[F_SMAX]
        s = min(max(s, -smax), smax)
    out[O_S] = s
    it = ip[I_ITOP]
    out[O_REL] = x[it] - x[0] if it >= 0 else 0.0
    out[O_SAT] = 1.0 if sat else 0.0
    ifd = ip[I_IFOUND]
    out[O_XF] = x[ifd] if ifd >= 0 else 0.0


@njit(cache=True)
def advance(x, u, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out):
    """Advance one control period (``nsub`` internal steps, command held) and sample.

    ``out`` receives the signals at the end of the period (indices ``O_*``) before
    sensor noise and quantization.
    """
    nm = ip[I_NM]
    iP = 2 * nm
    nd = ip[I_ND]
    smax = fp[F_SMAX]
    sat = abs(u) >= smax
    for _ in range(nsub):
        ud = u
        if nd > 0:
            pos = istate[0]
            ud = dbuf[pos]
            dbuf[pos] = u
            istate[0] = (pos + 1) % nd
        rk4_step(x, ud, h, fp, ip, MK, MC, mb, work)
        if abs(x[iP + 1]) >= smax:
            sat = True
        if ip[I_FILT]:
            out[O_X] = _filter(fb, fa, fz, 0, x[0])
            out[O_V] = _filter(fb, fa, fz, 1, x[nm])
            out[O_A] = _filter(fb, fa, fz, 2, table_acceleration(x, fp, ip, MK, MC, mb))
            out[O_P] = _filter(fb, fa, fz, 3, x[iP])
    _sample(x, sat, fp, ip, MK, MC, mb, fz, out)


@njit(cache=True)
def _measure(out, noise, qstep, meas):
    """Measured channels: value + noise, quantized to ``qstep`` (0 = none)."""
    for c in range(4):
        v = out[c] + noise[c]
        if qstep[c] > 0.0:
            v = qstep[c] * np.round(v / qstep[c])
        meas[c] = v
    for c in range(4, N_OUT):
        meas[c] = out[c]


@njit(cache=True)
def step(
    x, u, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out, noise, qstep, meas
):
    """One control period as the real-time loop sees it: advance, then measure."""
    advance(x, u, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out)
    _measure(out, noise, qstep, meas)


@njit(cache=True)
def run_open(
    x, useq, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out, noise, qstep, res
):
    """Open-loop batch: row k of ``res`` (N, N_OUT) is what ``step(useq[k])`` returns."""
    for k in range(useq.size):
        advance(x, useq[k], nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out)
        _measure(out, noise[k], qstep, res[k])


@njit(cache=True)
def run_closed(
    x,
    ref,
    kc_u,
    ncomp,
    meas0,
    nsub,
    h,
    fp,
    ip,
    MK,
    MC,
    mb,
    dbuf,
    istate,
    fb,
    fa,
    fz,
    work,
    out,
    noise,
    qstep,
    res,
    ucmd,
):
    """Closed P loop: at sample k, e = r_k − x_meas,k, u_k = kc_u·e, applied ``ncomp`` periods
    later (zero-order hold). Row k of ``res`` holds the measurement at t = k·T (``meas0`` for
    k = 0), ``ucmd[k]`` the command computed at k (fraction of full opening)."""
    n = ref.size
    for c in range(N_OUT):
        res[0, c] = meas0[c]
    for k in range(n):
        ucmd[k] = kc_u * (ref[k] - res[k, O_X])
        ua = ucmd[k - ncomp] if k >= ncomp else 0.0
        if k + 1 < n:
            advance(x, ua, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out)
            _measure(out, noise[k + 1], qstep, res[k + 1])
