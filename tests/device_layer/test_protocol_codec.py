"""The wire protocol against independent references: cantools (the DBC), crccheck (CRC
catalogue implementations), published check values and COBS vectors."""

from __future__ import annotations

import itertools
import math

import pytest
from crccheck.crc import Crc8Autosar, Crc16CcittFalse
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import protocol as P
from drivers.errors import ProtocolError

DB = P.load_database()
MESSAGES = sorted(P.LAYOUTS)


def _cantools_frame(name: str, values: dict, counter: int) -> bytes:
    """The frame as a standard tool builds it: cantools for the signals, a catalogue CRC."""
    msg = DB.get_message_by_name(name)
    data = bytearray(msg.encode({**values, "counter": counter, "crc": 0}, strict=True))
    data[7] = Crc8Autosar.calc(msg.frame_id.to_bytes(2, "big") + bytes(data[:7]))
    return bytes(data)


def _physical(sig: P.SignalLayout):
    """Values representable exactly on the signal's grid, within its declared range."""
    return st.integers(sig.raw_min, sig.raw_max).map(
        lambda r: r if sig.is_integer else r * sig.scale + sig.offset
    )


@st.composite
def message_values(draw, name: str):
    layout = P.LAYOUTS[name]
    return {s.name: draw(_physical(s)) for s in layout.payload}


# ---------------------------------------------------------------------------- CRC


def test_crc_check_values_from_the_catalogue():
    # CRC catalogue check values for the input "123456789"
    assert P.crc8(b"123456789") == 0xDF  # CRC-8/AUTOSAR
    assert P.crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE (IBM-3740)


@given(st.binary(min_size=0, max_size=40))
def test_crcs_agree_with_an_independent_implementation(data):
    assert P.crc8(data) == Crc8Autosar.calc(data)
    assert P.crc16(data) == Crc16CcittFalse.calc(data)


@given(st.sampled_from(MESSAGES), st.binary(min_size=8, max_size=8))
def test_frame_crc_covers_identifier_and_first_seven_bytes(name, data):
    can_id = P.LAYOUTS[name].frame_id
    assert P.frame_crc(can_id, data) == Crc8Autosar.calc(can_id.to_bytes(2, "big") + data[:7])


def _flip(can_id: int, data: bytes, bit: int) -> tuple[int, bytes]:
    """Flip one of the 11 identifier bits (0-10) or 64 data bits (11-74)."""
    if bit < 11:
        return can_id ^ (1 << bit), data
    b = bytearray(data)
    i = bit - 11
    b[i >> 3] ^= 1 << (i & 7)
    return can_id, bytes(b)


@settings(max_examples=300)
@given(
    st.sampled_from(MESSAGES),
    st.binary(min_size=8, max_size=8),
    st.integers(0, 15),
    st.integers(0, 74),
)
def test_crc_detects_every_single_bit_error(name, raw, counter, bit):
    layout = P.LAYOUTS[name]
    data = P.seal(layout.frame_id, int.from_bytes(raw, "little"), counter)
    assert P.check_frame(layout.frame_id, data)
    can_id, bad = _flip(layout.frame_id, data, bit)
    assert not P.check_frame(can_id, bad)


def test_crc_detects_every_single_bit_error_exhaustively_on_one_frame():
    layout = P.COMMAND
    data = layout.pack((1234, 0.25, 0), 7)
    for bit in range(75):
        assert not P.check_frame(*_flip(layout.frame_id, data, bit))


@settings(max_examples=300)
@given(
    st.sampled_from(MESSAGES),
    st.binary(min_size=8, max_size=8),
    st.lists(st.integers(0, 74), min_size=2, max_size=3, unique=True),
)
def test_crc_detects_two_and_three_bit_errors(name, raw, bits):
    # CRC-8/AUTOSAR has Hamming distance 4 up to 119 data bits; a frame has 75 + 8
    layout = P.LAYOUTS[name]
    can_id = layout.frame_id
    data = P.seal(can_id, int.from_bytes(raw, "little"), 3)
    for bit in bits:
        can_id, data = _flip(can_id, data, bit)
    assert not P.check_frame(can_id, data)


