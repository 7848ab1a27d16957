"""Simulated CiA 408 servo valves: ``canopen`` LocalNodes from the shipped EDS
(``stsi_valve.eds``) around the time-domain plant.

One :class:`SimulatedValveNodes` holds one or more valve nodes on one CAN bus (the NBUT
table's X axis has two actuators: both valves drive one plant, which follows the mean of
their spool commands). The host is the SYNC producer; at every SYNC each node, like the own
protocol's simulated device at its tick:

1. steps the plant one period under the setpoint latched at the previous SYNC (not at the
   first SYNC after start: that one samples the state the plant is in);
2. samples it and sends its synchronous TPDOs (transmission type 1), the SYNC's counter
   echoed in 0x2100;
3. latches the setpoint its RPDO brought since the previous SYNC (synchronous RPDO).

What it serves over SDO, NMT, heartbeat and EMCY is canopen's own (SdoServer, NmtSlave,
EmcyProducer); the CiA 408 device state machine (control word 0x6040, status word 0x6041)
and the values behind the objects are here. Fault injection: :class:`ValveFaults`.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError

from sim_backend.hydraulics import Hydraulics
from stsi_physics.errors import ModelError

__all__ = ["EDS_PATH", "ValveFaults", "SimulatedValveNodes", "EMCY_CODES"]

#: the simulated valve's EDS (shipped with the package)
EDS_PATH = Path(__file__).with_name("stsi_valve.eds")
#: EMCY error codes the simulated valve sends (CiA 301 error code classes: 0x81xx
#: communication, 0x84xx monitoring, 0x90xx external error; docs/canopen.md)
EMCY_CODES = {
    "sync_lost": 0x8100,
    "spool_deviation": 0x8400,
    "supply_low": 0x9000,
    "stroke_limit": 0xFF01,
}
_STATUS = {
    "NOT_READY": 0b0000,
    "INIT": 0b1000,
    "DISABLED": 0b1001,
    "HOLD": 0b1011,
    "ACTIVE": 0b1111,
    "FAULT_DISABLED": 0b0001,
    "FAULT_HOLD": 0b0011,
}
#: spool deviation monitoring: threshold (increments) and delay (s), the defaults of the
#: valve manual's 0x6354 and 0x6352
_DEVIATION_LIMIT = 512
_DEVIATION_DELAY = 0.030
_ABORT_STORE = 0x08000020
_ABORT_MAPPING = 0x06040041
_ABORT_VALUE = 0x06090030


@dataclass(frozen=True)
class ValveFaults:
    """Faults the simulated valve injects (all off by default), on node ``node`` (default
    the first).

    Attributes
    ----------
    sync_loss_at : int or None
        From this cycle the node receives no SYNC: no TPDOs; after ``sync_timeout`` s it
        faults with EMCY 0x8100.
    heartbeat_loss_at : int or None
        At this cycle the node's heartbeat producer stops (PDOs go on).
    spool_jam_at : int or None
        From this cycle the spool actual value freezes; the deviation monitor (0x6351 on)
        faults the node with EMCY 0x8400 (spool position control deviation).
    supply_loss_at : int or None
        From this cycle the supply pressure collapses (time constant ``supply_decay``);
        below ``supply_low`` of nominal: EMCY 0x9000 and FAULT_DISABLED.
    stale_at : int or None
        From this cycle the node repeats its previous TPDOs (old sample, old SYNC echo).
    sdo_abort : int or None
        Object index whose SDO writes are aborted (0x08000020).
    readback : int or None
        Object index whose writes are acknowledged but not taken (reads give the old value).
    refuse_mapping : int or None
        Object index the node refuses to map into a PDO (abort 0x06040041).
    device_type : int or None
        Value the node reports in 0x1000 (e.g. 0x192 for a CiA 402 drive).
    node : int or None
        Node-ID the faults apply to.
    """

    sync_loss_at: int | None = None
    heartbeat_loss_at: int | None = None
    spool_jam_at: int | None = None
    supply_loss_at: int | None = None
    supply_decay: float = 0.02
    stale_at: int | None = None
    sdo_abort: int | None = None
    readback: int | None = None
    refuse_mapping: int | None = None
    device_type: int | None = None
    node: int | None = None

    def __post_init__(self):
        if not self.supply_decay > 0:
            raise ModelError("fault injection supply_decay must be positive")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


class _Valve:
    """One CiA 408 valve node: its LocalNode and device state."""

    def __init__(self, sim: SimulatedValveNodes, node_id: int, faults: ValveFaults | None):
        self.sim = sim
        self.node_id = node_id
        self.faults = faults or ValveFaults()
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(EDS_PATH), node_id))
        self.dsm = "DISABLED"
        self.control_word = 0
        self.u_held = 0.0  # fraction of full opening, applied from the next step
        self.setpoint_raw = 0
        self.spool_raw = 0
        self.values: dict[tuple[int, int], int] = {}
        self.echo = 0
        self.last_tx: list[tuple[int, bytes]] = []
        self.pdo_dirty = True
        self.deviation_since: float | None = None
        self.jam_value: int | None = None
        self.emcy_sent: list[int] = []
        self.deviation_on = False
        self.hold_raw = 0
        od = self.node.object_dictionary
        #: scales of the analog inputs (read-only objects) and the spool's 100 %
        self.scales = {i: float(od[i].default) for i in (0x2110, 0x2111, 0x2112)}
        self.full = float(od[0x6311][1].default)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # -- SDO
    def _on_read(self, index: int, subindex: int, od):
        f = self.faults
        if index == 0x1000 and f.device_type is not None:
            return f.device_type
        if f.readback is not None and index == f.readback:
            # the write was acknowledged, not taken: reads give the old value
            return od.default if od.default is not None else 0
        if index == 0x6041:
            return self.status_word()
        if index == 0x6040:
            return self.control_word
        return self.values.get((index, subindex))

    def _on_write(self, index: int, subindex: int, od, data: bytes):
        f = self.faults
        if f.sdo_abort is not None and index == f.sdo_abort:
            raise SdoAbortedError(_ABORT_STORE)
        if (0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF) and subindex >= 1:
            entry = int.from_bytes(data, "little")
            target, sub = entry >> 16, (entry >> 8) & 0xFF
            if target and f.refuse_mapping is not None and target == f.refuse_mapping:
                raise SdoAbortedError(_ABORT_MAPPING)
            if target and not self._mappable(target, sub):
                raise SdoAbortedError(_ABORT_MAPPING)
        if 0x1400 <= index <= 0x1BFF:
            self.pdo_dirty = True
        if index == 0x1006:
            period_us = int.from_bytes(data, "little")
            if period_us != round(self.sim.period * 1e6):
                raise SdoAbortedError(_ABORT_VALUE)
        if f.readback is not None and index == f.readback:
            return
        if index == 0x6040:
            self._control(int.from_bytes(data, "little"))
        elif index == 0x6351:
            self.deviation_on = od.decode_raw(data) == 1
        elif index == 0x6314 and subindex == 1:
            self.hold_raw = od.decode_raw(data)

    def _mappable(self, index: int, sub: int) -> bool:
        od = self.node.object_dictionary
        try:
            obj = od[index]
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                obj = obj[sub]
        except KeyError:
            return False
        return bool(obj.pdo_mappable)

    # -- device state machine (CiA 408, the valve manual's figure 19)
    def status_word(self) -> int:
        word = _STATUS[self.dsm]
        if abs(self.setpoint_raw) >= 16384:
            word |= 0x0400  # limit touched
        if self.deviation_since is not None:
            word |= 0x0800  # control deviation
        return word

    def _control(self, word: int) -> None:
        rising_reset = bool(word & 0x8) and not (self.control_word & 0x8)
        self.control_word = word
        if self.dsm.startswith("FAULT"):
            if rising_reset and not self.sim.hydraulics.supply_low:
                self.dsm = "DISABLED" if self.dsm == "FAULT_DISABLED" else "HOLD"
                self.deviation_since = None
                self.node.emcy.reset()
            return
        mhd = word & 0x7
        if mhd == 0b111:
            if self.sim.hydraulics.supply_low:
                return  # interlock: stays where it is
            if self.dsm != "ACTIVE":
                self.u_held = 0.0
            self.dsm = "ACTIVE"
        elif mhd & 0b011 == 0b011:
            self.dsm = "HOLD"
        elif mhd & 0b001:
            self.dsm = "DISABLED"
        else:
            self.dsm = "INIT"

    def fault(self, kind: str, *, hold: bool) -> None:
        if self.dsm.startswith("FAULT"):
            return
        self.dsm = "FAULT_HOLD" if hold else "FAULT_DISABLED"
        self.u_held = 0.0
        code = EMCY_CODES[kind]
        self.emcy_sent.append(code)
        register = 0x10 if code & 0xFF00 == 0x8100 else 0x80 if code >= 0xFF00 else 0x01
        self.node.emcy.send(code, register, self.sim.cycle.to_bytes(4, "little")[:5])

    # -- cyclic
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def refresh_pdos(self) -> None:
        if self.pdo_dirty:
            self.pdo_dirty = False
            self.node.tpdo.read()
            self.node.rpdo.read()

    def latch(self) -> None:
        """Take the setpoint the RPDO brought (synchronous: acts from this SYNC on)."""
        rpdo = self.node.rpdo[1]
        raw = 0
        if rpdo.enabled and rpdo.map and rpdo.data:
            raw = rpdo.map[0].raw
        full = self.full
        self.setpoint_raw = raw
        if self.dsm == "ACTIVE" and self.operational():
            self.u_held = raw / full
        elif self.dsm in ("HOLD", "FAULT_HOLD") and self.operational():
            self.u_held = self.hold_raw / full
        else:
            self.u_held = 0.0  # fail-safe spool position


class SimulatedValveNodes:
    """CiA 408 valve nodes on one CAN bus around one plant (see the module docstring).

    Parameters
    ----------
    interface, channel : str
        python-can bus the nodes sit on (``virtual`` in tests).
    params : SystemParameters
        Table and specimen (SI).
    nodes : sequence of int
        Node-IDs; the first carries the table's transducers (analog inputs 0-1).
    rate : float, optional
        Loop rate the nodes expect (Hz; 0x1006 must match); default the table's.
    faults : ValveFaults, optional
    sync_timeout : float
        s without SYNC, while ACTIVE, after which a node faults (EMCY 0x8100).
    supply_low : float
        Fraction of nominal supply pressure below which the valves fault.
    effects : sim_backend.plant.PlantEffects, optional
    plant : object, optional
        A plant with ``step``, ``measure``, ``reset``; default a
        :class:`~sim_backend.plant.Plant` of ``params``.
    seed : int, optional
    bus_options : dict, optional
        Passed to ``can.Bus``.
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        params,
        *,
        nodes=(32,),
        rate: float | None = None,
        faults: ValveFaults | None = None,
        sync_timeout: float = 1.0,
        supply_low: float = 0.5,
        effects=None,
        plant=None,
        seed: int | None = None,
        bus_options: dict | None = None,
    ):
        nodes = [int(n) for n in nodes]
        if not nodes or any(not 1 <= n <= 127 for n in nodes) or len(set(nodes)) != len(nodes):
            raise ModelError(f"valve node-IDs must be distinct whole numbers 1 to 127: {nodes}")
        if rate is None:
            rate = params.loop_rate if params.loop_rate > 0 else 1000.0
        if not (rate > 0 and math.isfinite(rate)):
            raise ModelError(f"loop rate must be positive, got {rate!r}")
        if not sync_timeout > 0:
            raise ModelError("sync_timeout must be positive")
        self.params = params
        self.period = round(1e6 / rate) * 1e-6
        self.rate = 1.0 / self.period
        self.faults = faults or ValveFaults()
        self.sync_timeout = float(sync_timeout)
        self.hydraulics = Hydraulics(
            params, self.period, self.faults, supply_low, effects=effects, seed=seed, plant=plant
        )
        self.plant = self.hydraulics.plant
        self.cycle = -1
        self.ticks = 0
        self.syncs_ignored = 0
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._last_sync = time.monotonic()
        self._closed = False
        self._stop = threading.Event()
        self.network = canopen.Network()
        self.network.connect(interface=interface, channel=channel, **(bus_options or {}))
        self.valves: list[_Valve] = []
        try:
            for node_id in nodes:
                target = self.faults.node if self.faults.node is not None else nodes[0]
                v = _Valve(self, node_id, self.faults if node_id == target else None)
                self.network.add_node(v.node)
                v.node.nmt.send_command(0x80)  # boot-up, then PRE-OPERATIONAL
                self.valves.append(v)
            self._measure(self.plant.measure(), counter=0, send=False)
            self.network.subscribe(0x80, self._on_sync)
            self.network.subscribe(0, self._on_nmt)  # after each NmtSlave's own
        except BaseException:
            self.network.disconnect()
            raise
        self._watchdog = threading.Thread(target=self._watch, name="valve watchdog", daemon=True)
        self._watchdog.start()

    def __repr__(self) -> str:
        ids = ",".join(str(v.node_id) for v in self.valves)
        return f"SimulatedValveNodes(nodes {ids}, {self.rate:g} Hz)"

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(v.node_id for v in self.valves)

    def valve(self, node_id: int) -> _Valve:
        for v in self.valves:
            if v.node_id == node_id:
                return v
        raise KeyError(node_id)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop the nodes (heartbeats, watchdog) and leave the bus; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for v in self.valves:
            v.node.nmt.stop_heartbeat()
        self._watchdog.join(timeout=2.0)
        self.network.disconnect()

    def __enter__(self) -> SimulatedValveNodes:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _watch(self) -> None:
        """The nodes' SYNC timeout: an ACTIVE valve without SYNC faults."""
        while not self._stop.wait(0.01):
            with self._lock:
                if time.monotonic() - self._last_sync > self.sync_timeout:
                    for v in self.valves:
                        if v.dsm == "ACTIVE" and v.operational():
                            v.fault("sync_lost", hold=True)

    def _on_nmt(self, can_id: int, data, timestamp: float) -> None:
        """NMT stop is the e-stop: the spool to its fail-safe position at once, latched as
        FAULT_DISABLED until a fault reset."""
        with self._lock:
            for v in self.valves:
                if v.node.nmt.state == "STOPPED":
                    v.u_held = 0.0
                    if not v.dsm.startswith("FAULT"):
                        v.dsm = "FAULT_DISABLED"

    # ------------------------------------------------------------------ SYNC
    def _on_sync(self, can_id: int, data, timestamp: float) -> None:
        if self._closed:
            return
        try:
            with self._lock:
                self._tick(data[0] if data else 0)
        except BaseException as err:  # kept for the owner: a dead node must show
            self.error = err
            warnings.warn(f"{self!r} stopped: {err}", RuntimeWarning, stacklevel=1)

    def _tick(self, counter: int) -> None:
        f = self.faults
        nxt = self.cycle + 1
        if f.sync_loss_at is not None and nxt >= f.sync_loss_at:
            self.syncs_ignored += 1
            return
        self._last_sync = time.monotonic()
        for v in self.valves:
            v.refresh_pdos()
        if self.cycle >= 0:
            u = sum(v.u_held for v in self.valves) / len(self.valves)
            m = self.plant.step(u * self.hydraulics.flow_factor(self.cycle))
            self.ticks += 1
        else:
            m = self.plant.measure()
        self.cycle = nxt
        if f.heartbeat_loss_at is not None and nxt == f.heartbeat_loss_at:
            self._target().node.nmt.stop_heartbeat()
        self._measure(m, counter=counter, send=True)
        for v in self.valves:
            v.latch()

    def _target(self) -> _Valve:
        node = self.faults.node
        return self.valves[0] if node is None else self.valve(node)

    def _measure(self, m, *, counter: int, send: bool) -> None:
        x, a, p, s = m.table_displacement, m.table_acceleration, m.load_pressure, m.spool
        u_mean = sum(v.u_held for v in self.valves) / len(self.valves)
        for i, v in enumerate(self.valves):
            vals = v.values
            full = v.full
            spool = s + (v.u_held - u_mean)  # a split shares the mean out unevenly
            raw = _int16(spool * full)
            if v.faults.spool_jam_at is not None and self.cycle >= v.faults.spool_jam_at:
                if v.jam_value is None:
                    v.jam_value = v.spool_raw
                raw = v.jam_value
            v.spool_raw = raw
            vals[(0x6301, 1)] = raw
            vals[(0x6350, 1)] = _int16(v.setpoint_raw - raw) if v.dsm == "ACTIVE" else 0
            vals[(0x3214, 0)] = _int16(p / v.scales[0x2112])
            if i == 0:
                vals[(0x3204, 0)] = _int16(x / v.scales[0x2110])
                vals[(0x320C, 0)] = _int16(a / v.scales[0x2111])
            vals[(0x2100, 0)] = counter
            if send:
                self._monitor(v, x)
                self._send_tpdos(v)

    def _monitor(self, v: _Valve, x: float) -> None:
        if v.dsm == "ACTIVE":
            dev = v.values[(0x6350, 1)]
            if v.deviation_on and abs(dev) > _DEVIATION_LIMIT:
                if v.deviation_since is None:
                    v.deviation_since = self.cycle * self.period
                elif self.cycle * self.period - v.deviation_since >= _DEVIATION_DELAY:
                    v.fault("spool_deviation", hold=True)
            else:
                v.deviation_since = None
            if self.hydraulics.beyond_stroke(x):
                v.fault("stroke_limit", hold=True)
        if self.hydraulics.supply_low and v.dsm in ("ACTIVE", "HOLD", "DISABLED"):
            v.fault("supply_low", hold=False)

    def _send_tpdos(self, v: _Valve) -> None:
        if not v.operational():
            return
        f = v.faults
        if f.stale_at is not None and self.cycle >= f.stale_at and v.last_tx:
            for cob, data in v.last_tx:
                self.network.send_message(cob, data)
            return
        sent = []
        for number in (1, 2):
            m = v.node.tpdo.map.get(number)
            if m is None or not m.enabled or not m.map:
                continue
            for var in m.map:
                key = (var.index, var.subindex)
                if key == (0x6041, 0):
                    var.raw = v.status_word()
                else:
                    var.raw = v.values.get(key, 0)
            m.transmit()
            sent.append((m.cob_id, bytes(m.data)))
        v.last_tx = sent


def _int16(x: float) -> int:
    r = round(x)
    return -32768 if r < -32768 else 32767 if r > 32767 else r
