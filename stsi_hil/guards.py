"""Physics guards: what a run asks of the hydraulics against what the table has.

Three limits of a table profile's ``[limits]``, checked on a run's time histories
(:func:`check_run`, what ``stsi simulate`` reports and turns into its exit status) and,
before a run, on the linear model's prediction of a reference (:func:`preflight`, for the
run engine of ``stsi run``):

* **load pressure beyond supply**: |P_L| > P_s. The supply is the profile's
  ``supply_pressure``; a profile without one gets
  :data:`sim_backend.plant.DEFAULT_SUPPLY_PRESSURE` (21 MPa) and every summary says so
  (:func:`supply_pressure`);
* **flow beyond rated**: the valve flow |Q| > ``rated_flow`` · ``max_opening``; on a run
  Q is the valve's (rated_flow · spool, through the orifice law when it is on), in a
  prediction the oil column's continuity Q = A·ẋ_t + Cl·P_L + Ka·Ṗ_L;
* **stroke beyond limit**: |x_t| > ``stroke`` (the half stroke).

The linear model (the thesis') knows none of these limits, so a run it predicts can be
impossible on the real table: a flag says which limit, by how much and when.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sim_backend.plant import DEFAULT_SUPPLY_PRESSURE
from stsi_hil import model
from stsi_hil.safety import PreflightError
from stsi_physics.mechanics import orifice_flow

__all__ = [
    "LimitFlag",
    "supply_pressure",
    "check_run",
    "valve_flow",
    "predict",
    "preflight",
    "refuse_if_flagged",
    "EXIT_LIMITS",
]

#: Exit status of ``stsi simulate`` when a run exceeded a table limit (0 within them,
#: 2 bad input).
EXIT_LIMITS = 1


@dataclass(frozen=True)
class LimitFlag:
    """One limit a run exceeds.

    Attributes
    ----------
    limit : str
        ``load_pressure``, ``flow`` or ``stroke``.
    peak, bound : float
        The peak |value| and the limit (SI: Pa, m³/s, m).
    time_s : float
        When the peak is reached.
    message : str
        One line for a person, in the units a test engineer reads (MPa, L/min, mm).
    """

    limit: str
    peak: float
    bound: float
    time_s: float
    message: str

    def as_dict(self) -> dict:
        return asdict(self)


def supply_pressure(p, effects=None) -> tuple[float, str]:
    """The supply pressure a run uses (Pa) and where it comes from, as a phrase.

    ``effects.supply_pressure`` (``--set supply_pressure=…``) wins over the profile's
    ``[limits] supply_pressure``; without either it is the plant's default, which the
    phrase says.
    """
    if effects is not None and getattr(effects, "supply_pressure", None) is not None:
        return float(effects.supply_pressure), "--set supply_pressure"
    if p.limits.get("supply_pressure"):
        return float(p.limits["supply_pressure"]), "the table profile's [limits]"
    return (
        DEFAULT_SUPPLY_PRESSURE,
        f"default {DEFAULT_SUPPLY_PRESSURE / 1e6:g} MPa: the {p.table_name} profile declares "
        "no [limits] supply_pressure",
    )


def _flags(p, t, x, pressure, flow, ps: float, how: str) -> list[LimitFlag]:
    out = []
    checks = [("load_pressure", pressure, ps, 1e-6, "MPa", "supply pressure")]
    qmax = p.limits.get("rated_flow")
    if qmax:
        checks.append(("flow", flow, float(qmax) * p.max_opening, 60e3, "L/min", "rated flow"))
    stroke = p.limits.get("stroke")
    if stroke:
        checks.append(("stroke", x, float(stroke), 1e3, "mm", "stroke ±"))
    for name, sig, bound, scale, unit, what in checks:
        sig = np.abs(np.asarray(sig, dtype=float))
        if not sig.size or not math.isfinite(bound) or bound <= 0:
            continue
        i = int(np.argmax(sig))
        if sig[i] > bound:
            word = {
                "load_pressure": "load pressure",
                "flow": "valve flow",
                "stroke": "table displacement",
            }
            out.append(
                LimitFlag(
                    name,
                    float(sig[i]),
                    float(bound),
                    float(t[i]),
                    f"{how}{word[name]} {sig[i] * scale:.4g} {unit} exceeds the {what}"
                    f"{'' if name == 'stroke' else ' '}{bound * scale:.4g} {unit} at "
                    f"t = {t[i]:.3f} s ({100 * (sig[i] / bound - 1):.0f} % over)",
                )
            )
    return out


def valve_flow(p, spool, pressure, effects=None) -> np.ndarray:
    """The valve flow (m³/s) of a run: rated_flow · spool, through the square-root orifice
    law when the run had it on."""
    s = np.asarray(spool, dtype=float)
    if effects is not None and getattr(effects, "flow_law", False):
        ps, _ = supply_pressure(p, effects)
        return orifice_flow(s, np.asarray(pressure, dtype=float), p.rated_flow, ps)
    return p.rated_flow * s


def check_run(p, res: dict, effects=None) -> list[LimitFlag]:
    """The limits a run's time histories exceed (``time``, ``table_displacement``,
    ``load_pressure``, ``spool``: SI, as :func:`sim_backend.plant.simulate_closed_loop`
    returns them)."""
    ps, _ = supply_pressure(p, effects)
    flow = (
        valve_flow(p, res["spool"], res["load_pressure"], effects)
        if p.limits.get("rated_flow")
        else np.zeros(0)
    )
    return _flags(p, res["time"], res["table_displacement"], res["load_pressure"], flow, ps, "")


def predict(p, reference, fs: float) -> dict[str, np.ndarray]:
    """The linear model's table displacement (m), load pressure (Pa) and valve flow
    (m³/s) for a reference (m, at ``fs``).

    The reference is filtered through the closed-loop model's FRFs to table displacement
    and load pressure, zero-padded to twice its length so the response decays inside; the
    flow is the oil column's continuity Q = A·ẋ_t + Cl·P_L + Ka·Ṗ_L (thesis Eq. 3.10).
    """
    r = np.asarray(reference, dtype=float)
    n = r.size
    nfft = 1 << int(math.ceil(math.log2(max(2 * n, 4))))
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    f_eval = f.copy()
    f_eval[0] = f[1] * 1e-3  # the model at (almost) DC
    R = np.fft.rfft(r, nfft)
    x = np.fft.irfft(R * model.frf(p, f_eval).response, nfft)[:n]
    P = np.fft.irfft(R * model.frf(p, f_eval, "load_pressure").response, nfft)[:n]
    flow = p.A * np.gradient(x, 1.0 / fs) + p.Cl * P + p.Ka * np.gradient(P, 1.0 / fs)
    return {"time": np.arange(n) / fs, "table_displacement": x, "load_pressure": P, "flow": flow}


def preflight(p, reference, fs: float, effects=None) -> list[LimitFlag]:
    """The limits a reference would exceed, by the linear model's prediction
    (:func:`predict`). The run engine calls it before arming (:func:`refuse_if_flagged`).

    Returns
    -------
    list of LimitFlag
        Empty when the prediction stays inside every limit.
    """
    if np.asarray(reference).size < 4:
        return []
    pr = predict(p, reference, fs)
    ps, _ = supply_pressure(p, effects)
    return _flags(
        p, pr["time"], pr["table_displacement"], pr["load_pressure"], pr["flow"], ps, "predicted "
    )


def refuse_if_flagged(flags: list[LimitFlag], where: str = "reference") -> None:
    """Raise :class:`~stsi_hil.safety.PreflightError` with the first flag, one line.

    Raises
    ------
    PreflightError
        ``where: predicted load pressure 52.7 MPa exceeds the supply pressure 21 MPa at
        t = 3.120 s (151 % over)`` (and how many other limits are exceeded).
    """
    if flags:
        more = f" (and {len(flags) - 1} more limit{'s' if len(flags) > 2 else ''})"
        raise PreflightError(f"{where}: {flags[0].message}{more if len(flags) > 1 else ''}")
