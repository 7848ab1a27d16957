"""The own protocol's run in a capture (docs/protocol.md): the node's frames checked
(length, CRC-8, rolling counters), the cycles unwrapped, a row per loop command with the
feedback it answered.

Ownership (docs/protocol.md, "Ownership"): a capture of a bus with two controllers holds
both; a run starts only at an ARM the device accepted (an OWNER frame names its owner and
nonce), takes that session's commands only, and each controller's counters are checked
on their own."""

from __future__ import annotations

import numpy as np

from drivers.device import DeviceState
from drivers.protocol import (
    COMMAND,
    CONTROL,
    CRC8_TABLE,
    MAX_NODE,
    SESSION_MASK,
    FaultCode,
    ProtocolIds,
    Request,
)
from stsi_hil.capture.files import Capture, CaptureError
from stsi_hil.capture.frames import (
    BusRun,
    armed_stretches,
    decode_signals,
    enum_name,
    latest_before,
    loop_commands,
    newest_of_cycle,
    pick_stretch,
    signal_values,
    unwrap_counters,
)

__all__ = ["own_protocol_run"]


def _own_frames(cap: Capture, ids: ProtocolIds) -> dict[str, np.ndarray]:
    """Frame indices of each message of node ``ids``, after the length, CRC-8 and
    rolling-counter checks."""
    idx = np.nonzero(np.isin(cap.ids, sorted(ids.by_id)))[0]
    if not np.isin(cap.ids[idx], sorted(ids.device)).any():
        raise CaptureError(_no_feedback(cap, ids))
    short = idx[cap.dlc[idx] != 8]
    if short.size:
        i = int(short[0])
        raise CaptureError(
            f"{cap.where(i)}: {ids.by_id[int(cap.ids[i])].name} with {int(cap.dlc[i])} data "
            "bytes; the protocol's frames have 8"
        )
    cid, d = cap.ids[idx], cap.data[idx]
    table = np.asarray(CRC8_TABLE, dtype=np.uint8)
    c = table[0xFF ^ ((cid >> 8) & 0xFF)]
    c = table[c ^ (cid & 0xFF).astype(np.uint8)]
    for k in range(7):
        c = table[c ^ d[:, k]]
    c ^= 0xFF
    bad = np.nonzero(c != d[:, 7])[0]
    if bad.size:
        b = int(bad[0])
        raise CaptureError(
            f"{cap.where(int(idx[b]))}: {ids.by_id[int(cid[b])].name}: CRC-8 "
            f"0x{int(d[b, 7]):02X} does not match identifier and data (0x{int(c[b]):02X}): "
            "a damaged frame"
        )
    out = {m.name: idx[cid == ids[m.name]] for m in ids.by_id.values()}
    _check_counters(cap, ids, out)
    return out


def _no_feedback(cap: Capture, ids: ProtocolIds) -> str:
    """No feedback of node ``ids``: say whose there is."""
    head = f"{cap.path}: no feedback frames of own-protocol node {ids.node} ({ids!r})"
    for n in range(1, MAX_NODE + 1):
        other = ProtocolIds(n)
        hit = np.nonzero(np.isin(cap.ids, sorted(other.device)))[0]
        if hit.size:
            i = int(hit[0])
            return (
                f"{head}; {cap.where(i).split(': ', 1)[1]} is node {n}'s "
                f"{other.by_id[int(cap.ids[i])].name} (give node={n})"
            )
    sync = np.nonzero(cap.ids == 0x080)[0]
    if sync.size:
        return f"{head}; {cap.where(int(sync[0])).split(': ', 1)[1]} is a CANopen SYNC"
    return head


def _check_counters(cap: Capture, ids: ProtocolIds, frames: dict[str, np.ndarray]) -> None:
    """Every sender counts each identifier's frames mod 16: a capture that lacks a frame
    or holds one twice is refused. A controller that connects again starts its counters
    at 0 with a PING: its CONTROL and COMMAND sequences may restart there."""
    control = frames["CONTROL"]
    if control.size:
        req = decode_signals(cap, control, CONTROL)["request"]
        restarts = control[((cap.data[control, 6] >> 4) == 0) & (req == int(Request.PING))]
    else:
        restarts = control
    for name, every in frames.items():
        for idx in _by_sender(cap, name, every):
            _check_sequence(cap, ids, name, idx, restarts)


