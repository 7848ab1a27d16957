"""Time-domain servo-hydraulic plant: table, specimen, oil column and servovalve, with the
nonlinear effects the linear model leaves out.

The plant is built from the same :class:`~stsi_physics.parameters.SystemParameters` and the
same equations (:mod:`stsi_physics.mechanics`: mechanical matrices, oil column, servovalve,
flow law) as the frequency-domain model :mod:`stsi_hil.model`, and integrates, at a fixed internal step (≥ 10 kHz by default, RK4)::

    M·q̈ + C·q̇ + K·q = b_F·(A·P_L − F_friction)          mechanical DOFs (absolute)
    Ka·dP_L/dt = Q(spool, P_L) − A·(ẋ_t − ẋ_f) − Cl·P_L    oil column (thesis Eq. 3.10)
    Td·ṡ = u(t − τ) − s            or   s̈ + 2ζω·ṡ + ω²·s = ω²·u(t − τ)   servovalve

DOFs: table, (specimen base, with connection compliance), specimen DOFs, (foundation /
reaction mass, when ``Mf > 0``). ``b_F`` puts the actuator force on the table and its
reaction on the foundation. The spool ``s`` and the command ``u`` are fractions of full
opening (the project's valve convention): the linear flow is ``Q = rated_flow·s``, which is
the model's ``Kv·valve_gain·v`` with ``u = v / volts_per_full_opening``.

With :class:`PlantEffects` all off the plant is the thesis' linear model; the
small-amplitude test checks its FRF against :func:`stsi_hil.model.frf`. Effects that the
parameters already carry (second-order valve ``valve_fn``, transport ``delay``,
table-to-ground ``Kt``, foundation ``Mf/Kf/Cf``, MDOF specimens) are taken from them; the
others are switched on in :class:`PlantEffects`. ``docs/time-domain.md`` documents them.

Example
-------
>>> from stsi_physics.profiles import load_system
>>> plant = Plant(load_system("nbut", "nbut-sdof"))
>>> m = plant.step(0.01)          # 1 % opening for one 1 ms control period
>>> plant.time
0.001
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np

from sim_backend import _kernels as _k
from stsi_physics import parameters
from stsi_physics.constants import STANDARD_GRAVITY
from stsi_physics.errors import ModelError, PhysicsError
from stsi_physics.mechanics import mechanical_matrices, orifice_flow
from stsi_physics.parameters import SystemParameters
from stsi_physics.units import SI_UNITS, split_quantity, to_si

__all__ = [
    "DEFAULT_SUPPLY_PRESSURE",
    "PRESSURE_LIMITED_FRACTION",
    "Measurement",
    "PlantEffects",
    "DiscoverableEffect",
    "DISCOVERABLE",
    "apply_effect",
    "parse_effect",
    "Plant",
    "simulate_closed_loop",
    "fixed_base_response",
]

#: Rows of sensor noise drawn at once for :meth:`Plant.step` (4 channels each)
_NOISE_ROWS = 256
#: Supply pressure used by the flow law when the table profile declares none (Pa). The
#: thesis gives none; 21 MPa (3000 psi) is the common industrial supply of such tables.
DEFAULT_SUPPLY_PRESSURE = 21.0e6
#: With the flow law on, a sample counts as pressure-limited when the load pressure
#: against the flow exceeds this fraction of the supply: the metering edges then pass
#: under √(1/3) = 58 % of the opening's no-load flow, past the valve's maximum-power point
#: (the usual servovalve sizing limit, P_L = 2/3·P_s).
PRESSURE_LIMITED_FRACTION = 2.0 / 3.0


class Measurement(NamedTuple):
    """Signals at the end of one control period (SI).

    Displacement, velocity, acceleration and pressure carry the sensor filter, noise and
    quantization when those effects are on; the others are exact.
    """

    table_displacement: float  #: m
    table_velocity: float  #: m/s
    table_acceleration: float  #: m/s², absolute
    load_pressure: float  #: Pa, P_L = F/A
    spool: float  #: fraction of full opening (limited at the end stops when saturation is on)
    specimen_relative: float  #: m, top specimen DOF minus table (0 without a flexible specimen)
    #: the valve could not pass more flow at the end of the period: command or spool at
    #: ±max_opening during it, or pressure- or flow-limited flow (:meth:`Plant.limited_flow`)
    saturated: bool


#: ``_new_tuple(Measurement, fields)``: a Measurement from the kernels' tuple in one C call
_new_tuple = tuple.__new__


@dataclass(frozen=True)
class PlantEffects:
    """Effects beyond the thesis' linear model; every one is off by default.

    Attributes
    ----------
    spool_saturation : bool
        Limit the command and the spool at ±``max_opening`` of the table's ``[limits]``
        (default 1 = full opening): the flow saturates at ``rated_flow·max_opening``.
    flow_law : bool
        Square-root orifice law Q = Q_nl·s·√(1 − sgn(s)·P_L/P_s) (thesis Fig. 3.5, §5.3).
    supply_pressure : float or None
        P_s (Pa); ``None`` takes ``[limits] supply_pressure`` or :data:`DEFAULT_SUPPLY_PRESSURE`.
    flow_limit : float
        Cap on |Q| (m³/s) from the pump/accumulators; 0 = none.
    coulomb_force : float
        Coulomb friction on the actuator (N), regularized as F_c·tanh(v/``coulomb_velocity``).
    coulomb_velocity : float
        Regularization velocity (m/s) of the Coulomb friction.
    viscous_friction : float
        Extra viscous friction on the actuator (N·s/m), on top of the table's Ct.
    chamber_half_length : float
        Effective half length V0/A of each actuator chamber (m); > 0 makes the oil stiffen
        towards the stroke ends, Ka_eff = Ka·(1 − (x/L)²). 0 = constant Ka (thesis).
    connection_stiffness, connection_damping : float
        Specimen-to-table connection (N/m, N·s/m); stiffness 0 = rigid connection.
    connection_mass : float or None
        Mass of the specimen base above the connection (kg); ``None`` = the specimen's
        ``base_mass`` / rigid payload (``added_mass``), which then no longer rides rigidly on
        the table.
    displacement_noise, acceleration_noise, pressure_noise : float
        Standard deviation of white measurement noise (m, m/s², Pa).
    displacement_resolution, acceleration_resolution, pressure_resolution : float
        Quantization step of the measured channel (m, m/s², Pa); 0 = none.
    sensor_filter_hz : float
        Cut-off (Hz) of a second-order Butterworth anti-alias/sensor filter on the measured
        displacement, velocity, acceleration and pressure; 0 = none.
    valve_pilot : bool
        With a second-order valve (``valve_fn > 0``), keep the first-order T_d stage as a
        pilot ahead of it (a two-stage valve); off: the second-order stage alone.

    The effects the calibration can name map onto these fields and the parameters'
    through one table, :data:`DISCOVERABLE`.
    """

    spool_saturation: bool = False
    flow_law: bool = False
    supply_pressure: float | None = None
    flow_limit: float = 0.0
    coulomb_force: float = 0.0
    coulomb_velocity: float = 1e-3
    viscous_friction: float = 0.0
    chamber_half_length: float = 0.0
    connection_stiffness: float = 0.0
    connection_damping: float = 0.0
    connection_mass: float | None = None
    displacement_noise: float = 0.0
    acceleration_noise: float = 0.0
    pressure_noise: float = 0.0
    displacement_resolution: float = 0.0
    acceleration_resolution: float = 0.0
    pressure_resolution: float = 0.0
    sensor_filter_hz: float = 0.0
    valve_pilot: bool = False

    #: the unit (dimension name of :mod:`stsi_physics.units`) of each numeric field
    DIMENSIONS = {
        "supply_pressure": "pressure",
        "flow_limit": "flow",
        "coulomb_force": "force",
        "coulomb_velocity": "velocity",
        "viscous_friction": "damping",
        "chamber_half_length": "length",
        "connection_stiffness": "stiffness",
        "connection_damping": "damping",
        "connection_mass": "mass",
        "displacement_noise": "length",
        "acceleration_noise": "acceleration",
        "pressure_noise": "pressure",
        "displacement_resolution": "length",
        "acceleration_resolution": "acceleration",
        "pressure_resolution": "pressure",
        "sensor_filter_hz": "frequency",
    }

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or v is None:
                continue
            if not math.isfinite(v) or v < 0:
                raise ModelError(f"plant effect {f.name}: must be finite and >= 0, got {v!r}")
        if self.coulomb_velocity <= 0:
            raise ModelError("plant effect coulomb_velocity: must be positive")
        if self.supply_pressure is not None and self.supply_pressure <= 0:
            raise ModelError("plant effect supply_pressure: must be positive")

    def with_(self, **changes) -> PlantEffects:
        """A copy with some fields changed."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ModelError(
                f"unknown plant effect {sorted(unknown)[0]!r} "
                f"(known: {', '.join(f.name for f in fields(self))})"
            )
        return replace(self, **changes)

    def as_dict(self) -> dict:
        """Field values (SI), for logs and file attributes."""
        return asdict(self)

    @property
    def any_on(self) -> bool:
        """True when any effect differs from the linear thesis model."""
        return self != PlantEffects()

    @classmethod
    def valve_nonlinear(cls, **changes) -> PlantEffects:
        """The thesis' §5.3 valve nonlinearity: spool saturation and the square-root flow law."""
        return cls(spool_saturation=True, flow_law=True, **changes)

    @classmethod
    def typical(cls, p: SystemParameters, **changes) -> PlantEffects:
        """Every effect on, with example magnitudes for a table like ``p`` (assumptions).

        Spool saturation and flow law; Coulomb friction 1 % of the moving weight; chamber
        half length 1.08 × the half stroke (the thesis' 13 in over a 12 in stroke); 16-bit
        displacement over the stroke with 1 LSB rms noise, 0.002 g noise on a 16-bit ±10 g
        accelerometer, 10 kPa pressure noise; 300 Hz second-order sensor filter.
        Connection compliance is not included (it needs a base mass).
        """
        stroke = float(p.limits.get("stroke", 0.1))
        moving = p.Mt + p.specimen_mass
        dlsb = 2 * stroke / 2**16
        alsb = 20 * STANDARD_GRAVITY / 2**16
        base = dict(
            spool_saturation=True,
            flow_law=True,
            coulomb_force=0.01 * moving * STANDARD_GRAVITY,
            coulomb_velocity=1e-3,
            chamber_half_length=1.08 * stroke,
            displacement_noise=dlsb,
            displacement_resolution=dlsb,
            acceleration_noise=0.002 * STANDARD_GRAVITY,
            acceleration_resolution=alsb,
            pressure_noise=1e4,
            pressure_resolution=1e3,
            sensor_filter_hz=300.0,
        )
        base.update(changes)
        return cls(**base)


