"""The stsi-hil wire protocol: messages, scaling, rolling counter, CRC-8, serial framing and
frame accounting.

``stsi_hil.dbc`` (next to this module) is the single source of truth for identifiers,
signal positions and scaling: at import the DBC is read with cantools and every layout
below is taken from it, and the enumerations here are checked against its value tables.
Encoding and decoding on the hot path use those layouts over one 64-bit integer, as
straight-line code generated per message at import (about 1–2 µs per frame, against 2–7 µs
for cantools), and the CRC-8 two bytes per table lookup; the tests check them byte for
byte against cantools. ``docs/protocol.md`` is the specification for a device implementer.

Frame rules (every message):

* classic CAN, 11-bit identifier, 8 data bytes, Intel (little-endian) signal layout;
* bits 52–55: 4-bit rolling counter, incremented by the sender per transmission of that
  identifier (mod 16);
* byte 7: CRC-8/AUTOSAR (polynomial 0x2F, init 0xFF, final XOR 0xFF, not reflected) over
  the identifier as two big-endian bytes followed by data bytes 0–6.

Serial links carry the same 8 bytes in a frame ``identifier (2 bytes, big-endian) | data
(8) | CRC-16/CCITT-FALSE (2, big-endian)``, COBS-encoded and terminated by one zero byte.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cantools

from drivers.device import DeviceState
from drivers.errors import ProtocolError
from drivers.stats import LinkStats

__all__ = [
    "DBC_PATH",
    "load_database",
    "DeviceState",
    "FaultCode",
    "Request",
    "AckResult",
    "SignalLayout",
    "MessageLayout",
    "fused_packer",
    "LAYOUTS",
    "CONTROL",
    "FAULT",
    "COMMAND",
    "FEEDBACK_MOTION",
    "FEEDBACK_HYDRAULIC",
    "HEARTBEAT",
    "OWNER",
    "SESSION_MASK",
    "control_owner",
    "command_session",
    "CONTROLLER_IDS",
    "DEVICE_IDS",
    "ID_WINDOW",
    "NODE_STRIDE",
    "MAX_NODE",
    "ProtocolIds",
    "crc8",
    "CRC8_TABLE",
    "frame_crc",
    "seal",
    "check_frame",
    "frame_counter",
    "crc16",
    "cobs_encode",
    "cobs_decode",
    "encode_serial_frame",
    "SerialDeframer",
    "unwrap",
    "Verdict",
    "LinkStats",
    "FrameAccounting",
]

#: The DBC file that defines the protocol.
DBC_PATH = Path(__file__).with_name("stsi_hil.dbc")

FRAME_LENGTH = 8
COUNTER_START = 52
COUNTER_BITS = 4
COUNTER_MODULO = 1 << COUNTER_BITS
CRC_START = 56


class FaultCode(enum.IntEnum):
    """Fault codes (FAULT.fault_code, HEARTBEAT.fault_code)."""

    NONE = 0
    WATCHDOG = 1
    ESTOP = 2
    SUPPLY_PRESSURE = 3
    LINK = 4
    STROKE_LIMIT = 5
    TRANSDUCER = 6
    INTERNAL = 7


class Request(enum.IntEnum):
    """CONTROL.request opcodes."""

    ARM = 1
    DISARM = 2
    ESTOP = 3
    RESET = 4
    PING = 5


class AckResult(enum.IntEnum):
    """HEARTBEAT.ack_result: how the device answered the last request."""

    OK = 0
    REFUSED_STATE = 1
    REFUSED_INTERLOCK = 2
    UNKNOWN_REQUEST = 3
    REFUSED_OWNED = 4  #: another controller owns the device (docs/protocol.md, "Ownership")


# ---------------------------------------------------------------------------- CRC-8


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8/AUTOSAR lookup table (polynomial 0x2F), for vectorized checks of whole captures
CRC8_TABLE = _crc8_table(0x2F)


def crc8(data: bytes | bytearray | Iterable[int], *, init: int = 0xFF) -> int:
    """CRC-8/AUTOSAR of ``data`` (poly 0x2F, init 0xFF, final XOR 0xFF; check value of
    ``b"123456789"`` is 0xDF)."""
    crc = init
    table = CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def _crc8_pair_table(table: tuple[int, ...]) -> bytes:
    """Two bytes per lookup: entry ``b1 << 8 | (crc ^ b0)`` is the CRC state after ``b0``
    then ``b1`` (64 KiB). A little-endian 16-bit slice of the payload XORed with the state
    is the index, so the hot path never splits the payload into bytes."""
    return bytes(table[table[x] ^ b1] for b1 in range(256) for x in range(256))


_CRC8_PAIRS = _crc8_pair_table(CRC8_TABLE)


def _id_crc(can_id: int) -> int:
    """The CRC state after the identifier's two bytes (the first step of :func:`_word_crc`)."""
    return _CRC8_PAIRS[(can_id & 0xFF) << 8 | (0xFF ^ ((can_id >> 8) & 0xFF))]


