"""CANopen servo valves (CiA 301 communication, CiA 408 fluid-power profile) behind the
:class:`~drivers.device.Device` interface, on the ``canopen`` package.

URL::

    canopen:INTERFACE:CHANNEL?node=N[,M...]&eds=PATH[&OPTIONS]

e.g. ``canopen:socketcan:can0?node=32&eds=valve.eds`` or, for the NBUT table's two X
actuators, ``node=32,33`` (one loop, both valves in the same SYNC cycle).

========================  ================================================================
``node``                  valve node-ID(s), 1 to 127; the first one carries the table's
                          transducers (analog inputs 0-1: displacement, acceleration)
``eds``                   the valves' EDS file (required)
``clock``                 ``realtime`` (default: the host's SYNC at the loop rate) or
                          ``lockstep`` (one SYNC per command: for simulated valves)
``rate``                  loop rate, Hz (default 1000): SYNC period, 0x1006
``split``                 setpoint weights per node, e.g. ``1.1,0.9`` (normalized to mean 1;
                          default equal)
``control_mode``          0x6043 value (default 2: spool position closed loop)
``heartbeat_ms``          producer heartbeat time written to 0x1017 (default 100)
``bitrate``, others       passed to ``can.Bus``
device options            ``open_timeout``, ``feedback_timeout``, ``ack_timeout``,
                          ``heartbeat_timeout``, ``max_bad_run`` and the monitor's, as for
                          every backend
========================  ================================================================

Life of a connection (docs/canopen.md cites every object from the valve manual):

1. NMT pre-operational; 0x1000 device type must be profile 408 and 0x1018 vendor/product
   those of the EDS; every object the driver uses must be in the EDS.
2. SDO configuration, every value read back and compared: SYNC COB-ID 0x1005, cycle
   period 0x1006, sync window 0x1007, SYNC counter overflow 0x1019, heartbeat 0x1017,
   device mode 0x6042 = 1 (setpoint via bus), control mode 0x6043, hold setpoint 0x6314,
   spool deviation monitoring 0x6351; PDO mapping written with canopen's PDO maps and read
   back (RPDO1: 0x6300:01; TPDO1: 0x6041, 0x6301:01, load pressure, SYNC echo; TPDO2 on the
   first node: table displacement and acceleration, SYNC echo); scaling read from the
   node (0x6311:01 spool 100 %, the transducers' scale objects).
3. NMT operational, control word to HOLD (the valve holds its spool at the hold setpoint).
4. Each cycle: RPDO setpoints, then the host's SYNC; each valve samples at the SYNC and
   answers with its TPDOs, applying the setpoint at the next SYNC (synchronous PDOs,
   transmission type 1). A TPDO missing from its cycle is a lost frame, one whose SYNC
   echo did not advance a stale one; a run of them latches a link fault.
5. Heartbeat consumer and EMCY consumer: a lost heartbeat or an EMCY faults the device
   (the EMCY code in the fault report); ``arm`` = control word ACTIVE, ``disarm`` = HOLD,
   ``estop`` = NMT stop, ``close`` = DISABLED and NMT pre-operational.

Bad configuration (an EDS lacking an object, another device type, a refused mapping, an
SDO abort or timeout, a value that does not read back) is one line naming the node, the
object index/sub-index and the problem; nothing is armed.
"""

from __future__ import annotations

import collections
import math
import queue
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.device import Device, DeviceState, FaultReport, Feedback
from drivers.errors import (
    DriverConnectionError,
    DriverError,
    DriverOwnedError,
    DriverStateError,
    DriverTimeoutError,
    DriverUrlError,
)
from drivers.registry import (
    as_float,
    as_int,
    bus_options,
    device_options,
    split_can_target,
)
from drivers.stats import DeviceStats

__all__ = [
    "OBJECTS",
    "PDO_LAYOUT",
    "SYNC_OVERFLOW",
    "pdo_layout",
    "pdo_struct",
    "od_variable",
    "needed_objects",
    "nodes_and_weights",
    "STATUS_STATES",
    "CONTROL_WORDS",
    "CanopenDevice",
    "open_canopen",
    "dsm_state",
    "device_state",
]

#: The objects the driver uses: name -> (index, sub-index, meaning). docs/canopen.md cites
#: each one from the valve manual (CiA 301 and CiA 408 objects) or names it the simulated
#: valve's own (0x2100-0x2112, manufacturer-specific).
OBJECTS: dict[str, tuple[int, int, str]] = {
    "device_type": (0x1000, 0, "device type"),
    "vendor": (0x1018, 1, "identity: vendor-ID"),
    "product": (0x1018, 2, "identity: product code"),
    "revision": (0x1018, 3, "identity: revision number"),
    "serial": (0x1018, 4, "identity: serial number"),
    "sync_cob_id": (0x1005, 0, "COB-ID SYNC"),
    "cycle_period": (0x1006, 0, "communication cycle period"),
    "sync_window": (0x1007, 0, "synchronous window length"),
    "heartbeat_time": (0x1017, 0, "producer heartbeat time"),
    "sync_overflow": (0x1019, 0, "synchronous counter overflow value"),
    "control_word": (0x6040, 0, "control word"),
    "status_word": (0x6041, 0, "status word"),
    "device_mode": (0x6042, 0, "device mode"),
    "control_mode": (0x6043, 0, "control mode"),
    "spool_setpoint": (0x6300, 1, "spool position setpoint"),
    "spool_actual": (0x6301, 1, "spool position actual value"),
    "spool_reference": (0x6311, 1, "spool position reference value (100 %)"),
    "spool_hold": (0x6314, 1, "spool position hold setpoint"),
    "deviation_monitor": (0x6351, 0, "spool position control deviation monitoring"),
    "displacement": (0x3204, 0, "analog input 0: table displacement"),
    "acceleration": (0x320C, 0, "analog input 1: table acceleration"),
    "pressure": (0x3214, 0, "analog input 2: load pressure"),
    "displacement_scale": (0x2110, 0, "analog input 0 scale (m per increment)"),
    "acceleration_scale": (0x2111, 0, "analog input 1 scale (m/s^2 per increment)"),
    "pressure_scale": (0x2112, 0, "analog input 2 scale (Pa per increment)"),
    "sync_echo": (0x2100, 0, "counter of the SYNC the sample was taken at"),
}
#: status word bits 3..0 (R M H D) -> CiA 408 device state machine state (the manual's
#: figure 19); 0b0000 is NOT_READY or FAULT_INIT
STATUS_STATES = {
    0b0000: "NOT_READY",
    0b1000: "INIT",
    0b1001: "DISABLED",
    0b1011: "HOLD",
    0b1111: "ACTIVE",
    0b0001: "FAULT_DISABLED",
    0b0011: "FAULT_HOLD",
    0b0111: "FAULT_REACTION",
}
#: control words (bits 3..0 R M H D; the manual's transitions TR2-TR7, TR10/TR11 reset)
CONTROL_WORDS = {"DISABLED": 0x0001, "HOLD": 0x0003, "ACTIVE": 0x0007, "RESET": 0x0009}
#: the SYNC counter runs 1..SYNC_OVERFLOW (0x1019)
SYNC_OVERFLOW = 240
#: the PDOs the driver configures (docs/canopen.md, "PDO mapping"): name -> (canopen map
#: number, COB-ID = base + node-ID, mapped objects in order); ``sync_echo`` only where the
#: EDS has it, TPDO2 (the table's transducers) on the first node only
PDO_LAYOUT: dict[str, tuple[int, int, tuple[str, ...]]] = {
    "RPDO1": (1, 0x200, ("spool_setpoint",)),
    "TPDO1": (1, 0x180, ("status_word", "spool_actual", "pressure", "sync_echo")),
    "TPDO2": (2, 0x280, ("displacement", "acceleration", "sync_echo")),
}
_NMT_STOPPED = 4
_NMT_OPERATIONAL = 5
_PDO_NAMES = {1: "TPDO1", 2: "TPDO2"}