def test_crc16_detects_every_single_bit_error_in_a_serial_frame():
    frame = P.encode_serial_frame(
        P.FEEDBACK_MOTION.frame_id, P.FEEDBACK_MOTION.pack((1, 0.5, -2.0), 1)
    )
    body = P.cobs_decode(frame[:-1])
    for bit in range(len(body) * 8):
        b = bytearray(body)
        b[bit >> 3] ^= 1 << (bit & 7)
        assert P.crc16(bytes(b[:-2])) != (b[-2] << 8 | b[-1])


# ---------------------------------------------------------------------------- layouts


def test_every_message_is_a_classic_8_byte_standard_frame_with_counter_and_crc():
    for m in DB.messages:
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd and m.frame_id < 0x800
        names = {s.name: s for s in m.signals}
        assert (names["counter"].start, names["counter"].length) == (52, 4)
        assert (names["crc"].start, names["crc"].length) == (56, 8)
        used = sum(s.length for s in m.signals)
        assert used <= 64


def test_resolutions_meet_the_requirements():
    # issue: valve command <= 0.01 % of full opening, displacement <= 1 um, acceleration
    # <= 1 mm/s^2
    assert P.COMMAND.signals["valve_command"].scale <= 1e-4
    assert P.FEEDBACK_MOTION.signals["table_displacement"].scale <= 1e-6
    assert P.FEEDBACK_MOTION.signals["table_acceleration"].scale <= 1e-3
    # and the ranges cover the shipped tables: +/-125 mm stroke, +/-1 full opening, 5 g
    assert P.FEEDBACK_MOTION.signals["table_displacement"].maximum >= 1.0
    assert P.COMMAND.signals["valve_command"].maximum >= 1.0
    assert P.FEEDBACK_MOTION.signals["table_acceleration"].maximum >= 5 * 9.81
    assert P.FEEDBACK_HYDRAULIC.signals["load_pressure"].maximum >= 35e6


@pytest.mark.parametrize("name", MESSAGES)
@settings(max_examples=60)
@given(data=st.data(), counter=st.integers(0, 15))
def test_fast_encoder_matches_cantools_byte_for_byte(name, data, counter):
    values = data.draw(message_values(name))
    layout = P.LAYOUTS[name]
    ours = layout.pack(tuple(values[n] for n in layout.names), counter)
    assert ours == _cantools_frame(name, values, counter)
    assert layout.encode(values, counter=counter) == ours


def _frame_at(name: str, values: dict, counter: int, frame_id: int) -> bytes:
    """:func:`_cantools_frame` sealed for another node's identifier (catalogue CRC)."""
    data = bytearray(_cantools_frame(name, values, counter))
    data[7] = Crc8Autosar.calc(frame_id.to_bytes(2, "big") + bytes(data[:7]))
    return bytes(data)


@pytest.mark.parametrize(
    "names", [("FEEDBACK_MOTION", "FEEDBACK_HYDRAULIC")] + [(n,) for n in MESSAGES]
)
@settings(max_examples=30)
@given(data=st.data(), counters=st.lists(st.integers(0, 15), min_size=2, max_size=2))
def test_fused_packer_makes_the_frames_cantools_makes(names, data, counters):
    node = data.draw(st.integers(1, P.MAX_NODE))
    frames = [(P.LAYOUTS[n], P.LAYOUTS[n].frame_id + P.NODE_STRIDE * (node - 1)) for n in names]
    # integer signals as the caller's ints ("exact"), or through the rounding
    exact = [s.name for lay, _ in frames for s in lay.payload if s.is_integer]
    exact = data.draw(st.lists(st.sampled_from(exact), unique=True)) if exact else []
    args, expected = [], []
    for (lay, fid), counter in zip(frames, counters, strict=False):
        values = data.draw(message_values(lay.name))
        args += [values[n] for n in lay.names] + [counter]
        expected.append((fid, _frame_at(lay.name, values, counter, fid)))
    assert P.fused_packer(frames, exact=exact)(*args) == tuple(expected)