def _by_sender(cap: Capture, name: str, idx: np.ndarray) -> list[np.ndarray]:
    """The frames of ``idx`` by sender: a controller's CONTROL frames by owner id, its
    COMMAND frames by session (each controller counts its own frames)."""
    if name == "CONTROL":
        key = cap.data[idx, 2].astype(np.int64) | cap.data[idx, 3].astype(np.int64) << 8
    elif name == "COMMAND":
        key = cap.data[idx, 5].astype(np.int64) | (cap.data[idx, 6] & 0x0F).astype(np.int64) << 8
    else:
        return [idx]
    return [idx[key == k] for k in np.unique(key)]


def _check_sequence(
    cap: Capture, ids: ProtocolIds, name: str, idx: np.ndarray, restarts: np.ndarray
) -> None:
    if idx.size >= 2:
        c = (cap.data[idx, 6] >> 4).astype(np.int64)
        d = (c[1:] - c[:-1]) % 16
        bad = d != 1
        if ids.by_id[ids[name]].sender == "CONTROLLER" and restarts.size:
            first = np.searchsorted(idx, restarts)  # first frame at or after each PING
            excused = np.zeros(idx.size, bool)
            excused[first[first < idx.size]] = True
            bad &= ~(excused[1:] & (c[1:] == 0))
        if bad.any():
            j = int(np.nonzero(bad)[0][0]) + 1
            gap = int(d[j - 1])
            why = (
                "the same counter again: a frame held twice"
                if gap == 0
                else f"{gap - 1} frame(s) missing from the capture"
                if gap < 8
                else "an old frame out of order"
            )
            raise CaptureError(
                f"{cap.where(int(idx[j]))}: {name} rolling counter {c[j]} after "
                f"{c[j - 1]}: {why}; a capture must hold every frame of the run"
            )


def own_protocol_run(
    cap: Capture, ids: ProtocolIds | None = None, *, run: int | None = None
) -> BusRun:
    """The run of own-protocol node ``ids`` (default node 1) in a capture.

    Parameters
    ----------
    cap : Capture
    ids : ProtocolIds, optional
    run : int, optional
        Which armed run (1-based) when the capture holds several.

    Raises
    ------
    CaptureError
        No feedback of that node, a damaged frame, a counter gap, no loop cycles.
    """
    ids = ids or ProtocolIds()
    fr = _own_frames(cap, ids)
    dec = {name: decode_signals(cap, fr[name], ids.by_id[ids[name]]) for name in fr}
    if not fr["COMMAND"].size or not fr["FEEDBACK_HYDRAULIC"].size:
        raise CaptureError(
            f"{cap.path}: no valve commands or no hydraulic feedback of own-protocol node "
            f"{ids.node}: no loop ran"
        )
    cycles = _own_cycles(fr, dec)
    rows, start, end = _own_stretch(cap, fr, dec, cycles, run)
    bus = _own_rows(cap, ids, fr, dec, cycles, rows)
    _own_events(bus, fr, dec, cycles, start, end)
    return bus


