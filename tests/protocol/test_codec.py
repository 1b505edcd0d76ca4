"""Round trips, refusals and the UART decoder's robustness."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    Axis,
    Command,
    EncodeError,
    ErrorKind,
    FrameError,
    IntegratorFlag,
    Mode,
    Opcode,
    Position,
    RawSample,
    Status,
    StatusFlag,
    UartDecoder,
    Velocity,
    decode_can,
    encode_can,
    encode_uart,
)
from protocol.uart import MAX_ENCODED, cobs_decode, cobs_encode, crc16_ccitt_false

nodes = st.integers(1, 127)
u16 = st.integers(0, 0xFFFF)
i32 = st.integers(-(1 << 31), (1 << 31) - 1)

raw = st.builds(RawSample, nodes, u16, u16, u16, u16)
status = st.builds(
    Status,
    nodes,
    st.integers(0, 255),
    st.sampled_from(Mode),
    st.integers(1, 64),
    st.integers(0, 255).map(StatusFlag),
    st.integers(1, 0xFFFFFFFF),
)
integrator = st.one_of(
    st.builds(Position, nodes, u16, st.sampled_from(Axis), st.integers(0, 255).map(IntegratorFlag), i32),
    st.builds(Velocity, nodes, u16, st.sampled_from(Axis), st.integers(0, 255).map(IntegratorFlag), i32),
)


def _command(opcode: Opcode, data: st.DataObject) -> Command:
    node = data.draw(st.integers(0, 127))
    if opcode is Opcode.SET_MODE:
        arg = data.draw(st.sampled_from([0, 1, 2]))
    elif opcode is Opcode.SET_OVERSAMPLE:
        arg = data.draw(st.integers(1, 64))
    elif opcode is Opcode.SET_PERIOD:
        arg = data.draw(st.integers(1, 0xFFFFFFFF))
    else:
        arg = 0
    return Command(node, opcode, arg)


command = st.builds(lambda op, d: _command(op, d), st.sampled_from(Opcode), st.data())
messages = st.one_of(raw, status, integrator, command)


@given(messages)
def test_can_round_trip(msg) -> None:
    arbitration_id, data = encode_can(msg)
    assert arbitration_id <= 0x7FF and len(data) == 8
    assert decode_can(arbitration_id, data) == msg


@given(messages)
def test_uart_round_trip_whole_and_bytewise(msg) -> None:
    frame = encode_uart(msg)
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert UartDecoder().feed(frame) == [msg]
    decoder = UartDecoder()
    events = [e for b in frame for e in decoder.feed(bytes([b]))]
    assert events == [msg]


@given(st.lists(messages, min_size=1, max_size=20), st.randoms(use_true_random=False))
def test_uart_stream_in_random_chunks(msgs, rnd: random.Random) -> None:
    stream = b"".join(encode_uart(m) for m in msgs)
    decoder = UartDecoder()
    events = []
    i = 0
    while i < len(stream):
        step = rnd.randint(1, 40)
        events += decoder.feed(stream[i : i + step])
        i += step
    assert events == msgs
    assert decoder.buffered == 0


@given(st.binary(max_size=600))
def test_cobs_round_trip(data: bytes) -> None:
    enc = cobs_encode(data)
    assert b"\x00" not in enc
    assert cobs_decode(enc) == data


def _valid_messages(events):
    return [e for e in events if not isinstance(e, FrameError)]


@settings(max_examples=300)
@given(st.binary(max_size=400), st.randoms(use_true_random=False))
def test_garbage_never_raises_nor_yields_unchecked_messages(garbage: bytes, rnd: random.Random) -> None:
    decoder = UartDecoder()
    events = []
    i = 0
    while i < len(garbage):
        step = rnd.randint(1, 17)
        events += decoder.feed(garbage[i : i + step])
        i += step
    assert decoder.buffered <= MAX_ENCODED
    # any message that comes out must have passed a CRC: re-encoding it gives a frame that occurs in the input
    for msg in _valid_messages(events):
        assert encode_uart(msg)[:-1] in garbage


@settings(max_examples=300)
@given(st.lists(messages, min_size=2, max_size=8), st.data())
def test_bit_flips_truncations_and_fill_runs_resync(msgs, data) -> None:
    frames = [bytearray(encode_uart(m)) for m in msgs]
    victim = data.draw(st.integers(0, len(frames) - 2))
    action = data.draw(st.sampled_from(["flip", "truncate", "zeros", "ones"]))
    frame = frames[victim]
    if action == "flip":
        pos = data.draw(st.integers(0, len(frame) - 2))
        frame[pos] ^= 1 << data.draw(st.integers(0, 7))
    elif action == "truncate":
        del frame[data.draw(st.integers(0, len(frame) - 2)) : -1]
    elif action == "zeros":
        frame[0:0] = b"\x00" * data.draw(st.integers(1, 50))
    else:
        frame[0:0] = b"\xff" * data.draw(st.integers(1, 200))
    stream = b"".join(frames)
    decoder = UartDecoder()
    events = decoder.feed(stream)
    got = _valid_messages(events)
    refused = [e for e in events if isinstance(e, FrameError)]
    # every refusal is an event and is counted, by its kind
    assert sum(v for k, v in decoder.counters.items() if k != "messages") == len(refused)
    assert decoder.counters["messages"] == len(got)
    if action == "zeros" or (action == "truncate" and len(frame) == 1):
        # idle fill between frames loses nothing; a frame cut to its delimiter is no frame at all
        assert got == (msgs if action == "zeros" else msgs[:victim] + msgs[victim + 1 :]) and not refused
    else:
        # the damaged frame is refused and counted, the others come through: resync within one frame
        assert got == msgs[:victim] + msgs[victim + 1 :]
        assert refused


def test_overlong_run_is_reported_once_then_resyncs() -> None:
    good = encode_uart(RawSample(1, 7, 1, 2, 3))
    decoder = UartDecoder()
    events = decoder.feed(b"\xff" * 1000) + decoder.feed(b"\xff" * 1000 + b"\x00" + good)
    assert [e.kind for e in events if isinstance(e, FrameError)] == [ErrorKind.OVERLONG]
    assert events[-1] == RawSample(1, 7, 1, 2, 3)
    assert decoder.counters == {"overlong": 1, "messages": 1}


@pytest.mark.parametrize(
    ("arbitration_id", "data", "kind"),
    [
        (0x185, bytes(7), ErrorKind.LENGTH),
        (0x180, bytes(8), ErrorKind.IDENTIFIER),  # RAW_SAMPLE from node 0
        (0x385, bytes(8), ErrorKind.UNKNOWN_TYPE),  # type 7
        (0x005, bytes(8), ErrorKind.UNKNOWN_TYPE),  # type 0
        (0x105, bytes.fromhex("0101000000400000"), ErrorKind.VALUE),  # oversample 0
        (0x105, bytes.fromhex("0101410000400000"), ErrorKind.VALUE),  # oversample 65
        (0x105, bytes.fromhex("0101100000000000"), ErrorKind.VALUE),  # period 0
        (0x105, bytes.fromhex("0103100000400000"), ErrorKind.VALUE),  # mode 3
        (0x205, bytes.fromhex("0000030000000000"), ErrorKind.VALUE),  # axis 3
        (0x085, bytes.fromhex("0900000000000000"), ErrorKind.VALUE),  # opcode 9
        (0x085, bytes.fromhex("0100000000000001"), ErrorKind.VALUE),  # padding
        (0x085, bytes.fromhex("0101000000000000"), ErrorKind.VALUE),  # START with an argument
        (0x085, bytes.fromhex("0541000000000000"), ErrorKind.VALUE),  # oversample 65
        (0x085, bytes.fromhex("0400000000000000"), ErrorKind.VALUE),  # period 0
    ],
)
def test_can_refusals(arbitration_id: int, data: bytes, kind: ErrorKind) -> None:
    event = decode_can(arbitration_id, data)
    assert isinstance(event, FrameError) and event.kind is kind


def test_can_refuses_extended_remote_error_frames() -> None:
    for flags in ({"is_extended_id": True}, {"is_remote_frame": True}, {"is_error_frame": True}):
        event = decode_can(0x185, bytes(8), **flags)
        assert isinstance(event, FrameError) and event.kind is ErrorKind.IDENTIFIER
    assert decode_can(0x1FFFFFFF, bytes(8)).kind is ErrorKind.IDENTIFIER


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_can_decode_never_raises(arbitration_id: int, data: bytes) -> None:
    event = decode_can(arbitration_id, data)
    if not isinstance(event, FrameError):
        assert encode_can(event) == (arbitration_id, data)


@pytest.mark.parametrize(
    "msg",
    [
        RawSample(0, 0, 0, 0, 0),
        RawSample(1, 70000, 0, 0, 0),
        Status(1, 1, Mode.RAW, 0, StatusFlag(0), 100),
        Status(1, 1, Mode.RAW, 16, StatusFlag(0), 0),
        Position(1, 0, Axis.X, IntegratorFlag(0), 1 << 31),
        Command(128, Opcode.START),
        Command(1, Opcode.SET_OVERSAMPLE, 65),
        Command(1, Opcode.STOP, 1),
    ],
)
def test_encode_refuses_out_of_range(msg) -> None:
    with pytest.raises(EncodeError):
        encode_can(msg)


def test_crc_is_ccitt_false_not_xmodem() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


def test_node_from_text() -> None:
    from protocol import node_from_text

    assert [node_from_text(t) for t in ("1", "127", "007")] == [1, 127, 7]
    assert node_from_text("0", broadcast=True) == 0
    for bad in ("0", "128", "", "-1", "1.0", " 5", "\u00b2", "\u0665", "1000", "x"):
        assert node_from_text(bad) is None, bad


@settings(max_examples=300, deadline=None)
@given(
    arbitration_id=st.integers(0, (1 << 29) - 1),
    data=st.binary(max_size=8),
    extended=st.booleans(),
    remote=st.booleans(),
    error=st.booleans(),
)
def test_decode_can_message_reads_a_python_can_message_like_decode_can(
    arbitration_id: int, data: bytes, extended: bool, remote: bool, error: bool
) -> None:
    """The duck-typed adapter every CAN reader uses sees exactly what decode_can sees."""
    import can

    from protocol import decode_can_message

    if not extended:
        arbitration_id &= 0x7FF
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended,
                      is_remote_frame=remote, is_error_frame=error, check=False)  # fmt: skip
    # python-can itself empties the data of a remote frame: the adapter decodes what the message holds
    assert decode_can_message(msg) == decode_can(arbitration_id, bytes(msg.data), is_extended_id=extended,
                                                 is_remote_frame=remote, is_error_frame=error)  # fmt: skip
