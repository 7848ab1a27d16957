"""Running the simulated servo controller: in-process for ``sim:`` URLs, or as its own
process behind ``stsi serve-sim``.

``sim:TABLE?OPTIONS`` options (besides the :class:`~drivers.device.Device` ones):

========================  ================================================================
``specimen``              specimen profile (default bare table)
``clock``                 ``lockstep`` (default) or ``realtime``
``transport``             ``inproc`` (default: an in-process link, the same frames, CRCs and
                          counters without a bus: lockstep, a :class:`~drivers.link.DirectLink`
                          (the device steps in the controller's send); real time, a
                          :class:`~drivers.link.MemoryLink` to the device's thread), ``can`` (a
                          python-can ``virtual`` bus other python-can users can join:
                          a second controller, a logger) or ``serial`` (a pty)
``rate``                  loop rate, Hz (default the table's ``loop_rate`` or 1000)
``watchdog``              real-time watchdog, periods (default 20)
``command_hold``          real time: periods a missing command is held (default 2)
``command_ramp``          real time: periods the valve then ramps to zero over (default 10;
                          0: held until the watchdog)
``lockstep_timeout``      lockstep watchdog, s (default 1)
``heartbeat_interval``    s (default 0.1)
``supply_low``            low supply-pressure fault threshold, fraction (default 0.5)
``effects``               ``none`` (default) or ``typical`` (:meth:`PlantEffects.typical`)
``effect``                effects by the names ``stsi calibrate`` reports
                          (:data:`~sim_backend.plant.DISCOVERABLE`), ``;``-separated:
                          ``effect=transport_delay:tau=3ms;sensor_filter:sensor_filter_hz=30Hz``
``seed``                  seed of sensor noise and injected faults
``node``                  own-protocol node number, 1 to 12 (its identifiers; default 1)
``owner``                 the controller's owner id, 1 to 65535 (default random)
fault injection           every :class:`~sim_backend.device.FaultInjection` field:
                          ``drop``, ``duplicate``, ``corrupt``, ``delay``, ``delay_frames``,
                          ``command_drop``, ``stuck``, ``stuck_at``, ``spike``,
                          ``spike_every``, ``spike_size``, ``supply_loss_at``,
                          ``supply_decay``, ``frames_from``, ``estop_at``, ``freeze_at``
========================  ================================================================
"""

from __future__ import annotations

import uuid

from drivers.can_driver import CanDevice, CanLink
from drivers.errors import DriverUrlError
from drivers.link import DirectLink, MemoryLink
from drivers.protocol import ProtocolIds
from drivers.registry import (
    DeviceUrl,
    as_float,
    as_int,
    device_options,
    owner_option,
    protocol_ids,
)
from drivers.serial_driver import SerialDevice, SerialLink
from drivers.stsi_device import LinkDevice
from sim_backend.device import CHANNELS, CLOCKS, FaultInjection, SimulatedServoController
from sim_backend.plant import PlantEffects, apply_effect, parse_effect
from stsi_physics.errors import PhysicsError
from stsi_physics.profiles import load_system

__all__ = ["SIM_OPTIONS", "TRANSPORTS", "simulator_from_options", "open_sim"]

#: the ``transport`` option of ``sim:`` URLs (the first is the default)
TRANSPORTS = ("inproc", "can", "serial")

_INJECTION_FLOATS = (
    "drop",
    "duplicate",
    "corrupt",
    "delay",
    "command_drop",
    "spike_size",
    "supply_decay",
)
_INJECTION_INTS = (
    "delay_frames",
    "stuck_at",
    "spike_every",
    "supply_loss_at",
    "frames_from",
    "estop_at",
    "freeze_at",
)
SIM_OPTIONS = (
    (
        "specimen",
        "clock",
        "transport",
        "rate",
        "watchdog",
        "command_hold",
        "command_ramp",
        "lockstep_timeout",
        "heartbeat_interval",
        "supply_low",
        "effects",
        "effect",
        "seed",
        "node",
    )
    + _INJECTION_FLOATS
    + _INJECTION_INTS
    + ("stuck", "spike")
)