def pdo_layout(
    node_id: int, *, primary: bool, echo: bool = True
) -> dict[str, tuple[list[str], int]]:
    """The PDOs the driver configures on node ``node_id``: name -> (object keys of
    :data:`OBJECTS`, COB-ID). ``primary``: the node with the table's transducers (TPDO2);
    ``echo``: the node has the SYNC echo object."""
    out = {}
    for name, (_, base, keys) in PDO_LAYOUT.items():
        if name == "TPDO2" and not primary:
            continue
        out[name] = ([k for k in keys if echo or k != "sync_echo"], base + node_id)
    return out


def needed_objects(primary: bool) -> list[str]:
    """The keys of :data:`OBJECTS` a node's EDS must have (the first node's also name the
    table's transducers)."""
    keys = [
        "device_type",
        "vendor",
        "product",
        "sync_cob_id",
        "cycle_period",
        "sync_window",
        "heartbeat_time",
        "sync_overflow",
        "control_word",
        "status_word",
        "device_mode",
        "control_mode",
        "spool_setpoint",
        "spool_actual",
        "spool_reference",
        "spool_hold",
        "pressure",
        "pressure_scale",
    ]
    if primary:
        keys += ["displacement", "acceleration", "displacement_scale", "acceleration_scale"]
    return keys


def nodes_and_weights(url: str, nodes, split) -> tuple[list[int], list[float]]:
    """Valve node-IDs (distinct, 1-127) and their setpoint weights normalized to mean 1."""
    nodes = [int(n) for n in nodes]
    if not nodes or any(not 1 <= n <= 127 for n in nodes) or len(set(nodes)) != len(nodes):
        raise DriverUrlError(f"{url}: node-IDs must be distinct whole numbers 1 to 127")
    weights = [1.0] * len(nodes) if split is None else [float(w) for w in split]
    if len(weights) != len(nodes) or not all(w > 0 and math.isfinite(w) for w in weights):
        raise DriverUrlError(
            f"{url}: split needs one positive weight per node ({len(nodes)} nodes)"
        )
    mean = sum(weights) / len(weights)
    return nodes, [w / mean for w in weights]


def dsm_state(status_word: int) -> str:
    """The CiA 408 device state of a status word (bits 3..0)."""
    return STATUS_STATES.get(status_word & 0xF, f"UNDEFINED_{status_word & 0xF:04b}")


def device_state(status_word: int, *, nmt_state: int | None = None) -> DeviceState:
    """The loop's :class:`DeviceState` for a CiA 408 status word (and NMT state)."""
    if nmt_state == _NMT_STOPPED:
        return DeviceState.ESTOP
    name = dsm_state(status_word)
    if name == "ACTIVE":
        return DeviceState.ARMED
    if name in ("DISABLED", "HOLD"):
        return DeviceState.DISARMED
    if name in ("NOT_READY", "INIT"):
        return DeviceState.BOOT
    return DeviceState.FAULT


@dataclass
class CanopenStats(DeviceStats):
    """:class:`~drivers.stats.DeviceStats` plus the SYNCs sent and the EMCYs received."""

    syncs: int = 0
    emcy: int = 0
    #: frames only a master sends (NMT, SYNC, our nodes' RPDO and SDO requests) that came
    #: from another sender: a second master on the bus
    other_master: int = 0


class _ConfigError(DriverConnectionError):
    """One line naming node, object and problem (raised while connecting)."""


@dataclass
class _Node:
    """One valve node as the driver configured it."""

    node_id: int
    remote: canopen.RemoteNode
    weight: float
    primary: bool
    #: decoders of the mapped TPDOs: cob id -> (map number, struct, names)
    decoders: dict
    rpdo_cob: int = 0
    rpdo_struct: struct.Struct | None = None
    spool_full: float = 16384.0
    scales: dict | None = None
    status_word: int = 0
    nmt_state: int | None = None
    heartbeat_at: float = 0.0
    heartbeat_lost: bool = False
    faulted: bool = False
    supply_low: bool = False
    #: what 0x1000 and 0x1018 read when configured (hexadecimal text)
    identity: dict | None = None
    #: this driver asked for ACTIVE (and has not confirmed HOLD/DISABLED since)
    enabled: bool = False
    #: SYNC count when this driver last confirmed the node out of ACTIVE
    disabled_at: int = -1
    #: the node went ACTIVE without this driver (reported once)
    foreign_active: bool = False


#: identifiers only a CANopen master sends (CiA 301 predefined connection set)
_NMT_COB, _SYNC_COB, _SDO_REQUEST = 0x000, 0x080, 0x600
#: s an opening driver listens for another master before it sends anything
_LISTEN = 0.02


def _master_frame(can_id: int, nodes) -> str:
    if can_id == _NMT_COB:
        return "NMT"
    if can_id == _SYNC_COB:
        return "SYNC"
    for n in nodes:
        if can_id == n.rpdo_cob:
            return f"node {n.node_id}'s RPDO"
        if can_id == _SDO_REQUEST + n.node_id:
            return f"node {n.node_id}'s SDO request"
    return "frame"


def _fmt_obj(index: int, sub: int) -> str:
    return f"0x{index:04X}:{sub:02X}"