#: :func:`_id_crc` of every 11-bit identifier, looked up on the receive path
_ID_CRC = tuple(_id_crc(i) for i in range(0x800))


def _word_crc(can_id: int, word: int) -> int:
    """The frame CRC of a payload given as a 64-bit little-endian integer (bytes 0-6)."""
    pairs = _CRC8_PAIRS
    crc = pairs[(can_id & 0xFF) << 8 | (0xFF ^ ((can_id >> 8) & 0xFF))]
    crc = pairs[(word & 0xFFFF) ^ crc]
    crc = pairs[((word >> 16) & 0xFFFF) ^ crc]
    crc = pairs[((word >> 32) & 0xFFFF) ^ crc]
    return CRC8_TABLE[((word >> 48) & 0xFF) ^ crc] ^ 0xFF


def frame_crc(can_id: int, data: bytes | bytearray) -> int:
    """The frame CRC: CRC-8/AUTOSAR over ``can_id`` (2 bytes, big-endian) + ``data[0:7]``."""
    return _word_crc(can_id, int.from_bytes(data[:7], "little"))


def frame_counter(data: bytes | bytearray) -> int:
    """The rolling counter of a frame (bits 52–55)."""
    return data[6] >> 4


def seal(can_id: int, word: int, counter: int) -> bytes:
    """Put the rolling counter and the CRC into a payload given as a 64-bit integer."""
    word = (word & ~(0xFF << CRC_START | 0xF << COUNTER_START)) | ((counter & 0xF) << COUNTER_START)
    return (word | _word_crc(can_id, word) << CRC_START).to_bytes(8, "little")


def control_owner(data: bytes | bytearray) -> int:
    """The owner id of a CONTROL frame (bits 16-31), without decoding the rest."""
    return data[2] | data[3] << 8


def command_session(data: bytes | bytearray) -> int:
    """The session tag of a COMMAND frame (bits 40-51), without decoding the rest."""
    return data[5] | (data[6] & 0x0F) << 8


def check_frame(can_id: int, data: bytes | bytearray) -> bool:
    """True if ``data`` is 8 bytes and its CRC matches identifier and payload."""
    if len(data) != FRAME_LENGTH:
        return False
    word = int.from_bytes(data, "little")
    return _word_crc(can_id, word) == word >> CRC_START


# ---------------------------------------------------------------------------- layouts


@dataclass(frozen=True)
class SignalLayout:
    """Position and scaling of one signal, as the DBC declares it.

    Physical value = raw · ``scale`` + ``offset``; raw = round((value − offset)/scale),
    saturated to the declared physical range [``minimum``, ``maximum``].
    """

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def raw_min(self) -> int:
        lo = -(1 << (self.length - 1)) if self.signed else 0
        return max(lo, math.ceil(round((self.minimum - self.offset) / self.scale, 6)))

    @property
    def raw_max(self) -> int:
        hi = (1 << (self.length - 1)) - 1 if self.signed else self.mask
        return min(hi, math.floor(round((self.maximum - self.offset) / self.scale, 6)))

    @property
    def is_integer(self) -> bool:
        """A plain integer field (scale 1, offset 0): decoded as ``int``."""
        return self.scale == 1 and self.offset == 0

    def to_raw(self, value: float) -> int:
        """Raw integer for a physical value (rounded, saturated to the range)."""
        try:
            raw = round((value - self.offset) / self.scale)
        except (ValueError, OverflowError, TypeError) as err:
            raise ProtocolError(f"signal {self.name}: cannot encode {value!r}") from err
        lo, hi = self.raw_min, self.raw_max
        return lo if raw < lo else hi if raw > hi else raw

    def from_raw(self, raw: int) -> float | int:
        if self.is_integer:
            return raw
        return raw * self.scale + self.offset


