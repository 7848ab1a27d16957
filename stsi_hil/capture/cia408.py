"""A CANopen (CiA 408) valve run in a capture (docs/canopen.md): SYNCs numbered and
checked for gaps, TPDOs decoded with the driver's mapping and the EDS's data types and
placed in their SYNC by the echoed counter, a row per setpoint a SYNC latched."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import canopen
import numpy as np

from drivers.canopen_device import (
    OBJECTS,
    PDO_LAYOUT,
    SYNC_OVERFLOW,
    device_state,
    od_variable,
    pdo_layout,
    pdo_struct,
)
from drivers.device import DeviceState
from stsi_hil.capture.files import Capture, CaptureError
from stsi_hil.capture.frames import (
    BusRun,
    armed_stretches,
    latest_before,
    loop_commands,
    pick_stretch,
)
from stsi_hil.capture.setup import BusSetup

__all__ = ["canopen_run"]

_NMT_STOPPED = 4  # the NMT state byte of a node's heartbeat: STOPPED
#: struct codes of the mapped data types -> numpy's
_NUMPY_OF = {"b": "i1", "h": "i2", "i": "i4", "B": "u1", "H": "u2", "I": "u4", "f": "f4"}
#: expedited SDO: download request (client) and upload response (server) command bytes
_SDO_DOWNLOAD = (0x2F, 0x2B, 0x27, 0x23, 0x22)
_SDO_UPLOAD_ANSWER = (0x4F, 0x4B, 0x47, 0x43, 0x42)


def _pdo_values(cap: Capture, idx: np.ndarray, fmt: struct.Struct, keys) -> dict:
    """The mapped values of many PDOs (numpy reads the struct's layout)."""
    dtype = np.dtype([(k, "<" + _NUMPY_OF[c]) for k, c in zip(keys, fmt.format[1:], strict=True)])
    block = np.ascontiguousarray(cap.data[idx, : fmt.size])
    rec = block.view(dtype).ravel()
    return {k: rec[k].astype(np.float64 if rec[k].dtype.kind == "f" else np.int64) for k in keys}


def _sdo(cap: Capture, node: int, *, before: int):
    """Expedited SDO traffic of ``node`` before frame ``before``: ``(downloads,
    uploads)``, each ``{(index, sub): [(frame, 4 data bytes), ...]}``."""
    out = []
    for cob, commands in ((0x600 + node, _SDO_DOWNLOAD), (0x580 + node, _SDO_UPLOAD_ANSWER)):
        found: dict[tuple[int, int], list] = {}
        idx = np.nonzero((cap.ids == cob) & (cap.dlc == 8))[0]
        for i in idx[idx < before]:
            d = cap.data[i]
            if int(d[0]) in commands:
                key = (int(d[1]) | int(d[2]) << 8, int(d[3]))
                found.setdefault(key, []).append((int(i), bytes(d[4:8])))
        out.append(found)
    return out[0], out[1]


def _od_real(od, key: str) -> float:
    """An object's EDS default as the node sends it (REAL32 values through float32)."""
    var = od_variable(od, key)
    v = float(var.default)
    if var.data_type == canopen.objectdictionary.REAL32:
        v = struct.unpack("<f", struct.pack("<f", v))[0]
    return v


@dataclass
class _Pdo:
    """One TPDO of one node through the capture, a cycle at most once."""

    cycle: np.ndarray  #: SYNC cycle of each sample, increasing
    frame: np.ndarray  #: its frame
    values: dict  #: mapped values in increments
    stale: np.ndarray  #: frames that repeated a cycle already received
    at: np.ndarray | None = None  #: position of each complete cycle (set by _complete)

    def of(self, key: str, k: np.ndarray) -> np.ndarray:
        """``key`` at complete-cycle positions ``k``."""
        return self.values[key][self.at[k]]


@dataclass
class _Node:
    node_id: int
    weight: float
    primary: bool
    full: float  #: increments of 100 % spool (0x6311:01)
    scales: dict  #: SI per increment of the analog inputs
    pdos: dict  #: "TPDO1" (and "TPDO2" on the first node) -> _Pdo


def canopen_run(cap: Capture, setup: BusSetup, *, run: int | None = None) -> BusRun:
    """The run of CANopen valve node(s) ``setup.nodes`` in a capture.

    Raises
    ------
    CaptureError
        No SYNC or TPDO, a SYNC missing (counter gap), a PDO of another mapping, no
        loop cycles.
    """
    try:
        od = canopen.import_od(str(setup.eds), setup.nodes[0])
    except Exception as err:  # configparser / canopen parse errors
        raise CaptureError(f"{setup.eds}: cannot read the EDS: {err}") from None
    sync = np.nonzero(cap.ids == 0x080)[0]
    if not sync.size:
        raise CaptureError(f"{cap.path}: no CANopen SYNC (0x080): not a CANopen run")
    counter = _sync_counters(cap, sync)
    nodes = [_co_node(cap, od, setup, k, sync, counter) for k in range(len(setup.nodes))]
    comp_cycle, comp_frame, at_cycle = _complete(nodes)
    primary = nodes[0]
    rpdo, raw, answered, latch = _setpoints(cap, od, primary.node_id, sync, comp_cycle, comp_frame)
    states = _co_states(cap, nodes, comp_cycle, comp_frame)

    def rows_of(start: int, end: int):
        sel = np.nonzero((latch < end) & (rpdo > start) & (answered >= 0))[0]
        sel = sel[loop_commands(answered[sel], raw[sel], retransmissions=False)]
        ok = states[at_cycle[answered[sel]]] == int(DeviceState.ARMED)
        first = np.nonzero(ok)[0]
        return sel[first[0] :] if first.size else None

    arm, stop = _co_requests(cap, primary.node_id)
    rows, start, end = pick_stretch(cap, armed_stretches(len(cap), arm, stop), rows_of, run)
    k = at_cycle[answered[rows]]  # positions in the complete-cycle arrays
    t2 = primary.pdos["TPDO2"]
    # as the driver combines them: spool and load pressure the mean of the nodes
    spool = sum(n.pdos["TPDO1"].of("spool_actual", k) / n.full / n.weight for n in nodes)
    pressure = sum(n.pdos["TPDO1"].of("pressure", k) * n.scales["pressure"] for n in nodes)
    gain = primary.weight * primary.full
    plural = "s" if len(nodes) > 1 else ""
    bus = BusRun(
        protocol="canopen",
        description=f"CANopen node{plural} {', '.join(str(n.node_id) for n in nodes)}",
        period=_co_period(cap, primary.node_id, start, setup.rate),
        lockstep=setup.lockstep,
        cycle=answered[rows],
        command=raw[rows] / gain,
        command_step=1.0 / gain,
        command_raw=raw[rows],
        raw_range=(-32768, 32767),
        table_displacement=t2.of("displacement", k) * primary.scales["displacement"],
        table_acceleration=t2.of("acceleration", k) * primary.scales["acceleration"],
        load_pressure=pressure / len(nodes),
        spool=spool / len(nodes),
        device_state=states[k],
        frame=rpdo[rows],
    )
    _co_events(cap, bus, nodes, start, end)
    return bus


def _setpoints(cap: Capture, od, node_id: int, sync, comp_cycle, comp_frame):
    """The first node's setpoints a SYNC latched (a valve's synchronous RPDO acts at the
    next SYNC; one overwritten before it never acted): their frames, increments, the
    cycle each answers (the newest complete one before it; -1 none) and the latching
    SYNC's frame."""
    keys = list(PDO_LAYOUT["RPDO1"][2])
    rpdo = np.nonzero(cap.ids == PDO_LAYOUT["RPDO1"][1] + node_id)[0]
    fmt = pdo_struct(od, keys)
    _check_length(cap, rpdo, fmt.size, f"node {node_id} RPDO1 ({_objects(keys)})")
    raw = _pdo_values(cap, rpdo, fmt, keys)["spool_setpoint"]
    order = np.argsort(comp_frame, kind="stable")
    answered = np.full(rpdo.size, -1, dtype=np.int64)
    if order.size:
        newest = np.maximum.accumulate(comp_cycle[order])
        pos = latest_before(comp_frame[order], rpdo)
        answered = np.where(pos >= 0, newest[np.maximum(pos, 0)], -1)
    nxt = np.searchsorted(sync, rpdo)
    latch = np.where(nxt < sync.size, sync[np.minimum(nxt, sync.size - 1)], len(cap))
    overwritten = latch > np.append(rpdo[1:], len(cap))
    latch[overwritten] = len(cap)  # never acted: outside every stretch
    return rpdo, raw, answered, latch


def _objects(keys) -> str:
    return ", ".join(f"0x{OBJECTS[k][0]:04X}:{OBJECTS[k][1]:02X}" for k in keys)


def _check_length(cap: Capture, idx: np.ndarray, size: int, what: str) -> None:
    bad = idx[cap.dlc[idx] != size]
    if bad.size:
        i = int(bad[0])
        raise CaptureError(
            f"{cap.where(i)}: {what} has {int(cap.dlc[i])} data bytes, the mapping {size}: "
            "another PDO mapping (give the EDS the run used)"
        )


def _sync_counters(cap: Capture, sync: np.ndarray) -> np.ndarray | None:
    """The SYNC counters (1..240), checked for gaps; None if the SYNCs carry none."""
    if not np.all(cap.dlc[sync] == 1):
        return None
    c = cap.data[sync, 0].astype(np.int64)
    bad = np.nonzero(c[1:] != c[:-1] % SYNC_OVERFLOW + 1)[0]
    if bad.size:
        j = int(bad[0]) + 1
        raise CaptureError(
            f"{cap.where(int(sync[j]))}: SYNC counter {c[j]} after {c[j - 1]}: a SYNC is "
            "missing from the capture (a capture must hold every frame of the run)"
        )
    return c


def _co_node(cap, od, setup, k: int, sync: np.ndarray, counter) -> _Node:
    """One node's TPDOs (decoded, placed in their SYNC cycle) and scaling."""
    node_id = setup.nodes[k]
    primary = k == 0
    echo = True
    try:
        od_variable(od, "sync_echo")
    except KeyError:
        echo = False
    layout = pdo_layout(node_id, primary=primary, echo=echo)
    ups = _sdo(cap, node_id, before=len(cap))[1]

    def scale(key: str, fmt: str) -> float:
        got = ups.get(OBJECTS[key][:2])
        return (
            struct.unpack(fmt, got[-1][1][: struct.calcsize(fmt)])[0] if got else _od_real(od, key)
        )

    node = _Node(
        node_id,
        setup.weights[k],
        primary,
        float(scale("spool_reference", "<h")),
        {"pressure": scale("pressure_scale", "<f")},
        pdos={},
    )
    if primary:
        node.scales["displacement"] = scale("displacement_scale", "<f")
        node.scales["acceleration"] = scale("acceleration_scale", "<f")
    for name in ("TPDO1", "TPDO2") if primary else ("TPDO1",):
        keys, cob = layout[name]
        idx = np.nonzero(cap.ids == cob)[0]
        if not idx.size:
            raise CaptureError(_no_tpdo(cap, node_id, name, cob))
        fmt = pdo_struct(od, keys)
        _check_length(cap, idx, fmt.size, f"node {node_id} {name} ({_objects(keys)})")
        values = _pdo_values(cap, idx, fmt, keys)
        s = latest_before(sync, idx)
        if echo and counter is not None:
            back = (counter[np.maximum(s, 0)] - values["sync_echo"]) % SYNC_OVERFLOW
            cycle = s - back
        else:
            cycle = s
        keep = cycle >= 0
        idx, cycle = idx[keep], cycle[keep]
        values = {key: v[keep] for key, v in values.items()}
        # a repeat of a cycle already received is stale (an old sample sent again)
        _, first = np.unique(cycle, return_index=True)
        first.sort()
        stale = np.setdiff1d(np.arange(cycle.size), first)
        node.pdos[name] = _Pdo(
            cycle[first], idx[first], {key: v[first] for key, v in values.items()}, idx[stale]
        )
    return node


def _no_tpdo(cap: Capture, node_id: int, name: str, cob: int) -> str:
    base = cob - node_id
    found = np.unique(cap.ids[(cap.ids > base) & (cap.ids <= base + 127)] - base).tolist()
    hint = f"; the capture has {name}s of node(s) {', '.join(map(str, found))}" if found else ""
    return f"{cap.path}: no {name} (0x{cob:03X}) of CANopen node {node_id}{hint}"


def _complete(nodes: list[_Node]):
    """Cycles for which every node's TPDOs are there: their cycles, the frame that
    completed each, and a map cycle -> position (-1 for incomplete ones)."""
    pdos = [p for n in nodes for p in n.pdos.values()]
    common = pdos[0].cycle
    for p in pdos[1:]:
        common = np.intersect1d(common, p.cycle)
    frame = np.zeros(common.size, dtype=np.int64)
    for p in pdos:
        p.at = np.searchsorted(p.cycle, common)
        frame = np.maximum(frame, p.frame[p.at])
    at_cycle = np.full(int(common.max()) + 2 if common.size else 1, -1, dtype=np.int64)
    at_cycle[common] = np.arange(common.size)
    return common, frame, at_cycle


def _co_states(cap, nodes, comp_cycle, comp_frame) -> np.ndarray:
    """The loop's DeviceState of each complete cycle: the worst of the nodes', each from
    its status word and NMT state (heartbeats) through the driver's own mapping."""
    by_status = np.array([int(device_state(w)) for w in range(16)], dtype=np.int64)
    stopped = int(device_state(0, nmt_state=_NMT_STOPPED))
    order = (DeviceState.ESTOP, DeviceState.FAULT, DeviceState.BOOT, DeviceState.DISARMED)
    rank = np.full(8, len(order), dtype=np.int64)  # ARMED ranks last
    for r, st in enumerate(order):
        rank[int(st)] = r
    worst = np.full(comp_cycle.size, int(DeviceState.ARMED), dtype=np.int64)
    for n in nodes:
        st = by_status[n.pdos["TPDO1"].of("status_word", np.arange(comp_cycle.size)) & 0xF]
        hb = np.nonzero((cap.ids == 0x700 + n.node_id) & (cap.dlc >= 1))[0]
        if hb.size:
            pos = latest_before(hb, comp_frame)
            nmt = np.where(pos >= 0, cap.data[hb[np.maximum(pos, 0)], 0] & 0x7F, -1)
            st = np.where(nmt == _NMT_STOPPED, stopped, st)
        worst = np.where(rank[st] < rank[worst], st, worst)
    return worst


def _co_requests(cap: Capture, node_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames that arm the loop (the control word written ACTIVE) and that end it (written
    anything else, an NMT stop or pre-operational) for the first node."""
    cob = 0x600 + node_id
    sdo = np.nonzero((cap.ids == cob) & (cap.dlc == 8))[0]
    d = cap.data[sdo]
    cw = sdo[
        np.isin(d[:, 0], _SDO_DOWNLOAD) & (d[:, 1] == 0x40) & (d[:, 2] == 0x60) & (d[:, 3] == 0)
    ]
    value = cap.data[cw, 4]
    arm = cw[(value & 0x7) == 0x7]
    stop = cw[(value & 0x7) != 0x7]
    nmt = np.nonzero((cap.ids == 0) & (cap.dlc >= 2))[0]
    dn = cap.data[nmt]
    nmt_stop = nmt[np.isin(dn[:, 0], (0x02, 0x80, 0x81, 0x82)) & np.isin(dn[:, 1], (0, node_id))]
    return arm, np.sort(np.concatenate((stop, nmt_stop)))


def _co_period(cap: Capture, node_id: int, start: int, rate: float | None) -> float:
    """The loop period: the communication cycle period written to 0x1006 in the capture,
    else the URL's rate; 0 when neither says (the test profile's rate is taken)."""
    downloads = _sdo(cap, node_id, before=start + 1)[0].get(OBJECTS["cycle_period"][:2])
    if downloads:
        return int.from_bytes(downloads[-1][1], "little") * 1e-6
    return 1.0 / rate if rate else 0.0


def _co_events(cap: Capture, bus: BusRun, nodes: list[_Node], start: int, end: int) -> None:
    """EMCYs (the driver's words) and stale TPDOs of the run, at the first row after."""
    for n in nodes:
        idx = np.nonzero((cap.ids == 0x080 + n.node_id) & (cap.dlc == 8))[0]
        for i in idx[(idx >= start) & (idx < end)]:
            d = bytes(cap.data[i])
            code = int.from_bytes(d[:2], "little")
            if code & 0xFF00 == 0:
                continue  # error reset
            desc = canopen.emcy.EmcyError(code, d[2], d[3:8], 0.0).get_desc() or "unclassified"
            bus.events.append(
                (
                    int(np.searchsorted(bus.frame, i)),
                    "device_fault",
                    f"node {n.node_id}: EMCY 0x{code:04X} ({desc}), error register "
                    f"0x{d[2]:02X}, data {d[3:8].hex()}",
                )
            )
        for name, pdo in n.pdos.items():
            stale = pdo.stale[(pdo.stale >= start) & (pdo.stale < end)]
            if stale.size:
                bus.events.append(
                    (
                        int(np.searchsorted(bus.frame, stale[0])),
                        "stale_feedback",
                        f"node {n.node_id}: {stale.size} {name}(s) of a cycle already "
                        f"received (stale samples), the first {cap.where(int(stale[0])).split(': ', 1)[1]}",
                    )
                )
    bus.events.sort(key=lambda e: e[0])
