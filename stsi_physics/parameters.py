"""Table + specimen + controller parameters in SI, and the one parameter layout.

:class:`SystemParameters` is what every model of the table is built from: the
frequency-domain model (:mod:`stsi_hil.model`), the time-domain plant
(:mod:`sim_backend.plant`) and the calibration. Its scalar fields, in declaration order, are
the one **parameter layout** (:data:`SCALARS`): batches of parameter sets as arrays per
field (:func:`batch`), comparisons of two configurations (:func:`same_configuration`) and
the plant kernels' parameter array are all generated from it, so a field added here reaches
every one of them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np

from stsi_physics.errors import ProfileError

__all__ = [
    "SystemParameters",
    "SCALARS",
    "MATRICES",
    "INDEX",
    "vector",
    "batch",
    "same_configuration",
]


@dataclass(frozen=True)
class SystemParameters:
    """Table + specimen + controller, everything in SI.

    Attributes
    ----------
    Mt, Ct : float
        Table mass (kg), damping (N·s/m).
    A : float
        Piston area (m²).
    Ka : float
        Oil compressibility coefficient V/(4β) (m³/Pa).
    Cl : float
        Leakage coefficient (m³/(s·Pa)).
    Kv : float
        Valve flow gain (m³/s per unit opening).
    Td : float
        Servovalve time constant (s).
    valve_gain : float
        Valve opening per volt (1/V).
    CF, Gp : float
        Conversion factor (V/m) and proportional gain.
    Ms, Cs, Ks : numpy.ndarray
        Specimen fixed-base matrices (n x n, n = 0 for none), relative coordinates.
    added_mass : float
        Rigid mass on the table (kg): a rigid payload plus any specimen base mass.
    Kt : float
        Table-to-ground stiffness (N/m).
    delay, loop_rate : float
        Pure forward delay (s), controller rate (Hz, 0 = continuous).
    computation_delay : float
        Digital loop: time from taking a sample to applying the command computed from it
        (s). Any value in [0, 1/loop_rate] means itself (0 = at the sample instant); NaN,
        the default, means "not declared" and is read as one loop period
        (:attr:`effective_computation_delay`).
    valve_fn, valve_zeta : float
        Second-order valve natural frequency (Hz, 0 = first-order lag) and damping.
    Mf, Kf, Cf : float
        Reaction mass under the actuator (kg, 0 = rigid ground), its stiffness and damping.
    limits : dict
        SI limits (stroke m, rated_flow m³/s, ...), absent ones missing.
    """

    Mt: float
    Ct: float
    A: float
    Ka: float
    Cl: float
    Kv: float
    Td: float
    valve_gain: float
    CF: float
    Gp: float
    Ms: np.ndarray
    Cs: np.ndarray
    Ks: np.ndarray
    added_mass: float = 0.0
    Kt: float = 0.0
    delay: float = 0.0
    loop_rate: float = 0.0
    computation_delay: float = math.nan  # NaN: not declared, one loop period
    valve_fn: float = 0.0
    valve_zeta: float = 0.7
    Mf: float = 0.0
    Kf: float = 0.0
    Cf: float = 0.0
    limits: dict = field(default_factory=dict)
    table_name: str = ""
    specimen_name: str = ""

    @property
    def K0(self) -> float:
        """Forward flow gain per metre of error, 0.1·CF·Gp·Kv in SI (m²/s)."""
        return self.valve_gain * self.CF * self.Gp * self.Kv

    @property
    def effective_computation_delay(self) -> float:
        """Computation delay in effect (s): the declared ``computation_delay`` (0 means 0),
        one loop period when none is declared, 0 for a continuous loop."""
        if self.loop_rate <= 0:
            return 0.0
        if math.isnan(self.computation_delay):
            return 1.0 / self.loop_rate
        return float(self.computation_delay)

    @property
    def n_dof(self) -> int:
        """Number of specimen degrees of freedom."""
        return int(self.Ms.shape[0])

    @property
    def specimen_mass(self) -> float:
        """Total specimen mass moving with the table at low frequency (kg)."""
        return float(self.added_mass + self.Ms.sum())

    @property
    def max_opening(self) -> float:
        """Spool saturation, fraction of full opening (``[limits] max_opening``, default 1)."""
        return float(self.limits.get("max_opening", 1.0))

    @property
    def rated_flow(self) -> float:
        """No-load flow at full valve opening (m³/s): the profile's ``[limits] rated_flow``.

        Raises
        ------
        ProfileError
            If the table profile declares no rated flow.
        """
        q = self.limits.get("rated_flow")
        if not q:
            raise ProfileError(f"table {self.table_name!r}: [limits] rated_flow is needed here")
        return float(q)

    @property
    def volts_per_full_opening(self) -> float:
        """Controller output (V) that opens the valve fully: rated_flow/(valve_gain·Kv).

        The wire protocol and the plant take the valve command as a fraction u of full
        opening (±1); u = v / volts_per_full_opening keeps Q = Kv·valve_gain·v = rated_flow·u.
        """
        return self.rated_flow / (self.valve_gain * self.Kv)

    def with_(self, **changes) -> SystemParameters:
        """A copy with some fields changed (SI)."""
        return replace(self, **changes)


#: The scalar fields of :class:`SystemParameters`, in declaration order: the one layout of
#: every parameter vector and batch.
SCALARS: tuple[str, ...] = tuple(f.name for f in fields(SystemParameters) if f.type == "float")
#: The specimen matrices.
MATRICES: tuple[str, ...] = tuple(
    f.name for f in fields(SystemParameters) if f.type == "np.ndarray"
)
#: Position of each scalar in :func:`vector`.
INDEX: dict[str, int] = {name: i for i, name in enumerate(SCALARS)}


def vector(p: SystemParameters) -> np.ndarray:
    """The scalars of ``p`` as one float array in :data:`SCALARS` order."""
    return np.array([getattr(p, name) for name in SCALARS], dtype=float)


def batch(params: Sequence[SystemParameters]) -> dict[str, np.ndarray]:
    """Parameter sets as arrays per field: every scalar of :data:`SCALARS` as shape (P,),
    and the derived forward gain ``K0``."""
    rows = np.array([vector(p) for p in params], dtype=float).reshape(len(params), len(SCALARS))
    out = {name: rows[:, i] for i, name in enumerate(SCALARS)}
    out["K0"] = out["valve_gain"] * out["CF"] * out["Gp"] * out["Kv"]
    return out


def same_configuration(a: SystemParameters, b: SystemParameters) -> bool:
    """True when every scalar of the layout and every specimen matrix are equal."""
    if not np.array_equal(vector(a), vector(b), equal_nan=True):
        return False
    return all(
        getattr(a, m).shape == getattr(b, m).shape and np.array_equal(getattr(a, m), getattr(b, m))
        for m in MATRICES
    )