class MessageLayout:
    """One message of the DBC: identifier and signal layouts, with fast encode/decode.

    ``payload`` lists the signals other than ``counter`` and ``crc`` in DBC order; the
    tuple forms of :meth:`pack` and :meth:`unpack` use that order.
    """

    def __init__(self, name: str, frame_id: int, signals: list[SignalLayout], sender: str):
        self.name = name
        self.frame_id = frame_id
        self.sender = sender
        self.signals = {s.name: s for s in signals}
        self.payload = tuple(s for s in signals if s.name not in ("counter", "crc"))
        self.names = tuple(s.name for s in self.payload)
        c, k = self.signals.get("counter"), self.signals.get("crc")
        if not (c and c.start == COUNTER_START and c.length == COUNTER_BITS):
            raise ProtocolError(f"{DBC_PATH.name}: {name}: counter must be bits 52-55")
        if not (k and k.start == CRC_START and k.length == 8):
            raise ProtocolError(f"{DBC_PATH.name}: {name}: crc must be bits 56-63")
        # precomputed per-signal constants for the hot path
        self._enc = tuple(
            (s.start, s.mask, s.scale, s.offset, s.raw_min, s.raw_max) for s in self.payload
        )
        self._dec = tuple(
            (
                s.start,
                s.mask,
                (1 << (s.length - 1)) if s.signed else 0,
                1 << s.length,
                s.scale,
                s.offset,
                s.is_integer,
            )
            for s in self.payload
        )
        self._pack, self._unpack = _compile_codec(self)
        # the generated encoder and decoder themselves, not through the methods (one call
        # less per frame; the encoder translates its errors as :meth:`pack` says)
        self.pack = self._pack
        self.unpack = self._unpack

    def __repr__(self) -> str:
        return f"MessageLayout({self.name}, 0x{self.frame_id:03X})"

    def pack(self, values: tuple | list, counter: int, frame_id: int | None = None) -> bytes:
        """Encode the payload signals (in :attr:`names` order) and seal the frame (the CRC
        covers ``frame_id``, default the DBC's: node 1, see :class:`ProtocolIds`).

        Raises
        ------
        ProtocolError
            A value that cannot be encoded, or not one per signal."""
        return self._pack(values, counter, frame_id)

    def _encode_error(self, values, err: Exception) -> ProtocolError:
        """The error of :meth:`pack` for values the generated encoder could not take."""
        why = str(err)
        if len(values) != len(self._enc):  # the generated unpacking's words say less
            why = f"{len(values)} values for {len(self._enc)} signals"
        return ProtocolError(f"{self.name}: cannot encode {values!r}: {why}")

    def encode(self, values: Mapping[str, float], *, counter: int) -> bytes:
        """Encode from a mapping of signal name to physical value (missing ones are 0)."""
        unknown = set(values) - set(self.names) - {"counter", "crc"}
        if unknown:
            raise ProtocolError(f"{self.name}: unknown signal(s) {', '.join(sorted(unknown))}")
        return self.pack(tuple(values.get(n, 0) for n in self.names), counter)

    def unpack(self, data: bytes | bytearray) -> tuple:
        """Decode the payload signals (in :attr:`names` order); the CRC is not checked."""
        return self._unpack(data)

    def decode(self, data: bytes | bytearray) -> dict[str, float | int]:
        """Decode to a dict (payload signals plus ``counter`` and ``crc``)."""
        if len(data) != FRAME_LENGTH:
            raise ProtocolError(f"{self.name}: expected 8 data bytes, got {len(data)}")
        values = dict(zip(self.names, self.unpack(data), strict=True))
        values["counter"] = frame_counter(data)
        values["crc"] = data[7]
        return values


def _raw_expr(v: str, scale: float, offset: float) -> str:
    """The generated codecs' expression of the raw integer of physical value ``v`` (a
    name): ``round((v - offset) / scale)``, the terms that are no-ops left out (the same
    doubles as :meth:`SignalLayout.to_raw`)."""
    if scale == 1 and offset == 0:
        return f"round({v})"
    if offset == 0:
        return f"round({v} / {scale!r})"
    return f"round(({v} - {offset!r}) / {scale!r})"


