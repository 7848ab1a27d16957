"""Closed-loop responses of many parameter sets at once, for fitting.

The physics is :func:`stsi_hil.model.loop_polynomials` (table, specimen, oil column,
valve, reaction mass). This module adds what calibration needs on top of it:

* several measured outputs from one loop: table displacement, spool, load pressure,
  table acceleration and the controller output;
* a second-order Butterworth **sensor filter** F(s) on the measured channels. The
  controller feeds back the measured (filtered) displacement, so the filter sits in the
  feedback path *and* in the measurement: with the open loop L = K·G·F the measured
  closed loop is ``F·K·G / (1 + F·K·G)`` — the table itself moves ``K·G/(1 + F·K·G)``;
* the **sampled-data loop** (``loop_rate > 0``): zero-order hold, computation delay and a
  continuous forward delay of any length (not only whole periods). Every path
  y/v = n(s)/d(s) is expanded in partial fractions, Σ rᵢ/(s − pᵢ), and each mode is
  replaced by its exact modified-z transform under a ZOH input delayed by (m + α)·T::

      ZOH{e^{-s(m+α)T} r/(s − p)} = z^{-m} r·[ φ(1−α)·z⁻¹ + e^{p(1−α)T}·φ(1)·z⁻² / (1 − e^{pT} z⁻¹) ]

  with φ(x) = (e^{p x T} − 1)/p (→ x·T for p → 0). For α = 0 this is the ZOH equivalent
  ``φ(1)/(z − e^{pT})`` that :func:`stsi_hil.model.frf` builds with python-control; the
  tests hold the two against each other.

All arrays are SI; a batch is a list of :class:`~stsi_physics.parameters.SystemParameters`
(each may carry its own sensor-filter cut-off).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stsi_hil import model
from stsi_hil.frf import OUTPUTS
from stsi_hil.model import loop_polynomials_from, polymul
from stsi_physics import parameters
from stsi_physics.errors import ModelError
from stsi_physics.parameters import SystemParameters

__all__ = ["FIT_OUTPUTS", "LoopBatch", "loop_batch", "closed_loop", "closed_loop_outputs"]

#: Outputs the calibration fits: those of :data:`stsi_hil.frf.OUTPUTS` but the specimen's
#: relative displacement.
FIT_OUTPUTS = tuple(o for o in OUTPUTS if o != "specimen_relative")


# ------------------------------------------------------------------ polynomial helpers
# coefficient arrays are lowest power first, shape (P, n)


def _stack(polys: Sequence[np.ndarray]) -> np.ndarray:
    n = max(p.shape[-1] for p in polys)
    out = np.zeros((len(polys), n))
    for i, p in enumerate(polys):
        p = np.atleast_2d(p)[0]
        out[i, : p.size] = p
    return out


def _scaled_eval(coef: np.ndarray, s: np.ndarray, w0: np.ndarray) -> np.ndarray:
    """Evaluate (P, n) polynomials at points s (F,) in the scaled variable s/w0 (P,).

    Scaling keeps the powers near 1 whatever the SI magnitudes of the coefficients.
    """
    P, n = coef.shape
    k = np.arange(n)
    c = coef * w0[:, None] ** k[None, :]
    sig = s[None, :] / w0[:, None]  # (P, F)
    out = np.zeros((P, s.size), dtype=complex)
    for j in range(n - 1, -1, -1):  # Horner
        out = out * sig + c[:, j : j + 1]
    return out


def _omega0(den: np.ndarray) -> np.ndarray:
    """A frequency scale per set (rad/s): geometric mean magnitude of the roots."""
    out = np.empty(den.shape[0])
    for i, d in enumerate(den):
        nz = np.nonzero(np.abs(d) > 0)[0]
        lo, hi = nz[0], nz[-1]
        out[i] = abs(d[lo] / d[hi]) ** (1.0 / (hi - lo)) if hi > lo else 1.0
    return np.maximum(out, 1e-6)


# ------------------------------------------------------------------ the batch


@dataclass
class LoopBatch:
    """Loop polynomials of P parameter sets with everything the outputs need.

    Attributes
    ----------
    lp : stsi_hil.model.LoopPolynomials
        Batch polynomials (P, n) from :func:`stsi_hil.model.loop_polynomials`.
    K : numpy.ndarray
        Controller gain CF·Gp per set (V/m), shape (P,).
    rated_flow : numpy.ndarray
        No-load flow at full opening per set (m³/s; NaN when the profile has none).
    delay : numpy.ndarray
        Continuous forward delay per set (s), without the computation delay.
    Fn, Fd : numpy.ndarray
        Sensor-filter numerator/denominator (P, 3) (1 when there is no filter).
    Zf : numpy.ndarray
        Foundation polynomial Mf·s² + Cf·s + Kf (P, 3), 1 on rigid ground.
    Lg : numpy.ndarray
        Extra first-order stage 1 + τ·s in the valve (P, 2) (a pilot stage ahead of a
        second-order main spool); 1 when there is none.
    loop_rate : float
        Controller rate (Hz, 0 = continuous), shared by the batch.
    computation_delay : numpy.ndarray
        Computation delay in effect per set (s): a declared value means itself (0: the
        command leaves at the sampling instant), an undeclared one is one period.
    """

    lp: model.LoopPolynomials
    K: np.ndarray
    rated_flow: np.ndarray
    delay: np.ndarray
    Fn: np.ndarray
    Fd: np.ndarray
    Zf: np.ndarray
    Lg: np.ndarray
    loop_rate: float
    computation_delay: np.ndarray

    @property
    def size(self) -> int:
        return self.K.size

    def path(self, output: str) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator of y/e (output per controller error), (P, n) each."""
        lp = self.lp
        K0 = lp.K0[:, None]
        Vd = polymul(lp.Vd, self.Lg)
        if output == "spool":
            return lp.Vn * (K0 / self.rated_flow[:, None]), Vd
        den = polymul(polymul(Vd, lp.Pq), self.Fd)
        if output == "table_displacement":
            return polymul(polymul(lp.Vn * K0, lp.W), self.Fn), den
        if output == "table_acceleration":
            num = polymul(polymul(lp.Vn * K0, lp.W), self.Fn)
            return np.concatenate([np.zeros((num.shape[0], 2)), num], axis=1), den
        if output == "load_pressure":
            # P_L = Z·x_t/A with Z = D/N and W = A·N·Zf: P_L/e = K0·Vn·D·Zf/(Vd·Pq)
            return polymul(polymul(polymul(lp.Vn * K0, lp.D), self.Zf), self.Fn), den
        raise ModelError(f"no path for output {output!r}")


