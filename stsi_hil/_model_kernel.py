"""The compiled kernel of :func:`stsi_hil.model.frf_batch`: the closed loop of many
parameter sets on many lines in one pass.

For s = jω a real polynomial splits into its even and odd coefficients,
p(jω) = E(−ω²) + jω·O(−ω²), so the loop's numerator and denominator are two short
Horner recurrences each in y = −ω², real arithmetic only; the transport delay is one
rotation, the closed loop one complex division, and each value is written once into the
output. Nothing of the size of the output is allocated besides the output itself.

Compiled with ``cache=True``: the compile (about a second) is paid once per machine.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["closed_loop"]


@njit(cache=True, inline="always")
def _even_odd(c, p, y):
    """(E, O) of the polynomial c[p, :] (lowest power first): c(jω) = E + jω·O, y = −ω²."""
    n = c.shape[1]
    e = 0.0
    o = 0.0
    top_even = n - 1 if (n - 1) % 2 == 0 else n - 2
    for i in range(top_even, -1, -2):
        e = e * y + c[p, i]
    top_odd = n - 1 if (n - 1) % 2 == 1 else n - 2
    for i in range(top_odd, 0, -2):
        o = o * y + c[p, i]
    return e, o


@njit(cache=True)
def closed_loop(num, den, delay, w, acceleration, out):
    """out[p, k] = L/(1 + L) at s = j·w[k], L = num/den·e^{−s·delay} of set p.

    Parameters
    ----------
    num, den : (P, n) float arrays
        Open-loop numerator and denominator, lowest power first.
    delay : (P,) float array
        Pure forward delay (s).
    w : (F,) float array
        Angular frequencies (rad/s).
    acceleration : bool
        Multiply by s² = −ω² (table acceleration instead of displacement).
    out : (P, F) complex array
        Written in place.
    """
    P = num.shape[0]
    F = w.size
    for p in range(P):
        tau = delay[p]
        for k in range(F):
            wk = w[k]
            y = -wk * wk
            ne, no = _even_odd(num, p, y)
            de, do = _even_odd(den, p, y)
            nr = ne
            ni = wk * no
            if tau != 0.0:
                c = math.cos(wk * tau)
                s = math.sin(wk * tau)
                nr, ni = nr * c + ni * s, ni * c - nr * s
            tr = de + nr
            ti = wk * do + ni
            g = 1.0 / (tr * tr + ti * ti)
            if acceleration:
                g *= y
            out[p, k] = complex((nr * tr + ni * ti) * g, (ni * tr - nr * ti) * g)