def _substeps(control_period: float, internal_rate: float) -> int:
    """Internal steps per control period: the smallest whole n reaching ``internal_rate``."""
    return max(1, math.ceil(control_period * internal_rate - 1e-9))


# ------------------------------------------------------------------ the effect vocabulary


@dataclass(frozen=True)
class DiscoverableEffect:
    """An effect the calibration can name (``stsi_hil.calibration``'s library), and where it
    lives in the plant: fields of :class:`SystemParameters` (which the frequency-domain
    model reads too) or of :class:`PlantEffects` (the plant only).

    Attributes
    ----------
    name : str
        The effect's one name: in the calibration's report, ``stsi simulate --effect`` and
        the ``sim:`` device's ``effect=`` option.
    meaning : str
    parameters : tuple of (str, str, str)
        (name, dimension of :mod:`stsi_physics.units`, meaning) of each parameter, SI.
    options : dict
        Word options (name -> allowed values, the first the default).
    carried_by : str
        What switches it on: ``SystemParameters.<fields>`` or ``PlantEffects.<fields>``.
    """

    name: str
    meaning: str
    parameters: tuple[tuple[str, str, str], ...]
    carried_by: str
    _apply: object = None
    options: dict = field(default_factory=dict)

    def apply(self, params: SystemParameters, effects: PlantEffects, values: dict, **options):
        """``(params, effects)`` with the effect on at ``values`` (SI, by parameter name)."""
        want = {n for n, _d, _m in self.parameters}
        missing = want - set(values)
        if missing:
            raise ModelError(f"effect {self.name}: needs {', '.join(sorted(missing))}")
        extra = set(values) - want
        if extra:
            raise ModelError(f"effect {self.name}: unknown parameter {sorted(extra)[0]!r}")
        for k, allowed in self.options.items():
            options.setdefault(k, allowed[0])
            if options[k] not in allowed:
                raise ModelError(
                    f"effect {self.name}: {k}={options[k]!r} (expected {' or '.join(allowed)})"
                )
        return self._apply(params, effects, {k: float(v) for k, v in values.items()}, **options)