def test_fused_packer_saturates_as_pack_and_refuses_what_pack_refuses():
    frames = ((P.FEEDBACK_MOTION, 0x683), (P.FEEDBACK_HYDRAULIC, 0x684))
    pack = P.fused_packer(frames, exact=("cycle", "state"))
    big = (7, 1e9, -1e9, 3, 7, -1e12, 99.0, 4, 1.4, 0.6, -3, 2, 11)
    assert pack(*big) == (
        (0x683, P.FEEDBACK_MOTION.pack(big[:3], 3, 0x683)),
        (0x684, P.FEEDBACK_HYDRAULIC.pack(big[4:12], 11, 0x684)),
    )
    with pytest.raises(ProtocolError, match="FEEDBACK_HYDRAULIC"):
        pack(7, 0.0, 0.0, 3, 7, math.nan, 0.0, 4, 0, 0, 0, 0, 11)
    with pytest.raises(ProtocolError, match="not an integer signal"):
        P.fused_packer(frames, exact=("spool",))


@pytest.mark.parametrize("name", MESSAGES)
@settings(max_examples=60)
@given(raw=st.binary(min_size=8, max_size=8))
def test_fast_decoder_matches_cantools_on_any_payload(name, raw):
    msg = DB.get_message_by_name(name)
    theirs = msg.decode(raw, decode_choices=False, scaling=True)
    ours = P.LAYOUTS[name].decode(raw)
    assert set(ours) == set(theirs)
    for key, v in theirs.items():
        assert ours[key] == pytest.approx(v, rel=0, abs=1e-12)


def _limits(sig: P.SignalLayout) -> list[float]:
    lo = sig.raw_min * sig.scale + sig.offset
    hi = sig.raw_max * sig.scale + sig.offset
    return [lo, hi, lo + sig.scale, hi - sig.scale, 0.0 if lo <= 0 <= hi else lo]


@pytest.mark.parametrize("name", MESSAGES)
def test_round_trip_at_every_scaling_limit_and_saturation_beyond(name):
    layout = P.LAYOUTS[name]
    for i, sig in enumerate(layout.payload):
        for v in _limits(sig):
            values = [0] * len(layout.payload)
            values[i] = v
            back = layout.unpack(layout.pack(values, 0))[i]
            assert back == pytest.approx(v, abs=sig.scale * 1e-6), (sig.name, v)
        # beyond the range the value saturates at the limit, it never wraps
        for beyond, limit in (
            (sig.maximum + 10 * sig.scale, _limits(sig)[1]),
            (sig.minimum - 10 * sig.scale, _limits(sig)[0]),
        ):
            values = [0] * len(layout.payload)
            values[i] = beyond
            assert layout.unpack(layout.pack(values, 0))[i] == pytest.approx(limit)


@pytest.mark.parametrize("name", MESSAGES)
@settings(max_examples=80)
@given(data=st.data())
def test_round_trip_of_any_in_range_value_within_half_a_step(name, data):
    layout = P.LAYOUTS[name]
    values = []
    for sig in layout.payload:
        if sig.is_integer:
            values.append(data.draw(st.integers(sig.raw_min, sig.raw_max)))
        else:
            lo = sig.raw_min * sig.scale + sig.offset
            hi = sig.raw_max * sig.scale + sig.offset
            values.append(data.draw(st.floats(lo, hi, allow_nan=False)))
    back = layout.unpack(layout.pack(values, 0))
    for sig, v, b in zip(layout.payload, values, back, strict=True):
        assert abs(b - v) <= sig.scale / 2 + 1e-9 * max(1.0, abs(v)), sig.name


def test_counter_and_crc_positions_in_a_worked_example():
    # the worked example of docs/protocol.md: COMMAND, cycle 1000, u = +0.25, counter 3
    data = P.COMMAND.pack((1000, 0.25, 0), 3)
    assert data.hex(" ") == "e8 03 90 d0 03 00 30 " + f"{data[7]:02x}"
    assert P.frame_counter(data) == 3
    assert data[7] == Crc8Autosar.calc(bytes.fromhex("0682 e8 03 90 d0 03 00 30"))