def _compile_codec(layout: MessageLayout):
    """The layout's ``pack(values, counter, frame_id)`` and ``unpack(data)`` as straight-line
    code, one line per signal, the DBC's constants folded in (the way :mod:`dataclasses`
    builds its methods): no loop, no per-signal tuple, one ``bytes`` per frame. The
    arithmetic is the generic one's, term by term — raw = round((value − offset)/scale),
    saturated to [raw_min, raw_max]; value = raw·scale + offset — so the frames and values
    are identical (the tests check both against cantools)."""
    names = [f"v{i}" for i in range(len(layout._enc))]
    pack = [
        "def pack(values, counter, frame_id=None):",
        "  try:",
        "    if frame_id is None:",
        f"        frame_id = {layout.frame_id}",
        f"    {', '.join(names)}, = values",
    ]
    terms = []
    for i, (start, mask, scale, offset, lo, hi) in enumerate(layout._enc):
        v = names[i]
        pack.append(f"    r = {_raw_expr(v, scale, offset)}")
        pack.append(f"    r{i} = {lo} if r < {lo} else {hi} if r > {hi} else r")
        terms.append(f"(r{i} & {mask}) << {start}" if start else f"(r{i} & {mask})")
    terms.append(f"(counter & 15) << {COUNTER_START}")
    pack.append(f"    word = {' | '.join(terms)}")
    # _word_crc, inlined (a call costs as much as the lookups)
    pack += [
        "    c = _P[(frame_id & 255) << 8 | (255 ^ ((frame_id >> 8) & 255))]",
        "    c = _P[(word & 65535) ^ c]",
        "    c = _P[((word >> 16) & 65535) ^ c]",
        "    c = _P[((word >> 32) & 65535) ^ c]",
        "    c = _T[((word >> 48) & 255) ^ c] ^ 255",
        f"    return (word | c << {CRC_START}).to_bytes(8, 'little')",
        "  except (ValueError, OverflowError, TypeError) as err:",
        "    raise _error(values, err) from err",
    ]
    unpack = ["def unpack(data):", "    w = int.from_bytes(data, 'little')"]
    outs = []
    for i, (start, mask, sign, _span, scale, offset, integer) in enumerate(layout._dec):
        raw = f"(w >> {start}) & {mask}" if start else f"w & {mask}"
        if sign:  # two's complement: (raw + half) mod span − half
            raw = f"((((w >> {start}) + {sign}) & {mask}) - {sign})"
        unpack.append(f"    r{i} = {raw}")
        if integer:
            outs.append(f"r{i}")
        elif offset == 0:
            outs.append(f"r{i} * {scale!r}")
        else:
            outs.append(f"r{i} * {scale!r} + {offset!r}")
    unpack.append(f"    return ({', '.join(outs)},)")
    scope = {"_P": _CRC8_PAIRS, "_T": CRC8_TABLE, "_error": layout._encode_error}
    exec("\n".join(pack) + "\n\n" + "\n".join(unpack), scope)  # noqa: S102 - own constants
    return scope["pack"], scope["unpack"]


def fused_packer(frames, exact=()):
    """One function that encodes and seals a frame of each ``(layout, frame_id)`` of
    ``frames``: ``pack(values of the first frame..., its counter, values of the
    second..., its counter, ...)`` returns ``((frame_id, data), ...)`` in that order,
    ready for :meth:`~drivers.link.FrameLink.send_many` (a device's feedback frames of
    one cycle, for the price of one call).

    The bytes are those of each layout's :meth:`MessageLayout.pack`: each signal's raw
    value by the same expression, then the payload assembled and the CRC-8 taken two
    bytes at a time as there, but in 16-bit pieces (small integers: no 64-bit
    arithmetic). Values it cannot encode raise the :class:`ProtocolError` that
    :meth:`MessageLayout.pack` raises. ``exact`` names integer signals (scale 1, offset
    0) the caller passes as ints (or bools) within the signal's range: they go in
    without the rounding and saturation, which would leave them as they are."""
    exact = frozenset(exact)
    params, body, out = [], ["    try:"], []
    for j, (layout, frame_id) in enumerate(frames):
        pieces: list[list[str]] = [[], [], [], []]  # bits 0-15, 16-31, 32-47, 48-55
        for i, ((start, mask, scale, offset, lo, hi), name) in enumerate(
            zip(layout._enc, layout.names, strict=True)
        ):
            v = f"v{j}_{i}"
            params.append(v)
            if name in exact:
                if not (scale == 1 and offset == 0):
                    raise ProtocolError(f"{layout.name}.{name}: not an integer signal")
                body.append(f"        m{i} = {v} & {mask}")
            else:
                body.append(f"        r = {_raw_expr(v, scale, offset)}")
                body.append(
                    f"        m{i} = ({lo} if r < {lo} else {hi} if r > {hi} else r) & {mask}"
                )
            length = mask.bit_length()
            for q, piece in enumerate(pieces):  # the signal's bits that fall in piece q
                a, b = max(start, 16 * q), min(start + length, 16 * q + 16, COUNTER_START)
                if a < b:
                    e = f"(m{i} >> {a - start})" if a > start else f"m{i}"
                    if b - start < length:
                        e = f"({e} & {(1 << (b - a)) - 1})"
                    piece.append(f"{e} << {a - 16 * q}" if a > 16 * q else e)
        n = f"counter{j}"
        params.append(n)
        pieces[3].append(f"({n} & 15) << {COUNTER_START - 48}")
        body += [f"        k{q} = {' | '.join(piece) or '0'}" for q, piece in enumerate(pieces)]
        init = _id_crc(frame_id)
        body += [  # _word_crc on the pieces, its first step folded
            f"        c = _P[k0 ^ {init}]",
            "        c = _P[k1 ^ c]",
            "        c = _P[k2 ^ c]",
            "        c = _T[k3 ^ c] ^ 255",
            f"        d{j} = _S(k0, k1, k2, k3, c)",
        ]
        out.append(f"({frame_id}, d{j})")
    body += [
        "    except (ValueError, OverflowError, TypeError):",
        f"        return _slow({', '.join(params)})",
        f"    return ({', '.join(out)},)",
    ]

    def slow(*args):  # each layout's own pack: its frame, or its error
        done, k = [], 0
        for layout, frame_id in frames:
            n = len(layout._enc)
            done.append((frame_id, layout.pack(args[k : k + n], args[k + n], frame_id)))
            k += n + 1
        return tuple(done)

    scope = {"_P": _CRC8_PAIRS, "_T": CRC8_TABLE, "_S": struct.Struct("<HHHBB").pack, "_slow": slow}
    exec(f"def pack({', '.join(params)}):\n" + "\n".join(body), scope)  # noqa: S102
    return scope["pack"]


