"""Analytical table–structure model: closed-loop frequency responses (Xu 2022, Ch. 3).

Loop (SI inside)::

    r ─►(+)─ e ─► CF·Gp ─ v ─► e^{-sτ} ─► valve_gain·Gv(s) ─ x_v ─► Kv ─ Q ─► actuator ─► table(+specimen) ─► x_t
         ▲ −                                                                                                 │
         └───────────────────────────────────────────────────────────────────────────────────────────────────┘

Flow balance with the natural velocity feedback (control–structure interaction)::

    Q = A·s·(x_t − x_f) + (Ka·s + Cl)·P_L,      F = A·P_L = Z(s)·x_t

where Z(s) = F/x_t is the dynamic stiffness the actuator sees (table, specimen, table-to-ground
spring) and x_f the reaction mass under the actuator (``Mf``; rigid ground when 0). With
Z = D/N (N the fixed-base specimen polynomial) and no foundation the closed loop is::

    x_t/r = A·K0·Gv·N / ( (A²·s·N + (Ka·s + Cl)·D) + A·K0·Gv·N )     K0 = valve_gain·CF·Gp·Kv

which is Eq. 3.12 for N = 1, D = Mt·s² + Ct·s (first-order valve, Gv = 1/(Td·s + 1)). The
zeros N(s) = 0 put the notch at the fixed-base specimen frequency. ``docs/model.md`` has
the derivation.

Constructions:

* :func:`frf` (``method="poly"``, the continuous loop's default): closed-form
  polynomials, evaluated at all frequencies with one matrix product; :func:`frf_batch`
  evaluates them for many parameter sets in one compiled pass (:mod:`stsi_hil._model_kernel`)
  and :func:`frf_batch_chunks` streams any number of sets within a fixed memory budget.
* :func:`plant_matrices`: the full coupled mass, damping and stiffness matrices (Eq. 3.5
  with the stiffness matrix corrected), oil column and valve as one numpy state space.
  The digital loop (``loop_rate > 0``, ``method="zoh"``, its default) samples it with the
  zero-order hold (one matrix exponential of the augmented matrix) and the computation
  delay as it is declared — 0 is the sample instant, any part of a period is allowed (the
  modified z-transform) — and solves all lines at once.
* ``method="ss"``: the same plant built and evaluated by python-control (``c2d`` for the
  digital loop), the independent second construction the tests hold the others to; it
  costs about a second to import, so nothing else loads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stsi_hil.frf import FRF, OUTPUTS
from stsi_physics import mechanics, parameters
from stsi_physics.errors import ModelError
from stsi_physics.parameters import SystemParameters

__all__ = [
    "frf",
    "frf_batch",
    "frf_batch_chunks",
    "plant_matrices",
    "PLANT_OUTPUTS",
    "loop_polynomials",
    "loop_polynomials_from",
    "polymul",
    "open_loop_frf",
    "dynamic_stiffness",
    "g_st",
    "g_at",
    "g_oil",
    "state_space",
    "oil_column_formula_hz",
    "oil_column_poles_hz",
    "closed_loop_poles",
    "specimen_frequencies_hz",
]

# ---------------------------------------------------------------- polynomial arithmetic
# Coefficient arrays are lowest power first, shape (P, n): P parameter sets.


def _p(*coeffs) -> np.ndarray:
    arrs = np.broadcast_arrays(*[np.atleast_1d(np.asarray(c, dtype=float)) for c in coeffs])
    return np.stack(arrs, axis=-1)


def polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of batched polynomials (lowest power first, shape (P, n))."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    P = max(a.shape[0], b.shape[0])
    out = np.zeros((P, a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i : i + b.shape[1]] += a[:, i : i + 1] * b
    return out


def _add(*polys: np.ndarray) -> np.ndarray:
    polys = [np.atleast_2d(q) for q in polys]
    P = max(q.shape[0] for q in polys)
    n = max(q.shape[1] for q in polys)
    out = np.zeros((P, n))
    for q in polys:
        out[:, : q.shape[1]] += q
    return out


def _scale(a: np.ndarray, c) -> np.ndarray:
    return np.atleast_2d(a) * np.asarray(c, dtype=float).reshape(-1, 1)


def _shift(a: np.ndarray, k: int = 1) -> np.ndarray:
    """Multiply by s**k."""
    a = np.atleast_2d(a)
    return np.concatenate([np.zeros((a.shape[0], k)), a], axis=1)


def _powers(f_hz: np.ndarray, n: int) -> np.ndarray:
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    return s[None, :] ** np.arange(n)[:, None]  # (n, F)


def _evaluate(poly: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Evaluate (P, n) polynomials on powers S (n, F): two real matrix products."""
    poly = np.atleast_2d(poly)
    Sn = S[: poly.shape[1]]
    return poly @ Sn.real + 1j * (poly @ Sn.imag)