def test_encoding_a_non_number_is_a_protocol_error():
    with pytest.raises(ProtocolError, match="COMMAND"):
        P.COMMAND.pack((1, math.nan, 0), 0)
    with pytest.raises(ProtocolError, match="unknown signal"):
        P.COMMAND.encode({"valve": 0.1}, counter=0)


def test_python_enumerations_are_the_dbc_value_tables():
    sig = DB.get_message_by_name("HEARTBEAT").get_signal_by_name("state")
    assert {int(k): str(v) for k, v in sig.choices.items()} == {
        s.value: s.name for s in P.DeviceState
    }
    sig = DB.get_message_by_name("FAULT").get_signal_by_name("fault_code")
    assert {int(k): str(v) for k, v in sig.choices.items()} == {
        c.value: c.name for c in P.FaultCode
    }


# ---------------------------------------------------------------------------- cycle numbers


@given(st.integers(-(10**9), 10**9), st.integers(-128, 127))
def test_unwrap_recovers_any_cycle_within_half_the_counter_span(reference, offset):
    cycle = reference + offset
    assert P.unwrap(cycle & 0xFF, 8, reference) == cycle


# ---------------------------------------------------------------------------- COBS

# Cheshire & Baker (1999) / the usual published COBS examples
COBS_VECTORS = [
    ("00", "0101"),
    ("0000", "010101"),
    ("001100", "01021101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
    (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
    (bytes(range(0, 255)).hex(), "01ff" + bytes(range(1, 255)).hex()),
    (bytes(range(1, 256)).hex(), "ff" + bytes(range(1, 255)).hex() + "02ff"),
    ((bytes(range(2, 256)) + b"\x00").hex(), "ff" + bytes(range(2, 256)).hex() + "0101"),
]


@pytest.mark.parametrize(("raw", "encoded"), COBS_VECTORS)
def test_cobs_published_vectors(raw, encoded):
    assert P.cobs_encode(bytes.fromhex(raw)).hex() == encoded
    assert P.cobs_decode(bytes.fromhex(encoded)).hex() == raw


@given(st.binary(max_size=600))
def test_cobs_round_trip_and_no_zero_byte(data):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert P.cobs_decode(enc) == data


def test_cobs_rejects_malformed_blocks():
    for bad in (b"\x05\x11\x22", b"\x03\x11\x00", b"\x00"):
        with pytest.raises(ProtocolError):
            P.cobs_decode(bad)


@settings(max_examples=100)
@given(
    st.lists(
        st.tuples(st.sampled_from(sorted(P.DEVICE_IDS)), st.binary(min_size=8, max_size=8)),
        min_size=1,
        max_size=6,
    ),
    st.lists(st.integers(1, 30), min_size=1, max_size=10),
)
def test_serial_deframer_reassembles_frames_split_anywhere(frames, cuts):
    stream = b"".join(P.encode_serial_frame(i, d) for i, d in frames)
    deframer = P.SerialDeframer()
    out, pos = [], 0
    for c in itertools.cycle(cuts):
        if pos >= len(stream):
            break
        out += deframer.feed(stream[pos : pos + c])
        pos += c
    assert out == [(i, bytes(d)) for i, d in frames]


def test_serial_deframer_reports_a_damaged_frame_and_recovers():
    good = P.encode_serial_frame(0x110, bytes(8))
    bad = bytearray(good)
    bad[4] ^= 0x10
    deframer = P.SerialDeframer()
    assert deframer.feed(good + bytes(bad) + good) == [(0x110, bytes(8)), None, (0x110, bytes(8))]


def test_serial_deframer_drops_a_partial_frame_at_the_start_of_the_stream():
    good = P.encode_serial_frame(0x111, b"\x01" * 8)
    deframer = P.SerialDeframer()
    assert deframer.feed(good[5:] + good) == [(0x111, b"\x01" * 8)]
    assert deframer.discarded == 1


# ---------------------------------------------------------------------------- accounting


def _feed(acct, counters, can_id=0x110):
    return [acct.counter(can_id, c % 16) for c in counters]


def test_accounting_in_order_sequence_has_no_events_across_the_wrap():
    acct = P.FrameAccounting()
    assert set(_feed(acct, range(40))) == {P.Verdict.OK}
    s = acct.stats
    assert (s.lost, s.repeated, s.late, s.corrupted, s.rx_frames) == (0, 0, 0, 0, 40)


def test_accounting_counts_gaps_duplicates_and_out_of_order_frames():
    acct = P.FrameAccounting(max_bad_run=0)
    v = _feed(acct, [0, 1, 2, 4, 5, 5, 3, 6, 9, 8, 7, 10])
    R = P.Verdict
    assert v == [R.OK, R.OK, R.OK, R.OK, R.OK, R.REPEATED, R.LATE, R.OK, R.OK, R.LATE, R.LATE, R.OK]
    s = acct.stats
    # 3 missing, then came late; 7 and 8 missing, then came late: nothing is lost for good
    assert (s.lost, s.repeated, s.late) == (0, 1, 3)
    _feed(acct, [13])
    assert acct.stats.lost == 2
    # identifiers have separate sequences
    assert acct.counter(0x111, 0) == R.OK


def test_a_run_of_bad_frames_latches_a_fault_and_a_good_frame_ends_the_run():
    acct = P.FrameAccounting(max_bad_run=3)
    _feed(acct, [0, 1])
    acct.corrupted()
    acct.corrupted()
    _feed(acct, [2])
    assert not acct.fault and acct.stats.bad_run == 0
    acct.corrupted()
    _feed(acct, [2])  # repeated
    assert not acct.fault
    acct.corrupted()
    assert acct.fault and acct.stats.longest_bad_run == 3
    acct.clear_fault()
    assert not acct.fault


def test_a_gap_of_max_bad_run_frames_is_a_fault():
    acct = P.FrameAccounting(max_bad_run=4)
    _feed(acct, [0, 4])  # 3 lost
    assert not acct.fault
    _feed(acct, [9])  # 4 lost in a row
    assert acct.fault


def test_the_worked_examples_of_the_protocol_document_decode_as_stated():
    # decoded with cantools and checked with a catalogue CRC: the document is right
    doc = (P.DBC_PATH.parents[1] / "docs" / "protocol.md").read_text()
    examples = {
        "COMMAND": ("e8 03 90 d0 03 00 30 01", {"cycle": 1000, "valve_command": 0.25}, 3),
        "FEEDBACK_MOTION": (
            "2a 73 60 00 3c f6 9f 5e",
            {"cycle": 42, "table_displacement": 0.0123455, "table_acceleration": -2.5},
            9,
        ),
        "FEEDBACK_HYDRAULIC": (
            "2a b8 0b ec 01 08 90 4a",
            {"cycle": 42, "load_pressure": 1.5e6, "spool": 0.0123, "state": 2},
            9,
        ),
    }
    for name, (hexdata, values, counter) in examples.items():
        assert hexdata in doc, name
        raw = bytes.fromhex(hexdata)
        msg = DB.get_message_by_name(name)
        decoded = msg.decode(raw, decode_choices=False)
        for key, v in values.items():
            assert decoded[key] == pytest.approx(v), (name, key)
        assert decoded["counter"] == counter
        assert raw[7] == Crc8Autosar.calc(msg.frame_id.to_bytes(2, "big") + raw[:7])
    wire = "08 06 82 e8 03 90 d0 03 05 30 01 2a 1c 00"
    assert wire in doc
    body = P.cobs_decode(bytes.fromhex(wire)[:-1])
    assert body[:2] == b"\x06\x82" and body[2:10] == bytes.fromhex(examples["COMMAND"][0])
    assert Crc16CcittFalse.calc(body[:10]) == int.from_bytes(body[10:], "big") == 0x2A1C