def load_database(path: str | Path = DBC_PATH):
    """The protocol as a cantools database (``strict=True``: overlapping signals fail)."""
    try:
        return cantools.database.load_file(str(path), strict=True)
    except Exception as err:  # cantools raises several parse error types
        raise ProtocolError(f"{path}: cannot read the protocol DBC: {err}") from err


def _layouts_from_dbc() -> dict[str, MessageLayout]:
    db = load_database()
    layouts = {}
    for m in db.messages:
        if m.length != FRAME_LENGTH or m.is_extended_frame or m.is_fd:
            raise ProtocolError(f"{DBC_PATH.name}: {m.name}: must be a classic 8-byte frame")
        sigs = []
        for s in m.signals:
            if s.byte_order != "little_endian" or s.is_float:
                raise ProtocolError(f"{DBC_PATH.name}: {m.name}.{s.name}: must be Intel integer")
            sigs.append(
                SignalLayout(
                    name=s.name,
                    start=s.start,
                    length=s.length,
                    signed=s.is_signed,
                    scale=float(s.scale),
                    offset=float(s.offset),
                    minimum=float(s.minimum if s.minimum is not None else -math.inf),
                    maximum=float(s.maximum if s.maximum is not None else math.inf),
                    unit=s.unit or "",
                )
            )
        layouts[m.name] = MessageLayout(m.name, m.frame_id, sigs, m.senders[0])
    _check_enums(db)
    return layouts


def _check_enums(db) -> None:
    """The Python enumerations must say what the DBC's value tables say."""
    checks = [
        ("HEARTBEAT", "state", DeviceState),
        ("FEEDBACK_HYDRAULIC", "state", DeviceState),
        ("HEARTBEAT", "fault_code", FaultCode),
        ("FAULT", "fault_code", FaultCode),
        ("CONTROL", "request", Request),
        ("HEARTBEAT", "ack_result", AckResult),
    ]
    for msg, sig, enum_cls in checks:
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices or {}
        table = {int(k): str(v) for k, v in choices.items()}
        expected = {int(e): e.name for e in enum_cls}
        if table != expected:
            raise ProtocolError(
                f"{DBC_PATH.name}: {msg}.{sig} value table {table} does not match {enum_cls.__name__}"
            )