def _filter_polys(fc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = 2 * np.pi * fc
    on = fc > 0
    Fn = np.where(on[:, None], np.stack([w**2, 0 * w, 0 * w], 1), np.array([[1.0, 0, 0]]))
    Fd = np.where(
        on[:, None], np.stack([w**2, np.sqrt(2.0) * w, np.ones_like(w)], 1), np.array([[1.0, 0, 0]])
    )
    return Fn, Fd


def _diagonal(p: SystemParameters) -> bool:
    """True when the specimen matrices are diagonal: independent modes on the table."""
    return all(np.count_nonzero(m - np.diag(np.diag(m))) == 0 for m in (p.Ms, p.Cs, p.Ks))


def _parallel_modes(params: Sequence[SystemParameters], q: dict) -> model.LoopPolynomials:
    """Batch loop polynomials for specimens made of independent modes on the table.

    With N_i = m_i·s² + c_i·s + k_i, N = Π N_i and Z = D/N:
    D = (M·s² + C_t·s + K_t)·N + Σ_i m_i·s²·(c_i·s + k_i)·Π_{j≠i} N_j (for one mode
    this is the model's SDOF polynomial). The actuator and valve polynomials are the
    model's own (:func:`stsi_hil.model.loop_polynomials` builds them from N and D).
    """
    n = params[0].n_dof
    m = np.array([np.diag(p.Ms) for p in params])  # (P, n)
    c = np.array([np.diag(p.Cs) for p in params])
    k = np.array([np.diag(p.Ks) for p in params])
    Ni = [np.stack([k[:, i], c[:, i], m[:, i]], axis=1) for i in range(n)]
    N = Ni[0]
    for Nj in Ni[1:]:
        N = polymul(N, Nj)
    D = polymul(np.stack([q["Kt"], q["Ct"], q["Mt"] + q["added_mass"]], axis=1), N)
    for i in range(n):
        term = np.stack(
            [np.zeros(len(params)), np.zeros(len(params)), k[:, i] * m[:, i], c[:, i] * m[:, i]],
            axis=1,
        )
        for j in range(n):
            if j != i:
                term = polymul(term, Ni[j])
        D = np.concatenate([D, np.zeros((D.shape[0], max(0, term.shape[1] - D.shape[1])))], axis=1)
        D[:, : term.shape[1]] += term
    # the model's own construction of the flow balance and valve from N and D
    return loop_polynomials_from(q, N, D)


def _poly_from_roots(roots: np.ndarray) -> np.ndarray:
    """Monic polynomials (P, d + 1), lowest power first, with the given roots (P, d)."""
    P, d = roots.shape
    c = np.zeros((P, d + 1), dtype=complex)
    c[:, 0] = 1.0  # highest power first while building
    for j in range(d):
        c[:, 1 : j + 2] = c[:, 1 : j + 2] - roots[:, j : j + 1] * c[:, : j + 1]
    return c.real[:, ::-1]


def _mdof_batch(params: Sequence[SystemParameters], q: dict) -> model.LoopPolynomials:
    """Batch loop polynomials of coupled MDOF specimens of one size: the model's own
    construction (:func:`stsi_hil.model.loop_polynomials`, N = det(sI − A_s) and the
    s⁴ term from det(sI − A_s + b·c)) with every set's eigenvalues in one call."""
    n = params[0].n_dof
    P = len(params)
    Ms = np.array([p.Ms for p in params])
    Minv = np.linalg.inv(Ms)
    As = np.zeros((P, 2 * n, 2 * n))
    As[:, :n, n:] = np.eye(n)
    As[:, n:, :n] = -Minv @ np.array([p.Ks for p in params])
    As[:, n:, n:] = -Minv @ np.array([p.Cs for p in params])
    c = np.concatenate([np.einsum("i,pij->pj", np.ones(n), Ms), np.zeros((P, n))], axis=1)
    b = np.concatenate([np.zeros(n), np.ones(n)])
    N = _poly_from_roots(np.linalg.eigvals(As))
    G = (_poly_from_roots(np.linalg.eigvals(As - b[None, :, None] * c[:, None, :])) - N)[
        :, : 2 * n - 1
    ]
    mass = q["Mt"] + q["added_mass"] + Ms.sum(axis=(1, 2))
    base = np.stack([q["Kt"], q["Ct"], mass], axis=1)
    D = polymul(base, N)
    D[:, 4 : 4 + G.shape[1]] -= G
    return loop_polynomials_from(q, N, D)


def loop_batch(
    params: Sequence[SystemParameters], *, sensor_filter_hz=None, pilot_lag_s=None
) -> LoopBatch:
    """Build a :class:`LoopBatch` from parameter sets of one configuration.

    Parameters
    ----------
    params : sequence of SystemParameters
        P sets; they must share the structure (all or none with a reaction mass, all or
        none with the second-order valve, the same controller rate).
    sensor_filter_hz : array_like, optional
        Butterworth cut-off per set (Hz); 0 or None = no filter.
    pilot_lag_s : array_like, optional
        Time constant of an extra first-order valve stage per set (s); 0 or None = none.
    """
    params = list(params)
    P = len(params)
    if P == 0:
        raise ModelError("empty parameter batch")
    rates = {p.loop_rate for p in params}
    if len(rates) != 1:
        raise ModelError("a batch must share one controller rate")
    q = parameters.batch(params)
    if all(p.n_dof <= 1 for p in params):
        d = dict(q)
        if params[0].n_dof == 1:
            if any(p.n_dof != 1 for p in params):
                raise ModelError("a batch must share the specimen structure")
            d["Mst"] = np.array([p.Ms[0, 0] for p in params])
            d["Kst"] = np.array([p.Ks[0, 0] for p in params])
            d["Cst"] = np.array([p.Cs[0, 0] for p in params])
        lp = model.loop_polynomials(d)
    elif all(_diagonal(p) for p in params) and len({p.n_dof for p in params}) == 1:
        lp = _parallel_modes(params, q)
    elif len({p.n_dof for p in params}) == 1:
        lp = _mdof_batch(params, q)
    else:
        parts = [model.loop_polynomials(p) for p in params]
        lp = model.LoopPolynomials(
            N=_stack([q.N for q in parts]),
            D=_stack([q.D for q in parts]),
            W=_stack([q.W for q in parts]),
            Pq=_stack([q.Pq for q in parts]),
            Vn=_stack([q.Vn for q in parts]),
            Vd=_stack([q.Vd for q in parts]),
            K0=np.concatenate([q.K0 for q in parts]),
            delay=np.concatenate([q.delay for q in parts]),
        )
    fc = np.zeros(P) if sensor_filter_hz is None else np.broadcast_to(sensor_filter_hz, (P,))
    Fn, Fd = _filter_polys(np.asarray(fc, dtype=float))
    Zf = np.where(
        (q["Mf"] > 0)[:, None],
        np.stack([q["Kf"], q["Cf"], q["Mf"]], 1),
        np.array([[1.0, 0, 0]]),
    )
    qr = np.array([float(p.limits.get("rated_flow") or np.nan) for p in params])
    lag = np.zeros(P) if pilot_lag_s is None else np.broadcast_to(pilot_lag_s, (P,)).astype(float)
    Lg = np.stack([np.ones(P), lag], axis=1)
    return LoopBatch(
        lp=lp,
        K=q["CF"] * q["Gp"],
        rated_flow=qr,
        delay=q["delay"],
        Fn=Fn,
        Fd=Fd,
        Zf=Zf,
        Lg=Lg,
        loop_rate=float(params[0].loop_rate),
        computation_delay=np.array([p.effective_computation_delay for p in params]),
    )


# ------------------------------------------------------------------ evaluation


def _continuous(num, den, f_hz, delay) -> np.ndarray:
    s = 2j * np.pi * f_hz
    w0 = _omega0(den)
    # common scale so the ratio is unaffected
    G = _scaled_eval(num, s, w0) / _scaled_eval(den, s, w0)
    return G * np.exp(-s[None, :] * delay[:, None])


def _phi(p: np.ndarray, x, T: float) -> np.ndarray:
    """(e^{p·x·T} − 1)/p, with the limit x·T at p = 0."""
    pxT = p * x * T
    small = np.abs(pxT) < 1e-8
    safe = np.where(small, 1.0, pxT)
    return np.where(small, x * T * (1 + pxT / 2), np.expm1(safe) / np.where(small, 1.0, p))


def _horner(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Evaluate polynomials c (P, n), lowest power first, at points x (P, m)."""
    out = np.zeros(x.shape, dtype=complex)
    for j in range(c.shape[1] - 1, -1, -1):
        out = out * x + c[:, j : j + 1]
    return out


def _modes(num: np.ndarray, den: np.ndarray):
    """Poles (P, d), residues (P, d) and direct terms (P,) of num/den for a batch.

    Polynomials are lowest power first; the batch shares the denominator degree.
    """
    P = den.shape[0]
    # structural zeros are exact (products of polynomials with zero top terms)
    nzcol = np.nonzero(np.any(den != 0, axis=0))[0]
    den = den[:, : nzcol[-1] + 1]
    d = den.shape[1] - 1
    if np.any(den[:, -1] == 0):
        raise ModelError("a batch must share the denominator degree")
    ncol = np.nonzero(np.any(num != 0, axis=0))[0]
    num = num[:, : (ncol[-1] + 1 if ncol.size else 1)]
    if num.shape[1] > den.shape[1]:
        raise ModelError("improper transfer function in the sampled loop")
    D = np.zeros(P)
    if num.shape[1] == den.shape[1]:
        D = num[:, -1] / den[:, -1]
        num = (num - D[:, None] * den)[:, :-1]
    w0 = _omega0(den)
    a = den * w0[:, None] ** np.arange(d + 1)[None, :]
    a = a / a[:, -1:]
    b = num * (w0[:, None] ** np.arange(num.shape[1])[None, :]) / (den[:, -1:] * w0[:, None] ** d)
    comp = np.zeros((P, d, d))
    comp[:, 0, :] = -a[:, -2::-1]
    if d > 1:
        comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
    sig = np.linalg.eigvals(comp)  # (P, d)
    # nearly repeated poles make the residues meaningless: nudge them apart
    for _ in range(3):
        gap = np.abs(sig[:, :, None] - sig[:, None, :]) + np.eye(d)[None] * 1e9
        close = gap < 1e-7 * np.maximum(1.0, np.abs(sig))[:, :, None]
        if not close.any():
            break
        for i, j, k in np.argwhere(close):
            if j < k:
                sig[i, k] *= 1 + 1e-6
    da = a[:, 1:] * np.arange(1, d + 1)[None, :]
    r = _horner(b, sig) / _horner(da, sig) * w0[:, None]
    return sig * w0[:, None], r, D


def _sampled(num, den, f_hz, delay, T) -> np.ndarray:
    """ZOH sampled-data equivalent of num/den·e^{−s·delay} at z = e^{jωT}, (P, F)."""
    w = np.exp(-2j * np.pi * f_hz * T)  # z^-1
    deg = np.array([np.nonzero(d)[0][-1] for d in den])
    if np.any(deg != deg[0]):
        # sets of different structure: evaluate each degree group on its own
        out = np.empty((den.shape[0], f_hz.size), dtype=complex)
        for g in np.unique(deg):
            sel = deg == g
            out[sel] = _sampled(num[sel], den[sel], f_hz, np.asarray(delay)[sel], T)
        return out
    p, r, D = _modes(num, den)
    tau = np.asarray(delay, dtype=float) / T
    m = np.floor(tau + 1e-9)
    a = tau - m
    a = np.where(a < 1e-9, 0.0, a)
    eT = np.exp(p * T)
    e1 = _phi(p, (1.0 - a)[:, None], T)
    e2 = np.exp(p * ((1.0 - a) * T)[:, None]) * _phi(p, 1.0, T)
    # Σ r·[e1·w + e2·w²/(1 − e^{pT}·w)] over the modes
    Q = 1.0 / (1.0 - eT[:, :, None] * w[None, None, :])
    G = np.einsum("pd,pdf->pf", r * e2, Q) * (w * w)[None, :]
    G += (r * e1).sum(axis=1)[:, None] * w[None, :]
    G += D[:, None] * np.where(a[:, None] > 0, w[None, :], 1.0)
    return G * w[None, :] ** m[:, None]


def closed_loop(batch: LoopBatch, f_hz, output: str = "table_displacement") -> np.ndarray:
    """Closed-loop FRF reference → ``output`` of every set in the batch.

    Parameters
    ----------
    batch : LoopBatch
    f_hz : array_like
        Frequencies (Hz), shape (F,). For a sampled loop they must lie below Nyquist.
    output : str
        A key of :data:`FIT_OUTPUTS`.

    Returns
    -------
    numpy.ndarray
        Complex (P, F).
    """
    return closed_loop_outputs(batch, f_hz, (output,))[output]


def closed_loop_outputs(batch: LoopBatch, f_hz, outputs) -> dict[str, np.ndarray]:
    """Like :func:`closed_loop` for several outputs at once (the loop is built once)."""
    for o in outputs:
        if o not in FIT_OUTPUTS:
            raise ModelError(f"unknown output {o!r} (choose from {', '.join(FIT_OUTPUTS)})")
    f = np.asarray(f_hz, dtype=float)
    num_x, den_x = batch.path("table_displacement")
    if batch.loop_rate > 0:
        T = 1.0 / batch.loop_rate
        # the computation delay in effect: 0 means 0, an undeclared one is one period
        tau = batch.delay + batch.computation_delay
        L = _sampled(num_x, den_x, f, tau, T)
        ev = lambda n, d: _sampled(n, d, f, tau, T)  # noqa: E731
    else:
        L = _continuous(num_x, den_x, f, batch.delay)
        ev = lambda n, d: _continuous(n, d, f, batch.delay)  # noqa: E731
    S = 1.0 / (1.0 + L)
    out = {}
    for o in outputs:
        if o == "table_displacement":
            out[o] = L * S
        elif o == "valve_command":
            out[o] = batch.K[:, None] * S
        else:
            num, den = batch.path(o)
            out[o] = ev(num, den) * S
    return out