class CanopenDevice(Device):
    """One loop over one or more CiA 408 valve nodes (see the module docstring).

    Parameters
    ----------
    interface, channel : str
        python-can interface and channel.
    nodes : sequence of int
        Valve node-IDs; the first carries the table's transducers.
    eds : str or Path
        The valves' EDS file.
    clock : {"realtime", "lockstep"}
    rate : float
        Loop rate (Hz).
    split : sequence of float, optional
        Setpoint weight per node (normalized to mean 1).
    control_mode : int
        Value for 0x6043.
    heartbeat_ms : int
        Producer heartbeat time for 0x1017.
    bus_options : dict, optional
        Passed to ``can.Bus``.
    url : str, optional
    **options
        The timeouts, ``max_bad_run`` (lost or stale PDOs in a row that latch a link
        fault) and ``monitor`` of :class:`~drivers.device.Device`; ``retry_interval`` is
        accepted for symmetry (SYNCs are never repeated: a SYNC is a tick).
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        *,
        nodes,
        eds,
        clock: str = "realtime",
        rate: float = 1000.0,
        split=None,
        control_mode: int = 2,
        heartbeat_ms: int = 100,
        bus_options: dict | None = None,
        url: str | None = None,
        **options,
    ):
        url = url or f"canopen:{interface}:{channel}"
        super().__init__(url, **options)
        if clock not in ("realtime", "lockstep"):
            raise DriverUrlError(f"{url}: clock must be realtime or lockstep, got {clock!r}")
        if not (rate > 0 and math.isfinite(rate)) or not 1 <= round(1e6 / rate) <= 0xFFFFFFFF:
            raise DriverUrlError(f"{url}: rate must be a positive number of Hz")
        self.interface, self.channel = interface, channel
        self.node_ids, self.weights = nodes_and_weights(url, nodes, split)
        self.eds = Path(eds)
        self.clock = clock
        self.period_us = round(1e6 / rate)
        self._period = self.period_us * 1e-6
        self.control_mode = int(control_mode)
        self.heartbeat_ms = int(heartbeat_ms)
        self.bus_options = dict(bus_options or {})
        # three producer periods at least: one late heartbeat is no loss
        self.heartbeat_timeout = max(self.heartbeat_timeout, 3e-3 * self.heartbeat_ms)
        self._stats = CanopenStats()
        self.network: canopen.Network | None = None
        self._nodes: list[_Node] = []
        self._rx: queue.SimpleQueue = queue.SimpleQueue()
        self._events: collections.deque = collections.deque()
        self._state: DeviceState | None = None
        self._sync_lock = threading.Lock()
        self._sync_thread: threading.Thread | None = None
        self._sync_stop = threading.Event()
        self._reset_cycle()

    def _reset_cycle(self) -> None:
        """The cycle bookkeeping of a new connection."""
        self._sync_count = -1  # cycle of the last SYNC sent
        self._sync_times: dict[int, float] = {}
        self._partial: dict[int, dict] = {}
        self._ready: collections.deque[Feedback] = collections.deque(maxlen=256)
        self._delivered = -1
        self._last_command: tuple[int, float] = (-1, 0.0)
        self._command_sent: dict[int, float] = {}
        self._newest_complete = -1
        self._bad_run = 0
        self._faults_seen = 0  # faults reported before the last timeout message

    # ------------------------------------------------------------------ lifecycle
    def _connect(self) -> None:
        if not self.eds.is_file():
            raise DriverUrlError(f"{self.url}: EDS file {str(self.eds)!r} does not exist")
        net = canopen.Network()
        try:
            net.connect(interface=self.interface, channel=self.channel, **self.bus_options)
        except Exception as err:  # python-can raises several types for a missing interface
            raise DriverConnectionError(
                f"{self.url}: cannot open CAN interface {self.interface!r} channel "
                f"{self.channel!r}: {err}"
            ) from err
        self.network = net
        # python-can never hands a bus its own frames back: every NMT command or SYNC that
        # arrives was sent by another master (CiA 408 has no ownership to refuse it with)
        self._masters: dict[int, list] = {}  # can id -> [count, first seen, last seen]
        self._masters_lock = threading.Lock()
        for cob in (_NMT_COB, _SYNC_COB):
            net.subscribe(cob, self._on_master_frame)

    def _on_master_frame(self, can_id: int, data, timestamp: float) -> None:
        # canopen's notifier thread: count (one writer), the loop thread reports
        now = time.monotonic()
        with self._masters_lock:
            seen = self._masters.get(can_id)
            if seen is None:
                self._masters[can_id] = [1, now, now]
                self._events.append(("master", can_id, None))
            else:
                seen[0] += 1
                seen[2] = now
        self._stats.other_master += 1

    def _other_master(self) -> str | None:
        """What shows another master on the bus, or None."""
        with self._masters_lock:
            masters = sorted((cid, list(v)) for cid, v in self._masters.items())
        if not masters:
            return None
        now = time.monotonic()
        seen = ", ".join(
            f"{_master_frame(cid, self._nodes)} 0x{cid:03X} x{v[0]} (last {now - v[2]:.2g} s ago)"
            for cid, v in masters
        )
        nodes = ", ".join(str(n) for n in self.node_ids)
        return (
            f"{self.url}: another CANopen master is on the bus ({seen}, from another sender); "
            f"CiA 408 has no ownership: both masters would command node {nodes}; stop the "
            "other controller first (docs/canopen.md, 'One master')"
        )

    def _greet(self) -> None:
        """Listen for another master, configure every node (read back), start them, run
        the first SYNC."""
        time.sleep(max(_LISTEN, 3 * self._period))  # a running master SYNCs every period
        other = self._other_master()
        if other is not None:
            raise DriverConnectionError(other)
        for i, node_id in enumerate(self.node_ids):
            self._nodes.append(self._configure(node_id, self.weights[i], primary=i == 0))
        for n in self._nodes:
            self._start(n)
        if self.clock == "realtime":
            self._sync_thread = threading.Thread(
                target=self._sync_producer, name=f"SYNC {self.url}", daemon=True
            )
            self._sync_thread.start()
        else:
            self._sync()
        self._first_feedback()

    def _disconnect(self) -> None:
        """Stop the SYNC; each valve to its fail-safe spool position (DISABLED) and NMT
        pre-operational (PDOs off); leave the bus."""
        self._sync_stop.set()
        if self._sync_thread is not None:
            self._sync_thread.join(timeout=2.0)
        for n in self._nodes:
            try:
                self._write_control(n, "DISABLED", check=False)
            except DriverError:
                pass
            try:
                n.remote.nmt.send_command(0x80)  # enter PRE-OPERATIONAL
            except Exception:  # the bus may be gone: closing is best effort
                pass
        self.network.disconnect()

    def _fail(self, node: int, what: str, err: Exception | None = None) -> _ConfigError:
        tail = ""
        if isinstance(err, SdoAbortedError):
            tail = f": SDO abort 0x{err.code:08X} ({_abort_text(err)})"
        elif isinstance(err, SdoCommunicationError):
            tail = f": no SDO answer within {canopen.sdo.SdoClient.RESPONSE_TIMEOUT:g} s ({err})"
        elif err is not None:
            tail = f": {err}"
        return _ConfigError(f"{self.url}: node {node}: {what}{tail}")

    def _od_var(self, remote, node_id: int, key: str):
        try:
            return od_variable(remote.object_dictionary, key)
        except KeyError:
            index, sub, meaning = OBJECTS[key]
            raise self._fail(
                node_id,
                f"the EDS {self.eds.name} lacks object {_fmt_obj(index, sub)} ({meaning}), "
                "which the driver needs",
            ) from None

    def _read(self, remote, node_id: int, key: str):
        index, sub, meaning = OBJECTS[key]
        var = self._od_var(remote, node_id, key)
        try:
            return var.decode_raw(remote.sdo.upload(index, sub))
        except (SdoAbortedError, SdoCommunicationError) as err:
            raise self._fail(node_id, f"reading {_fmt_obj(index, sub)} ({meaning})", err) from None

    def _write(self, remote, node_id: int, key: str, value) -> None:
        """SDO download, then upload and compare: a value that does not read back refuses
        the configuration."""
        index, sub, meaning = OBJECTS[key]
        var = self._od_var(remote, node_id, key)
        try:
            remote.sdo.download(index, sub, var.encode_raw(value))
        except (SdoAbortedError, SdoCommunicationError) as err:
            raise self._fail(
                node_id, f"writing {_fmt_obj(index, sub)} ({meaning}) = {value!r}", err
            ) from None
        back = self._read(remote, node_id, key)
        if back != value:
            raise self._fail(
                node_id,
                f"{_fmt_obj(index, sub)} ({meaning}) reads back {back!r} after writing "
                f"{value!r}: configuration refused",
            )

    def _configure(self, node_id: int, weight: float, *, primary: bool) -> _Node:
        """Check, configure and read back one node (docs/canopen.md); its :class:`_Node`."""
        try:
            remote = self.network.add_node(node_id, str(self.eds))
        except Exception as err:  # configparser / canopen parse errors
            raise DriverUrlError(f"{self.url}: EDS {self.eds}: cannot read it: {err}") from err
        self._check_eds(remote, node_id, primary)
        remote.sdo.RESPONSE_TIMEOUT = min(canopen.sdo.SdoClient.RESPONSE_TIMEOUT, self.open_timeout)
        remote.nmt.send_command(0x80)  # PRE-OPERATIONAL: configuration, no PDOs
        identity = self._check_identity(remote, node_id)
        # communication
        self._write(remote, node_id, "sync_cob_id", 0x80)
        self._write(remote, node_id, "cycle_period", self.period_us)
        self._write(remote, node_id, "sync_window", max(1, self.period_us * 8 // 10))
        self._write(remote, node_id, "sync_overflow", SYNC_OVERFLOW)
        self._write(remote, node_id, "heartbeat_time", self.heartbeat_ms)
        # the CiA 408 device: setpoint from the bus, spool control, safe hold setpoint
        self._write(remote, node_id, "device_mode", 1)
        self._write(remote, node_id, "control_mode", self.control_mode)
        self._write(remote, node_id, "spool_hold", 0)
        if "deviation_monitor" in _present(remote, ["deviation_monitor"]):
            self._write(remote, node_id, "deviation_monitor", 1)
        self._configure_pdos(remote, node_id, primary)
        node = _Node(
            node_id=node_id,
            remote=remote,
            weight=weight,
            primary=primary,
            decoders={},
            identity=identity,
        )
        self._read_scaling(node)
        for name in ("TPDO1", "TPDO2") if primary else ("TPDO1",):
            m = remote.tpdo[PDO_LAYOUT[name][0]]
            node.decoders[m.cob_id] = (PDO_LAYOUT[name][0], *_decoder(m))
        rpdo = remote.rpdo[1]
        node.rpdo_cob = rpdo.cob_id
        node.rpdo_struct = _decoder(rpdo)[0]
        return node

    def _check_eds(self, remote, node_id: int, primary: bool) -> None:
        """Every object and PDO object the driver uses must be in the EDS."""
        for key in needed_objects(primary):
            self._od_var(remote, node_id, key)
        for number in (0x1400, 0x1600, 0x1800, 0x1A00) + ((0x1801, 0x1A01) if primary else ()):
            if number not in remote.object_dictionary:
                raise self._fail(
                    node_id, f"the EDS {self.eds.name} lacks PDO object 0x{number:04X}"
                )

    def _check_identity(self, remote, node_id: int) -> dict:
        """0x1000 must say CiA 408; 0x1018 vendor and product must be the EDS's. Returns
        what the node reported (0x1000, 0x1018 vendor, product and, where the EDS has them,
        revision and serial number), hexadecimal text."""
        dtype = self._read(remote, node_id, "device_type")
        if dtype & 0xFFFF != 408:
            raise self._fail(
                node_id,
                f"0x1000:00 (device type) is 0x{dtype:08X}: profile {dtype & 0xFFFF}, not "
                "CiA 408 (fluid power)",
            )
        info = remote.object_dictionary.device_information
        for key, want in (("vendor", info.vendor_number), ("product", info.product_number)):
            got = self._read(remote, node_id, key)
            if want is not None and got != want:
                index, sub, meaning = OBJECTS[key]
                raise self._fail(
                    node_id,
                    f"{_fmt_obj(index, sub)} ({meaning}) is 0x{got:08X}, the EDS "
                    f"{self.eds.name} says 0x{want:08X}: another device",
                )
        identity = {"node": node_id, "device_type": f"0x{dtype:08X}"}
        for key in ("vendor", "product", "revision", "serial"):
            if key in ("vendor", "product") or key in _present(remote, [key]):
                identity[key] = f"0x{self._read(remote, node_id, key):08X}"
        return identity

    def _configure_pdos(self, remote, node_id: int, primary: bool) -> None:
        """The PDO maps of :func:`pdo_layout`, written through canopen's maps, read back
        and compared."""
        layout = pdo_layout(node_id, primary=primary, echo=bool(_present(remote, ["sync_echo"])))
        maps = {"RPDO1": remote.rpdo[1], "TPDO1": remote.tpdo[1]}
        if primary:
            maps["TPDO2"] = remote.tpdo[2]
        elif 2 in remote.tpdo.map:
            self._map(remote, node_id, remote.tpdo[2], [], 0x280 + node_id, enabled=False)
        for name, pdo_map in maps.items():
            self._map(remote, node_id, pdo_map, *layout[name])
        remote.tpdo.read()
        remote.rpdo.read()
        for name, pdo_map in maps.items():
            self._check_map(node_id, pdo_map, *layout[name])

    def _read_scaling(self, node: _Node) -> None:
        """The spool's 100 % and the transducers' scales, from the node."""
        remote, node_id = node.remote, node.node_id
        full = self._read(remote, node_id, "spool_reference")
        if not full > 0:
            raise self._fail(node_id, f"0x6311:01 (spool reference value) is {full}: not > 0")
        node.spool_full = float(full)
        node.scales = {"pressure": self._scale(remote, node_id, "pressure_scale")}
        if node.primary:
            node.scales["displacement"] = self._scale(remote, node_id, "displacement_scale")
            node.scales["acceleration"] = self._scale(remote, node_id, "acceleration_scale")
            if self.monitor is not None and self.monitor.resolution is None:
                self.monitor.resolution = node.scales["displacement"]

    def _scale(self, remote, node_id: int, key: str) -> float:
        v = float(self._read(remote, node_id, key))
        if not (v > 0 and math.isfinite(v)):
            index, sub, meaning = OBJECTS[key]
            raise self._fail(node_id, f"{_fmt_obj(index, sub)} ({meaning}) is {v}: not > 0")
        return v

    def _map(self, remote, node_id, pdo_map, keys, cob_id, *, enabled=True) -> None:
        pdo_map.clear()
        for key in keys:
            index, sub, meaning = OBJECTS[key]
            var = self._od_var(remote, node_id, key)
            if not var.pdo_mappable:
                raise self._fail(
                    node_id,
                    f"{_fmt_obj(index, sub)} ({meaning}) is not PDO-mappable in the EDS "
                    f"{self.eds.name}",
                )
            pdo_map.add_variable(index, sub)
        pdo_map.cob_id = cob_id
        pdo_map.trans_type = 1  # synchronous: TPDO sampled at every SYNC, RPDO acts at the next
        pdo_map.enabled = enabled
        try:
            pdo_map.save()
        except (SdoAbortedError, SdoCommunicationError) as err:
            what = ", ".join(_fmt_obj(*OBJECTS[k][:2]) for k in keys) or "nothing"
            raise self._fail(
                node_id,
                f"PDO 0x{pdo_map.map_array.od.index:04X} refused the mapping of {what}",
                err,
            ) from None

    def _check_map(self, node_id, pdo_map, keys, cob_id) -> None:
        want = [OBJECTS[k][:2] for k in keys]
        got = [(v.index, v.subindex) for v in pdo_map.map]
        where = f"0x{pdo_map.map_array.od.index:04X}"
        if got != want or pdo_map.cob_id != cob_id or not pdo_map.enabled:
            raise self._fail(
                node_id,
                f"PDO {where} reads back mapping {[_fmt_obj(*g) for g in got]}, COB-ID "
                f"0x{pdo_map.cob_id or 0:03X}, {'enabled' if pdo_map.enabled else 'disabled'} "
                f"after configuring {[_fmt_obj(*w) for w in want]}, 0x{cob_id:03X}: "
                "configuration refused",
            )
        if pdo_map.trans_type != 1:
            raise self._fail(
                node_id,
                f"PDO {where} transmission type reads back {pdo_map.trans_type}, not 1 "
                "(synchronous): configuration refused",
            )

    def _start(self, n: _Node) -> None:
        remote = n.remote
        net = self.network

        def on_heartbeat(state: int, node=n) -> None:
            node.heartbeat_at = time.monotonic()
            node.nmt_state = state

        remote.nmt.add_heartbeat_callback(on_heartbeat)
        remote.emcy.add_callback(lambda entry, node=n: self._events.append(("emcy", node, entry)))
        for cob in n.decoders:
            net.subscribe(cob, self._on_pdo)
        for cob in (n.rpdo_cob, _SDO_REQUEST + n.node_id):  # only a master sends these
            net.subscribe(cob, self._on_master_frame)
        remote.nmt.send_command(0x01)  # START: OPERATIONAL
        deadline = time.monotonic() + self.open_timeout
        while n.nmt_state != _NMT_OPERATIONAL:
            if time.monotonic() > deadline:
                raise self._fail(
                    n.node_id,
                    f"no heartbeat saying OPERATIONAL within {self.open_timeout:g} s of NMT "
                    f"start (0x1017 = {self.heartbeat_ms} ms)",
                )
            time.sleep(1e-3)
        n.heartbeat_at = time.monotonic()
        self._write_control(n, "HOLD")

    def _first_feedback(self) -> None:
        try:
            fb = self._wait(self._sync_count, self.open_timeout)
        except DriverTimeoutError as err:
            raise DriverConnectionError(f"{self.url}: {err}") from None
        self._ready.appendleft(fb)
        self._delivered = fb.cycle - 1

    # ------------------------------------------------------------------ SYNC
    def _sync(self) -> int:
        """Send the next SYNC (with its counter); returns its cycle."""
        with self._sync_lock:
            k = self._sync_count + 1
            self._sync_count = k
            self._sync_times[k] = time.monotonic()
            if len(self._sync_times) > 512:
                for c in [c for c in self._sync_times if c < k - 256]:
                    del self._sync_times[c]
            self.network.send_message(0x80, bytes((k % SYNC_OVERFLOW + 1,)))
        self._stats.syncs += 1
        self._stats.tx_frames += 1
        return k

    def _sync_producer(self) -> None:
        t0 = time.monotonic()
        k = 0
        period = self._period
        stop = self._sync_stop
        while not stop.is_set():
            k += 1
            deadline = t0 + k * period
            now = time.monotonic()
            if now < deadline:
                if deadline - now > 6e-4:
                    stop.wait(deadline - now - 5e-4)
                while time.monotonic() < deadline:
                    pass
            elif now - deadline > 100 * period:  # the process was stopped: no burst
                k += int((now - deadline) / period)
                continue
            try:
                self._sync()
            except Exception:  # the bus went away while closing
                return

    # ------------------------------------------------------------------ receiving
    def _on_pdo(self, can_id: int, data, timestamp: float) -> None:
        # canopen's notifier thread: hand over, decode on the loop thread
        self._rx.put((can_id, bytes(data), time.monotonic()))

    def _cycle_of(self, echo: int | None, t: float) -> int:
        k = self._sync_count
        if echo is None:
            return k
        # the newest SYNC whose counter is echo, at or before the newest sent
        return k - ((k % SYNC_OVERFLOW + 1 - echo) % SYNC_OVERFLOW)

    def _bad(self, n: int = 1) -> None:
        self._bad_run += n
        st = self._stats
        st.bad_run = self._bad_run
        st.longest_bad_run = max(st.longest_bad_run, self._bad_run)
        if self.max_bad_run and self._bad_run >= self.max_bad_run and self._link_fault is None:
            self._latch_link_fault()

    def _latch_link_fault(self) -> None:
        st = self._stats
        self._link_fault = self._report(
            FaultReport(
                "driver",
                "LINK_ERRORS",
                self._sync_count,
                st.bad_run,
                (
                    f"link fault: {st.bad_run} bad PDOs in a row (lost {st.lost}, late {st.late}, "
                    f"stale {st.stale} since the device was opened); the valves were set to "
                    "zero. Check the cable and the bus termination, then reset the device"
                ),
                time.monotonic(),
            )
        )
        self._hold_all()

    def _hold_all(self) -> None:
        """A loop that cannot trust its feedback must not keep the valves open."""
        for n in self._nodes:
            try:
                self._send_setpoint(n, 0.0)
            except Exception:  # best effort on a failing bus
                pass

    def _handle(self, item) -> None:
        can_id, data, t = item
        st = self._stats
        for n in self._nodes:
            dec = n.decoders.get(can_id)
            if dec is not None:
                break
        else:
            st.foreign += 1
            return
        number, layout, names = dec
        st.rx_frames += 1
        if len(data) != layout.size:
            st.corrupted += 1
            self._bad()
            return
        values = dict(zip(names, layout.unpack(data), strict=True))
        echo = values.get("sync_echo")
        cycle = self._cycle_of(echo, t)
        parts = self._partial.get(cycle)
        if cycle <= self._delivered or (parts is not None and (n.node_id, number) in parts):
            st.stale += 1
            self._report(
                FaultReport(
                    "driver",
                    "STALE_FEEDBACK",
                    self._sync_count,
                    echo or 0,
                    f"node {n.node_id}: {_PDO_NAMES[number]} sample counter {echo} is of "
                    f"cycle {cycle}, already received (SYNC {self._sync_count} sent)",
                    t,
                )
            )
            self._bad()
            return
        if parts is None:
            parts = self._partial[cycle] = {}
        parts[(n.node_id, number)] = values
        if number == 1:
            n.status_word = values["status_word"]
            if (
                not n.enabled
                and not n.foreign_active
                and cycle > n.disabled_at
                and dsm_state(n.status_word) == "ACTIVE"
            ):
                n.foreign_active = True
                self._on_foreign_active(n)
        if len(parts) == self._expected:
            del self._partial[cycle]
            self._complete(cycle, parts, t)
        for c in [c for c in self._partial if c < cycle - 1]:
            missing = self._expected - len(self._partial.pop(c))
            st.lost += missing
            st.feedback_incomplete += 1
            self._bad(missing)

    def _complete(self, cycle: int, parts: dict, t: float) -> None:
        st = self._stats
        for c in [c for c in self._partial if c < cycle]:
            missing = self._expected - len(self._partial.pop(c))
            st.lost += missing
            st.feedback_incomplete += 1
            self._bad(missing)
        self._bad_run = 0
        st.bad_run = 0
        self._newest_complete = max(self._newest_complete, cycle)
        spool = pressure = 0.0
        states = []
        saturated = False
        x = a = 0.0
        for n in self._nodes:
            v1 = parts[(n.node_id, 1)]
            spool += v1["spool_actual"] / n.spool_full / n.weight
            pressure += v1["pressure"] * n.scales["pressure"]
            states.append(
                DeviceState.FAULT
                if n.faulted or n.heartbeat_lost
                else device_state(v1["status_word"], nmt_state=n.nmt_state)
            )
            saturated |= bool(v1["status_word"] & 0x0400)  # bit 10: limit touched
            if n.primary:
                v2 = parts[(n.node_id, 2)]
                x = v2["displacement"] * n.scales["displacement"]
                a = v2["acceleration"] * n.scales["acceleration"]
        k = len(self._nodes)
        state = _combine(states)
        u_prev = self._last_command
        sent = self._command_sent.pop(cycle - 1, None)
        sync_t = self._sync_times.get(cycle)
        held = (
            state == DeviceState.ARMED
            and self.clock == "realtime"
            and (sent is None or (sync_t is not None and sent > sync_t))
        )
        refused = state != DeviceState.ARMED and u_prev[0] == cycle - 1 and u_prev[1] != 0.0
        if held:
            st.commands_held += 1
        if refused:
            st.commands_refused += 1
        fb = Feedback(
            cycle,
            cycle * self._period,
            x,
            a,
            pressure / k,
            spool / k,
            state,
            saturated,
            refused,
            held,
            any(n.faulted and n.supply_low for n in self._nodes),
            t,
        )
        self._state = state
        ready = self._ready
        if ready and ready[-1].cycle >= cycle:
            return
        if len(ready) == ready.maxlen:
            st.feedback_skipped += 1
        ready.append(fb)
        self._check_plausibility(fb, self._period)

    def _events_and_heartbeats(self) -> None:
        events = self._events
        while events:
            kind, n, entry = events.popleft()
            if kind == "emcy":
                self._on_emcy(n, entry)
            elif kind == "master":
                self._on_second_master(n)
        now = time.monotonic()
        for n in self._nodes:
            if not n.heartbeat_lost and now - n.heartbeat_at > self.heartbeat_timeout:
                n.heartbeat_lost = True
                self._state = DeviceState.FAULT
                self._report(
                    FaultReport(
                        "device",
                        "HEARTBEAT_LOST",
                        self._sync_count,
                        self.heartbeat_ms,
                        f"node {n.node_id}: heartbeat lost (none for {now - n.heartbeat_at:.3g}"
                        f" s; producer time 0x1017 = {self.heartbeat_ms} ms)",
                        now,
                    )
                )
                self._hold_all()

    def _on_second_master(self, can_id: int) -> None:
        """The first frame of a kind from another master: reported; while armed a link
        fault (the valves hold: whose setpoints they follow is unknown)."""
        message = self._other_master() or f"{self.url}: another CANopen master"
        report = self._report(
            FaultReport(
                "driver",
                "SECOND_MASTER",
                self._sync_count,
                can_id,
                message.split(": ", 1)[1],
                time.monotonic(),
            )
        )
        if self._state == DeviceState.ARMED and self._link_fault is None:
            self._link_fault = report
            self._hold_all()

    def _on_foreign_active(self, n: _Node) -> None:
        """A node ACTIVE that this driver did not enable: another master wrote its
        control word (seen even where its frames are not: a gateway, a second segment)."""
        report = self._report(
            FaultReport(
                "driver",
                "SECOND_MASTER",
                self._sync_count,
                n.status_word,
                f"node {n.node_id} is ACTIVE (status word 0x{n.status_word:04X}) though this "
                "controller did not enable it: another master wrote its control word",
                time.monotonic(),
            )
        )
        if self._link_fault is None:
            self._link_fault = report
        self._hold_all()

    def _on_emcy(self, n: _Node, entry) -> None:
        self._stats.emcy += 1
        if entry.code & 0xFF00 == 0:
            return  # error reset: the fault state ends with the device's reset
        n.faulted = True
        n.supply_low = entry.code & 0xFF00 == 0x9000  # external error: the hydraulic supply
        self._state = DeviceState.FAULT
        desc = entry.get_desc() or "unclassified"
        self._report(
            FaultReport(
                "device",
                f"EMCY_{entry.code:04X}",
                self._sync_count,
                entry.register,
                (
                    f"node {n.node_id}: EMCY 0x{entry.code:04X} ({desc}), error register "
                    f"0x{entry.register:02X}, data {entry.data.hex()}"
                ),
                time.monotonic(),
            )
        )

    def _drain(self, timeout: float) -> bool:
        """Handle one received PDO (waiting up to ``timeout``) and the rest queued."""
        try:
            item = self._rx.get(timeout=max(timeout, 0.0)) if timeout > 0 else self._rx.get_nowait()
        except queue.Empty:
            self._events_and_heartbeats()
            return False
        self._handle(item)
        for _ in range(10_000):
            try:
                item = self._rx.get_nowait()
            except queue.Empty:
                break
            self._handle(item)
        self._events_and_heartbeats()
        return True

    def _wait(self, cycle: int | None, timeout: float) -> Feedback:
        deadline = time.monotonic() + timeout
        while True:
            if self._link_fault is not None:
                self._raise_if_link_fault()
            fb = self._take(cycle)
            if fb is not None:
                return fb
            left = deadline - time.monotonic()
            if left <= 0:
                what = "new feedback" if cycle is None else f"feedback for cycle {cycle}"
                missing = self._missing(cycle)
                raise DriverTimeoutError(
                    f"{self.url}: no {what} within {timeout:g} s ({missing}; device "
                    f"{self._state.name if self._state is not None else 'silent'}"
                    f"{self._new_device_fault()})"
                )
            self._drain(min(left, 0.05))

    def _new_device_fault(self) -> str:
        """``; <message>`` of the newest device fault not named in a timeout yet (the cause
        of a silence: an EMCY 0x8100 after the SYNC stopped reaching a node), else ``""``."""
        with self._fault_lock:
            kept = list(self._faults)
            new = min(self._faults_reported - self._faults_seen, len(kept))
            self._faults_seen = self._faults_reported
        recent = kept[len(kept) - new :]
        device = [f for f in recent if f.source == "device"]
        return f"; {device[-1].message}" if device else ""

    def _missing(self, cycle: int | None) -> str:
        c = self._sync_count if cycle is None else cycle
        parts = self._partial.get(c, {})
        want = [(n.node_id, m) for n in self._nodes for m in ((1, 2) if n.primary else (1,))]
        lost = [f"node {i} {_PDO_NAMES[m]}" for i, m in want if (i, m) not in parts]
        return f"SYNC {c}: missing {', '.join(lost)}" if lost else f"SYNC {c}: complete"

    def _take(self, cycle: int | None) -> Feedback | None:
        ready = self._ready
        while ready:
            fb = ready[0]
            if fb.cycle <= self._delivered:
                ready.popleft()
                continue
            if cycle is not None and self.clock == "lockstep" and fb.cycle < cycle:
                ready.popleft()
                self._stats.feedback_skipped += 1
                continue
            if self.clock == "realtime" or cycle is None:
                newest = ready[-1]
                self._stats.feedback_skipped += len(ready) - 1
                ready.clear()
                fb = newest
            else:
                ready.popleft()
            self._delivered = fb.cycle
            return fb
        return None

    # ------------------------------------------------------------------ the cycle
    def _send_setpoint(self, n: _Node, u: float) -> None:
        raw = round(u * n.weight * n.spool_full)
        raw = max(-32768, min(32767, raw))
        self.network.send_message(n.rpdo_cob, n.rpdo_struct.pack(raw))
        self._stats.tx_frames += 1

    def send_command(self, cycle: int, u: float) -> None:
        u = self._command_value(cycle, u)
        for n in self._nodes:
            self._send_setpoint(n, u)
        self._last_command = (int(cycle), u)
        self._command_sent[int(cycle)] = time.monotonic()
        if len(self._command_sent) > 64:
            for c in [c for c in self._command_sent if c < cycle - 32]:
                del self._command_sent[c]
        if self.clock == "lockstep" and (
            cycle >= self._sync_count or self._newest_complete < self._sync_count
        ):
            # command k makes tick k+1; a command for a cycle the valves are already past
            # (the tick after a request) acts at the next SYNC, as a real valve's RPDO,
            # unless the newest SYNC's feedback never came: then the loop needs a tick
            self._sync()

    def recv_feedback(self, cycle: int | None = None, *, timeout: float | None = None) -> Feedback:
        self._check_open()
        return self._wait(cycle, self.feedback_timeout if timeout is None else timeout)

    def poll(self, timeout: float = 0.0) -> int:
        self._check_open()
        n = 0
        while self._drain(timeout if n == 0 else 0.0):
            n += 1
            if n > 10_000:
                break
        return n

    # ------------------------------------------------------------------ requests
    def _write_control(self, n: _Node, name: str, *, check: bool = True) -> None:
        index, sub, meaning = OBJECTS["control_word"]
        if name == "ACTIVE":
            n.enabled = True  # before the write: a TPDO may say ACTIVE before it returns
        try:
            n.remote.sdo.download(index, sub, struct.pack("<H", CONTROL_WORDS[name]))
        except (SdoAbortedError, SdoCommunicationError) as err:
            raise DriverStateError(
                f"{self.url}: node {n.node_id}: writing {_fmt_obj(index, sub)} ({meaning}) "
                f"for {name}: {err}"
            ) from None
        if not check:
            return
        want = {"HOLD": "HOLD", "ACTIVE": "ACTIVE", "DISABLED": "DISABLED", "RESET": "DISABLED"}
        deadline = time.monotonic() + self.ack_timeout
        while True:
            status = self._status(n)
            if dsm_state(status) == want[name]:
                n.status_word = status
                if name != "ACTIVE":
                    # TPDOs of later SYNCs must not say ACTIVE unless we enable it again
                    n.enabled, n.disabled_at = False, self._sync_count
                return
            if time.monotonic() > deadline:
                raise DriverStateError(
                    f"{self.url}: node {n.node_id} refused {name}: status word 0x{status:04X} "
                    f"({dsm_state(status)})"
                )
            time.sleep(1e-3)

    def _status(self, n: _Node) -> int:
        index, sub, meaning = OBJECTS["status_word"]
        try:
            return struct.unpack("<H", n.remote.sdo.upload(index, sub)[:2])[0]
        except (SdoAbortedError, SdoCommunicationError) as err:
            raise DriverTimeoutError(
                f"{self.url}: node {n.node_id}: reading {_fmt_obj(index, sub)} ({meaning}): {err}"
            ) from None

    def _tick_after_request(self) -> None:
        """Lockstep: one SYNC, and its feedback in, so that the next feedback shows the new
        state."""
        if self.clock != "lockstep":
            return
        k = self._sync()
        deadline = time.monotonic() + self.ack_timeout
        while not (self._ready and self._ready[-1].cycle >= k):
            left = deadline - time.monotonic()
            if left <= 0 or self._link_fault is not None:
                return  # recv_feedback reports it
            self._drain(min(left, 0.05))

    def arm(self, *, timeout: float | None = None) -> None:
        self._check_open()
        self._raise_if_link_fault()
        self.poll()
        other = self._other_master()
        if other is None and any(n.foreign_active for n in self._nodes):
            other = f"{self.url}: " + next(
                (f.message for f in reversed(self.faults) if f.code == "SECOND_MASTER"),
                "a node went ACTIVE without this controller: another master",
            )
        if other is not None:
            raise DriverOwnedError(other)
        bad = [n for n in self._nodes if n.faulted or n.heartbeat_lost]
        if bad:
            why = self._faults[-1].message if self._faults else "fault"
            raise DriverStateError(
                f"{self.url}: device refused ARM: node {bad[0].node_id} in FAULT ({why})"
            )
        armed = []
        try:
            for n in self._nodes:
                self._write_control(n, "ACTIVE")
                armed.append(n)
        except DriverError:
            for n in armed:
                try:
                    self._write_control(n, "HOLD", check=False)
                except DriverError:
                    pass
            raise
        self._tick_after_request()
        if self.monitor is not None:
            self.monitor.reset()

    def disarm(self, *, timeout: float | None = None) -> None:
        self._check_open()
        errors = []
        for n in self._nodes:
            try:
                self._send_setpoint(n, 0.0)
                if not (n.faulted or n.heartbeat_lost):
                    self._write_control(n, "HOLD")
            except DriverError as err:
                errors.append(err)
        self._tick_after_request()
        if errors:
            raise errors[0]

    def reset(self, *, timeout: float | None = None) -> None:
        self._check_open()
        self.poll()
        for n in self._nodes:
            if n.nmt_state != _NMT_OPERATIONAL:
                n.remote.nmt.send_command(0x01)  # START (after an NMT stop: the e-stop)
                deadline = time.monotonic() + self.ack_timeout + 3e-3 * self.heartbeat_ms
                while n.nmt_state != _NMT_OPERATIONAL:
                    if time.monotonic() > deadline:
                        raise DriverTimeoutError(
                            f"{self.url}: node {n.node_id}: no heartbeat saying OPERATIONAL "
                            "after NMT start"
                        )
                    time.sleep(1e-3)
            self._write_control(n, "DISABLED", check=False)
            self._write_control(n, "RESET")
            self._write_control(n, "HOLD")
            n.faulted = False
            if n.heartbeat_lost and time.monotonic() - n.heartbeat_at < self.heartbeat_timeout:
                n.heartbeat_lost = False
        self._link_fault = None
        self._bad_run = 0
        self._stats.bad_run = 0
        self._state = DeviceState.DISARMED
        self._tick_after_request()

    def estop(self, *, timeout: float = 0.2) -> bool:
        """NMT stop to every valve (one frame each: any thread may send it); True once every
        heartbeat says STOPPED."""
        if self._closed or not self._opened:
            raise DriverStateError(f"{self.url}: device is not open")
        for n in self._nodes:
            n.remote.nmt.send_command(0x02)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(n.nmt_state == _NMT_STOPPED for n in self._nodes):
                self._state = DeviceState.ESTOP
                self._report(
                    FaultReport(
                        "device", "ESTOP", self._sync_count, 0, "NMT stop", time.monotonic()
                    )
                )
                return True
            time.sleep(1e-3)
        return False

    # ------------------------------------------------------------------ status
    @property
    def state(self) -> DeviceState | None:
        return self._state

    @property
    def period(self) -> float:
        return self._period

    @property
    def lockstep(self) -> bool:
        return self.clock == "lockstep"

    @property
    def online(self) -> bool:
        now = time.monotonic()
        return bool(self._nodes) and all(
            now - n.heartbeat_at <= self.heartbeat_timeout for n in self._nodes
        )

    @property
    def stats(self) -> CanopenStats:
        return self._stats

    @property
    def nodes(self) -> tuple[int, ...]:
        return tuple(self.node_ids)

    @property
    def identity(self) -> dict:
        """CiA 301 identity of every valve node as read when configured: 0x1000 device type
        and 0x1018 vendor-ID, product code and, where the EDS has them, revision and serial
        number."""
        return {
            "protocol": "CANopen CiA 301 / CiA 408",
            "eds": self.eds.name,
            "nodes": [dict(n.identity or {}) for n in self._nodes],
        }

    def node_status(self, node_id: int) -> str:
        """The CiA 408 state of a node as of its last TPDO (for consoles and tests)."""
        for n in self._nodes:
            if n.node_id == node_id:
                return dsm_state(n.status_word)
        raise KeyError(node_id)

    @property
    def _expected(self) -> int:
        """PDOs per complete cycle."""
        return sum(len(n.decoders) for n in self._nodes)


def _combine(states: list[DeviceState]) -> DeviceState:
    for s in (DeviceState.ESTOP, DeviceState.FAULT, DeviceState.BOOT, DeviceState.DISARMED):
        if s in states:
            return s
    return DeviceState.ARMED


def _present(remote, keys) -> list[str]:
    out = []
    od = remote.object_dictionary
    for key in keys:
        index, sub, _ = OBJECTS[key]
        if index in od:
            obj = od[index]
            if isinstance(obj, canopen.objectdictionary.ODVariable) or sub in obj:
                out.append(key)
    return out


_STRUCT_CODES = {
    canopen.objectdictionary.INTEGER8: "b",
    canopen.objectdictionary.INTEGER16: "h",
    canopen.objectdictionary.INTEGER32: "i",
    canopen.objectdictionary.UNSIGNED8: "B",
    canopen.objectdictionary.UNSIGNED16: "H",
    canopen.objectdictionary.UNSIGNED32: "I",
    canopen.objectdictionary.REAL32: "f",
}
_KEY_OF = {(i, s): k for k, (i, s, _) in OBJECTS.items()}


def od_variable(od, key: str):
    """The entry of ``OBJECTS[key]`` in an object dictionary (``canopen.import_od``).

    Raises
    ------
    KeyError
        If the dictionary lacks it.
    """
    index, sub, _ = OBJECTS[key]
    obj = od[index]
    return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]


def pdo_struct(od, keys) -> struct.Struct:
    """The little-endian layout of a PDO mapping ``keys`` (of :data:`OBJECTS`, in order),
    with the data types the object dictionary ``od`` gives them."""
    return struct.Struct("<" + "".join(_STRUCT_CODES[od_variable(od, k).data_type] for k in keys))


def _decoder(pdo_map) -> tuple[struct.Struct, tuple[str, ...]]:
    """A struct for a byte-aligned PDO map, taken from canopen's configured map (its
    variables' offsets, lengths and data types)."""
    fmt, names, offset = "<", [], 0
    for var in pdo_map.map:
        if var.offset != offset or var.length % 8:
            raise DriverConnectionError(
                f"PDO 0x{pdo_map.map_array.od.index:04X}: {var.name} is not byte-aligned"
            )
        fmt += _STRUCT_CODES[var.od.data_type]
        names.append(_KEY_OF.get((var.index, var.subindex), var.name))
        offset += var.length
    return struct.Struct(fmt), tuple(names)