def _append_mode(p: SystemParameters, m: float, k: float, c: float, attach: str):
    """The specimen with one more oscillator (relative fixed-base coordinates): on the table
    (a parallel mode) or carried by the specimen's top DOF (the new top)."""
    n = p.n_dof
    M, K, C = (np.zeros((n + 1, n + 1)) for _ in range(3))
    if attach == "top" and n > 0:
        M[:n, :n], K[:n, :n], C[:n, :n] = p.Ms, p.Ks, p.Cs
        M[n, n], K[n, n], C[n, n] = m, k, c
        for mat, v in ((K, k), (C, c)):
            mat[n - 1, n - 1] += v
            mat[n - 1, n] -= v
            mat[n, n - 1] -= v
    else:  # first, so that the specimen's own top DOF stays the top
        M[1:, 1:], K[1:, 1:], C[1:, 1:] = p.Ms, p.Ks, p.Cs
        M[0, 0], K[0, 0], C[0, 0] = m, k, c
    return p.with_(Ms=M, Ks=K, Cs=C)


def _specimen_mode(p, e, v, attach="table"):
    m, w = v["mode_mass"], 2 * math.pi * v["mode_hz"]
    return _append_mode(p, m, m * w * w, 2 * v["mode_zeta"] * m * w, attach), e


def _foundation(p, e, v):
    mf, w = v["Mf"], 2 * math.pi * v["foundation_hz"]
    return p.with_(Mf=mf, Kf=mf * w * w, Cf=2 * v["foundation_zeta"] * mf * w), e


def _flow(p, e, v):
    # a value at its null (no pressure drop, no stop within reach) leaves that part off
    law = v["supply_pressure"] < FLOW_LAW_OFF
    stop = v["max_opening"] < SATURATION_OFF
    p = p.with_(limits={**p.limits, "max_opening": v["max_opening"]}) if stop else p
    return p, e.with_(
        flow_law=e.flow_law or law,
        supply_pressure=v["supply_pressure"] if law else e.supply_pressure,
        spool_saturation=e.spool_saturation or stop,
    )


#: A supply pressure at or above this (Pa) is no flow law at all: the pressure drop never
#: matters (the calibration's null value of the parameter).
FLOW_LAW_OFF = 1e9
#: A spool stop at or above this fraction of full opening is never reached.
SATURATION_OFF = 5.0


def _plant_effects_field(
    name: str, meaning: str, parameter: tuple[str, str, str]
) -> DiscoverableEffect:
    """An effect that is one :class:`PlantEffects` field, set to its one parameter's value
    (``parameter``: name = the field, dimension, meaning)."""
    key = parameter[0]
    return DiscoverableEffect(
        name,
        meaning,
        (parameter,),
        f"PlantEffects.{key}",
        lambda p, e, v: (p, e.with_(**{key: v[key]})),
    )