def _own_stretch(cap: Capture, fr: dict, dec: dict, cycles: dict, run: int | None):
    """The loop commands of the armed stretch asked for (from the first that answers
    ARMED feedback) and the stretch's frame range."""
    hyd = dec["FEEDBACK_HYDRAULIC"]
    cmd_idx, cmd_cycle = fr["COMMAND"], cycles["COMMAND"]
    # only a lockstep driver repeats a command (its feedback did not come); in real time a
    # second command for a cycle is the controller running on its last sample
    lockstep = dec["HEARTBEAT"]["lockstep"]
    repeats = bool(lockstep[-1]) if lockstep.size else True

    arm, stop, sessions = _accepted_arms(fr, dec)
    session_of = dict(zip(arm.tolist(), sessions, strict=True))

    def rows_of(start: int, end: int):
        sel = np.nonzero((cmd_idx > start) & (cmd_idx < end))[0]
        session = session_of.get(start)
        if session is not None:  # that ARM's controller's commands, no other's
            sel = sel[dec["COMMAND"]["session"][sel] == session]
        u = dec["COMMAND"]["valve_command"][sel]
        sel = sel[loop_commands(cmd_cycle[sel], u, retransmissions=repeats)]
        h = newest_of_cycle(
            dec["FEEDBACK_HYDRAULIC"]["cycle"],
            fr["FEEDBACK_HYDRAULIC"],
            cmd_cycle[sel] & 0xFF,
            cmd_idx[sel],
            len(cap),
        )
        state = hyd["state"][np.maximum(h, 0)]
        armed = np.nonzero((h >= 0) & (state == int(DeviceState.ARMED)))[0]
        return sel[armed[0] :] if armed.size else None

    return pick_stretch(cap, armed_stretches(len(cap), arm, stop), rows_of, run)


def _accepted_arms(fr: dict, dec: dict) -> tuple[np.ndarray, np.ndarray, list[int | None]]:
    """The ARMs the device accepted (an OWNER frame after one names its owner and nonce),
    the stops that count (an e-stop from anyone, a DISARM from the owner) and each arm's
    session. A capture without OWNER frames (a device from before ownership): every ARM
    and stop, sessions unknown."""
    ctl, own = dec["CONTROL"], dec["OWNER"]
    req, at = ctl["request"], fr["CONTROL"]
    is_arm = req == int(Request.ARM)
    is_stop = (req == int(Request.DISARM)) | (req == int(Request.ESTOP))
    if not fr["OWNER"].size:
        return at[is_arm], at[is_stop], [None] * int(is_arm.sum())
    own_at = fr["OWNER"]
    arms, sessions, owners = [], [], []
    for k in np.nonzero(is_arm)[0]:
        later = own_at > at[k]
        if np.any(later & (own["owner"] == ctl["owner"][k]) & (own["nonce"] == ctl["nonce"][k])):
            arms.append(int(at[k]))
            sessions.append(int(ctl["nonce"][k]) & SESSION_MASK)
            owners.append(int(ctl["owner"][k]))
    stops = []
    for k in np.nonzero(is_stop)[0]:
        before = [o for a, o in zip(arms, owners, strict=True) if a < at[k]]
        if req[k] == int(Request.ESTOP) or (before and ctl["owner"][k] == before[-1]):
            stops.append(int(at[k]))
    return np.asarray(arms, dtype=np.int64), np.asarray(stops, dtype=np.int64), sessions


def _own_rows(cap: Capture, ids: ProtocolIds, fr: dict, dec: dict, cycles: dict, rows) -> BusRun:
    """The rows: each loop command with the newest feedback of its cycle before it."""
    c, at = cycles["COMMAND"][rows], fr["COMMAND"][rows]
    n_all = len(cap)
    mot, hyd = dec["FEEDBACK_MOTION"], dec["FEEDBACK_HYDRAULIC"]
    m = newest_of_cycle(mot["cycle"], fr["FEEDBACK_MOTION"], c & 0xFF, at, n_all)
    h = newest_of_cycle(hyd["cycle"], fr["FEEDBACK_HYDRAULIC"], c & 0xFF, at, n_all)
    missing = np.nonzero((m < 0) | (h < 0))[0]
    if missing.size:
        i = int(missing[0])
        raise CaptureError(
            f"{cap.where(int(at[i]))}: the command answers cycle {int(c[i])}, whose feedback "
            "the capture does not hold"
        )
    hb = dec["HEARTBEAT"]
    sig = COMMAND.signals["valve_command"]
    bus = BusRun(
        protocol="stsi",
        description=f"own protocol node {ids.node}",
        period=float(np.median(hb["period"])) if hb["period"].size else 0.0,
        lockstep=bool(hb["lockstep"][-1]) if hb["lockstep"].size else None,
        cycle=c,
        command=dec["COMMAND"]["valve_command"][rows],
        command_step=sig.scale,
        command_raw=signal_values(cap.words[at], sig, raw=True),
        raw_range=(sig.raw_min, sig.raw_max),
        table_displacement=mot["table_displacement"][m],
        table_acceleration=mot["table_acceleration"][m],
        load_pressure=hyd["load_pressure"][h],
        spool=hyd["spool"][h],
        device_state=hyd["state"][h],
        frame=at,
    )
    if bus.lockstep is False:  # a lockstep driver takes its numbers from the device
        _numbering(bus, cycles["FEEDBACK_HYDRAULIC"][h])
    return bus