_ABORT_TEXT = {
    0x05040000: "SDO protocol timed out",
    0x06010000: "unsupported access to an object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed the PDO length",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000022: "data cannot be transferred or stored because of the present device state",
}


def _abort_text(err: SdoAbortedError) -> str:
    return _ABORT_TEXT.get(err.code, "see CiA 301 abort codes")


# ---------------------------------------------------------------------------- URL


def canopen_options(u, opts: dict) -> dict:
    """Pop the ``canopen:`` options from ``opts`` (a URL's query) into keywords of
    :class:`CanopenDevice` (the nodes and EDS included)."""
    if "node" not in opts:
        raise u.error("option node is required (the valve node-ID, e.g. node=32 or node=32,33)")
    try:
        nodes = [int(x, 0) for x in opts.pop("node").split(",")]
    except ValueError:
        raise u.error("option node: expected node-IDs such as 32 or 32,33") from None
    kw = device_options(u, opts)
    kw["nodes"] = nodes
    if "eds" in opts:
        kw["eds"] = opts.pop("eds")
    if "clock" in opts:
        kw["clock"] = opts.pop("clock")
    if "rate" in opts:
        kw["rate"] = as_float(u, "rate", opts.pop("rate"), positive=True)
    if "split" in opts:
        try:
            kw["split"] = [float(x) for x in opts.pop("split").split(",")]
        except ValueError:
            raise u.error("option split: expected weights such as 1,1 or 1.1,0.9") from None
    if "control_mode" in opts:
        kw["control_mode"] = as_int(u, "control_mode", opts.pop("control_mode"), minimum=0)
    if "heartbeat_ms" in opts:
        kw["heartbeat_ms"] = as_int(u, "heartbeat_ms", opts.pop("heartbeat_ms"), minimum=1)
    return kw


def open_canopen(u, overrides: dict) -> CanopenDevice:
    """The ``canopen:`` backend: configure the valve node(s) and return the open device."""
    interface, channel = split_can_target(u)
    opts = dict(u.options)
    kw = canopen_options(u, opts)
    if "eds" not in kw:
        raise u.error("option eds is required (the valves' EDS file)")
    kw.update(overrides)
    try:
        dev = CanopenDevice(interface, channel, bus_options=bus_options(opts), url=u.url, **kw)
    except DriverUrlError as err:
        raise u.error(str(err).split(": ", 1)[-1]) from None
    return dev.open()