# ---------------------------------------------------------------- the loop polynomials


@dataclass
class LoopPolynomials:
    """Polynomials (lowest power first, shape (P, n)) of the loop.

    Attributes
    ----------
    N : specimen polynomial; Z(s) = D/N.
    D : dynamic-stiffness numerator.
    W : A·N (·Zf with a foundation): flow-balance weight.
    Pq : actuator polynomial, Q·W = Pq·x_t (valve closed: open-loop oil-column modes).
    Vn, Vd : valve numerator/denominator, opening = valve_gain·Vn/Vd·v.
    K0 : (P,) forward gain valve_gain·CF·Gp·Kv (m²/s).
    delay : (P,) pure forward delay (s).
    """

    N: np.ndarray
    D: np.ndarray
    W: np.ndarray
    Pq: np.ndarray
    Vn: np.ndarray
    Vd: np.ndarray
    K0: np.ndarray
    delay: np.ndarray

    @property
    def ol_num(self) -> np.ndarray:
        """Open loop L = x_t/e, numerator (without the delay)."""
        return _scale(polymul(self.Vn, self.W), self.K0)

    @property
    def ol_den(self) -> np.ndarray:
        return polymul(self.Vd, self.Pq)

    @property
    def cl_den(self) -> np.ndarray:
        """Closed-loop denominator (valid without pure delay)."""
        return _add(self.ol_den, self.ol_num)


def _mdof_polys(p: SystemParameters) -> tuple[np.ndarray, np.ndarray]:
    """N(s) and s⁴-term numerator for an MDOF specimen, from characteristic polynomials.

    (Ms²+Cs+K)⁻¹ = [I 0](sI − As)⁻¹[0; M⁻¹]; with c = [1ᵀM, 0], b = [0; 1]:
    1ᵀM(Ms²+Cs+K)⁻¹M1 = c·adj(sI − As)·b / det(sI − As), and
    c·adj(sI − As)·b = det(sI − As + b·c) − det(sI − As).
    """
    n = p.n_dof
    Minv = np.linalg.inv(p.Ms)
    As = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ p.Ks, -Minv @ p.Cs]])
    one = np.ones(n)
    c = np.concatenate([one @ p.Ms, np.zeros(n)])
    b = np.concatenate([np.zeros(n), one])
    N = np.poly(As)[::-1]  # lowest first, monic in s^(2n)
    # c·b = 0, so the s^(2n-1) term vanishes: drop its round-off
    G = (np.poly(As - np.outer(b, c))[::-1] - N)[: 2 * n - 1]
    return N[None, :], G[None, :]


def loop_polynomials(p: SystemParameters | dict) -> LoopPolynomials:
    """Build the loop polynomials for one parameter set or a batch.

    Parameters
    ----------
    p : SystemParameters or dict
        One set, or a dict of arrays (P,) keyed by the fields of
        :class:`~stsi_physics.parameters.SystemParameters` (``Mt Ct A Ka Cl Td`` at least, the
        others default), the forward gain ``K0`` (or ``valve_gain CF Gp Kv``) and, for an SDOF
        specimen, ``Mst Kst Cst`` (SDOF or bare only).
    """
    if isinstance(p, SystemParameters):
        q = parameters.batch([p])
        if p.n_dof > 1:
            N, G = _mdof_polys(p)
            base = _p(p.Kt, p.Ct, p.Mt + p.added_mass + float(p.Ms.sum()))
            return loop_polynomials_from(q, N, _add(polymul(base, N), -_shift(G, 4)))
        if p.n_dof == 1:
            q.update(Mst=p.Ms[0, 0], Kst=p.Ks[0, 0], Cst=p.Cs[0, 0])
        p = q
    q = {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in p.items()}
    z = np.zeros_like(q["Mt"])
    Mt = q["Mt"] + q.get("added_mass", z)
    Kt, Ct = q.get("Kt", z), q["Ct"]
    if "Mst" in q:
        Mst, Kst, Cst = q["Mst"], q["Kst"], q["Cst"]
        N = _p(Kst, Cst, Mst)
        D = _add(polymul(_p(Kst + Kt, Cst + Ct, Mt), N), -polymul(_p(Kst, Cst), _p(Kst, Cst)))
    else:
        N = _p(np.ones_like(Mt))
        D = _p(Kt, Ct, Mt)
    return loop_polynomials_from(q, N, D)