def _numbering(bus: BusRun, device_cycle: np.ndarray) -> None:
    """Real time: an event where the controller's cycle numbers leave the device's own
    count (from its heartbeats, every 100 ms) by half the 8-bit window or more: the device
    discards those commands as out of sequence (the driver projects the cycle from the
    elapsed time, and a device that stalled with the host breaks that projection)."""
    off = np.nonzero(np.abs(bus.cycle - device_cycle) >= 128)[0]
    if off.size:
        k = int(off[0])
        bus.events.append(
            (
                k,
                "warning",
                f"the controller numbers the device's cycle {int(device_cycle[k])} as "
                f"{int(bus.cycle[k])} ({int(bus.cycle[k] - device_cycle[k]):+d}): the device "
                "takes such commands for another cycle and holds its previous one",
            )
        )


def _own_cycles(fr: dict, dec: dict) -> dict[str, np.ndarray]:
    """Full cycle numbers: the commands' as the controller numbered them (their 16-bit
    cycles unwrapped), the heartbeats', fault reports' and feedback frames' as the device
    counts (16-bit cycles unwrapped; each feedback's 8-bit one nearest the newest of
    them). A command answers the newest feedback whose low 8 bits it carries, whatever
    the high bits: the controller reconstructs those itself (docs/protocol.md, "Cycle")."""
    out = {"COMMAND": unwrap_counters(dec["COMMAND"]["cycle"], 16)}
    names16 = ("HEARTBEAT", "FAULT")
    idx16 = np.concatenate([fr[n] for n in names16])
    order = np.argsort(idx16, kind="stable")
    full = np.empty(idx16.size, dtype=np.int64)
    full[order] = unwrap_counters(np.concatenate([dec[n]["cycle"] for n in names16])[order], 16)
    out["HEARTBEAT"], out["FAULT"] = full[: fr["HEARTBEAT"].size], full[fr["HEARTBEAT"].size :]
    for n in ("FEEDBACK_MOTION", "FEEDBACK_HYDRAULIC"):
        c8 = dec[n]["cycle"]
        if not full.size:
            out[n] = c8.astype(np.int64)
            continue
        ref = full[order][np.maximum(latest_before(idx16[order], fr[n]), 0)]
        out[n] = ref + (c8 - ref + 128) % 256 - 128
    return out


def _own_events(bus: BusRun, fr: dict, dec: dict, cycles: dict, start: int, end: int) -> None:
    """Device faults of the run (FAULT frames; a heartbeat's fault code whose FAULT frame
    is not in the capture), at the first row after them."""
    flt, hb = dec["FAULT"], dec["HEARTBEAT"]
    seen = set()
    for j, i in enumerate(fr["FAULT"]):
        if not start <= i < end:
            continue
        code = int(flt["fault_code"][j])
        seen.add(code)
        bus.events.append(
            (
                int(np.searchsorted(bus.frame, i)),
                "device_fault",
                f"device fault {enum_name(FaultCode, code)} at cycle "
                f"{int(cycles['FAULT'][j])} (detail {int(flt['detail'][j])}), now "
                f"{enum_name(DeviceState, int(flt['state'][j]))}",
            )
        )
    inside = (fr["HEARTBEAT"] >= start) & (fr["HEARTBEAT"] < end)
    for code in sorted({int(c) for c in hb["fault_code"][inside]} - seen - {0}):
        i = int(fr["HEARTBEAT"][np.nonzero(inside & (hb["fault_code"] == code))[0][0]])
        bus.events.append(
            (
                int(np.searchsorted(bus.frame, i)),
                "device_fault",
                f"device reports {enum_name(FaultCode, code)}",
            )
        )
    bus.events.sort(key=lambda e: e[0])