#: Every message of the protocol, by name.
LAYOUTS: dict[str, MessageLayout] = _layouts_from_dbc()
CONTROL = LAYOUTS["CONTROL"]
FAULT = LAYOUTS["FAULT"]
COMMAND = LAYOUTS["COMMAND"]
FEEDBACK_MOTION = LAYOUTS["FEEDBACK_MOTION"]
FEEDBACK_HYDRAULIC = LAYOUTS["FEEDBACK_HYDRAULIC"]
HEARTBEAT = LAYOUTS["HEARTBEAT"]
OWNER = LAYOUTS["OWNER"]
#: the COMMAND's session tag: the low bits of the accepted ARM's nonce
SESSION_MASK = COMMAND.signals["session"].mask
#: identifiers sent by each side (node 1, the DBC's)
CONTROLLER_IDS = frozenset(m.frame_id for m in LAYOUTS.values() if m.sender == "CONTROLLER")
DEVICE_IDS = frozenset(m.frame_id for m in LAYOUTS.values() if m.sender == "DEVICE")

# ---------------------------------------------------------------------------- identifiers

#: The window the own protocol lives in: between CANopen's default SDO identifiers
#: (0x581-0x67F) and the identifiers CiA 301 reserves below the NMT error control ones
#: (0x6E0-0x6FF; heartbeat 0x701-0x77F). Nothing of the CANopen predefined connection set
#: (NMT 0x000, SYNC 0x080, EMCY 0x081-0x0FF, TIME 0x100, PDOs 0x180-0x57F, SDO 0x580-0x67F,
#: heartbeat 0x700-0x77F, LSS 0x7E4/0x7E5) falls inside it (docs/protocol.md, "Identifiers").
ID_WINDOW = (0x680, 0x6DF)
#: identifiers per node: the seven messages and one spare
NODE_STRIDE = 8
MAX_NODE = (ID_WINDOW[1] - ID_WINDOW[0] + 1) // NODE_STRIDE


class ProtocolIds:
    """The identifiers of one own-protocol device on a bus: node ``n`` (1 to
    :data:`MAX_NODE`) uses the DBC's identifiers (node 1) plus ``8·(n − 1)``.

    Parameters
    ----------
    node : int
        Device node number.
    """

    __slots__ = ("node", "offset", "by_id", "ids", "controller", "device")

    def __init__(self, node: int = 1):
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= MAX_NODE:
            raise ProtocolError(
                f"own-protocol node {node!r}: must be a whole number from 1 to {MAX_NODE}"
            )
        self.node = node
        self.offset = NODE_STRIDE * (node - 1)
        #: can id -> layout
        self.by_id: dict[int, MessageLayout] = {
            m.frame_id + self.offset: m for m in LAYOUTS.values()
        }
        #: message name -> can id
        self.ids: dict[str, int] = {m.name: m.frame_id + self.offset for m in LAYOUTS.values()}
        self.controller = frozenset(i for i, m in self.by_id.items() if m.sender == "CONTROLLER")
        self.device = frozenset(i for i, m in self.by_id.items() if m.sender == "DEVICE")

    def __repr__(self) -> str:
        lo, hi = min(self.by_id), max(self.by_id)
        return f"ProtocolIds(node={self.node}, 0x{lo:03X}-0x{hi:03X})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ProtocolIds) and other.node == self.node

    def __hash__(self) -> int:
        return hash(self.node)

    def __getitem__(self, name: str) -> int:
        return self.ids[name]


def _check_window() -> None:
    lo = min(m.frame_id for m in LAYOUTS.values())
    hi = max(m.frame_id for m in LAYOUTS.values())
    if lo != ID_WINDOW[0] or hi - lo >= NODE_STRIDE:
        raise ProtocolError(
            f"{DBC_PATH.name}: node 1's identifiers must start at 0x{ID_WINDOW[0]:03X} and "
            f"fit in {NODE_STRIDE}"
        )


_check_window()


def unwrap(raw: int, bits: int, reference: int) -> int:
    """The integer nearest ``reference`` whose low ``bits`` bits are ``raw``."""
    span = 1 << bits
    half = span >> 1
    return reference + ((raw - reference + half) % span) - half


# ---------------------------------------------------------------------------- serial


def _crc16_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        table.append(crc)
    return tuple(table)


_CRC16_TABLE = _crc16_table()


def crc16(data: bytes | bytearray, *, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR; check
    value of ``b"123456789"`` is 0x29B1)."""
    crc = init
    table = _CRC16_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing (Cheshire & Baker 1999), canonical form: the result
    has no zero byte; the delimiter is not included."""
    out = bytearray()
    block = bytearray()
    n = len(data)
    for i, b in enumerate(data):
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 0xFE:
                out.append(0xFF)
                out += block
                block.clear()
                if i == n - 1:
                    return bytes(out)  # a full block ends the data: no empty block after it
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Inverse of :func:`cobs_encode` (input without the delimiter).

    Raises
    ------
    ProtocolError
        If ``data`` is not a valid COBS block.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ProtocolError("COBS: zero byte inside a frame")
        end = i + code
        if end > n:
            raise ProtocolError("COBS: block runs past the end of the frame")
        block = data[i + 1 : end]
        if 0 in block:
            raise ProtocolError("COBS: zero byte inside a frame")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