def loop_polynomials_from(q: dict, N: np.ndarray, D: np.ndarray) -> LoopPolynomials:
    """The loop polynomials for given specimen polynomials N and dynamic-stiffness numerator
    D (Z = D/N), with the actuator, foundation and valve from the parameter dict ``q``."""
    g = lambda k, d=0.0: np.atleast_1d(np.asarray(q.get(k, d), dtype=float))  # noqa: E731
    A, Ka, Cl = g("A"), g("Ka"), g("Cl")
    act = _p(Cl, Ka)  # Ka·s + Cl
    Mf = g("Mf")
    if np.any(Mf > 0):
        if not np.all(Mf > 0):
            raise ModelError("a batch must have a foundation mass in every set or in none")
        Zf = _p(g("Kf"), g("Cf"), Mf)
        W = _scale(polymul(N, Zf), A)
        Pq = _add(_scale(_shift(_add(polymul(N, Zf), D)), A**2), polymul(polymul(act, D), Zf))
    else:
        W = _scale(N, A)
        Pq = _add(_scale(_shift(N), A**2), polymul(act, D))
    Vn, Vd = mechanics.valve_polynomials(g("Td"), g("valve_fn"), g("valve_zeta", 0.7))
    if "K0" in q:
        K0 = g("K0")
    else:
        K0 = g("valve_gain") * g("CF") * g("Gp") * g("Kv")
    return LoopPolynomials(N=N, D=D, W=W, Pq=Pq, Vn=Vn, Vd=Vd, K0=K0, delay=g("delay"))


# ---------------------------------------------------------------- frequency responses


def _closed_loop_from_polys(lp: LoopPolynomials, f_hz: np.ndarray) -> dict[str, np.ndarray]:
    f_hz = np.asarray(f_hz, dtype=float)
    n = max(lp.ol_den.shape[1], lp.ol_num.shape[1], lp.D.shape[1], lp.N.shape[1])
    S = _powers(f_hz, n)
    num = _evaluate(lp.ol_num, S)
    den = _evaluate(lp.ol_den, S)
    if np.any(lp.delay > 0):
        num = num * np.exp(-2j * np.pi * lp.delay[:, None] * f_hz[None, :])
    H = num / (den + num)
    return {"H": H, "S": S, "num": num, "den": den}


#: sets per chunk of :func:`frf_batch`: the loop polynomials of one chunk stay small
#: against the output
_BATCH_CHUNK = 1 << 16
_BATCH_OUTPUTS = ("table_displacement", "table_acceleration")


