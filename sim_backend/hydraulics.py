"""What every simulated device shares about the table it drives (the own protocol's
:class:`~sim_backend.device.SimulatedServoController` and the CiA 408 valve nodes of
:mod:`sim_backend.canopen_node`): the plant, ready to serve, the stroke and the supply
pressure with its injected collapse."""

from __future__ import annotations

import math

__all__ = ["Hydraulics"]


class Hydraulics:
    """What every simulated device shares about the table it drives: the plant (built, its
    kernels loaded, at rest), the stroke and the supply pressure with its injected collapse.

    Parameters
    ----------
    params : SystemParameters
        Table and specimen (SI); ``[limits] stroke`` is the stroke (0: none).
    period : float
        Loop period (s).
    faults : object
        The fault injection (``supply_loss_at``: device cycle from which the supply
        collapses, or None; ``supply_decay``: its time constant, s).
    supply_low : float
        Fraction of nominal supply pressure below which the supply counts as low.
    effects, seed
        Of the default plant (:class:`~sim_backend.plant.Plant`).
    plant : object, optional
        A ready plant with ``step(u) -> Measurement``, ``measure()``, ``reset()`` and
        ``supply_pressure`` (Pa; default 21 MPa when it has none).
    """

    def __init__(
        self,
        params,
        period: float,
        faults,
        supply_low: float = 0.5,
        *,
        effects=None,
        seed: int | None = None,
        plant=None,
    ):
        if plant is None:
            from sim_backend.plant import Plant  # the numba kernels: loaded when a plant is

            plant = Plant(params, control_period=period, effects=effects, seed=seed)
        # one step and back to rest before serving: the kernels' first call may compile or
        # load from the cache (up to seconds), which must not land inside a watchdog window
        plant.step(0.0)
        plant.reset()
        self.plant = plant
        self.period = float(period)
        self.stroke = float(params.limits.get("stroke") or 0.0)
        self.nominal = float(getattr(plant, "supply_pressure", 21e6))
        self.pressure = self.nominal
        self.low_fraction = float(supply_low)
        self.loss_at: int | None = faults.supply_loss_at
        self.decay = float(faults.supply_decay)
        self._loss_cycle: int | None = None

    @property
    def supply_low(self) -> bool:
        """The supply pressure is below ``supply_low`` of nominal."""
        return self.pressure < self.low_fraction * self.nominal

    def beyond_stroke(self, x: float) -> bool:
        """Table displacement ``x`` (m) is beyond the stroke."""
        return bool(self.stroke) and abs(x) > self.stroke

    def flow_factor(self, cycle: int) -> float:
        """The supply pressure at ``cycle`` (updated) and what it leaves of the valve's
        flow: sqrt(P_s / P_s0), the orifice law at the valve's ports."""
        if self.loss_at is None or cycle < self.loss_at:
            return 1.0
        if self._loss_cycle is None:
            self._loss_cycle = cycle
        dt = (cycle - self._loss_cycle) * self.period
        self.pressure = self.nominal * math.exp(-dt / self.decay)
        return math.sqrt(max(self.pressure, 0.0) / self.nominal)