#: The one effect vocabulary of the plant, the model and the calibration.
DISCOVERABLE: dict[str, DiscoverableEffect] = {
    d.name: d
    for d in (
        DiscoverableEffect(
            "transport_delay",
            "pure delay between the controller output and the valve, e^{-s·tau}",
            (("tau", "time", "delay"),),
            "SystemParameters.delay",
            lambda p, e, v: (p.with_(delay=p.delay + v["tau"]), e),
        ),
        DiscoverableEffect(
            "valve_dynamics",
            "second-order main stage (natural frequency, damping) behind the first-order T_d "
            "stage, a two-stage valve",
            (
                ("valve_fn", "frequency", "main-stage natural frequency"),
                ("valve_zeta", "dimensionless", "main-stage damping ratio"),
            ),
            "SystemParameters.valve_fn, valve_zeta; PlantEffects.valve_pilot",
            lambda p, e, v: (
                p.with_(valve_fn=v["valve_fn"], valve_zeta=v["valve_zeta"]),
                e.with_(valve_pilot=True),
            ),
        ),
        DiscoverableEffect(
            "flow_nonlinearity",
            "square-root pressure-drop flow law (supply P_s) and the spool stopping at a "
            "fraction of its full opening (flow saturation)",
            (
                ("supply_pressure", "pressure", "supply pressure P_s"),
                ("max_opening", "dimensionless", "spool stop, fraction of full opening"),
            ),
            "PlantEffects.flow_law, supply_pressure, spool_saturation; [limits] max_opening",
            _flow,
        ),
        _plant_effects_field(
            "friction",
            "Coulomb friction on the actuator",
            ("coulomb_force", "force", "Coulomb force F_c"),
        ),
        DiscoverableEffect(
            "foundation_compliance",
            "reaction mass under the actuator on a spring and damper to ground",
            (
                ("Mf", "mass", "reaction mass"),
                ("foundation_hz", "frequency", "sqrt(Kf/Mf)/2pi"),
                ("foundation_zeta", "dimensionless", "Cf/(2 sqrt(Kf Mf))"),
            ),
            "SystemParameters.Mf, Kf, Cf",
            _foundation,
        ),
        DiscoverableEffect(
            "specimen_mode",
            "one more specimen mode (modal mass, fixed-base frequency, damping), on the table "
            "or carried by the specimen's top DOF",
            (
                ("mode_mass", "mass", "modal mass"),
                ("mode_hz", "frequency", "fixed-base frequency"),
                ("mode_zeta", "dimensionless", "damping ratio"),
            ),
            "SystemParameters.Ms, Ks, Cs",
            _specimen_mode,
            {"attach": ("table", "top")},
        ),
        _plant_effects_field(
            "sensor_filter",
            "second-order Butterworth filter on the measured channels (fed back too)",
            ("sensor_filter_hz", "frequency", "cut-off frequency"),
        ),
        DiscoverableEffect(
            "leakage",
            "leakage coefficient changed by a factor (cross-port and valve leakage)",
            (("Cl_factor", "dimensionless", "Cl / nominal Cl"),),
            "SystemParameters.Cl",
            lambda p, e, v: (p.with_(Cl=p.Cl * v["Cl_factor"]), e),
        ),
        DiscoverableEffect(
            "table_stiffness",
            "table-to-ground horizontal stiffness",
            (("Kt", "stiffness", "stiffness to ground"),),
            "SystemParameters.Kt",
            lambda p, e, v: (p.with_(Kt=p.Kt + v["Kt"]), e),
        ),
    )
}


def apply_effect(
    params: SystemParameters, effects: PlantEffects | None, name: str, values: dict, **options
) -> tuple[SystemParameters, PlantEffects]:
    """``params`` and ``effects`` with the discoverable effect ``name`` switched on.

    Raises
    ------
    ModelError
        Unknown effect, or a missing or unknown parameter.
    """
    if name not in DISCOVERABLE:
        raise ModelError(f"unknown effect {name!r} (known: {', '.join(DISCOVERABLE)})")
    return DISCOVERABLE[name].apply(params, effects or PlantEffects(), values, **options)


def parse_effect(text: str) -> tuple[str, dict, dict]:
    """Read ``NAME:PARAM=VALUE,...`` (values with their units, e.g.
    ``transport_delay:tau=3ms``, ``specimen_mode:mode_mass=2t,mode_hz=20Hz,mode_zeta=0.02,
    attach=top``) into (name, SI values, word options).

    Raises
    ------
    ModelError
        With what is wrong, in one line.
    """
    name, _, rest = text.strip().partition(":")
    name = name.strip()
    if name not in DISCOVERABLE:
        raise ModelError(
            f"effect {text!r}: unknown effect {name!r} (known: {', '.join(DISCOVERABLE)})"
        )
    d = DISCOVERABLE[name]
    dims = {n: dim for n, dim, _m in d.parameters}
    values, options = {}, {}
    for item in (s.strip() for s in rest.split(",") if s.strip()):
        key, eq, val = item.partition("=")
        key, val = key.strip(), val.strip()
        if not eq:
            raise ModelError(f"effect {text!r}: expected PARAM=VALUE, got {item!r}")
        if key in d.options:
            options[key] = val
        elif key in dims:
            values[key] = _quantity(text, key, val, dims[key])
        else:
            known = ", ".join([*dims, *d.options])
            raise ModelError(f"effect {text!r}: unknown parameter {key!r} (known: {known})")
    missing = [n for n in dims if n not in values]
    if missing:
        raise ModelError(f"effect {text!r}: needs {', '.join(missing)}")
    return name, values, options


def _quantity(text: str, key: str, val: str, dim: str) -> float:
    q = split_quantity(val)
    if q is None:
        raise ModelError(f"effect {text!r}: {key}={val!r} is not a number with a unit")
    if not q[1] and dim != "dimensionless":
        raise ModelError(f"effect {text!r}: {key}={val!r} needs a unit ({SI_UNITS[dim]} in SI)")
    try:
        v = to_si(q[0], q[1] or SI_UNITS[dim], dim)
    except PhysicsError as err:
        raise ModelError(f"effect {text!r}: {key}: {err}") from None
    if not math.isfinite(v) or v < 0:
        raise ModelError(f"effect {text!r}: {key} must be finite and >= 0")
    return float(v)