def _batch_size(params: dict) -> int:
    sizes = {np.size(v) for v in params.values()} - {1}
    if len(sizes) > 1:
        raise ModelError(f"parameter arrays of different lengths {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def _batch_slice(params: dict, sl: slice) -> dict:
    return {k: (v[sl] if np.size(v) > 1 else v) for k, v in params.items()}


def _fill(params: dict, f_hz: np.ndarray, output: str, out: np.ndarray) -> None:
    """The closed loop of the sets ``params`` written into ``out`` (P, F) by the kernel."""
    # numba costs 0.3 s to import: loaded by the batch only, not by every model user
    from stsi_hil import _model_kernel

    lp = loop_polynomials(params)
    num, den = lp.ol_num, lp.ol_den
    delay = np.broadcast_to(lp.delay, (out.shape[0],)).astype(float)
    _model_kernel.closed_loop(
        np.ascontiguousarray(np.broadcast_to(num, (out.shape[0], num.shape[1]))),
        np.ascontiguousarray(np.broadcast_to(den, (out.shape[0], den.shape[1]))),
        np.ascontiguousarray(delay),
        2 * np.pi * f_hz,
        output == "table_acceleration",
        out,
    )


def frf_batch(params: dict, f_hz, output: str = "table_displacement") -> np.ndarray:
    """Closed-loop FRF for many parameter sets at once (the fast path, continuous loop).

    One compiled pass over sets and lines (:mod:`stsi_hil._model_kernel`: real Horner
    recurrences in ω², the delay as one rotation), chunk by chunk over the sets: the only
    large allocation is the result. For more sets than fit in memory use
    :func:`frf_batch_chunks`.

    Parameters
    ----------
    params : dict of array_like
        Parameter arrays of shape (P,) (or scalars shared by all sets) in SI; see
        :func:`loop_polynomials`.
    f_hz : array_like
        Frequencies (Hz), shape (F,).
    output : str
        ``table_displacement`` or ``table_acceleration``.

    Returns
    -------
    numpy.ndarray
        Complex array (P, F).
    """
    if output not in _BATCH_OUTPUTS:
        raise ModelError(
            f"frf_batch gives table_displacement or table_acceleration, not {output!r}"
        )
    f = np.ascontiguousarray(np.asarray(f_hz, dtype=float).ravel())
    n = _batch_size(params)
    out = np.empty((n, f.size), dtype=complex)
    for i in range(0, n, _BATCH_CHUNK):
        sl = slice(i, min(i + _BATCH_CHUNK, n))
        _fill(_batch_slice(params, sl), f, output, out[sl])
    return out


def frf_batch_chunks(
    params: dict,
    f_hz,
    output: str = "table_displacement",
    *,
    max_bytes: int = 64 << 20,
):
    """:func:`frf_batch` streamed: yields ``(start, H)`` chunk by chunk within a fixed
    memory budget, whatever the number of sets.

    ``H`` (complex, (m, F)) holds sets ``start … start + m − 1``. It is a view of one buffer
    of about ``max_bytes`` that the next chunk overwrites: reduce it or copy it before
    asking for the next.

    Examples
    --------
    >>> peaks = np.empty(n_sets)                                    # doctest: +SKIP
    >>> for i, H in frf_batch_chunks(params, f):                    # doctest: +SKIP
    ...     peaks[i : i + len(H)] = np.abs(H).max(axis=1)
    """
    if output not in _BATCH_OUTPUTS:
        raise ModelError(
            f"frf_batch gives table_displacement or table_acceleration, not {output!r}"
        )
    f = np.ascontiguousarray(np.asarray(f_hz, dtype=float).ravel())
    n = _batch_size(params)
    m = max(1, min(n, int(max_bytes) // (16 * max(f.size, 1))))
    buf = np.empty((m, f.size), dtype=complex)
    for i in range(0, n, m):
        k = min(m, n - i)
        _fill(_batch_slice(params, slice(i, i + k)), f, output, buf[:k])
        yield i, buf[:k]


def dynamic_stiffness(p: SystemParameters, f_hz) -> np.ndarray:
    """Z(jω) = F/x_t (N/m) the actuator sees: table, payload and specimen."""
    lp = loop_polynomials(p)
    S = _powers(f_hz, max(lp.D.shape[1], lp.N.shape[1]))
    return (_evaluate(lp.D, S) / _evaluate(lp.N, S))[0]


def g_st(p: SystemParameters, f_hz) -> np.ndarray:
    """Eq. 3.8: table displacement per actuator force, x_t/F (m/N)."""
    return 1.0 / dynamic_stiffness(p, f_hz)


def g_at(p: SystemParameters, f_hz) -> np.ndarray:
    """Eq. 3.11 (derived): table velocity per valve flow, with the natural velocity feedback.

    ``s·x_t/Q = s·Ga·Gst / (1 + Ga·Gst·A·s)`` with Ga = A/(Ka·s + Cl); (m/s)/(m³/s).
    Rigid ground under the actuator.
    """
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    Ga = p.A / (p.Ka * s + p.Cl)
    Gst = g_st(p, f_hz)
    return s * Ga * Gst / (1 + Ga * Gst * p.A * s)


def g_oil(p: SystemParameters, f_hz) -> np.ndarray:
    """Open loop (valve closed): table displacement per external force on the table (m/N).

    ``(Ka·s + Cl) / ((Ka·s + Cl)·Z + A²·s)``; for the bare table this is the thesis'
    G_oil of Ch. 4 (whose first printed form drops the Cl·Mt·s term its second form keeps).
    """
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    Z = dynamic_stiffness(p, f_hz)
    return (p.Ka * s + p.Cl) / ((p.Ka * s + p.Cl) * Z + p.A**2 * s)


def open_loop_frf(p: SystemParameters, f_hz) -> np.ndarray:
    """Loop transfer L(jω) = x_t/e, continuous model, delay included."""
    r = _closed_loop_from_polys(loop_polynomials(p), f_hz)
    return (r["num"] / r["den"])[0]


def frf(
    p: SystemParameters,
    f_hz,
    output: str = "table_displacement",
    *,
    method: str | None = None,
) -> FRF:
    """Closed-loop frequency response from reference displacement to ``output``.

    Parameters
    ----------
    p : SystemParameters
    f_hz : array_like
        Frequencies (Hz).
    output : str
        A key of :data:`stsi_hil.frf.OUTPUTS`. ``spool`` is the fraction of full opening
        per metre (it needs the table's ``[limits] rated_flow``).
    method : {"poly", "zoh", "ss"}, optional
        Construction. ``poly`` (default for a continuous loop): the closed-form
        polynomials. ``zoh`` (default when ``p.loop_rate > 0``, the digital controller):
        :func:`plant_matrices` sampled with the zero-order hold and the computation delay
        (any part of a period) by the matrix exponential. ``ss``: the same loop built and
        evaluated by python-control — the independent second construction (slow to import).

    Returns
    -------
    FRF
    """
    if output not in OUTPUTS:
        raise ModelError(f"unknown output {output!r} (choose from {', '.join(OUTPUTS)})")
    f_hz = np.asarray(f_hz, dtype=float)
    if method is None:
        method = "zoh" if p.loop_rate > 0 else "poly"
    if method == "ss":
        return FRF(f_hz, _close_loop(p, _control_plant(p, f_hz), output), output, estimator="model")
    if method == "zoh":
        if p.loop_rate <= 0:
            raise ModelError("method 'zoh' is the digital loop: it needs loop_rate > 0")
        return FRF(f_hz, _close_loop(p, _sampled_plant(p, f_hz), output), output, estimator="model")
    if method != "poly":
        raise ModelError(f"unknown method {method!r} (poly, zoh or ss)")
    if p.loop_rate > 0:
        raise ModelError("the digital loop (loop_rate > 0) is built by method='zoh' or 'ss'")
    lp = loop_polynomials(p)
    r = _closed_loop_from_polys(lp, f_hz)
    H = r["H"][0]
    s = 2j * np.pi * f_hz
    if output == "table_displacement":
        out = H
    elif output == "table_acceleration":
        out = s**2 * H
    elif output == "valve_command":
        out = p.CF * p.Gp * (1 - H)
    elif output == "spool":
        S = r["S"]
        gv = (_evaluate(lp.Vn, S) / _evaluate(lp.Vd, S))[0] * np.exp(-s * p.delay)
        # valve_gain·gv·v is the opening in Kv's unit; Kv/rated_flow makes it the fraction
        out = p.valve_gain * gv * p.CF * p.Gp * (1 - H) * (p.Kv / p.rated_flow)
    elif output == "load_pressure":
        out = dynamic_stiffness(p, f_hz) * H / p.A
    else:  # specimen_relative (top DOF)
        if p.n_dof == 0:
            raise ModelError("specimen_relative needs a flexible specimen (sdof or mdof)")
        out = _specimen_relative(p, s) * H
    return FRF(f_hz, out, output, estimator="model")


def _specimen_relative(p: SystemParameters, s: np.ndarray) -> np.ndarray:
    """u_top/x_t = −[(Ms²+Cs+K)⁻¹ M 1]_top · s², all lines in one batched solve."""
    n = p.n_dof
    s3 = s[:, None, None]
    rhs = np.broadcast_to((p.Ms @ np.ones(n))[:, None], (s.size, n, 1))
    u = np.linalg.solve(p.Ms * s3**2 + p.Cs * s3 + p.Ks, rhs)[:, -1, 0]
    return -u * s**2


# ---------------------------------------------------------------- state-space construction

#: rows of :func:`plant_matrices`' output matrix (and of :func:`state_space`' outputs)
PLANT_OUTPUTS = ("x_t", "a_t", "u_top", "P_L", "x_v")
_OUT_INDEX = {
    "table_displacement": 0,
    "table_acceleration": 1,
    "specimen_relative": 2,
    "load_pressure": 3,
    "spool": 4,
}


def plant_matrices(p: SystemParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open-loop plant ẋ = A·x + B·v, y = C·x from controller output v (V), numpy only.

    States: mechanical displacements and velocities, actuator force F = A·P_L, valve
    opening (and its rate for the second-order valve), diagonally scaled (balanced) so the
    oil-column row (~1e9 against the mechanical rows) keeps its digits. Outputs
    (:data:`PLANT_OUTPUTS`, in order): table displacement, table acceleration, specimen top
    relative displacement (0 if none), load pressure, valve opening x_v (in the unit Kv is
    given per: the flow is Kv·x_v).

    Returns
    -------
    A : (n, n), B : (n,), C : (5, n)
        Continuous plant; pure delay is not included.
    """
    mech = mechanics.mechanical_matrices(p)
    nm = mech.M.shape[0]
    Minv = np.linalg.inv(mech.M)
    Av, Bv = mechanics.valve_state_space(p.Td, p.valve_fn, p.valve_zeta)
    nv = Av.shape[0]
    nx = 2 * nm + 1 + nv
    iF = 2 * nm
    iv = iF + 1
    Amat = np.zeros((nx, nx))
    Bmat = np.zeros(nx)
    Amat[:nm, nm : 2 * nm] = np.eye(nm)
    Amat[nm : 2 * nm, :nm] = -Minv @ mech.K
    Amat[nm : 2 * nm, nm : 2 * nm] = -Minv @ mech.C
    Amat[nm : 2 * nm, iF] = Minv @ mech.b
    # the oil column in the force state F = A·P_L: dF/dt = A·dP_L/dt, linear in the flow
    # Q = Kv·x_v, the piston velocity b·q̇ and the pressure F/A
    rate = lambda Q, v, P: p.A * mechanics.oil_column_rate(Q, v, P, p.A, p.Ka, p.Cl)  # noqa: E731
    Amat[iF, iF] = rate(0.0, 0.0, 1.0 / p.A)
    Amat[iF, iv] = rate(p.Kv, 0.0, 0.0)
    Amat[iF, nm : 2 * nm] = rate(0.0, 1.0, 0.0) * mech.b
    # the valve opening x_v = valve_gain·spool(v)
    Amat[iv : iv + nv, iv : iv + nv] = Av
    Bmat[iv : iv + nv] = Bv * p.valve_gain
    Cmat = np.zeros((len(PLANT_OUTPUTS), nx))
    Cmat[0, 0] = 1.0
    Cmat[1, :] = Amat[nm, :]  # table acceleration = d(v_t)/dt
    if p.n_dof:
        Cmat[2, p.n_dof] = 1.0  # top specimen DOF (absolute) minus table
        Cmat[2, 0] = -1.0
    Cmat[3, iF] = 1.0 / p.A
    Cmat[4, iv] = 1.0
    # balance by a diagonal similarity so frequency responses keep their digits
    T = _balancing_scales(Amat)
    return Amat * (1.0 / T)[:, None] * T[None, :], Bmat / T, Cmat * T[None, :]


def _balancing_scales(A: np.ndarray) -> np.ndarray:
    """Scales d (powers of 2) with D⁻¹·A·D, D = diag(d), of about equal row and column norms.

    The Parlett–Reinsch iteration (LAPACK's gebal without permutations) in numpy: the
    small command-line uses of the model then need no scipy.linalg (0.2 s to import).
    """
    A = np.array(A, dtype=float)
    n = A.shape[0]
    d = np.ones(n)
    off = ~np.eye(n, dtype=bool)
    for _ in range(100):
        done = True
        for i in range(n):
            c = float(np.abs(A[:, i][off[:, i]]).sum())
            r = float(np.abs(A[i, :][off[i, :]]).sum())
            if c == 0.0 or r == 0.0:
                continue
            s, f = c + r, 1.0
            while c < r / 2.0:
                f, c, r = f * 2.0, c * 2.0, r / 2.0
            while c >= r * 2.0:
                f, c, r = f / 2.0, c / 2.0, r * 2.0
            if (c + r) < 0.95 * s:
                done = False
                d[i] *= f
                A[i, :] /= f
                A[:, i] *= f
        if done:
            break
    return d


def _control():
    """python-control, imported on first use: it costs about 1.2 s to import (it loads
    scipy.signal and matplotlib) and only the independent construction (``method="ss"``,
    :func:`state_space`) uses it."""
    import control

    return control


def state_space(p: SystemParameters):
    """:func:`plant_matrices` as a python-control system (input ``v``, outputs
    :data:`PLANT_OUTPUTS`).

    Returns
    -------
    control.StateSpace
        Continuous plant (input v). Pure delay is not included (see :func:`frf`).
    """
    A, B, C = plant_matrices(p)
    return _control().ss(
        A,
        B[:, None],
        C,
        np.zeros((C.shape[0], 1)),
        inputs=["v"],
        outputs=list(PLANT_OUTPUTS),
        name=f"{p.table_name or 'table'}+{p.specimen_name or 'bare'}",
    )


def _split_delay(delay: float, T: float) -> tuple[int, float]:
    """delay = (m + α)·T with m whole and 0 ≤ α < 1 (α snapped to 0 within 1e-9)."""
    x = delay / T
    m = math.floor(x + 1e-9)
    alpha = x - m
    return m, (0.0 if abs(alpha) < 1e-9 else alpha)


def _zoh(A: np.ndarray, B: np.ndarray, T: float, alpha: float):
    """The plant sampled at T with its held input arriving α·T after each sample.

    Over one period the input is v_{k−1} for α·T, then v_k, so
    x_{k+1} = Φ·x_k + Γ0·v_k + Γ1·v_{k−1} with Φ = e^{AT}, Γ0 = ∫₀^{(1−α)T} e^{Aη}dη·B,
    Γ1 = e^{A(1−α)T}·∫₀^{αT} e^{Aη}dη·B — each block from one exponential of the augmented
    matrix [[A, B], [0, 0]] (Van Loan).
    """
    # scipy.linalg costs 0.2 s to import; only the digital loop needs it
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    late = expm(M * ((1.0 - alpha) * T))
    Phi, G0 = late[:n, :n], late[:n, n]
    G1 = np.zeros(n)
    if alpha > 0:
        early = expm(M * (alpha * T))
        G1 = Phi @ early[:n, n]
        Phi = Phi @ early[:n, :n]
    return Phi, G0, G1


def _sampled_plant(p: SystemParameters, f_hz: np.ndarray) -> np.ndarray:
    """Outputs per controller output v_k of the sampled plant, delay included: (5, F).

    The held v_k reaches the valve δ = computation delay + transport delay = (m + α)·T after
    sample k (the modified z-transform of the zero-order hold); the outputs are read at the
    sample instants. All lines in one batched solve of (z·I − Φ)·X = [Γ0, Γ1].
    """
    A, B, C = plant_matrices(p)
    T = 1.0 / p.loop_rate
    m, alpha = _split_delay(p.effective_computation_delay + p.delay, T)
    Phi, G0, G1 = _zoh(A, B, T, alpha)
    z = np.exp(2j * np.pi * f_hz * T)
    n = A.shape[0]
    Mz = z[:, None, None] * np.eye(n) - Phi  # (F, n, n)
    X = np.linalg.solve(Mz, np.broadcast_to(np.stack([G0, G1], axis=1), (z.size, n, 2)))
    Xz = X[..., 0] + X[..., 1] / z[:, None]  # (F, n)
    return (C @ Xz.T) * z ** (-m)


def _control_plant(p: SystemParameters, f_hz: np.ndarray) -> np.ndarray:
    """Like :func:`_sampled_plant` (or the continuous plant with its delay), built and
    evaluated by python-control: the independent construction of ``method="ss"``."""
    ctl = _control()
    plant = state_space(p)
    w = 2 * np.pi * f_hz
    if p.loop_rate <= 0:
        return plant(1j * w)[:, 0, :] * np.exp(-1j * w * p.delay)
    T = 1.0 / p.loop_rate
    m, alpha = _split_delay(p.effective_computation_delay + p.delay, T)
    late = ctl.c2d(plant, (1.0 - alpha) * T, method="zoh")
    n = late.nstates
    Phi, G0, G1 = np.asarray(late.A), np.asarray(late.B), np.zeros((n, 1))
    if alpha > 0:
        early = ctl.c2d(plant, alpha * T, method="zoh")
        G1 = Phi @ np.asarray(early.B)
        Phi = Phi @ np.asarray(early.A)
    # the input of the period before as a state: [x; v_{k-1}]
    sysd = ctl.ss(
        np.block([[Phi, G1], [np.zeros((1, n)), np.zeros((1, 1))]]),
        np.vstack([G0, [[1.0]]]),
        np.hstack([np.asarray(late.C), np.zeros((late.noutputs, 1))]),
        np.zeros((late.noutputs, 1)),
        dt=T,
    )
    z = np.exp(1j * w * T)
    return sysd(z)[:, 0, :] * z ** (-m)


def _close_loop(p: SystemParameters, G: np.ndarray, output: str) -> np.ndarray:
    """Closed loop v = CF·Gp·(r − x_t) around the plant outputs G per v (delay included)."""
    if output == "specimen_relative" and p.n_dof == 0:
        raise ModelError("specimen_relative needs a flexible specimen (sdof or mdof)")
    kc = p.CF * p.Gp
    e_over_r = 1.0 / (1.0 + kc * G[0])
    if output == "valve_command":
        return kc * e_over_r
    out = G[_OUT_INDEX[output]] * kc * e_over_r
    if output == "spool":  # opening in Kv's unit -> fraction of full opening
        out = out * (p.Kv / p.rated_flow)
    return out


# ---------------------------------------------------------------- poles and closed forms


def oil_column_formula_hz(p: SystemParameters) -> float:
    """Closed-form oil-column frequency (1/2π)·√(A²/(Ka·M)) (Hz), M = everything on the table.

    Equivalent to the thesis' f = (A/π)·√(β/(V·m_t)) with Ka = V/(4β).
    """
    return mechanics.oil_column_hz(p.A, p.Ka, p.Mt + p.specimen_mass)


def oil_column_poles_hz(p: SystemParameters) -> float | None:
    """Oil-column frequency from the open-loop poles (valve closed), or None if overdamped.

    The valve-closed poles are the eigenvalues of the plant without its valve states; the
    oil-column pair is the complex pair whose natural frequency is nearest the closed-form
    value :func:`oil_column_formula_hz`.
    """
    A, _, _ = plant_matrices(p)
    nv = 2 if p.valve_fn > 0 else 1
    ev = np.linalg.eigvals(A[:-nv, :-nv])
    pairs = ev[ev.imag > 1e-9 * np.abs(ev).max()]
    if pairs.size == 0:
        return None
    wn = np.abs(pairs) / (2 * np.pi)
    target = oil_column_formula_hz(p)
    return float(wn[np.argmin(np.abs(np.log(wn / target)))])


def closed_loop_poles(p: SystemParameters) -> np.ndarray:
    """Closed-loop poles (rad/s) of the continuous loop without pure delay.

    Eigenvalues of A − B·CF·Gp·C_x (unity displacement feedback around the plant).
    """
    A, B, C = plant_matrices(p)
    return np.linalg.eigvals(A - p.CF * p.Gp * np.outer(B, C[0]))


def specimen_frequencies_hz(p: SystemParameters) -> np.ndarray:
    """Fixed-base natural frequencies of the specimen (Hz), undamped."""
    if p.n_dof == 0:
        return np.array([])
    ev = np.linalg.eigvals(np.linalg.solve(p.Ms, p.Ks))
    return np.sort(np.sqrt(ev.real)) / (2 * np.pi)
