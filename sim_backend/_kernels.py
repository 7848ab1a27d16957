"""Compiled kernels of :mod:`sim_backend.plant`: right-hand side, fixed-step RK4, one
control period, batch loops (open and closed loop).

Everything here works on flat arrays that :class:`sim_backend.plant.Plant` builds once:

* ``fp`` float parameters (SI): the parameter layout of
  :data:`stsi_physics.parameters.SCALARS` (every scalar of ``SystemParameters``, in field
  order), then :data:`PLANT_FLOATS`; the ``F_*`` slots below are looked up in them by name;
* ``ip`` integer flags and sizes, indices ``I_*``;
* ``MK``, ``MC`` (nm x nm) = M⁻¹K, M⁻¹C and ``mb`` (nm) = M⁻¹·b of the mechanical DOFs
  (:func:`stsi_physics.mechanics.mechanical_matrices`);
* state ``x`` = [q (nm), q̇ (nm), P_L, spool, (spool rate), (pilot)];
* ``dbuf``/``istate``: ring buffer of the transport delay (in internal steps) and its index;
* ``fb``/``fa``/``fz``: sensor-filter biquad coefficients and states (4 channels x 2).

The real-time :func:`step` takes all of them packed in one float and one int buffer
(:func:`pack`; the plant's arrays are views into them): numba's per-call cost grows with
each array argument (about 1 µs for 19 arguments, 0.1 µs for these two and the command).

The oil column, servovalve and flow law are :mod:`stsi_physics.mechanics`' own functions,
compiled here. Compiled with ``cache=True`` so the compile cost (a few seconds) is paid once
per machine.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
from numba import config, njit, typeof

from stsi_physics import mechanics
from stsi_physics.parameters import INDEX, SCALARS

#: what ``fp`` holds after the parameter layout: values the plant derives or its effects set
PLANT_FLOATS = (
    "rated_flow",  # no-load flow at full opening, m³/s
    "max_opening",  # spool/command limit, fraction of full opening
    "supply_pressure",  # Pa
    "valve_w",  # second-order valve natural frequency, rad/s
    "coulomb_force",  # N
    "coulomb_velocity",  # Coulomb regularization velocity, m/s
    "viscous_friction",  # extra viscous friction, N·s/m
    "flow_limit",  # m³/s
    "chamber_half_length",  # for position-dependent oil stiffness, m
)
_SLOT = {**INDEX, **{name: len(SCALARS) + i for i, name in enumerate(PLANT_FLOATS)}}
N_FP = len(_SLOT)
F_A = _SLOT["A"]
F_KA = _SLOT["Ka"]
F_CL = _SLOT["Cl"]
F_TD = _SLOT["Td"]
F_ZV = _SLOT["valve_zeta"]
F_QR = _SLOT["rated_flow"]
F_SMAX = _SLOT["max_opening"]
F_PS = _SLOT["supply_pressure"]
F_WV = _SLOT["valve_w"]
F_FC = _SLOT["coulomb_force"]
F_VS = _SLOT["coulomb_velocity"]
F_CV = _SLOT["viscous_friction"]
F_QLIM = _SLOT["flow_limit"]
F_LH = _SLOT["chamber_half_length"]

# numba freezes the slots above into the compiled (and cached) kernels, and its cache is
# keyed on this file alone: a changed parameter layout must change this file, or cached
# kernels would read the wrong slots. The check below makes it.
_LAYOUT_CRC = 0x6C6735BE
if zlib.crc32(" ".join(SCALARS).encode()) != _LAYOUT_CRC:
    raise ImportError(
        "sim_backend._kernels: the parameter layout of stsi_physics.parameters changed; set "
        f"_LAYOUT_CRC = {zlib.crc32(' '.join(SCALARS).encode()):#010x} in {__file__}"
    )

# Numba reference-counts the arrays a compiled function holds: two atomic updates per
# array on every call between compiled functions and per inlined pass, which the loops
# below make 40 times a period: 5 of the 6.2 µs a period (10 RK4 steps, nbut-sdof) went to
# them. The kernels never allocate — every array comes from the caller, who keeps it alive
# — so they are compiled without numba's runtime (``_nrt=False``: no reference counts;
# views and slices work as before; a view cannot be returned from a compiled function,
# only from an inlined one). ``_nrt`` is an underscored numba option, outside its
# documented API: after a numba upgrade, run the plant's tests.
_JIT = dict(cache=True, _nrt=False)

_orifice_flow = njit(**_JIT)(mechanics.orifice_flow)
_oil_column_rate = njit(**_JIT)(mechanics.oil_column_rate)
_valve_rate = njit(**_JIT)(mechanics.valve_rate)
_valve_acceleration = njit(**_JIT)(mechanics.valve_acceleration)

# integer flags
I_NM = 0  # mechanical DOFs
I_IFOUND = 1  # index of the foundation DOF, -1 = rigid ground
I_VORDER = 2  # 1 = first-order lag, 2 = second-order spool, 3 = T_d pilot + second order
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


@njit(**_JIT)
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


@njit(**_JIT)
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
    if ip[I_FLOWLAW]:
        Q = _orifice_flow(s, P, fp[F_QR], fp[F_PS])
    else:
        Q = fp[F_QR] * s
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
    dx[iP] = _oil_column_rate(Q, vr, P, fp[F_A], ka, fp[F_CL])
    if ip[I_VORDER] == 1:
        dx[iP + 1] = _valve_rate(u, x[iP + 1], fp[F_TD])
    else:
        if ip[I_VORDER] == 3:  # a two-stage valve: the T_d pilot drives the main stage
            dx[iP + 3] = _valve_rate(u, x[iP + 3], fp[F_TD])
            u = x[iP + 3]
        dx[iP + 1] = x[iP + 2]
        dx[iP + 2] = _valve_acceleration(u, x[iP + 1], x[iP + 2], fp[F_WV], fp[F_ZV])


@njit(**_JIT)
def table_acceleration(x, fp, ip, MK, MC, mb):
    """Absolute table acceleration (m/s²) of state ``x``."""
    nm = ip[I_NM]
    F, _, _ = _forces(x, fp, ip)
    acc = mb[0] * F
    for j in range(nm):
        acc -= MK[0, j] * x[j] + MC[0, j] * x[nm + j]
    return acc


# inlined into advance()'s loop: 0.94 instead of 1.08 µs a period. Inlining rhs() into it
# as well would make 0.66 µs, at twice the one-time compile (4.6 instead of 2.4 s).
@njit(**_JIT, inline="always")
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


@njit(**_JIT)
def _filter(fb, fa, fz, c, v):
    # biquad, transposed direct form II
    y = fb[0] * v + fz[c, 0]
    fz[c, 0] = fb[1] * v - fa[1] * y + fz[c, 1]
    fz[c, 1] = fb[2] * v - fa[2] * y
    return y


@njit(**_JIT)
def sample(x, sat, fp, ip, MK, MC, mb, fz, out):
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


@njit(**_JIT)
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
    pos = istate[0]
    for _ in range(nsub):
        ud = u
        if nd > 0:
            ud = dbuf[pos]
            dbuf[pos] = u
            pos += 1
            if pos == nd:  # the ring wraps (pos < nd always)
                pos = 0
        rk4_step(x, ud, h, fp, ip, MK, MC, mb, work)
        if abs(x[iP + 1]) >= smax:
            sat = True
        if ip[I_FILT]:
            out[O_X] = _filter(fb, fa, fz, 0, x[0])
            out[O_V] = _filter(fb, fa, fz, 1, x[nm])
            out[O_A] = _filter(fb, fa, fz, 2, table_acceleration(x, fp, ip, MK, MC, mb))
            out[O_P] = _filter(fb, fa, fz, 3, x[iP])
    istate[0] = pos
    sample(x, sat, fp, ip, MK, MC, mb, fz, out)


@njit(**_JIT)
def measure(out, noise, qstep, meas):
    """Measured channels: value + noise, quantized to ``qstep`` (0 = none)."""
    for c in range(4):
        v = out[c] + noise[c]
        if qstep[c] > 0.0:
            v = qstep[c] * np.round(v / qstep[c])
        meas[c] = v
    for c in range(4, N_OUT):
        meas[c] = out[c]


# ------------------------------------------------------------------ the packed real-time step

#: the arrays :func:`step` and :func:`take` find in one float buffer, in this order (the
#: names of :func:`pack`'s ``floats``); ``noise`` is rows of the four channels' sensor
#: noise, the period's row at ``I[J_NOISE_ROW]``; ``limits`` is [internal step h (s),
#: pressure-limited load pressure (Pa), flow-limited |Q| (m³/s)]
PACKED = (
    "x",
    "fp",
    "MK",
    "MC",
    "mb",
    "dbuf",
    "fb",
    "fa",
    "fz",
    "work",
    "out",
    "noise",
    "qstep",
    "meas",
    "limits",
)
(P_X, P_FP, P_MK, P_MC, P_MB, P_DBUF, P_FB, P_FA, P_FZ, P_WORK, P_OUT, P_NOISE, P_QSTEP, P_MEAS,
 P_LIM) = range(len(PACKED))  # fmt: skip
# the int buffer: ip (N_IP), the delay line's index, the substeps per period, the noise
# row, then where each packed float array starts and where the last ends
J_ISTATE = N_IP
J_NSUB = N_IP + 1
J_NOISE_ROW = N_IP + 2
J_OFF = N_IP + 3


def pack(floats: dict, ip: np.ndarray, nsub: int):
    """The one float and one int buffer of :func:`step`, holding ``floats`` (arrays by the
    names of :data:`PACKED`, copied in) and ``ip``; and views into them of the same shapes
    (names of :data:`PACKED`, and ``ip``, ``istate``), which the other kernels take and the
    plant reads and writes in place."""
    sizes = [np.size(floats[name]) for name in PACKED]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    F = np.zeros(int(off[-1]))
    for name, a, b in zip(PACKED, off[:-1], off[1:]):
        F[a:b] = np.ravel(floats[name])
    I = np.concatenate([np.asarray(ip, dtype=np.int64), [0, nsub, 0], off]).astype(np.int64)
    return F, I, views(F, I, {name: np.shape(floats[name]) for name in PACKED})


def views(F: np.ndarray, I: np.ndarray, shapes: dict) -> dict:
    """The views of :func:`pack` into buffers ``F`` and ``I`` (a copy's own buffers, say):
    the arrays of :data:`PACKED` in ``shapes``, and ``ip``, ``istate``."""
    off = I[J_OFF : J_OFF + len(PACKED) + 1]
    v = {name: F[off[k] : off[k + 1]].reshape(shapes[name]) for k, name in enumerate(PACKED)}
    v["ip"] = I[:N_IP]
    v["istate"] = I[J_ISTATE : J_ISTATE + 1]
    return v


@njit(**_JIT, inline="always")
def _segment(F, I, k):
    return F[I[J_OFF + k] : I[J_OFF + k + 1]]


@njit(**_JIT)
def _limited(meas, fp, ip, lim):
    """The period's saturation verdict from the measured channels: the opening at its limit
    (the kernels' flag), or pressure-limited flow (flow law on: the load pressure against
    the flow above ``lim[1]``), or flow-limited flow (|Q| at least ``lim[2]``)."""
    if meas[O_SAT] > 0.5:
        return True
    s = meas[O_S]
    P = meas[O_P]
    if ip[I_FLOWLAW] and s != 0 and math.copysign(1.0, s) * P > lim[1]:
        return True
    if ip[I_QLIM]:
        Q = _orifice_flow(s, P, fp[F_QR], fp[F_PS]) if ip[I_FLOWLAW] else fp[F_QR] * s
        return abs(Q) >= lim[2]
    return False


@njit(**_JIT, inline="always")
def _take(F, I):
    m = _segment(F, I, P_MEAS)
    r = 4 * I[J_NOISE_ROW]
    noise = _segment(F, I, P_NOISE)[r : r + 4]
    measure(_segment(F, I, P_OUT), noise, _segment(F, I, P_QSTEP), m)
    verdict = _limited(m, _segment(F, I, P_FP), I[:N_IP], _segment(F, I, P_LIM))
    return m[O_X], m[O_V], m[O_A], m[O_P], m[O_S], m[O_REL], verdict


@njit(**_JIT)
def step(F, I, u):
    """One control period as the real-time loop sees it, on the buffers of :func:`pack`:
    advance, then measure (noise from row ``I[J_NOISE_ROW]`` of ``noise``; every channel
    into ``meas``).

    Returns
    -------
    tuple
        The fields of ``sim_backend.plant.Measurement``: displacement, velocity,
        acceleration, pressure, spool and specimen-relative measurement (floats,
        ``meas[:6]``), then the period's saturation verdict (bool): the opening at its
        limit, or pressure- or flow-limited flow.
    """
    nm = I[I_NM]
    x = _segment(F, I, P_X)
    advance(
        x,
        u,
        I[J_NSUB],
        _segment(F, I, P_LIM)[0],
        _segment(F, I, P_FP),
        I[:N_IP],
        _segment(F, I, P_MK).reshape((nm, nm)),
        _segment(F, I, P_MC).reshape((nm, nm)),
        _segment(F, I, P_MB),
        _segment(F, I, P_DBUF),
        I[J_ISTATE : J_ISTATE + 1],
        _segment(F, I, P_FB),
        _segment(F, I, P_FA),
        _segment(F, I, P_FZ).reshape((4, 2)),
        _segment(F, I, P_WORK).reshape((5, x.size)),
        _segment(F, I, P_OUT),
    )
    return _take(F, I)


@njit(**_JIT)
def take(F, I):
    """What :func:`step` returns, without advancing (the same noise row)."""
    return _take(F, I)


if config.DISABLE_JIT:
    # numba's compilation off (a debugging mode): the two kernels the plant calls run as
    # Python on numpy scalars; their results become Python floats and bools, as compiled
    def _python_scalars(kernel):
        def call(*args):
            return tuple(v.item() if isinstance(v, np.generic) else v for v in kernel(*args))

        call.__doc__ = kernel.__doc__
        return call

    step = _python_scalars(step)
    take = _python_scalars(take)


def entry(kernel, *args):
    """``kernel``'s compiled function for the types of ``args``, compiled or loaded from the
    cache now: calling it skips the dispatcher's type resolution on every call (0.12 µs
    instead of 0.22 µs for two arrays and a float). The dispatcher itself where numba's
    compilation is off (``NUMBA_DISABLE_JIT``)."""
    compile_ = getattr(kernel, "compile", None)
    if compile_ is None:
        return kernel
    return compile_(tuple(typeof(a) for a in args))


@njit(**_JIT)
def run_open(
    x, useq, nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out, noise, qstep, res
):
    """Open-loop batch: row k of ``res`` (N, N_OUT) is what ``step(useq[k])`` returns."""
    for k in range(useq.size):
        advance(x, useq[k], nsub, h, fp, ip, MK, MC, mb, dbuf, istate, fb, fa, fz, work, out)
        measure(out, noise[k], qstep, res[k])


@njit(**_JIT)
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
            measure(out, noise[k + 1], qstep, res[k + 1])