def simulator_from_options(u: DeviceUrl, table: str, opts: dict, link_factory):
    """Build a :class:`SimulatedServoController` from URL-style options (popped from
    ``opts``); ``link_factory(transport)`` gives its link."""
    specimen = opts.pop("specimen", None) or None
    clock = opts.pop("clock", "lockstep")
    if clock not in CLOCKS:
        raise u.error(f"option clock={clock!r}: expected one of {', '.join(CLOCKS)}")
    transport = opts.pop("transport", "inproc")
    if transport not in TRANSPORTS:
        raise u.error(f"option transport={transport!r}: expected {', '.join(TRANSPORTS)}")
    kw: dict = {"clock": clock}
    if "rate" in opts:
        kw["rate"] = as_float(u, "rate", opts.pop("rate"), positive=True)
    if "watchdog" in opts:
        kw["watchdog_periods"] = as_int(u, "watchdog", opts.pop("watchdog"), minimum=1)
    for key in ("command_hold", "command_ramp"):
        if key in opts:
            kw[f"{key}_periods"] = as_int(u, key, opts.pop(key), minimum=0)
    for key in ("lockstep_timeout", "heartbeat_interval"):
        if key in opts:
            kw[key] = as_float(u, key, opts.pop(key), positive=True)
    if "supply_low" in opts:
        kw["supply_low"] = as_float(u, "supply_low", opts.pop("supply_low"), minimum=0)
    seed = as_int(u, "seed", opts.pop("seed"), minimum=0) if "seed" in opts else None
    kw["seed"] = seed
    inj: dict = {"seed": seed}
    for key in _INJECTION_FLOATS:
        if key in opts:
            inj[key] = as_float(u, key, opts.pop(key), minimum=None if key == "spike_size" else 0)
    for key in _INJECTION_INTS:
        if key in opts:
            inj[key] = as_int(u, key, opts.pop(key), minimum=0)
    for key in ("stuck", "spike"):
        if key in opts:
            v = opts.pop(key)
            if v not in CHANNELS:
                raise u.error(f"option {key}={v!r}: expected one of {', '.join(CHANNELS)}")
            inj[key] = v
    effects_name = opts.pop("effects", "none")
    effect_text = opts.pop("effect", "")
    ids = protocol_ids(u, opts)
    if ids is not None:
        kw["ids"] = ids
    if opts:
        raise u.error(f"unknown option(s) {', '.join(sorted(opts))}")
    try:
        params = load_system(table, specimen)
        if effects_name == "typical":
            kw["effects"] = PlantEffects.typical(params)
        elif effects_name != "none":
            raise u.error(f"option effects={effects_name!r}: expected none or typical")
        for text in (t for t in effect_text.split(";") if t.strip()):
            name, values, options = parse_effect(text)
            params, kw["effects"] = apply_effect(params, kw.get("effects"), name, values, **options)
        faults = FaultInjection(**inj)
    except PhysicsError as err:
        raise DriverUrlError(f"device URL {u.url!r}: {err}") from err
    link = link_factory(transport)
    try:
        return SimulatedServoController(link, params, faults=faults, **kw)
    except PhysicsError as err:
        link.close()
        raise DriverUrlError(f"device URL {u.url!r}: {err}") from err
    except BaseException:
        link.close()
        raise


def open_sim(u: DeviceUrl, overrides: dict):
    """The ``sim:`` backend: start a simulated device on a private in-process transport
    and return the controller's :class:`~drivers.device.Device` for it, open.

    The simulator runs on one thread of its own and is closed with the device; it is
    reachable as ``device.simulator``.
    """
    opts = dict(u.options)
    node = opts.get("node")
    dev_kw = device_options(u, opts)
    dev_kw.update(owner_option(u, opts))
    dev_kw.update(overrides)
    ids = dev_kw.get("ids") or ProtocolIds()
    if node is not None:
        opts["node"] = node  # the simulator takes the same identifiers
    # no trailing digits: python-can's BLF and ASC writers read those as the channel
    # number (a 16-bit field), so a logger on this channel could fail
    channel = f"stsi-sim-{uuid.uuid4().hex[:12]}-bus"
    chosen: dict = {}

    def link_factory(transport: str):
        chosen["transport"] = transport
        if transport == "inproc":
            # the option was checked before the link is made; lockstep: no thread hop
            lockstep = u.options.get("clock", "lockstep") == "lockstep"
            pair = DirectLink.pair if lockstep else MemoryLink.pair
            device_end, chosen["controller_end"] = pair(
                f"{u.url} (device)", f"{u.url} (controller)"
            )
            return device_end
        if transport == "can":
            return CanLink("virtual", channel, receive=ids.controller, name=f"{u.url} (device)")
        link = SerialLink("pty", name=f"{u.url} (device)")
        chosen["pty"] = link.pty_path
        return link

    sim = simulator_from_options(u, u.target, opts, link_factory)
    try:
        if chosen["transport"] == "inproc":
            controller_end = chosen["controller_end"]
            dev = LinkDevice(u.url, lambda: controller_end, **dev_kw)
        elif chosen["transport"] == "can":
            dev = CanDevice("virtual", channel, url=u.url, **dev_kw)
        else:
            dev = SerialDevice(chosen["pty"], url=u.url, **dev_kw)
    except BaseException:
        sim.close()
        if "controller_end" in chosen:
            chosen["controller_end"].close()
        raise
    dev.simulator = sim
    dev.own(sim)
    sim.start()
    dev.open()  # closes the simulator too if no answer comes
    return dev