SERIAL_BODY = 2 + FRAME_LENGTH + 2


def encode_serial_frame(can_id: int, data: bytes | bytearray) -> bytes:
    """One serial frame: COBS(id_hi, id_lo, data[8], crc16_hi, crc16_lo) + b"\\x00"."""
    body = bytearray(((can_id >> 8) & 0xFF, can_id & 0xFF))
    body += data
    c = crc16(body)
    body.append(c >> 8)
    body.append(c & 0xFF)
    return cobs_encode(body) + b"\x00"


class SerialDeframer:
    """Splits a byte stream into frames at zero bytes and checks COBS, length and CRC-16.

    :meth:`feed` returns ``(can_id, data)`` for good frames and ``None`` for each bad one.
    Until the first good frame, bad data is taken for a partial frame at the start of the
    stream and dropped silently (counted in :attr:`discarded`).
    """

    def __init__(self, *, max_frame: int = 64):
        self._buf = bytearray()
        self._synced = False
        self.max_frame = max_frame
        self.discarded = 0

    def feed(self, chunk: bytes | bytearray) -> list[tuple[int, bytes] | None]:
        buf = self._buf
        buf += chunk
        out: list[tuple[int, bytes] | None] = []
        start = 0
        while True:
            end = buf.find(0, start)
            if end < 0:
                break
            raw = buf[start:end]
            start = end + 1
            if not raw:
                continue  # idle delimiter
            out.append(self._frame(raw))
        del buf[:start]
        if len(buf) > self.max_frame:  # garbage with no delimiter: drop it
            buf.clear()
            out.append(self._bad())
        return [f for f in out if f is not False]

    def _bad(self):
        if not self._synced:
            self.discarded += 1
            return False
        return None

    def _frame(self, raw: bytes | bytearray):
        try:
            body = cobs_decode(raw)
        except ProtocolError:
            return self._bad()
        if len(body) != SERIAL_BODY or crc16(body[:-2]) != (body[-2] << 8 | body[-1]):
            return self._bad()
        self._synced = True
        return (body[0] << 8 | body[1], bytes(body[2:-2]))


# ---------------------------------------------------------------------------- accounting


class Verdict(enum.IntEnum):
    """What the rolling counter says about a received frame."""

    OK = 0  #: next in sequence (possibly after a gap, counted lost)
    LATE = 1  #: an older frame that was counted missing: it arrived out of order
    REPEATED = 2  #: the same counter again (or an old frame not missing): a duplicate


@dataclass
class _Sequence:
    last: int
    missing: set[int] = field(default_factory=set)


