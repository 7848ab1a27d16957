"""What was on the bus: the protocol, node(s), EDS and rate of a run, from its device
URL (the grammar of :mod:`drivers.registry`) or found in the capture."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.canopen_device import canopen_options, nodes_and_weights
from drivers.protocol import MAX_NODE, ProtocolIds
from drivers.registry import parse_url, protocol_ids
from sim_backend.canopen_node import EDS_PATH
from stsi_hil.capture.files import Capture, CaptureError

__all__ = ["BusSetup", "bus_setup"]


@dataclass
class BusSetup:
    """What was on the bus, from the run's device URL (or found in the capture).

    Attributes
    ----------
    protocol : str
        ``"stsi"`` or ``"canopen"``.
    url : str
        The device URL (kept in the run log's ``device`` attribute).
    ids : ProtocolIds or None
        Own protocol: the node's identifiers.
    nodes, weights : list
        CANopen: valve node-IDs (the first with the table's transducers) and setpoint
        weights (mean 1).
    eds : Path or None
        CANopen: the valves' EDS (data types, default scaling).
    rate : float or None
        The URL's loop rate (Hz), if it gives one.
    lockstep : bool or None
        The URL's clock, if it says.
    table, specimen : str or None
        What a ``sim:`` / ``sim-canopen:`` URL names.
    """

    protocol: str
    url: str
    ids: ProtocolIds | None = None
    nodes: list = field(default_factory=list)
    weights: list = field(default_factory=list)
    eds: Path | None = None
    rate: float | None = None
    lockstep: bool | None = None
    table: str | None = None
    specimen: str | None = None


_OWN_SCHEMES = ("can", "serial", "sim")
_CANOPEN_SCHEMES = ("canopen", "sim-canopen")


def bus_setup(url: str | None, cap: Capture) -> BusSetup:
    """The :class:`BusSetup` a device URL describes; without one, the own-protocol node
    whose feedback the capture holds.

    Raises
    ------
    CaptureError
        No URL and no own-protocol node (or several) found; a CANopen capture without a
        URL (its mapping and scaling come from an EDS).
    DriverUrlError
        A malformed URL.
    """
    if url is None:
        return _found_setup(cap)
    u = parse_url(url)
    opts = dict(u.options)
    sim = u.scheme.startswith("sim")
    table = u.target if sim else None
    specimen = opts.get("specimen") if sim else None
    if u.scheme in _OWN_SCHEMES:
        ids = protocol_ids(u, opts) or ProtocolIds()
        return BusSetup("stsi", url, ids=ids, table=table, specimen=specimen)
    if u.scheme not in _CANOPEN_SCHEMES:
        raise u.error(
            f"a capture holds own-protocol ({', '.join(_OWN_SCHEMES)}) or CANopen "
            f"({', '.join(_CANOPEN_SCHEMES)}) traffic, not {u.scheme}:"
        )
    if u.scheme == "sim-canopen":
        opts.setdefault("node", "32")
        opts.setdefault("eds", str(EDS_PATH))
        opts.setdefault("clock", "lockstep")
    kw = canopen_options(u, opts)
    if "eds" not in kw:
        raise u.error("option eds is required: the PDO data types and scaling come from it")
    nodes, weights = nodes_and_weights(url, kw["nodes"], kw.get("split"))
    return BusSetup(
        "canopen",
        url,
        nodes=nodes,
        weights=weights,
        eds=Path(kw["eds"]),
        rate=kw.get("rate"),
        lockstep=None if "clock" not in kw else kw["clock"] == "lockstep",
        table=table,
        specimen=specimen,
    )


def _found_setup(cap: Capture) -> BusSetup:
    nodes = [
        n for n in range(1, MAX_NODE + 1) if np.isin(cap.ids, sorted(ProtocolIds(n).device)).any()
    ]
    if len(nodes) == 1:
        return BusSetup(
            "stsi", f"(capture) own protocol node {nodes[0]}", ids=ProtocolIds(nodes[0])
        )
    if len(nodes) > 1:
        raise CaptureError(
            f"{cap.path}: own-protocol feedback of nodes {', '.join(map(str, nodes))}: give "
            f"the device URL of one (--device 'can:INTERFACE:CHANNEL?node={nodes[0]}')"
        )
    if (cap.ids == 0x080).any():
        raise CaptureError(
            f"{cap.path}: a CANopen capture: give its device URL with the node(s) and EDS "
            "(--device 'canopen:INTERFACE:CHANNEL?node=32&eds=valve.eds')"
        )
    raise CaptureError(f"{cap.path}: no own-protocol feedback and no CANopen SYNC in the capture")