class Plant:
    """The table as a real-time loop sees it: one call advances one control period.

    Parameters
    ----------
    params : SystemParameters
        Table, specimen and options (SI), e.g. from :func:`stsi_physics.profiles.load_system`.
        Needs ``[limits] rated_flow`` (the valve convention).
    control_period : float
        Period of :meth:`step` (s); the command is held over it (zero-order hold).
    internal_rate : float
        Minimum internal integration rate (Hz); the step is control_period / n with the
        smallest whole n that reaches it.
    effects : PlantEffects, optional
        Nonlinear and sensor effects; default all off (the thesis' linear model).
    seed : int, optional
        Seed of the sensor noise.

    Raises
    ------
    ModelError
        If the parameters or effects cannot be simulated at this step (RK4 would be
        unstable, missing base mass, ...).
    """

    def __init__(
        self,
        params: SystemParameters,
        *,
        control_period: float = 1e-3,
        internal_rate: float = 10_000.0,
        effects: PlantEffects | None = None,
        seed: int | None = None,
    ):
        if not (control_period > 0 and math.isfinite(control_period)):
            raise ModelError(f"control_period must be positive, got {control_period!r}")
        if not (internal_rate > 0 and math.isfinite(internal_rate)):
            raise ModelError(f"internal_rate must be positive, got {internal_rate!r}")
        self.params = params
        self.effects = effects if effects is not None else PlantEffects()
        self.control_period = float(control_period)
        self.n_substeps = _substeps(control_period, internal_rate)
        self.internal_step = self.control_period / self.n_substeps
        self.seed = seed
        self._build()
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        p, e = self.params, self.effects
        mech = mechanical_matrices(
            p,
            connection_stiffness=e.connection_stiffness,
            connection_damping=e.connection_damping,
            connection_mass=e.connection_mass,
        )
        nm = len(mech.names)
        Minv = np.linalg.inv(mech.M)
        self.mechanical_dofs = tuple(mech.names)
        self._MK = np.ascontiguousarray(Minv @ mech.K)
        self._MC = np.ascontiguousarray(Minv @ mech.C)
        self._mb = np.ascontiguousarray(Minv @ mech.b)
        second = p.valve_fn > 0
        pilot = second and e.valve_pilot and p.Td > 0
        self.n_states = 2 * nm + 2 + (1 if second else 0) + (1 if pilot else 0)
        self.state_names = tuple(
            [f"x_{n}" for n in mech.names]
            + [f"v_{n}" for n in mech.names]
            + ["load_pressure", "spool"]
            + (["spool_rate"] if second else [])
            + (["pilot"] if pilot else [])
        )
        self.max_opening = p.max_opening
        self.supply_pressure = float(
            e.supply_pressure
            if e.supply_pressure is not None
            else p.limits.get("supply_pressure") or DEFAULT_SUPPLY_PRESSURE
        )
        self._p_limited = PRESSURE_LIMITED_FRACTION * self.supply_pressure
        fp = self._float_parameters()
        h = self.internal_step
        nd = int(round(p.delay / h)) if p.delay > 0 else 0
        if p.delay > 0 and abs(nd * h - p.delay) > 1e-6 * max(p.delay, h) + 1e-12:
            raise ModelError(
                f"transport delay {p.delay:g} s is not a whole number of internal steps "
                f"({h:g} s); change delay or internal_rate"
            )
        self.delay_steps = nd
        ip = np.zeros(_k.N_IP, dtype=np.int64)
        ip[_k.I_NM] = nm
        ip[_k.I_IFOUND] = mech.foundation
        ip[_k.I_VORDER] = 3 if pilot else 2 if second else 1
        ip[_k.I_SAT] = int(e.spool_saturation)
        ip[_k.I_FLOWLAW] = int(e.flow_law)
        ip[_k.I_FRIC] = int(e.coulomb_force > 0 or e.viscous_friction > 0)
        ip[_k.I_QLIM] = int(e.flow_limit > 0)
        ip[_k.I_CHAMBER] = int(e.chamber_half_length > 0)
        ip[_k.I_ITOP] = mech.top
        ip[_k.I_ND] = nd
        ip[_k.I_FILT] = int(e.sensor_filter_hz > 0)
        self._fp, self._ip = fp, ip
        self._fb = np.array([1.0, 0.0, 0.0])
        self._fa = np.array([1.0, 0.0, 0.0])
        if e.sensor_filter_hz > 0:
            fs = 1.0 / h
            if e.sensor_filter_hz >= 0.45 * fs:
                raise ModelError(
                    f"sensor_filter_hz {e.sensor_filter_hz:g} Hz is too close to the internal "
                    f"Nyquist frequency ({fs / 2:g} Hz)"
                )
            self._fb, self._fa = butterworth2(e.sensor_filter_hz, fs)
        self._noise_std = np.array(
            [e.displacement_noise, 0.0, e.acceleration_noise, e.pressure_noise]
        )
        self._qstep = np.array(
            [e.displacement_resolution, 0.0, e.acceleration_resolution, e.pressure_resolution]
        )
        self._noisy = bool(np.any(self._noise_std > 0))
        self._check_stability()
        self._allocate()

    def _allocate(self) -> None:
        """Every array the kernels take, inside the two buffers of the real-time step
        (:func:`sim_backend._kernels.pack`); the attributes are views into them, only ever
        written in place."""
        n = self.n_states
        F, I, v = _k.pack(
            {
                "x": np.zeros(n),
                "fp": self._fp,
                "MK": self._MK,
                "MC": self._MC,
                "mb": self._mb,
                "dbuf": np.zeros(max(self.delay_steps, 1)),
                "fb": self._fb,
                "fa": self._fa,
                "fz": np.zeros((4, 2)),
                "work": np.zeros((5, n)),
                "out": np.zeros(_k.N_OUT),
                "noise": np.zeros((_NOISE_ROWS if self._noisy else 1, 4)),
                "qstep": self._qstep,
                "meas": np.zeros(_k.N_OUT),
                "limits": [
                    self.internal_step,
                    self._p_limited,
                    self.effects.flow_limit * (1 - 1e-9),
                ],
            },
            self._ip,
            self.n_substeps,
        )
        self._shapes = {name: v[name].shape for name in _k.PACKED}
        self._wire(F, I, v)

    #: the attributes that are views into the buffers (and the compiled step): not part of
    #: a pickled or copied plant's state, made again from its own buffers
    _VIEWS = (
        "_x",
        "_fp",
        "_ip",
        "_MK",
        "_MC",
        "_mb",
        "_dbuf",
        "_istate",
        "_fb",
        "_fa",
        "_fz",
        "_work",
        "_out",
        "_noise_rows",
        "_qstep",
        "_meas",
        "_kernel_state",
        "_step_kernel",
    )

    def _wire(self, F: np.ndarray, I: np.ndarray, v: dict) -> None:
        """Point the plant at buffers ``F``, ``I`` and their views ``v``."""
        self._F, self._I = F, I
        self._x, self._fp, self._ip = v["x"], v["fp"], v["ip"]
        self._MK, self._MC, self._mb = v["MK"], v["MC"], v["mb"]
        self._dbuf, self._istate, self._fb, self._fa = v["dbuf"], v["istate"], v["fb"], v["fa"]
        self._fz, self._work, self._out = v["fz"], v["work"], v["out"]
        self._noise_rows, self._qstep, self._meas = v["noise"], v["qstep"], v["meas"]
        # the parameter and state arrays the batch kernels take, in the kernels' order
        self._kernel_state = (
            self._fp,
            self._ip,
            self._MK,
            self._MC,
            self._mb,
            self._dbuf,
            self._istate,
            self._fb,
            self._fa,
            self._fz,
            self._work,
            self._out,
        )
        # the compiled step itself (compiled or loaded from numba's cache now), called
        # without the dispatcher's per-call type resolution
        self._step_kernel = _k.entry(_k.step, F, I, 0.0)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        # a pickled or deep-copied plant: its own buffers, its views made again (copied
        # one by one, views would come apart from the buffers the kernels step)
        self.__dict__.update(state)
        self._wire(self._F, self._I, _k.views(self._F, self._I, self._shapes))

    def __copy__(self) -> Plant:
        """An independent plant in the same state: the buffers are the plant's state, so
        a copy that shared them would step (and reset) the original with it."""
        new = type(self).__new__(type(self))
        state = self.__getstate__()
        state.update(_F=self._F.copy(), _I=self._I.copy(), _rng=copy.deepcopy(self._rng))
        new.__setstate__(state)
        return new

    def _float_parameters(self) -> np.ndarray:
        """The kernels' parameter array: the parameter layout, then the plant's own values."""
        p, e = self.params, self.effects
        own = {
            **e.as_dict(),
            "rated_flow": p.rated_flow,
            "max_opening": self.max_opening,
            "supply_pressure": self.supply_pressure,
            "valve_w": 2 * math.pi * p.valve_fn,
            "chamber_half_length": e.chamber_half_length if e.chamber_half_length > 0 else 1.0,
        }
        return np.concatenate([parameters.vector(p), [float(own[n]) for n in _k.PLANT_FLOATS]])

    def jacobian(self) -> np.ndarray:
        """State matrix of the plant linearized at rest (1/s), by central differences."""
        n = self.n_states
        x0 = np.zeros(n)
        scale = np.full(n, 1e-6)
        scale[2 * len(self.mechanical_dofs)] = 1.0  # pressure state, Pa
        J = np.empty((n, n))
        dp, dm = np.empty(n), np.empty(n)
        for i in range(n):
            xp, xm = x0.copy(), x0.copy()
            xp[i] += scale[i]
            xm[i] -= scale[i]
            _k.rhs(xp, 0.0, self._fp, self._ip, self._MK, self._MC, self._mb, dp)
            _k.rhs(xm, 0.0, self._fp, self._ip, self._MK, self._MC, self._mb, dm)
            J[:, i] = (dp - dm) / (2 * scale[i])
        return J

    def _check_stability(self) -> None:
        lam = np.linalg.eigvals(self.jacobian())
        worst = float(np.max(np.abs(lam))) * self.internal_step
        # RK4's stability region reaches |λh| ≈ 2.8 on both axes; keep a margin
        if worst > 2.0:
            raise ModelError(
                f"internal step {self.internal_step:g} s is too long for the fastest plant "
                f"mode ({np.max(np.abs(lam)) / (2 * math.pi):.0f} Hz): raise internal_rate"
                " (or a regularization such as coulomb_velocity)"
            )

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to rest at t = 0: every state zero, delay line and filters empty, noise
        reseeded."""
        for a in (
            self._x,
            self._dbuf,
            self._istate,
            self._fz,
            self._work,
            self._out,
            self._noise_rows,
            self._meas,
        ):
            a[...] = 0
        self._rng = np.random.default_rng(self.seed)
        self._noise_row = len(self._noise_rows) - 1  # the last row used: none drawn
        self._I[_k.J_NOISE_ROW] = 0
        self._k = 0
        # signals at rest
        _k.sample(
            self._x, False, self._fp, self._ip, self._MK, self._MC, self._mb, self._fz, self._out
        )

    @property
    def time(self) -> float:
        """Simulated time (s): control periods advanced times the control period."""
        return self._k * self.control_period

    @property
    def state(self) -> np.ndarray:
        """A copy of the state vector (SI, order :attr:`state_names`)."""
        return self._x.copy()

    def _draw_noise(self) -> None:
        """Point the kernels at the next row of sensor noise, drawing _NOISE_ROWS at once
        when none is left (one draw of 4 values per period cost 0.9 µs; a generator's
        stream does not depend on how it is cut, so the rows are the values 4 at a time
        would be)."""
        r = self._noise_row + 1
        if r == len(self._noise_rows):
            rows = self._noise_rows
            self._rng.standard_normal(out=rows)
            np.multiply(rows, self._noise_std, out=rows)
            r = 0
        self._noise_row = r
        self._I[_k.J_NOISE_ROW] = r

    def measure(self) -> Measurement:
        """The measured signals now, without advancing (draws new sensor noise)."""
        if self._noisy:
            self._draw_noise()
        # the kernel's saturation verdict: the opening at its limit, or pressure- or
        # flow-limited flow as limited_flow() judges it
        return _new_tuple(Measurement, _k.take(self._F, self._I))

    # ------------------------------------------------------------------ stepping
    def step(self, u: float) -> Measurement:
        """Apply valve command ``u`` (fraction of full opening) for one control period.

        Parameters
        ----------
        u : float
            Normalized valve command, held over the period (±1 = full opening).

        Returns
        -------
        Measurement
            The signals at the end of the period.
        """
        if self._noisy:
            self._draw_noise()
        m = self._step_kernel(self._F, self._I, float(u))
        self._k += 1
        # Measurement's own __new__ is a Python function: a tenth of a microsecond more
        return _new_tuple(Measurement, m)

    def run(self, u_sequence) -> dict[str, np.ndarray]:
        """Apply a sequence of commands, one per control period (the offline batch).

        Row k of every array is what :meth:`step` would return for ``u_sequence[k]``
        (the signals at the end of period k); ``time`` is that instant; the causes of
        ``saturated`` come with it (:meth:`_pack`). The plant's state
        and time advance as with repeated :meth:`step` calls.

        Returns
        -------
        dict of numpy.ndarray
            ``time`` (s), ``command`` (fraction), the :class:`Measurement` fields and
            ``foundation_displacement`` (m, 0 on rigid ground).
        """
        u = np.ascontiguousarray(np.asarray(u_sequence, dtype=float).ravel())
        if not np.all(np.isfinite(u)):
            raise ModelError("valve command sequence must be finite")
        n = u.size
        noise = self._noise_block(n)
        res = np.zeros((n, _k.N_OUT))
        _k.run_open(
            self._x,
            u,
            self.n_substeps,
            self.internal_step,
            *self._kernel_state,
            noise,
            self._qstep,
            res,
        )
        t = (self._k + 1 + np.arange(n)) * self.control_period
        self._k += n
        return self._pack(t, res, command=u)

    def _noise_block(self, n: int) -> np.ndarray:
        """Sensor noise of the next ``n`` periods: the rows drawn for :meth:`step` and not
        used yet, then new draws (the same stream as one period at a time)."""
        if not self._noisy:
            return np.zeros((n, 4))
        left = self._noise_rows[self._noise_row + 1 :][:n]
        self._noise_row += len(left)
        new = self._rng.standard_normal((n - len(left), 4)) * self._noise_std
        return np.concatenate([left, new]) if len(left) else new

    def limited_flow(self, spool, pressure) -> tuple[np.ndarray, np.ndarray]:
        """Which samples of a run had pressure-limited and flow-limited valve flow.

        Pressure-limited (flow law on): the load pressure against the flow,
        sgn(s)·P_L, above :data:`PRESSURE_LIMITED_FRACTION` of the supply. Flow-limited
        (``flow_limit`` on): |Q| at the cap.
        """
        s = np.asarray(spool, dtype=float)
        P = np.asarray(pressure, dtype=float)
        e = self.effects
        pressure_limited = np.zeros(s.shape, dtype=bool)
        if e.flow_law:
            pressure_limited = (s != 0) & (
                np.sign(s) * P > PRESSURE_LIMITED_FRACTION * self.supply_pressure
            )
        flow_limited = np.zeros(s.shape, dtype=bool)
        if e.flow_limit > 0:
            rated = self.params.rated_flow
            Q = orifice_flow(s, P, rated, self.supply_pressure) if e.flow_law else rated * s
            flow_limited = np.abs(Q) >= e.flow_limit * (1 - 1e-9)
        return pressure_limited, flow_limited

    def _pack(self, t, res, **extra) -> dict[str, np.ndarray]:
        """The batch results: every :class:`Measurement` field, ``saturated`` counting
        every limited sample, and the causes: ``opening_saturated`` (command or spool at
        ±max_opening), ``pressure_limited``, ``flow_limited`` (:meth:`limited_flow`)."""
        out = {"time": t, **extra}
        for i, name in enumerate(Measurement._fields):
            out[name] = res[:, i] > 0.5 if name == "saturated" else res[:, i].copy()
        out["foundation_displacement"] = res[:, _k.O_XF].copy()
        opening = out["saturated"]
        pressure, flow = self.limited_flow(out["spool"], out["load_pressure"])
        out["opening_saturated"] = opening
        out["pressure_limited"] = pressure
        out["flow_limited"] = flow
        out["saturated"] = opening | pressure | flow
        return out

    def _run_closed(self, ref: np.ndarray, kc_u: float, ncomp: int) -> dict[str, np.ndarray]:
        n = ref.size
        noise = self._noise_block(n)
        meas0 = np.zeros(_k.N_OUT)
        _k.measure(self._out, noise[0], self._qstep, meas0)
        res = np.zeros((n, _k.N_OUT))
        ucmd = np.zeros(n)
        _k.run_closed(
            self._x,
            ref,
            kc_u,
            ncomp,
            meas0,
            self.n_substeps,
            self.internal_step,
            *self._kernel_state,
            noise,
            self._qstep,
            res,
            ucmd,
        )
        t0 = self._k
        self._k += max(n - 1, 0)
        t = (t0 + np.arange(n)) * self.control_period
        return self._pack(t, res, command=ucmd)


def butterworth2(fc: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Second-order digital Butterworth low-pass, cut-off ``fc`` (Hz) at rate ``fs`` (Hz).

    The bilinear transform of the analog prototype ω²/(s² + √2·ω·s + ω²) with the cut-off
    pre-warped, K = tan(π·fc/fs) — what ``scipy.signal.butter(2, fc, fs=fs)`` designs, in
    closed form (importing scipy.signal costs about 0.7 s of every plant's set-up).

    Returns
    -------
    b, a : numpy.ndarray
        Numerator and denominator (a[0] = 1), highest power of z first.
    """
    K = math.tan(math.pi * fc / fs)
    r2 = math.sqrt(2.0)
    d = 1.0 + r2 * K + K * K
    b0 = K * K / d
    b = np.array([b0, 2.0 * b0, b0])
    a = np.array([1.0, 2.0 * (K * K - 1.0) / d, (1.0 - r2 * K + K * K) / d])
    return b, a