class FrameAccounting:
    """Rolling-counter and CRC bookkeeping of received frames; a run of bad frames is a fault.

    Parameters
    ----------
    max_bad_run : int
        Number of consecutive bad frames (lost, repeated, late or corrupted, no good frame
        in between) that latches :attr:`fault`. 0 disables it.
    """

    def __init__(self, *, max_bad_run: int = 5):
        if max_bad_run < 0:
            raise ValueError("max_bad_run must be >= 0")
        self.max_bad_run = int(max_bad_run)
        self.stats = LinkStats()
        self.fault = False
        self._seq: dict[int, _Sequence] = {}

    def reset(self) -> None:
        """Clear counters, sequences and the latched fault."""
        self.stats = LinkStats()
        self.fault = False
        self._seq.clear()

    def resync(self) -> None:
        """Forget the counter sequences (keep the counts): the next frame of each message
        starts a new sequence. For a receiver that knows it missed an unknown number."""
        self._seq.clear()
        self.stats.bad_run = 0

    def clear_fault(self) -> None:
        self.fault = False
        self.stats.bad_run = 0

    def _bad(self, n: int = 1) -> None:
        st = self.stats
        st.bad_run += n
        if st.bad_run > st.longest_bad_run:
            st.longest_bad_run = st.bad_run
        if self.max_bad_run and st.bad_run >= self.max_bad_run:
            self.fault = True

    def corrupted(self) -> None:
        """Record a frame that failed its CRC, length or framing check."""
        self.stats.rx_frames += 1
        self.stats.corrupted += 1
        self._bad()

    def foreign(self) -> None:
        self.stats.foreign += 1

    def accept(self, frame, ids, *, judge: bool = True) -> bool:
        """Account for one received frame (a :class:`~drivers.link.RawFrame`): True if it
        is to be processed, a good frame of ``ids`` that is not a repeat.

        A transport error or a wrong CRC or length counts as corrupted, an identifier
        outside ``ids`` as foreign; ``judge=False`` counts the frame without judging its
        counter (a receiver's own backlog)."""
        cid, data, _, ok = frame
        if not ok:
            self.corrupted()
            return False
        if cid not in ids:
            self.foreign()
            return False
        # check_frame, inlined (the receive path's one call per frame it saves)
        if len(data) != FRAME_LENGTH:
            self.corrupted()
            return False
        word = int.from_bytes(data, "little")
        if _word_crc(cid, word) != word >> CRC_START:
            self.corrupted()
            return False
        if not judge:
            self.stats.rx_frames += 1
            return True
        counter = (word >> COUNTER_START) & 0xF
        seq = self._seq.get(cid)
        if seq is not None and not seq.missing and counter == (seq.last + 1) % COUNTER_MODULO:
            # the next frame in sequence, nothing missing: what counter() would conclude
            seq.last = counter
            st = self.stats
            st.rx_frames += 1
            st.bad_run = 0
            return True
        return self.counter(cid, counter) != Verdict.REPEATED

    def next_good(self, frame, ids) -> int:
        """The rolling counter of ``frame`` if it is a good frame of ``ids`` (11-bit, 8
        bytes, its CRC right) next in its sequence with nothing missing, else -1. Nothing
        is counted: such a frame, handed to :meth:`accept` alone, is accepted and cannot
        latch a fault (the receive path checks the first frame of a pair with it before it
        takes the second from the link)."""
        cid, data, _, ok = frame
        if not ok or cid not in ids or cid > 0x7FF or len(data) != FRAME_LENGTH:
            return -1  # (not 11-bit: not in the identifier table below)
        seq = self._seq.get(cid)
        if seq is None or seq.missing:
            return -1
        w = int.from_bytes(data, "little")
        c = (w >> COUNTER_START) & 0xF
        if c != (seq.last + 1) & 0xF:
            return -1
        # _word_crc, inlined, the identifier's part looked up
        pairs = _CRC8_PAIRS
        k = pairs[(w & 0xFFFF) ^ _ID_CRC[cid]]
        k = pairs[((w >> 16) & 0xFFFF) ^ k]
        k = pairs[((w >> 32) & 0xFFFF) ^ k]
        if CRC8_TABLE[((w >> 48) & 0xFF) ^ k] ^ 0xFF != w >> CRC_START:
            return -1
        return c

    def take_pair(self, cid1: int, c1: int, cid2: int, c2: int) -> None:
        """Count two frames of two different identifiers that :meth:`next_good` passed
        (their counters ``c1``, ``c2``): what two :meth:`accept` calls would count."""
        seqs = self._seq
        seqs[cid1].last = c1
        seqs[cid2].last = c2
        st = self.stats
        st.rx_frames += 2
        st.bad_run = 0

    def counter(self, can_id: int, counter: int) -> Verdict:
        """Record a frame with a good CRC and judge its rolling counter."""
        st = self.stats
        st.rx_frames += 1
        seq = self._seq.get(can_id)
        if seq is None:
            self._seq[can_id] = _Sequence(counter)
            st.bad_run = 0
            return Verdict.OK
        d = (counter - seq.last) % COUNTER_MODULO
        if d == 0:
            st.repeated += 1
            self._bad()
            return Verdict.REPEATED
        if d < COUNTER_MODULO // 2:
            if d > 1:
                st.lost += d - 1
                seq.missing.update((seq.last + i) % COUNTER_MODULO for i in range(1, d))
            seq.last = counter
            if seq.missing:
                # counters half a cycle behind are no longer distinguishable: forget them
                seq.missing = {
                    c for c in seq.missing if (counter - c) % COUNTER_MODULO < COUNTER_MODULO // 2
                }
            if d > 1:
                self._bad(d - 1)  # the gap may complete a run; this frame itself is good
            st.bad_run = 0
            return Verdict.OK
        if counter in seq.missing:
            seq.missing.discard(counter)
            st.lost -= 1
            st.late += 1
            self._bad()
            return Verdict.LATE
        st.repeated += 1
        self._bad()
        return Verdict.REPEATED
