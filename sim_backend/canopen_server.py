"""``sim-canopen:`` URLs: simulated CiA 408 valve nodes in-process, and the host's
:class:`~drivers.canopen_device.CanopenDevice` for them.

``sim-canopen:TABLE?OPTIONS`` options (besides the device ones, as for ``canopen:``):

========================  ================================================================
``specimen``              specimen profile (default bare table)
``node``                  valve node-ID(s), default 32; ``node=32,33`` for two actuators
``clock``                 ``lockstep`` (default: one SYNC per command) or ``realtime``
``rate``                  loop rate, Hz (default the table's ``loop_rate`` or 1000)
``split``                 setpoint weights per node (default equal)
``eds``                   the EDS the host reads (default the simulated valve's own)
``effects``               ``none`` (default) or ``typical``
``seed``                  seed of sensor noise
``sync_timeout``          s without SYNC after which an ACTIVE valve faults (default 1)
``supply_low``            fraction of nominal supply pressure (default 0.5)
fault injection           every :class:`~sim_backend.canopen_node.ValveFaults` field:
                          ``sync_loss_at``, ``heartbeat_loss_at``, ``spool_jam_at``,
                          ``supply_loss_at``, ``supply_decay``, ``stale_at``, ``sdo_abort``,
                          ``readback``, ``refuse_mapping``, ``device_type``, ``fault_node``
========================  ================================================================
"""

from __future__ import annotations

import uuid

from drivers.canopen_device import CanopenDevice, canopen_options
from drivers.errors import DriverUrlError
from drivers.registry import DeviceUrl, as_float, as_int
from sim_backend.canopen_node import EDS_PATH, SimulatedValveNodes, ValveFaults
from sim_backend.plant import PlantEffects
from stsi_physics.errors import PhysicsError
from stsi_physics.profiles import load_system

__all__ = ["open_sim_canopen", "valves_from_options"]

_FAULT_INTS = (
    "sync_loss_at",
    "heartbeat_loss_at",
    "spool_jam_at",
    "supply_loss_at",
    "stale_at",
    "sdo_abort",
    "readback",
    "refuse_mapping",
    "device_type",
)


def valves_from_options(u: DeviceUrl, opts: dict, interface: str, channel: str, nodes):
    """Build :class:`SimulatedValveNodes` from URL options (popped from ``opts``)."""
    specimen = opts.pop("specimen", None) or None
    kw: dict = {}
    for key in ("sync_timeout", "supply_low"):
        if key in opts:
            kw[key] = as_float(u, key, opts.pop(key), positive=True)
    seed = as_int(u, "seed", opts.pop("seed"), minimum=0) if "seed" in opts else None
    inj: dict = {}
    for key in _FAULT_INTS:
        if key in opts:
            inj[key] = as_int(u, key, opts.pop(key), minimum=0)
    if "supply_decay" in opts:
        inj["supply_decay"] = as_float(u, "supply_decay", opts.pop("supply_decay"), positive=True)
    if "fault_node" in opts:
        inj["node"] = as_int(u, "fault_node", opts.pop("fault_node"), minimum=1)
    effects_name = opts.pop("effects", "none")
    try:
        params = load_system(u.target, specimen)
        if effects_name == "typical":
            kw["effects"] = PlantEffects.typical(params)
        elif effects_name != "none":
            raise u.error(f"option effects={effects_name!r}: expected none or typical")
        faults = ValveFaults(**inj)
        if faults.node is not None and faults.node not in nodes:
            raise u.error(f"option fault_node={faults.node}: not one of the nodes {nodes}")
        return SimulatedValveNodes(
            interface, channel, params, nodes=nodes, faults=faults, seed=seed, **kw
        )
    except PhysicsError as err:
        raise DriverUrlError(f"device URL {u.url!r}: {err}") from err


def open_sim_canopen(u: DeviceUrl, overrides: dict):
    """The ``sim-canopen:`` backend: simulated valve node(s) on a private python-can
    ``virtual`` channel and the CANopen device for them, open; the nodes are
    ``device.simulator`` and close with the device."""
    opts = dict(u.options)
    opts.setdefault("node", "32")
    opts.setdefault("clock", "lockstep")
    opts.setdefault("eds", str(EDS_PATH))
    sim_keys = {"specimen", "seed", "sync_timeout", "supply_low", "supply_decay", "effects"}
    sim_keys |= set(_FAULT_INTS) | {"fault_node"}
    sim_opts = {k: opts.pop(k) for k in list(opts) if k in sim_keys}
    kw = canopen_options(u, opts)
    if opts:
        raise u.error(f"unknown option(s) {', '.join(sorted(opts))}")
    kw.update(overrides)
    # no trailing digits: python-can's BLF and ASC writers read those as the channel number
    channel = f"stsi-sim-canopen-{uuid.uuid4().hex[:12]}-bus"
    sim = valves_from_options(u, sim_opts, "virtual", channel, kw["nodes"])
    if "rate" not in kw:
        kw["rate"] = sim.rate
    try:
        dev = CanopenDevice("virtual", channel, url=u.url, **kw)
    except BaseException:
        sim.close()
        raise
    dev.simulator = sim
    dev.own(sim)
    dev.open()  # closes the simulator too if the configuration fails
    return dev