def simulate_closed_loop(
    params: SystemParameters,
    reference,
    *,
    effects: PlantEffects | None = None,
    seed: int | None = None,
    internal_rate: float = 10_000.0,
    control_period: float | None = None,
    computation_delay: float | None = None,
) -> dict[str, np.ndarray]:
    """Offline run of the thesis' digital P loop around the plant.

    At sample k the controller reads the measured table displacement x_k, computes
    v_k = CF·Gp·(r_k − x_k) (V) and the command u_k = v_k / volts_per_full_opening, which
    is applied (held) from one computation delay later — the loop that
    :func:`stsi_hil.model.frf` models with ``loop_rate > 0``.

    Parameters
    ----------
    params : SystemParameters
    reference : array_like
        Reference table displacement r_k (m), one value per control period from t = 0.
    effects : PlantEffects, optional
    seed : int, optional
        Sensor-noise seed.
    internal_rate : float
        Minimum internal integration rate (Hz).
    control_period : float, optional
        Controller period (s); default 1/``params.loop_rate``, or 1 ms if that is 0.
    computation_delay : float, optional
        Delay from sampling to applying the command (s); default
        ``params.effective_computation_delay`` (the declared value, 0 meaning 0; one period
        when none is declared), as the model. Whole periods delay the command in the
        controller; the part of a period left is a transport delay of the held command
        (the same thing), so it must be a whole number of internal steps.

    Returns
    -------
    dict of numpy.ndarray
        Per sample k (t = k·T): ``time``, ``reference`` (m), ``valve_command`` (V, computed
        at k), ``command`` (fraction, computed at k), the :class:`Measurement` fields at k,
        ``foundation_displacement``; ``saturated`` and its causes ``opening_saturated``,
        ``pressure_limited``, ``flow_limited`` (:meth:`Plant.limited_flow`).
    """
    ref = np.ascontiguousarray(np.asarray(reference, dtype=float).ravel())
    if ref.size == 0 or not np.all(np.isfinite(ref)):
        raise ModelError("reference must be a non-empty finite sequence")
    if control_period is None:
        control_period = 1.0 / params.loop_rate if params.loop_rate > 0 else 1e-3
    if computation_delay is None:
        cd = params.computation_delay
        computation_delay = control_period if math.isnan(cd) else cd
    if not (computation_delay >= 0 and math.isfinite(computation_delay)):
        raise ModelError(f"computation_delay must be >= 0 s, got {computation_delay!r}")
    x = computation_delay / control_period
    nc = math.floor(x + 1e-9)
    part = max(x - nc, 0.0) * control_period
    h = control_period / _substeps(control_period, internal_rate)
    if part < 1e-9 * control_period:
        part = 0.0
    elif abs(part / h - round(part / h)) > 1e-6:
        raise ModelError(
            f"computation_delay {computation_delay:g} s: the part beyond whole control periods "
            f"({part:g} s) must be a whole number of internal steps ({h:g} s); change "
            "internal_rate"
        )
    plant = Plant(
        params.with_(delay=params.delay + part) if part else params,
        control_period=control_period,
        internal_rate=internal_rate,
        effects=effects,
        seed=seed,
    )
    vpfo = params.volts_per_full_opening
    kc = params.CF * params.Gp
    out = plant._run_closed(ref, kc / vpfo, nc)
    out["reference"] = ref
    out["valve_command"] = out["command"] * vpfo
    return out


def fixed_base_response(params: SystemParameters, ground_displacement, dt: float) -> np.ndarray:
    """Top-DOF displacement relative to the ground of the specimen on rigid ground.

    The same structure as on the table, its base following ``ground_displacement`` (m,
    sampled at ``dt``) exactly: M·ü + C·u̇ + K·u = −M·1·ẍ_g, solved exactly for a
    piecewise-linear ground displacement (first-order hold, so ẍ_g is never formed).

    Returns
    -------
    numpy.ndarray
        Relative displacement of the top DOF (m), same length.
    """
    from scipy.signal import StateSpace, lsim  # 0.7 s to import (see Plant._build)

    n = params.n_dof
    if n == 0:
        raise ModelError("fixed_base_response needs a flexible specimen (sdof or mdof)")
    xg = np.asarray(ground_displacement, dtype=float)
    Minv = np.linalg.inv(params.Ms)
    one = np.ones(n)
    # absolute coordinates y: M·ÿ + C·(ẏ − 1ẋ_g) + K·(y − 1x_g) = 0. The states
    # z1 = y, z2 = ẏ − M⁻¹C1·x_g keep ẋ_g out of the input: ż1 = z2 + c1·x_g,
    # ż2 = −M⁻¹K·z1 − M⁻¹C·z2 + (k1 − M⁻¹C·c1)·x_g with c1 = M⁻¹C1, k1 = M⁻¹K1
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ params.Ks, -Minv @ params.Cs]])
    c1 = Minv @ params.Cs @ one
    k1 = Minv @ params.Ks @ one
    B = np.concatenate([c1, k1 - Minv @ params.Cs @ c1])[:, None]
    Cm = np.zeros((1, 2 * n))
    Cm[0, n - 1] = 1.0
    D = np.array([[-1.0]])
    t = np.arange(xg.size) * dt
    _, y, _ = lsim(StateSpace(A, B, Cm, D), xg, t, interp=True)
    return np.asarray(y, dtype=float)
